"""The defaults of an evaluation, as plain literals: what ``advgym-evaluate --help`` shows without loading anything.

The modules that use them (:mod:`advgym.evaluation.settings`, :mod:`advgym.data.continuation`)
import them from here, so the command line's parser, built from this module alone, starts in a
fraction of a second: it needs no torch, scipy or Stable-Baselines3.
"""

from __future__ import annotations

MODES = ("search", "estimate", "both", "select")
"""What an evaluation runs: a failure search, a risk estimate, both, or the ranking of a run's checkpoints."""
ESTIMATORS = {"avf": "avf", "adaptive": "avf-adaptive", "cem": "cem", "cem-avf": "cem+avf", "ams": "ams"}
"""The risk estimators ``estimator`` names, and the name each estimate is reported under."""
PEER_ESTIMATORS = ("cem", "cem-avf", "ams")
"""The peer methods, which steer by robustness (:mod:`~advgym.estimation.peers.cross_entropy`, ``splitting``)."""
COMPARISONS = ("prioritized-replay", "vmc")
"""The baselines ``--compare`` runs beside the AVF methods, on the same budget."""
#: Default episode budget per method (each adversary's search, each estimator), by env id: what a
#: 2-core laptop runs in a couple of minutes. Other envs get :data:`FALLBACK_EPISODES`.
DEFAULT_EPISODES = {"advgym/CartPole-v0": 500, "advgym/Highway-v0": 200, "advgym/HumanoidStand-v0": 300}
FALLBACK_EPISODES = 300
MAX_PLANNED_EPISODES = 10_000_000
"""The most episodes a fixed-budget estimate plans: it draws every episode's x and seed before the first one runs
(about 1 KB each, with its outcome and log record). A target (``precision``, ``certify_below``) draws them as they
run, and a failure search streams them: their caps are unbounded."""
NOISE_LEVELS = (0.0, 0.1, 0.2, 0.3, 0.5)
"""Continuation data's default family: the agent under test (0) and four noisier versions of it (noise levels)."""
DEFAULT_CONTINUATION_EPISODES = 1000
"""Continuation data's default budget (all levels together), from ``benchmarks/continuation.py``."""
