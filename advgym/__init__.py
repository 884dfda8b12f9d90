"""advgym: find and measure the rare catastrophic failures of RL agents (Uesato et al., ICLR 2019).

The public names are imported lazily, so ``import advgym`` stays cheap (it registers the
``advgym/*`` Gymnasium ids and nothing else). The modules live in subpackages by pipeline stage:
``common`` < ``engine`` (episodes) < ``data`` (training data) < ``avf`` < ``search`` and ``estimation`` <
``hardening`` and ``evaluation`` < ``report`` < ``cli``; each imports only the ones before it.
"""

from __future__ import annotations

import importlib
from typing import Any

from advgym import wrappers as wrappers  # registers the advgym/* env ids

__version__ = "0.1.0"

_EXPORTS = {
    "AVFDataCallback": "advgym.data.callbacks",
    "AVFCurriculumCallback": "advgym.hardening.curriculum",
    "make_training_env": "advgym.data.callbacks",
    "FailureDataset": "advgym.data.dataset",
    "AVF": "advgym.avf.model",
    "AVFTrainer": "advgym.avf.trainer",
    "EpisodeOutcome": "advgym.engine.episode",
    "RolloutEngine": "advgym.engine.rollout",
    "run_episodes": "advgym.engine.rollout",
    "load_policy": "advgym.engine.policies",
    "VMCAdversary": "advgym.search.adversaries",
    "PrioritizedReplayAdversary": "advgym.search.adversaries",
    "AVFAdversary": "advgym.search.adversaries",
    "SearchResult": "advgym.search.adversaries",
    "Estimator": "advgym.estimation.base",
    "VMCEstimator": "advgym.estimation.vmc",
    "AVFEstimator": "advgym.estimation.importance",
    "AdaptiveAVFEstimator": "advgym.estimation.stratified",
    "CrossEntropyEstimator": "advgym.estimation.peers.cross_entropy",
    "SplittingEstimator": "advgym.estimation.peers.splitting",
    "Estimate": "advgym.estimation.base",
    "RolloutOptions": "advgym.estimation.base",
    "select_most_reliable": "advgym.estimation.selection",
}

__all__ = ["__version__", "wrappers", *sorted(_EXPORTS)]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'advgym' has no attribute {name!r}")
