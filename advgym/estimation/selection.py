"""Model selection: rank policy checkpoints by an upper confidence bound on their failure probability (Section 4.3).

Failures of good agents are too rare for VMC to tell them apart with a practical budget; the AVF
estimator, queried at each checkpoint's own θ (its training progress and noise), finds the weak
ones' failures quickly. :func:`select_most_reliable` estimates every checkpoint's p with the same
seed (the same proposal randomness for each, so differences come from the agents) and ranks them
with :func:`rank`: by an upper confidence bound on p, the smallest first, so a checkpoint wins by
evidence of reliability rather than by lack of evidence. The default is the certified bound
(``Estimate.certified_high``), which holds whatever the AVF; at budgets T ≪ w_max / p it is
≈ p̂ + w_max ln(1/δ) / T, so it orders policies by the evidence on top of a common allowance, and
when their proposals differ (an AVF queried at different θ) small differences in w_max also move
it. ``by="ci_high"`` ranks by the headline interval instead, which is narrower but rests on the
AVF covering the failure regions (and widens when a checkpoint has too few failures to establish
the AVF's trend). Checkpoints whose bounds are equal (e.g. several with no failure in the same VMC
budget) are tied: their order is drawn at random from the seed, as the paper does, and each result
names the tied set. Picking the smallest
of several noisy estimates biases the winner's own estimate low (the winner's curse), so the chosen
policy is estimated again on fresh episodes, from a different seed stream (``reestimate``).

Example:
    >>> from advgym.estimation import RolloutOptions, select_most_reliable
    >>> from advgym.wrappers.synthetic import ConstantActionPolicy
    >>> ranking = select_most_reliable([ConstantActionPolicy(0), ConstantActionPolicy(3)], None,
    ...                                "advgym/Synthetic-v0", episodes=3000,
    ...                                rollout=RolloutOptions(workers=1, progress=False))
    >>> ranking[0].index
    1

"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from advgym.data.checkpoints import read_index
from advgym.engine.envs import EnvLike
from advgym.engine.policies import PolicyLike
from advgym.engine.sampling import AVFLike, Theta
from advgym.estimation.base import Estimate, EstimationError, Estimator, RolloutOptions
from advgym.estimation.importance import AVFEstimator
from advgym.estimation.vmc import VMCEstimator

__all__ = ["RANK_BY", "SelectionResult", "checkpoints_from_index", "fresh_seed", "rank", "ranking_score",
           "select_most_reliable"]  # fmt: skip


@dataclass
class SelectionResult:
    """One checkpoint's place in the ranking."""

    rank: int
    """1 = the lowest estimated failure probability."""
    index: int
    """Its position in the ``policies`` given."""
    policy: PolicyLike
    theta: Theta
    """The θ the AVF was queried at (None: the AVF's final agent)."""
    estimate: Estimate
    tied: list[int] = field(default_factory=list)
    """Indices of the policies ranked on the same score as this one, itself included (alone: ``[index]``);
    their order among themselves was drawn at random."""
    reestimate: Estimate | None = None
    """The chosen policy only (rank 1, with ``reestimate``): its estimate on fresh episodes, free of the
    selection's bias."""

    @property
    def path(self) -> Path:
        """The policy's file (what an evaluation ranks: its checkpoints), or a TypeError for a policy object."""
        if not isinstance(self.policy, (str, os.PathLike)):
            raise TypeError(f"policy {self.policy!r} is no file")
        return Path(self.policy)

    def to_dict(self) -> dict[str, object]:
        """JSON-able form (the policy as its path, or its repr)."""
        policy = str(self.policy) if isinstance(self.policy, (str, os.PathLike)) else repr(self.policy)
        theta = None if self.theta is None else np.asarray(self.theta, dtype=np.float64).tolist()
        extra = {"tied": list(self.tied), "reestimate": None if self.reestimate is None else self.reestimate.to_dict()}
        return {"rank": self.rank, "index": self.index, "policy": policy, "theta": theta, **self.estimate.to_dict(),
                **extra}  # fmt: skip


def checkpoints_from_index(directory: str | os.PathLike[str]) -> tuple[list[Path], list[np.ndarray]]:
    """The checkpoints of ``<directory>/index.json`` and their θ = (progress, noise), in index order.

    That index is what :class:`advgym.AVFDataCallback` writes beside its ``ckpt-*.zip`` files; see
    :func:`advgym.data.checkpoints.read_index` for its checks.
    """
    entries = read_index(directory)
    return [entry.path for entry in entries], [entry.theta for entry in entries]


SELECTION_NORMALIZER_SAMPLES = 100_000
"""The least P_X draws of each checkpoint's normalising constant, with the default AVF estimator."""

RANK_BY = ("certified_high", "ci_high", "p")
_TIE_STREAM, _REESTIMATE_STREAM = 41, 42


def ranking_score(estimate: Estimate, by: str = "certified_high") -> float:
    """The number :func:`rank` sorts on: the certified upper bound on p (default), the interval's upper end, or p̂.

    An estimate without a certified bound (made before there was one) is ranked by ``ci_high``.
    """
    if by not in RANK_BY:
        raise EstimationError(f"unknown ranking {by!r}; use one of {', '.join(RANK_BY)}")
    if by == "certified_high" and estimate.certified_high is not None:
        return float(estimate.certified_high)
    return float(estimate.ci_high if by != "p" else estimate.p)


