"""Failure search: adversaries that look for failing initial conditions with few episodes.

Modules: adversaries (VMCAdversary, PrioritizedReplayAdversary, AVFAdversary and their SearchResult).

May import: advgym.wrappers, advgym.common, advgym.engine, advgym.data, advgym.avf.
"""
