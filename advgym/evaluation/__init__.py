"""The evaluation of one policy, as ``advgym-evaluate`` runs it: find the inputs, fit the AVF, search, estimate.

Modules: pipeline (evaluate: the whole run, and the search phase), settings (EvaluationSettings and the defaults),
result (Evaluation: what a run produced), estimate (the risk estimation phase), ranking (--mode select).

May import: advgym.wrappers, advgym.common, advgym.engine, advgym.data, advgym.avf, advgym.search, advgym.estimation.
"""