def rank(results: Sequence[SelectionResult], *, by: str = "certified_high", seed: int = 0) -> list[SelectionResult]:
    """Order by :func:`ranking_score`, smallest first, ties in an order drawn from ``seed``; number the ranks from 1.

    Scores within a relative 1e-9 of each other are ties (e.g. every policy with no failure in the
    same VMC budget has the same Clopper–Pearson bound): each result's ``tied`` lists the indices of
    its tied set, so a caller can see that the data did not separate them. Ranking by an upper
    bound rather than by p̂ prefers the policy whose risk is shown to be low; by p̂, a policy whose
    failures were not met yet would beat one whose rare failures were.
    """
    rng = np.random.default_rng([seed, _TIE_STREAM])
    items = sorted(results, key=lambda r: (ranking_score(r.estimate, by), r.index))
    scores = [ranking_score(r.estimate, by) for r in items]
    ranked: list[SelectionResult] = []
    start = 0
    while start < len(items):
        end = start + 1
        while end < len(items) and np.isclose(scores[end], scores[start], rtol=1e-9, atol=0.0):
            end += 1
        group = items[start:end]
        tied = sorted(r.index for r in group)
        for i in rng.permutation(len(group)):
            group[i].tied = tied
            ranked.append(group[i])
        start = end
    for position, result in enumerate(ranked, start=1):
        result.rank = position
    return ranked


def fresh_seed(seed: int) -> int:
    """A master seed for the winner's re-estimate, from a stream the ranking's ``seed`` never uses."""
    return int(np.random.SeedSequence([seed, _REESTIMATE_STREAM]).generate_state(1)[0])


def select_most_reliable(
    policies: Sequence[PolicyLike] | str | os.PathLike[str],
    avf: AVFLike | None,
    env: EnvLike,
    *,
    episodes: int = 1000,
    thetas: Sequence[Theta] | None = None,
    seed: int = 0,
    rollout: RolloutOptions | None = None,
    by: str = "certified_high",
    reestimate: bool = True,
    reestimate_episodes: int | None = None,
    estimator: Estimator | None = None,
) -> list[SelectionResult]:
    """Estimate every policy's failure probability and rank them by an upper bound on it, most reliable first.

    Args:
        policies: SB3 models, ``.zip`` paths or callables; or a checkpoint directory with an
            ``index.json`` (its θ are then read from the index unless ``thetas`` is given).
        avf: The AVF (queried at each policy's θ); None ranks by VMC instead.
        env: An env id, a zero-argument factory or an env.
        episodes: Episodes per policy.
        thetas: One θ per policy for the AVF (None: every policy is treated as the final agent).
        seed: The same seed for every policy.
        rollout: How the episodes run (workers, backend, progress bars).
        by: What :func:`rank` sorts on: ``"certified_high"`` (default), ``"ci_high"`` or ``"p"``.
        reestimate: Estimate the chosen policy again on ``reestimate_episodes`` fresh episodes (seed
            :func:`fresh_seed`), into its ``reestimate``: the estimate to report for the winner.
        reestimate_episodes: Episodes of the re-estimate (default: ``episodes``).
        estimator: What estimates each policy (default: ``AVFEstimator(avf)``, or ``VMCEstimator()`` without an
            AVF).

    Returns:
        One :class:`SelectionResult` per policy, ordered by :func:`rank` (ties in an order drawn from
        ``seed``; ``tied`` names them). Every result carries its interval and certified bound, so
        read them together: two agents whose intervals overlap are not shown to differ.

    """
    if isinstance(policies, (str, os.PathLike)):
        paths, index_thetas = checkpoints_from_index(policies)
        policies, thetas = paths, (index_thetas if thetas is None else thetas)
    policies = list(policies)
    if not policies:
        raise EstimationError("select_most_reliable needs at least one policy")
    if thetas is not None and len(thetas) != len(policies):
        raise EstimationError(f"got {len(thetas)} thetas for {len(policies)} policies; give one θ per policy")
    if estimator is None:
        # The same generous normaliser for every checkpoint: the ranking compares certified bounds, whose Ẑ part
        # (an empirical-Bernstein bound over m draws) must be small beside p and alike across checkpoints; the
        # variance-based default sizes m for p̂'s interval alone, per checkpoint.
        m = max(SELECTION_NORMALIZER_SAMPLES, 100 * episodes)
        estimator = VMCEstimator() if avf is None else AVFEstimator(avf, normalizer_samples=m)
    results = []
    for i, policy in enumerate(policies):
        theta = None if thetas is None else thetas[i]
        estimate = estimator.estimate(policy, env, episodes=episodes, seed=seed, theta=theta, rollout=rollout)
        results.append(SelectionResult(0, i, policy, theta, estimate))
    ranked = rank(results, by=by, seed=seed)
    if reestimate:
        best = ranked[0]
        best.reestimate = estimator.estimate(best.policy, env, episodes=reestimate_episodes or episodes,
                                             seed=fresh_seed(seed), theta=best.theta, rollout=rollout)  # fmt: skip
    return ranked
