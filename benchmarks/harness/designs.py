"""The adaptive AVF estimator's designs (stratified, staged, both) replayed on outcome pools.

For each design, the episodes to 95 % (p̂ within a factor 3 of p) with a pool-bootstrap range.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from advgym.estimation import AdaptiveAVFEstimator, Seam
from harness.agent_pools import AgentPool
from harness.curves import DELTA, NORMALIZER_SAMPLES, outside

DESIGNS: dict[str, dict[str, Any]] = {
    "stratified": {"stratify": True, "stages": 1, "alpha": 0.5},
    "staged": {"stratify": False, "stages": 2, "alpha": "pilot"},
    "stratified+staged": {"stratify": True, "stages": 2, "alpha": "pilot"},
}


STEP = 1.25


BOOTSTRAP = 200


def design_point(agent: AgentPool, labels: np.ndarray, design: dict[str, Any], t: int, trials: int, seed: int) -> dict:
    """``trials`` estimates of T = t episodes: misses of (p/3, 3p), coverage of both upper ends, p̂ / p."""
    assert agent.scores is not None
    pool, p = agent.pool, agent.p
    estimator = AdaptiveAVFEstimator(None, normalizer_samples=NORMALIZER_SAMPLES, **design)
    score, sample_components = pool.scorer(agent.scores), pool.component_sampler(labels)
    seam = Seam(pool.sample, pool.evaluate, score=score, sample_components=sample_components)
    ests = [estimator.run(seam, episodes=t, seed=seed + i).estimate for i in range(trials)]
    p_hat = np.array([e.p for e in ests])
    return {
        "episodes": t,
        "outside": outside(p_hat, p).tolist(),
        "covered": [bool(e.ci_low <= p <= e.ci_high) for e in ests],
        "certified": [bool(p <= (e.certified_high or 1.0)) for e in ests],
        "p_hat_over_p": (p_hat / p).tolist(),
    }


def needed(ts: np.ndarray, miss: np.ndarray) -> int | None:
    """Smallest evaluated T from which every larger evaluated T misses with probability < δ (None: not on the grid)."""
    above = np.flatnonzero(np.asarray(miss) >= DELTA)
    if len(above) == 0:
        return int(ts[0])
    if above[-1] == len(ts) - 1:
        return None
    return int(ts[above[-1] + 1])


def bootstrap_range(points: list[dict], trials: int, seed: int) -> list[float]:
    """2.5-97.5 % range of :func:`needed` over resamples of each T's trials (a resampled miss count is binomial).

    A resample with no crossing on the grid counts as +inf (shown as "> the grid's top").
    """
    ts = np.array([q["episodes"] for q in points])
    miss = np.array([q["outside"] for q in points])
    rng = np.random.default_rng(seed)
    boot = [needed(ts, rng.binomial(trials, miss) / trials) for _ in range(BOOTSTRAP)]
    spread = np.array([np.inf if b is None else b for b in boot], dtype=np.float64)
    return [float(np.percentile(spread, 2.5, method="lower")), float(np.percentile(spread, 97.5, method="higher"))]


def design_row(agent: AgentPool, labels: np.ndarray, design: dict[str, Any], start: int, trials: int, seed: int,
               t_cap: int) -> dict[str, Any]:  # fmt: skip
    """Walk the grid from ``start`` (see the module docstring) and read the episodes to 95 %."""
    points: dict[int, dict] = {}

    def miss(t: int) -> float:
        if t not in points:
            points[t] = design_point(agent, labels, design, t, trials, seed)
        return float(np.mean(points[t]["outside"]))

    t = max(int(start), 10)
    if miss(t) < DELTA:
        low_run = 0
        while low_run < 2 and t > 10:
            t = max(10, round(t / STEP))
            low_run = low_run + 1 if miss(t) >= DELTA else 0
    else:
        while miss(t) >= DELTA and t < t_cap:
            t = min(t_cap, round(t * STEP))
        below = 0  # on until two points in a row are below δ (the bootstrap stands on them), or the cap
        while below < 2 and t < t_cap:
            t = min(t_cap, round(t * STEP))
            below = below + 1 if miss(t) < DELTA else 0
    rows = sorted(points.values(), key=lambda r: r["episodes"])
    summary = [{"episodes": r["episodes"], "outside": float(np.mean(r["outside"])),
                "coverage": float(np.mean(r["covered"])), "certified_coverage": float(np.mean(r["certified"])),
                "mean_p_hat_over_p": float(np.mean(r["p_hat_over_p"])),
                "se_p_hat_over_p": float(np.std(r["p_hat_over_p"], ddof=1) / np.sqrt(len(r["p_hat_over_p"])))}
               for r in rows]  # fmt: skip
    return {
        "design": design,
        "episodes_to_95": needed(np.array([q["episodes"] for q in summary]), np.array([q["outside"] for q in summary])),
        "episodes_to_95_range": bootstrap_range(summary, trials, seed),
        "points": summary,
    }
