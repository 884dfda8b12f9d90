"""advgym: find and measure the rare catastrophic failures of RL agents (Uesato et al., ICLR 2019).

The public names are imported lazily, so ``import advgym`` stays cheap (it registers the
``advgym/*`` Gymnasium ids and nothing else).
"""

from __future__ import annotations

import importlib
from typing import Any

from advgym import wrappers as wrappers  # registers the advgym/* env ids

__version__ = "0.1.0"

_EXPORTS = {
    "AVFDataCallback": "advgym.callbacks",
    "AVFCurriculumCallback": "advgym.curriculum",
    "make_training_env": "advgym.callbacks",
    "FailureDataset": "advgym.dataset",
    "AVF": "advgym.avf",
    "AVFTrainer": "advgym.avf",
    "EpisodeOutcome": "advgym.rollout",
    "RolloutEngine": "advgym.rollout",
    "run_episodes": "advgym.rollout",
    "load_policy": "advgym.policies",
    "VMCAdversary": "advgym.adversaries",
    "PrioritizedReplayAdversary": "advgym.adversaries",
    "AVFAdversary": "advgym.adversaries",
    "SearchResult": "advgym.adversaries",
    "VMCEstimator": "advgym.estimators",
    "AVFEstimator": "advgym.estimators",
    "AdaptiveAVFEstimator": "advgym.stratified",
    "Estimate": "advgym.estimators",
    "select_most_reliable": "advgym.selection",
}

__all__ = ["__version__", "wrappers", *sorted(_EXPORTS)]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'advgym' has no attribute {name!r}")
