"""Model selection: rank policy checkpoints by estimated failure probability (the paper's Section 4.3).

Failures of good agents are too rare for VMC to tell them apart with a practical budget; the AVF
estimator, queried at each checkpoint's own θ (its training progress and noise), finds the weak
ones' failures quickly. :func:`select_most_reliable` estimates every checkpoint's p with the same
seed (the same proposal randomness for each, so differences come from the agents) and ranks them.

Example:
    >>> import advgym
    >>> from advgym.selection import select_most_reliable
    >>> from advgym.wrappers.synthetic import ConstantActionPolicy
    >>> ranking = select_most_reliable([ConstantActionPolicy(0), ConstantActionPolicy(3)], None,
    ...                                "advgym/Synthetic-v0", episodes=3000, workers=1, progress=False)
    >>> ranking[0].index
    1

"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from advgym.checkpoints import read_index
from advgym.envs import EnvLike
from advgym.estimators import AVFEstimator, Estimate, VMCEstimator


@dataclass
class SelectionResult:
    """One checkpoint's place in the ranking."""

    rank: int
    """1 = the lowest estimated failure probability."""
    index: int
    """Its position in the ``policies`` given."""
    policy: Any
    theta: Any
    """The θ the AVF was queried at (None: the AVF's final agent)."""
    estimate: Estimate

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (the policy as its path, or its repr)."""
        policy = str(self.policy) if isinstance(self.policy, (str, os.PathLike)) else repr(self.policy)
        theta = None if self.theta is None else np.asarray(self.theta, dtype=np.float64).tolist()
        return {"rank": self.rank, "index": self.index, "policy": policy, "theta": theta, **self.estimate.to_dict()}


def checkpoints_from_index(directory: str | os.PathLike[str]) -> tuple[list[Path], list[np.ndarray]]:
    """The checkpoints of ``<directory>/index.json`` and their θ = (progress, noise), in index order.

    That index is what :class:`advgym.AVFDataCallback` writes beside its ``ckpt-*.zip`` files; see
    :func:`advgym.checkpoints.read_index` for its checks.
    """
    entries = read_index(directory)
    return [entry.path for entry in entries], [entry.theta for entry in entries]


def rank(results: Sequence[SelectionResult]) -> list[SelectionResult]:
    """Sort by estimated p (ties: the upper end of the interval, then input order) and number the ranks from 1."""
    ranked = sorted(results, key=lambda r: (r.estimate.p, r.estimate.ci_high, r.index))
    for position, result in enumerate(ranked, start=1):
        result.rank = position
    return ranked


def select_most_reliable(
    policies: Sequence[Any] | str | os.PathLike[str],
    avf: Any,
    env: EnvLike,
    *,
    episodes: int = 1000,
    thetas: Sequence[Any] | None = None,
    seed: int = 0,
    workers: int | None = None,
    progress: bool = True,
    backend: str = "local",
    **estimator_kwargs: Any,
) -> list[SelectionResult]:
    """Estimate every policy's failure probability and rank them, most reliable first.

    Args:
        policies: SB3 models, ``.zip`` paths or callables; or a checkpoint directory with an
            ``index.json`` (its θ are then read from the index unless ``thetas`` is given).
        avf: The AVF (queried at each policy's θ); None ranks by VMC instead.
        env: An env id, a zero-argument factory or an env.
        episodes: Episodes per policy.
        thetas: One θ per policy for the AVF (None: every policy is treated as the final agent).
        seed: The same seed for every policy.
        workers: Worker processes per estimate.
        progress: Show progress bars.
        backend: Where the episodes run: ``"local"`` (processes on this machine) or ``"ray"``.
        **estimator_kwargs: Passed to :class:`~advgym.estimators.AVFEstimator` (e.g. ``alpha``) or
            :class:`~advgym.estimators.VMCEstimator` (``confidence``).

    Returns:
        One :class:`SelectionResult` per policy, ordered by :func:`rank`. Every result carries its
        interval, so read them together: two agents whose intervals overlap are not shown to differ.

    """
    if isinstance(policies, (str, os.PathLike)):
        paths, index_thetas = checkpoints_from_index(policies)
        policies, thetas = paths, (index_thetas if thetas is None else thetas)
    policies = list(policies)
    if not policies:
        raise ValueError("select_most_reliable needs at least one policy")
    if thetas is not None and len(thetas) != len(policies):
        raise ValueError(f"got {len(thetas)} thetas for {len(policies)} policies; give one θ per policy")
    estimator = VMCEstimator(**estimator_kwargs) if avf is None else AVFEstimator(avf, **estimator_kwargs)
    results = []
    for i, policy in enumerate(policies):
        theta = None if thetas is None else thetas[i]
        estimate = estimator.estimate(
            policy, env, episodes=episodes, seed=seed, workers=workers, theta=theta, progress=progress, backend=backend
        )
        results.append(SelectionResult(0, i, policy, theta, estimate))
    return rank(results)
