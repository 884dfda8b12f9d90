"""Exact pool quantities and their pool-bootstrap ranges: the AVF adversary's cost, VMC's, and their ratio.

An outcome pool is N entries (x, Z) drawn once from P_X × P_Z, each with its fixed outcome C. The
AVF adversary (Algorithm 2) on P_X := uniform over the pool, each step drawing ``n`` candidates
with replacement and running the one with the highest f, fails at a step with probability

    q_pool = Σ_r [((N − r + 1)/N)^n − ((N − r)/N)^n] · C_(r)

over the entries sorted by f, highest first (r = 1 is the top): the bracket is the chance that the
step's argmax is the entry of rank r. Tied scores share their bracket, and the argmax picks among
tied candidates in draw order, i.e. uniformly, so a tie group counts with its mean C. Steps are
independent, so the episodes to the first failure are geometric, mean exactly 1/q_pool; the count
is in proposal order, so a lookahead (several proposals in flight) does not change it. The
simulated search of ``failure_search.py`` draws without replacement (an entry runs at most once per
search); the two agree when the search retires few of the entries that decide the argmax, which
``effective_entries`` measures: 1/Σ_i w_i² over the per-entry argmax probabilities w_i, ≈ 2N/n
(so ≥ 200 when N ≥ 100 n; ≈ 4 for the humanoid's former n = 10,000 on 20,000 entries).

The pool is itself a sample of P_X, so every number read off it has a sampling error that search
seeds do not show. ``bootstrap_search`` redraws the pool (N entries with replacement, the AVF's
scores held fixed: it was fitted on training data, not on the pool) and recomputes q_pool, p and
the acceleration factor q_pool/p on each replicate (Efron & Tibshirani 1993, ch. 6 and 13: the
percentile interval). Everything is vectorised numpy: no episode is replayed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

BOOTSTRAP_REPLICATES = 1000
_BOOTSTRAP_STREAM = 53


@dataclass(frozen=True)
class ScoreOrder:
    """A pool's entries sorted by f (ascending), grouped into runs of equal scores."""

    order: np.ndarray
    """Entry indices, by score ascending."""
    starts: np.ndarray
    """Start of each tie group in ``order``."""
    failure_sorted: np.ndarray

    @classmethod
    def of(cls, failure: np.ndarray, scores: np.ndarray) -> ScoreOrder:
        scores = np.asarray(scores, dtype=np.float64)
        failure = np.asarray(failure, dtype=bool)
        if scores.shape != failure.shape or scores.ndim != 1 or len(scores) == 0:
            raise ValueError(f"scores {scores.shape} and failure {failure.shape} must be one non-empty row each")
        order = np.argsort(scores, kind="stable")
        s = scores[order]
        starts = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
        return cls(order, starts, failure[order])

    def groups(self, counts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(entries, failures) per tie group, each entry counted ``counts[i]`` times (default once)."""
        m = np.ones(len(self.order)) if counts is None else np.asarray(counts, dtype=np.float64)[self.order]
        return np.add.reduceat(m, self.starts), np.add.reduceat(m * self.failure_sorted, self.starts)


def _argmax_group_probabilities(sizes: np.ndarray, n: int) -> np.ndarray:
    """P(the highest of n uniform draws over the entries lands in each group); groups by score ascending."""
    total = sizes.sum()
    below = np.cumsum(sizes) / total
    cdf = np.power(below, n)
    return np.diff(np.r_[0.0, cdf])


def exact_search(failure: np.ndarray, scores: np.ndarray, n: int) -> dict[str, float]:
    """q_pool, the expected episodes 1/q_pool and the effective number of entries behind the argmax."""
    groups = ScoreOrder.of(failure, scores)
    sizes, fails = groups.groups()
    w = _argmax_group_probabilities(sizes, n)
    q = float(np.sum(w * fails / sizes))
    return {
        "n_candidates": int(n),
        "q_pool": q,
        "expected_episodes": 1.0 / q if q > 0 else float("inf"),
        "effective_entries": float(1.0 / np.sum(w * w / sizes)),
    }


def bootstrap_search(
    failure: np.ndarray,
    scores: np.ndarray,
    ns: Sequence[int],
    replicates: int = BOOTSTRAP_REPLICATES,
    seed: int = 0,
) -> dict[str, Any]:
    """Pool-bootstrap replicates of 1/p (VMC), 1/q_pool (AVF adversary) at every n, and their ratio.

    Replicate b redraws the N entries with replacement (``np.random.default_rng([seed, 53, b])``):
    entry i appears m_i times, m ~ Multinomial(N, 1/N); q_pool and p are recomputed with those counts.
    A replicate without failures has 1/p = inf (kept: it is a real outcome of the pool's size).
    """
    groups = ScoreOrder.of(failure, scores)
    big_n = len(groups.order)
    vmc = np.empty(replicates)
    avf = {int(n): np.empty(replicates) for n in ns}
    for b in range(replicates):
        rng = np.random.default_rng([seed, _BOOTSTRAP_STREAM, b])
        counts = np.bincount(rng.integers(big_n, size=big_n), minlength=big_n)
        sizes, fails = groups.groups(counts)
        p = fails.sum() / big_n
        vmc[b] = 1.0 / p if p > 0 else np.inf
        mean_c = np.divide(fails, sizes, out=np.zeros_like(fails), where=sizes > 0)
        for n in avf:
            q = float(np.sum(_argmax_group_probabilities(sizes, n) * mean_c))
            avf[n][b] = 1.0 / q if q > 0 else np.inf
    return {"replicates": replicates, "seed": seed, "vmc": vmc, "avf": avf}


def percentile_range(values: np.ndarray, level: float = 0.95) -> list[float]:
    """The bootstrap percentile interval [(1 − level)/2, (1 + level)/2] (inf where replicates were)."""
    v = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ends = np.quantile(v, [(1 - level) / 2, (1 + level) / 2])
    # np.quantile interpolates towards an inf replicate (a search that met no failure) as inf - inf:
    # nan. The end is inf there (costs are never -inf).
    ends = np.where(np.isnan(ends) & np.isinf(v).any(), np.inf, ends)
    return [float(ends[0]), float(ends[1])]


def search_summary(failure: np.ndarray, scores: np.ndarray, ns: Sequence[int], replicates: int = BOOTSTRAP_REPLICATES,
                   seed: int = 0) -> dict[str, Any]:  # fmt: skip
    """Exact costs at every n with their pool-bootstrap 95 % ranges, and the factor VMC / AVF with its range."""
    boot = bootstrap_search(failure, scores, ns, replicates, seed)
    p = float(np.mean(failure))
    out: dict[str, Any] = {
        "replicates": replicates,
        "bootstrap_seed": seed,
        "vmc": {"expected_episodes": 1.0 / p, "range95": percentile_range(boot["vmc"])},
        "avf": {},
    }
    for n in ns:
        exact = exact_search(failure, scores, n)
        with np.errstate(invalid="ignore"):  # inf / inf (a replicate without failures): nan, dropped below
            factor = boot["vmc"] / boot["avf"][int(n)]
        exact["range95"] = percentile_range(boot["avf"][int(n)])
        exact["factor"] = exact["q_pool"] / p
        exact["factor_range95"] = percentile_range(factor[np.isfinite(factor)]) if np.isfinite(factor).any() else None
        exact["pool_over_100n"] = len(failure) / (100 * n)
        out["avf"][str(int(n))] = exact
    return out


def is_variance_ratio(failure: np.ndarray, h: np.ndarray) -> float:
    """VMC's per-episode variance over importance sampling's with proposal q ∝ h on the pool (Z known).

    With P_X uniform over N entries, q_i = h_i / Σh, and the IS estimator C/(N q), its variance is
    Σ_i C_i / (N² q_i) − p² (Owen 2013, §9.1). The ratio is the factor by which IS needs fewer episodes
    for the same standard error: the risk-estimation gain without trials (Ẑ and the pilot ignored).
    """
    c = np.asarray(failure, dtype=bool)
    h = np.asarray(h, dtype=np.float64)
    big_n = len(c)
    q = h / h.sum()
    p = c.mean()
    var_is = float(np.sum(1.0 / (big_n**2 * q[c]))) - p * p
    return float(p * (1 - p) / var_is) if var_is > 0 else float("inf")
