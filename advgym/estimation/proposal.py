"""The AVF estimator's proposal q ∝ h · p_X: the acceptance function h, the plan fixed before any episode, the sampler.

:class:`Proposal` is h (from the AVF, floored and capped), :class:`ProposalPlan` everything the AVF
estimator fixes before its episodes run (the proposals, their h, the normaliser Ẑ),
:func:`rejection_sample` draws from q by rejection from P_X, and :func:`importance_sampling_estimate`
is the estimate of Algorithm 1 on the outcomes of a plan's episodes
(:class:`~advgym.estimation.importance.AVFEstimator` runs them).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from advgym.common.errors import SettingError
from advgym.engine.sampling import Sampler
from advgym.estimation.base import Estimate, WeightDetails
from advgym.estimation.intervals import (
    certified_upper_bound,
    check_confidence,
    failure_weight_warnings,
    gamma_interval,
    unseen_failure_weight,
)

__all__ = [
    "AVF_INTERVAL_ASSUMPTION",
    "Proposal",
    "ProposalPlan",
    "check_alpha",
    "importance_sampling_estimate",
    "rejection_sample",
]

AVF_INTERVAL_ASSUMPTION = (
    "assumes the AVF covers the failure regions (an unseen failure weighs at most 5x the heaviest seen, "
    "and below the AVF's floor failures follow its calibration trend); certified_high assumes nothing"
)


def check_alpha(alpha: object, *, pilot: bool = False) -> None:
    """The one check of the proposal's exponent α: a finite positive number (with ``pilot``, also ``"pilot"``).

    The estimators' constructors and :class:`~advgym.evaluation.settings.EvaluationSettings` call it, and
    ``advgym-evaluate --alpha`` gets its message in flags (a :class:`~advgym.common.errors.SettingError`).
    """
    if pilot and isinstance(alpha, str) and alpha == "pilot":
        return
    if (
        not isinstance(alpha, (int, float, np.integer, np.floating))
        or isinstance(alpha, bool)
        or not (0.0 < float(alpha) < math.inf)
    ):
        also = " or 'pilot'" if pilot else ""
        raise SettingError(f"{{alpha}} must be a finite positive number{also} (0.5 is variance-optimal for an exact "
                           f"AVF), got {alpha!r}", "alpha")  # fmt: skip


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

    def running_p(self, failure: np.ndarray) -> np.ndarray:
        """p̂ after each of the first ``len(failure)`` episodes: Ẑ · mean_{s ≤ t}(C_s / h_s), for every t at once.

        What ``plan.estimate(failure[:t]).p`` gives (the point estimate only).
        """
        c = np.asarray(failure, dtype=bool).reshape(-1)
        t = np.arange(1, len(c) + 1)
        return self.normalizer * np.cumsum(c / np.asarray(self.acceptance[: len(c)])) / t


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


def importance_sampling_estimate(
    failure: np.ndarray,
    acceptance: np.ndarray,
    normalizer: float,
    normalizer_variance: float = 0.0,
    *,
    min_acceptance: float,
    confidence: float = 0.95,
    normalizer_samples: int | None = None,
    proposal_draws: int | None = None,
    floor_mass: float | None = None,
    normalizer_min_acceptance: float | None = None,
    method: str = "avf",
) -> Estimate:
    """Run the AVF estimator on arrays: outcomes C_t of episodes from x_t ~ q, with q = h p_X / Z.

    Estimates p = E_{P_X}[C] by p̂ = Ẑ · mean_t(C_t / h(x_t)) — Algorithm 1's ``Z S / T`` — i.e. the
    importance weights are w_t = p_X/q = Ẑ / h(x_t) (Section 3.2). p̂ is unbiased when Ẑ is an
    unbiased estimate of Z = E_{P_X}[h] independent of the episodes (or exact) and h > 0 wherever the
    agent can fail. Its variance, by the delta method over the two independent means (exact for a
    product of independent means), is Z² Var(S̄) + S̄² Var(Ẑ) + Var(S̄) Var(Ẑ) with plug-in estimates.

    The headline interval is :func:`gamma_interval` (Fay & Feuer 1997) with that variance and "one
    more failure" of weight w*. The weights are heavy-tailed: the failures the AVF under-rates are
    rare under q, carry large weights and are mostly not seen at a budget T, so w* = the largest
    *observed* failing weight leaves the interval too narrow (80 % coverage on a real agent), while
    the largest *possible* weight Ẑ / h_min makes it 30-100× p wide. w* is the largest of

    * the heaviest failure seen, times :data:`TAIL_FACTOR` (5) — but no heavier than the heaviest
      episode: a failure the proposal met less often than those seen may weigh up to 5× more;
    * T a_F r_F⁺, capped at Ẑ / h_min: the most one more failure can add where the AVF is below its
      floor — the region holds P_X-mass a_F (``floor_mass``, from the normaliser draws; else estimated
      from the episodes), fails at a rate r_F⁺ at most (:func:`floor_rate_upper`, the AVF's
      calibration trend extrapolated to the floor), and there q is P_X itself, the AVF blind.

    With no failures w* = Ẑ⁺ / h_min (Ẑ⁺ = Ẑ + z·se(Ẑ)), which is rigorous up to Ẑ: p = E_q[w C] ≤
    w_max · P_q(C = 1), and 0 failures in T bound P_q(C = 1) by ≈ -ln(δ/2) / T. The interval rests on
    :data:`AVF_INTERVAL_ASSUMPTION`; ``certified_high`` (:func:`certified_upper_bound`) does not.

    Args:
        failure: C_t, shape (T,).
        acceptance: h(x_t) in (0, 1], shape (T,).
        normalizer: Ẑ (or the exact Z).
        normalizer_variance: Var(Ẑ), i.e. sample variance of h / m; 0 for an exact Z.
        min_acceptance: The smallest value h can take (the floor), for the zero-failure bound.
        confidence: Interval level.
        normalizer_samples: m, for the certified bound on Z, and reported.
        proposal_draws: P_X draws of the rejection sampler, reported as is.
        floor_mass: P_X(h = h_min), the share of P_X below the AVF's floor (None: estimated from the
            episodes, Ẑ · #floor episodes / (T h_min)).
        normalizer_min_acceptance: The smallest h among the m normaliser draws (None: h_min).
        method: Name in the result.

    """
    check_confidence(confidence)
    c = np.asarray(failure, dtype=bool).ravel()
    h = np.asarray(acceptance, dtype=np.float64).ravel()
    if len(c) == 0 or c.shape != h.shape:
        raise ValueError(f"failure and acceptance must be non-empty and of one shape, got {c.shape} and {h.shape}")
    if not np.all((h > 0.0) & (h <= 1.0)):
        raise ValueError("acceptance probabilities must lie in (0, 1]")
    t, k = len(c), int(c.sum())
    s = c / h
    s_bar = float(s.mean())
    var_s = float(s.var(ddof=1)) / t if t > 1 else 0.0
    z = float(normalizer)
    p = z * s_bar
    var = z * z * var_s + s_bar * s_bar * normalizer_variance + var_s * normalizer_variance
    w = z / h
    fw = w[c]
    w_star, w_max = unseen_failure_weight(
        c, h, z, normalizer_variance, min_acceptance=min_acceptance, floor_mass=floor_mass,
        normalizer_min_acceptance=normalizer_min_acceptance, confidence=confidence,
    )  # fmt: skip
    low, high = gamma_interval(p, var, w_star / t, confidence)
    certified = certified_upper_bound(
        c, h, z, normalizer_variance, min_acceptance=min_acceptance, normalizer_samples=normalizer_samples,
        normalizer_min_acceptance=normalizer_min_acceptance, confidence=confidence,
    )  # fmt: skip
    ess = float(w.sum() ** 2 / (w * w).sum())
    ess_f = float(fw.sum() ** 2 / (fw * fw).sum()) if k else 0.0
    warnings = failure_weight_warnings(t, fw, high)
    if normalizer_variance > (0.1 * z) ** 2:
        warnings.append("the normalising constant Z is uncertain by more than 10%; raise normalizer_samples")
    if p > 1.0:
        # The unbiased weighted mean can exceed 1 with few episodes; a probability cannot.
        warnings.append(f"the importance-sampling mean {p:.3g} exceeds 1 (too few episodes); p reported as 1")
        p = 1.0
    details = WeightDetails(ess, ess_f, float(fw.max()) if k else w_max, normalizer=z,
                            normalizer_samples=normalizer_samples, proposal_draws=proposal_draws)  # fmt: skip
    return Estimate(p, math.sqrt(var), low, high, confidence, t, k, method, warnings=tuple(warnings),
                    certified_high=certified, assumption=AVF_INTERVAL_ASSUMPTION, details=details)  # fmt: skip
