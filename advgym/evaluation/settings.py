"""What ``advgym-evaluate`` runs: :class:`EvaluationSettings` (its options) and the defaults they fall back on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from advgym.common.defaults import DEFAULT_EPISODES, ESTIMATORS, FALLBACK_EPISODES, MODES, PEER_ESTIMATORS
from advgym.common.errors import SettingError
from advgym.data.continuation import (
    DEFAULT_CONTINUATION_EPISODES,
)
from advgym.engine.envs import EnvLike
from advgym.engine.policies import Policy
from advgym.engine.rollout import RolloutEngine
from advgym.engine.sampling import check_planned_episodes, check_run_args
from advgym.estimation.anytime import stopping_rule
from advgym.estimation.proposal import check_alpha

__all__ = [
    "DEFAULT_EPISODES",
    "ESTIMATORS",
    "FALLBACK_EPISODES",
    "MODES",
    "PEER_ESTIMATORS",
    "EvaluationSettings",
    "rollout_engine",
]


@dataclass(frozen=True)
class EvaluationSettings:
    """How ``advgym-evaluate`` evaluates a policy (its options, with the same names)."""

    mode: str = "both"
    """``"search"``, ``"estimate"``, ``"both"`` or ``"select"`` (rank the run's checkpoints)."""
    episodes: int | None = None
    """Episode budget per method (default: :data:`DEFAULT_EPISODES` for the env)."""
    alpha: float | str | None = None
    """The AVF estimator's exponent α; ``"pilot"`` (adaptive only): ½ in the first stage, then chosen per component
    from the stages before; None: the estimator's default (0.5 for ``"avf"``, ``"pilot"`` for ``"adaptive"``)."""
    estimator: str = "avf"
    """The risk estimator: ``"avf"`` (:class:`~advgym.estimation.importance.AVFEstimator`) or ``"adaptive"``
    (:class:`~advgym.estimation.stratified.AdaptiveAVFEstimator`: stratified by P_X's components, in two stages)."""
    arch: str = "mlp"
    """AVF architecture to fit (``"mlp"`` or ``"dnd"``) when no AVF is given."""
    workers: int | None = None
    """Rollout worker processes (default: one per core)."""
    seed: int = 0
    """Fixes every proposal and episode seed."""
    deterministic: bool = True
    """Deterministic actions (else sampled, seeded per episode)."""
    compare_vmc: bool = False
    """Also run VMC on the same budget (a search beside the AVF adversary's, an estimate beside the AVF estimator's)."""
    compare_replay: bool = False
    """Also search by prioritized replay of the training data's failures, on the same budget."""
    device: str = "cpu"
    """Torch device for the policy and the AVF."""
    backend: str = "local"
    """``"local"`` or ``"ray"``."""
    continuation_episodes: int = DEFAULT_CONTINUATION_EPISODES
    """Without training data or an AVF: episodes of the policy under exploration noise to fit the AVF on."""
    precision: float | None = None
    """Estimate until a confidence sequence certifies p to within this factor ρ (``episodes`` is the cap)."""
    certify_below: float | None = None
    """Estimate until a confidence sequence decides p < p₀ or p > p₀ at this p₀ (``episodes`` is the cap)."""
    harder_starts: bool = False
    """Fit the AVF on continuation data that include the domain's harder starts (the policy under test, noise-free,
    from a wider P_X; :mod:`advgym.data.continuation`), in place of the training data of the final agent's run. Off:
    a run's training data, and continuation data of the noise levels alone, as without the option."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise SettingError(f"unknown {{mode}} {self.mode!r}; use one of {', '.join(MODES)}", "mode")
        if self.episodes is not None:
            check_run_args(self.episodes, self.seed)
        check_run_args(1, self.seed)
        if self.estimator not in ESTIMATORS:
            raise SettingError(f"unknown {{estimator}} {self.estimator!r}; use one of {', '.join(ESTIMATORS)}",
                               "estimator")  # fmt: skip
        if self.alpha is None:  # the estimator's own default
            object.__setattr__(self, "alpha", "pilot" if self.estimator == "adaptive" else 0.5)
        if self.alpha == "pilot" and self.estimator != "adaptive":
            raise SettingError("{alpha} 'pilot' (chosen from the first stage) needs {estimator} adaptive",
                               "alpha", "estimator")  # fmt: skip
        check_alpha(self.alpha, pilot=self.estimator == "adaptive")
        if self.workers is not None and (
            not isinstance(self.workers, (int, np.integer)) or isinstance(self.workers, bool) or self.workers < 1
        ):
            raise SettingError(f"{{workers}} must be a positive integer, got {self.workers!r}", "workers")
        n = self.continuation_episodes
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 2:
            raise SettingError(f"{{continuation_episodes}} must be an integer >= 2, got {n!r}", "continuation_episodes")
        check_planned_episodes(int(n), "continuation_episodes", targets=False)
        if not isinstance(self.harder_starts, (bool, np.bool_)):
            raise SettingError(f"{{harder_starts}} is on or off (True or False), got {self.harder_starts!r}",
                               "harder_starts")  # fmt: skip
        target = ("precision", "certify_below", "mode")
        if self.precision is not None or self.certify_below is not None:
            stopping_rule(self.precision, self.certify_below)  # the one check of a target
            if self.mode not in ("estimate", "both"):
                raise SettingError(f"{{precision}} and {{certify_below}} stop the risk estimation; use {{mode}} "
                                   f"estimate or both, not {self.mode}", *target)  # fmt: skip
        fixed_budget = self.mode != "search" and self.precision is None and self.certify_below is None
        if self.episodes is not None and fixed_budget:
            check_planned_episodes(int(self.episodes))  # refused at once, not allocated or drawn for ever
        if self.estimator in PEER_ESTIMATORS and (
            self.mode not in ("estimate", "both") or self.precision is not None or self.certify_below is not None
        ):
            raise SettingError(f"{{estimator}} {self.estimator} is a fixed-budget risk estimate; use {{mode}} "
                               "estimate or both, without {precision} or {certify_below}",
                               "estimator", *target)  # fmt: skip
        if self.estimator == "adaptive":
            if self.mode not in ("estimate", "both"):
                raise SettingError(f"{{estimator}} adaptive runs the risk estimation; use {{mode}} estimate or both, "
                                   f"not {self.mode}", "estimator", "mode")  # fmt: skip
            if self.precision is not None or self.certify_below is not None:
                raise SettingError("{precision} and {certify_below} run the plain AVF estimator's confidence "
                                   "sequence, and {estimator} adaptive is a fixed-budget design (its stages and "
                                   "allocation are fixed by {episodes}); drop them or use {estimator} avf",
                                   "precision", "certify_below", "estimator", "episodes")  # fmt: skip

    def budget(self, env_id: str) -> int:
        """The episode budget per method for ``env_id``."""
        return int(self.episodes) if self.episodes is not None else DEFAULT_EPISODES.get(env_id, FALLBACK_EPISODES)


def rollout_engine(policy: Policy, env: EnvLike, settings: EvaluationSettings) -> RolloutEngine:
    """A rollout engine for ``policy`` in ``env`` with the settings' workers, actions and backend."""
    return RolloutEngine(policy, env, workers=settings.workers, deterministic=settings.deterministic, progress=False,
                         backend=settings.backend)  # fmt: skip
