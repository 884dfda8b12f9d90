"""The evaluation of one policy, as ``advgym-evaluate`` runs it: find the inputs, fit the AVF, search, estimate.

Modules: pipeline (evaluate: the whole run, and the search phase), settings (EvaluationSettings and the defaults),
result (Evaluation: what a run produced), estimate (the risk estimation phase), ranking (--mode select).

May import: advgym.wrappers, advgym.common, advgym.engine, advgym.data, advgym.avf, advgym.search, advgym.estimation.
"""

from __future__ import annotations

from typing import Any

from advgym._compat import moved_attribute


def __getattr__(name: str) -> Any:
    # The names of the flat module ``advgym.evaluation`` of advgym 0.1, for one release (with a DeprecationWarning).
    return moved_attribute(__name__, name)
