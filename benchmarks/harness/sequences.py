"""Anytime-valid runs on outcome pools: one trial's scaled outcomes y, for the confidence sequences read off them."""

from __future__ import annotations

import numpy as np

from advgym.estimation import AVFEstimator
from advgym.estimation.anytime import avf_scale, vmc_items, vmc_scale
from harness.agent_pools import AgentPool

SEED = 20_000


CHUNK = 50
"""Trials whose sequences are computed together (memory: CHUNK × cap floats)."""


def trial_sequences(agent: AgentPool, method: str, cap: int, seed: int) -> tuple[np.ndarray, float, float, float]:
    """(y of the run's ``cap`` episodes, the scale's low and high, the share of δ for y) for one anytime trial."""
    pool = agent.pool
    if method == "vmc":
        items = vmc_items(pool.sample, cap, seed)[:]
        scale = vmc_scale()
        return pool.evaluate(items, items).astype(np.float64), scale.low, scale.high, scale.split
    assert agent.scores is not None
    estimator = AVFEstimator(None)
    plan = estimator.anytime_plan(pool.sample, pool.scorer(agent.scores), cap, seed)
    scale = avf_scale(plan, estimator.confidence)
    c = pool.evaluate(plan.initial_conditions[:], plan.initial_conditions[:])
    y = c * (plan.proposal.min_acceptance / plan.acceptance[:])
    return y, scale.low, scale.high, scale.split
