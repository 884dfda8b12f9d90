"""Estimator curves on outcome pools: P(p̂ ∉ (p/ρ, ρp)) against T for VMC and the AVF estimator.

And the episodes each needs until that probability stays below δ = 5 % (the episodes to 95 %).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import stats

from advgym.estimation import AVFEstimator, Seam, VMCEstimator
from harness.outcome_pool import OutcomePool

RHO, DELTA = 3.0, 0.05


ALPHA, FLOOR = 0.5, 0.1  # the AVF estimator's defaults (advgym.AVFEstimator), the paper's α


NORMALIZER_SAMPLES = 100_000
"""m, the P_X draws behind Ẑ: the floor of the estimator's default (which grows as 100 T), fixed so that
the long horizons of the rare agents stay affordable; Ẑ's error is then ≈ 0.3-2 %, within the interval."""


def grid(t_max: int, points: int = 40, t_min: int = 10) -> np.ndarray:
    """Log-spaced episode counts from ``t_min`` to ``t_max``."""
    return np.unique(np.geomspace(t_min, max(t_max, t_min + 1), points).round().astype(np.int64))


def outside(estimates: np.ndarray, p: float, rho: float = RHO) -> np.ndarray:
    """Whether each estimate misses the open interval (p/ρ, ρp)."""
    return (estimates <= p / rho) | (estimates >= rho * p)


def vmc_curve(pool: OutcomePool, ts: np.ndarray, trials: int, seed: int = 0) -> np.ndarray:
    """P(p̂_VMC ∉ (p/3, 3p)) at every T in ``ts``, over ``trials`` runs of the VMC estimator on the pool."""
    estimator = VMCEstimator()
    misses = np.zeros(len(ts))
    for t in range(trials):
        record = estimator.run(Seam(pool.sample, pool.evaluate), episodes=int(ts[-1]), seed=seed + t)
        misses += outside(record.running_p()[ts - 1], pool.p)
    return misses / trials


def vmc_exact(p: float, ts: np.ndarray, rho: float = RHO) -> np.ndarray:
    """The same probability for VMC exactly: failures ~ Binomial(T, p)."""
    lo = np.floor(ts * p / rho + 1e-12)  # p̂ <= p/ρ  <=>  k <= T p / ρ
    hi = np.ceil(ts * p * rho - 1e-12)  # p̂ >= ρ p  <=>  k >= T p ρ
    return stats.binom.cdf(lo, ts, p) + stats.binom.sf(hi - 1, ts, p)


def proposal_weights(scores: np.ndarray, alpha: float = ALPHA, floor: float = FLOOR) -> np.ndarray:
    """h at every pool entry for the proposal a pilot of the whole pool would fix (q ∝ h · P_X)."""
    f = np.asarray(scores, dtype=np.float64)
    return AVFEstimator(None, alpha=alpha, floor=floor).proposal(f)(f)


def avf_curve(
    pool: OutcomePool, scores: np.ndarray, ts: np.ndarray, trials: int, seed: int = 0, alpha: float = ALPHA,
    floor: float = FLOOR,
) -> np.ndarray:  # fmt: skip
    """P(p̂_AVF ∉ (p/3, 3p)) at every T in ``ts``, over ``trials`` runs of the AVF estimator on the pool."""
    estimator = AVFEstimator(None, alpha=alpha, floor=floor, normalizer_samples=NORMALIZER_SAMPLES)
    score = pool.scorer(scores)
    misses = np.zeros(len(ts))
    for t in range(trials):
        record = estimator.run(Seam(pool.sample, pool.evaluate, score=score), episodes=int(ts[-1]), seed=seed + t)
        misses += outside(record.running_p()[ts - 1], pool.p)
    return misses / trials


def crossing(ts: np.ndarray, miss: np.ndarray, delta: float = DELTA) -> float | None:
    """The T at which P(outside) last falls below δ, interpolated linearly in log T between grid points.

    Between the last grid point at or above δ and the next one (below δ); the first grid point if
    none is above; None if the last one is. Read on one grid for every estimator, so the ratio of
    two crossings does not depend on where each estimator's grid happens to put its points.
    """
    above = np.flatnonzero(miss >= delta)
    if len(above) == 0:
        return float(ts[0])
    i = int(above[-1])
    if i == len(ts) - 1:
        return None
    m0, m1 = float(miss[i]), float(miss[i + 1])
    share = (m0 - delta) / (m0 - m1) if m0 > m1 else 1.0
    return float(np.exp(np.log(ts[i]) + share * (np.log(ts[i + 1]) - np.log(ts[i]))))


def episodes_needed(ts: np.ndarray, miss: np.ndarray, delta: float = DELTA) -> int | None:
    """Smallest T of the grid from which on every point has P(outside) < δ (None if the grid never gets there)."""
    above = np.flatnonzero(miss >= delta)
    if len(above) == 0:
        return int(ts[0])
    if above[-1] == len(ts) - 1:
        return None
    return int(ts[above[-1] + 1])


def avf_episodes(
    pool: OutcomePool, scores: np.ndarray, t_cap: int, trials: int, seed: int, points: int, alpha: float = ALPHA
) -> tuple[np.ndarray, np.ndarray, int | None]:
    """The AVF estimator's curve on a grid whose horizon grows 4× at a time until the curve settles below δ.

    Returns the grid, the curve and the episodes to 95 % (None if not reached by ``t_cap``).
    """
    t_avf = min(1024, t_cap)
    while True:
        ts_avf = grid(t_avf, points)
        avf = avf_curve(pool, scores, ts_avf, trials, seed, alpha=alpha)
        need = episodes_needed(ts_avf, avf)
        if (need is not None and avf[-1] < DELTA / 2) or t_avf >= t_cap:
            return ts_avf, avf, need
        t_avf = min(4 * t_avf, t_cap)


SWEEP_POINTS_PER_DECADE = 16


def sweep_grid(p: float, t_min: int = 10) -> np.ndarray:
    """One log grid for both estimators, 10 ... 100/p (VMC's ρ = 1.5 crossing is ≈ 23/p), 16 points a decade."""
    t_max = int(np.ceil(100 / p))
    points = int(np.ceil(SWEEP_POINTS_PER_DECADE * np.log10(t_max / t_min))) + 1
    return grid(t_max, points, t_min)


def trial_estimates(run_trial: Any, ts: np.ndarray, trials: int, seed: int) -> np.ndarray:
    """(trials, len(ts)) p̂ at every T of ``ts``: trial t is one run of ``ts[-1]`` episodes, seed ``seed + t``."""
    out = np.empty((trials, len(ts)))
    for t in range(trials):
        out[t] = run_trial(int(ts[-1]), seed + t).running_p()[ts - 1]
    return out


def vmc_exact_every_t(p: float, t_max: int, rho: float = RHO, delta: float = DELTA) -> int | None:
    """VMC's episodes to 95 % read at every T from 1 to ``t_max`` (exact binomial): one past the last T at or above δ.

    VMC's curve is not monotone (the failure count is an integer, so (p/ρ, ρp) holds a changing number
    of counts), and its last excursion above δ can fall between the points of any grid.
    """
    ts = np.arange(1, int(t_max) + 1)
    above = np.flatnonzero(vmc_exact(p, ts, rho) >= delta)
    if len(above) == 0:
        return 1
    return None if above[-1] == len(ts) - 1 else int(ts[above[-1]] + 1)
