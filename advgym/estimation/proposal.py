"""The AVF estimator's proposal q ∝ h · p_X: the acceptance function h, the plan fixed before any episode, the sampler.

:class:`Proposal` is h (from the AVF, floored and capped), :class:`ProposalPlan` everything the AVF
estimator fixes before its episodes run (the proposals, their h, the normaliser Ẑ), and
:func:`rejection_sample` draws from q by rejection from P_X. :class:`EstimationRecord` is what one
run of an estimator did (:mod:`advgym.estimation.estimators`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from advgym.engine.sampling import (
    Sampler,
)
from advgym.estimation.estimates import (
    Estimate,
    importance_sampling_estimate,
)

__all__ = ["EstimationRecord", "Proposal", "ProposalPlan", "rejection_sample"]


@dataclass(frozen=True)
class Proposal:
    """h(x) = min(max(f(x)^α, ε), cap) / cap: the rejection sampler's acceptance probability.

    Any h that is fixed before the episodes and positive gives an unbiased estimator, so ε and cap
    may be chosen from a pilot sample of P_X: ε = floor · E_pilot[f^α] keeps q ≥ (ε / Z) p_X
    everywhere (weights at most Z / h_min ≈ 1 + 1/floor), cap = max_pilot max(f^α, ε) raises the
    acceptance rate when f is small everywhere (values above cap are clipped, which only flattens q).
    """

    alpha: float
    epsilon: float
    cap: float

    def __call__(self, f: np.ndarray) -> np.ndarray:
        g = np.maximum(np.power(f, self.alpha), self.epsilon)
        return np.minimum(g, self.cap) / self.cap

    @property
    def min_acceptance(self) -> float:
        return min(self.epsilon, self.cap) / self.cap


@dataclass(frozen=True)
class ProposalPlan:
    """Everything the AVF estimator fixes before any episode runs."""

    initial_conditions: np.ndarray
    """The T proposals x_t ~ q (or pool indices)."""
    acceptance: np.ndarray
    """h(x_t)."""
    proposal: Proposal
    normalizer: float
    """Ẑ, the mean of h over ``normalizer_samples`` fresh draws from P_X."""
    normalizer_variance: float
    normalizer_samples: int
    proposal_draws: int
    floor_mass: float | None = None
    """Share of the normaliser draws at the floor, h = h_min: P_X's mass where the AVF is below its floor."""
    normalizer_min_acceptance: float | None = None
    """The smallest h among the normaliser draws (the certified bound's range is 1 / this)."""

    @property
    def weights(self) -> np.ndarray:
        """Each planned episode's importance weight w_t = Ẑ / h(x_t), so that p̂ = mean(w_t C_t)."""
        return self.normalizer / self.acceptance

    def estimate(self, failure: np.ndarray, confidence: float = 0.95) -> Estimate:
        """:func:`importance_sampling_estimate` from the outcomes C_t of the first ``len(failure)`` planned episodes.

        A prefix is the estimate the first t episodes give (for running estimates and curves).
        """
        c = np.asarray(failure, dtype=bool).reshape(-1)
        if len(c) > len(self.acceptance):
            raise ValueError(f"got {len(c)} outcomes for a plan of {len(self.acceptance)} episodes")
        complete = len(c) == len(self.acceptance)
        return importance_sampling_estimate(
            c,
            self.acceptance[: len(c)],
            self.normalizer,
            self.normalizer_variance,
            min_acceptance=self.proposal.min_acceptance,
            confidence=confidence,
            normalizer_samples=self.normalizer_samples,
            proposal_draws=self.proposal_draws if complete else None,
            floor_mass=self.floor_mass,
            normalizer_min_acceptance=self.normalizer_min_acceptance,
        )


@dataclass
class EstimationRecord:
    """What one run of an estimator did: every episode in order, its outcome, and the estimate."""

    method: str
    initial_conditions: np.ndarray
    """The items that ran (rows of x, or what the sampler hands out), in episode order."""
    seeds: np.ndarray
    failure: np.ndarray
    """C of each episode."""
    estimate: Estimate
    acceptance: np.ndarray | None = None
    """h(x_t): each proposal's probability under q, up to the normaliser Z (importance sampling only)."""
    plan: ProposalPlan | None = None
    safeguard: EstimationRecord | None = None
    """The VMC half of a safeguarded AVF estimate."""

    def running_p(self) -> np.ndarray:
        """p̂ after each episode: entry t - 1 is the estimate the first t episodes give (the point estimate only).

        VMC: the failure fraction so far; importance sampling: Ẑ · mean_{s ≤ t}(C_s / h_s), with the
        plan's Ẑ. What ``plan.estimate(failure[:t]).p`` gives, for every t at once.
        """
        t = np.arange(1, len(self.failure) + 1)
        if self.acceptance is None or self.plan is None:
            return np.cumsum(self.failure) / t
        return self.plan.normalizer * np.cumsum(self.failure / self.acceptance) / t


def rejection_sample(
    sample: Sampler,
    accept: Callable[[np.ndarray], np.ndarray],
    n: int,
    rng: np.random.Generator,
    batch_size: int = 65536,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Draw ``n`` items from q ∝ accept · P_X by rejection (Bucklew 2004, §1.2.2; the paper's Prop. 3.3).

    Each item y ~ P_X is kept with probability ``accept(y)`` ≤ 1, in draw order until ``n`` are kept.

    Returns:
        (items, their acceptance probabilities, number of P_X draws up to the n-th acceptance).

    """
    kept: list[np.ndarray] = []
    kept_h: list[np.ndarray] = []
    accepted = draws = 0
    while accepted < n:
        rate = (accepted + 1) / (draws + 1) if draws else 0.01
        size = int(min(max(1.2 * (n - accepted) / rate, 256), batch_size))
        items = sample(size, rng)
        h = accept(items)
        keep = rng.random(size) < h
        idx = np.flatnonzero(keep)[: n - accepted]
        draws += size if accepted + keep.sum() < n else int(idx[-1]) + 1
        kept.append(items[idx])
        kept_h.append(h[idx])
        accepted += len(idx)
        if draws > 10**10:
            raise RuntimeError("rejection sampling made 1e10 draws; the acceptance probability is ~0")
    return np.concatenate(kept), np.concatenate(kept_h), draws
