"""Hardening an agent: training it on its own failures, found by the AVF.

Modules: curriculum (AVFCurriculumCallback, which replays during training the starts the AVF says the agent fails
on).

May import: advgym.wrappers, advgym.common, advgym.engine, advgym.data, advgym.avf, advgym.search, advgym.estimation.
"""
