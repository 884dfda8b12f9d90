"""Anytime-valid runs: an estimator's episodes in order until its confidence sequence meets a target.

:func:`run_anytime` runs a :class:`~advgym.estimation.estimators.VMCEstimator` or an
:class:`~advgym.estimation.estimators.AVFEstimator` (each says, through ``anytime_items``, which
episodes and which scale) and reads the betting confidence sequence of
:mod:`advgym.estimation.anytime` at its look times. :func:`vmc_items` and :func:`anytime_plan` make
the episodes a prefix of one sequence for every cap, so a resumed run reuses every logged episode.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from typing import Any

import numpy as np

from advgym.engine.sampling import (
    Evaluator,
    Sampler,
    Scorer,
    check_run_args,
    failure_flags,
)
from advgym.estimation.anytime import (
    ANYTIME_NORMALIZER_EPISODES,
    AVF_BLOCK_STREAM,
    BLOCK,
    VMC_BLOCK_STREAM,
    AnytimeResult,
    BettingConfidenceSequence,
    check_schedule,
    describe,
    stopping_rule,
    y_of,
)
from advgym.estimation.blocks import BlockColumn, BlockRows, EpisodeSeeds, proposal_draws
from advgym.estimation.estimates import (
    Estimate,
    vmc_estimate,
)
from advgym.estimation.hedged import run_hedged
from advgym.estimation.proposal import EstimationRecord, ProposalPlan, rejection_sample

__all__ = ["anytime_plan", "run_anytime", "vmc_items"]


def vmc_items(sample: Sampler, episodes: int, seed: int) -> BlockColumn:
    """VMC's first ``episodes`` items, in blocks (block b from ``default_rng([seed, 12, b])``): a prefix for any cap.

    Drawn as they are read (:class:`~advgym.estimation.blocks.BlockColumn`): ``vmc_items(...)[a:b]``
    draws only the blocks rows a..b-1 need.
    """
    return BlockRows(episodes, BLOCK, lambda b: (sample(BLOCK, np.random.default_rng([seed, VMC_BLOCK_STREAM, b])),)
                     ).column(0)  # fmt: skip


def anytime_plan(estimator: Any, sample: Sampler, score: Scorer, episodes: int, seed: int = 0) -> Any:
    """The AVF estimator's plan for an anytime run of up to ``episodes``: the same for every cap, up to its length.

    The pilot (so h) is :meth:`~advgym.estimation.estimators.AVFEstimator.plan`'s; the proposals come in blocks
    (block b by rejection from ``default_rng([seed, 24, b])``), and Ẑ's m does not depend on the cap
    (:data:`ANYTIME_NORMALIZER_EPISODES`), so a resumed run with a larger cap reuses every episode.
    """
    f_pilot, h = estimator.pilot(sample, score, seed)

    def draw(b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        items, acceptance, draws = rejection_sample(sample, lambda y: h(estimator.scores(score, y)), BLOCK,
                                                    np.random.default_rng([seed, AVF_BLOCK_STREAM, b]),
                                                    batch_size=estimator.batch_size)  # fmt: skip
        return items, acceptance, np.array([draws])

    blocks = BlockRows(episodes, BLOCK, draw)  # the proposals are drawn as the episodes read them
    m = estimator.normalizer_samples or estimator.default_normalizer_samples(h(f_pilot), ANYTIME_NORMALIZER_EPISODES)
    z, var_z, floor_mass, lowest = estimator.normalizer(sample, score, h, m, seed)
    return ProposalPlan(blocks.column(0), blocks.column(1), h, z, var_z, m, 0, floor_mass, lowest)  # type: ignore[arg-type]


def _executed_plan(plan: Any, episodes: int) -> Any:
    """``plan``'s first ``episodes`` episodes as arrays (a lazily drawn plan's P_X draws counted over its blocks)."""
    return dataclasses.replace(plan, initial_conditions=plan.initial_conditions[:episodes],
                               acceptance=plan.acceptance[:episodes],
                               proposal_draws=proposal_draws(plan.acceptance, plan.proposal_draws))  # fmt: skip


def run_anytime(
    estimator: Any,
    sample: Sampler,
    evaluate: Evaluator,
    *,
    episodes: int,
    seed: int = 0,
    precision: float | None = None,
    certify_below: float | None = None,
    score: Scorer | None = None,
    theta: Any = None,
    plan: Any = None,
    hedge: bool = True,
) -> Any:
    """Run ``estimator``'s episodes in order until its confidence sequence meets the target, or ``episodes`` (the cap).

    The target is ``precision`` ρ (stop when high / low ≤ ρ²; the estimate sqrt(low · high) is then
    within a factor ρ of p) or ``certify_below`` p₀ (stop when high < p₀ or low > p₀). The bounds
    are checked at :func:`check_schedule`; at a stop the evaluator's iterator is closed, which
    cancels the episodes not yet run. The episodes are a prefix of the same sequence for every cap
    (:func:`vmc_items`, :func:`anytime_plan`), so a run resumed from an episode log with a tighter ρ
    or a larger cap reuses every logged episode and its bounds stay valid (the sequence holds at
    every t, including after a look that said "go on").

    With an :class:`~advgym.estimation.estimators.AVFEstimator` and ``certify_below``, the run is hedged
    (``hedge=True``, :func:`advgym.estimation.hedged.run_hedged`): VMC episodes while the data point to
    p < p₀, the AVF's while they point above, in one confidence sequence, so it is VMC's own run until its first failure
    (an AVF alone needs ≈ w_max times VMC's episodes to certify p < p₀). ``hedge=False`` runs the
    AVF's episodes only.

    Returns:
        An :class:`~advgym.estimation.proposal.EstimationRecord` of the episodes run; its estimate (the
        ordinary fixed-T one of those episodes) carries the :class:`AnytimeResult` as ``anytime``.

    """
    check_run_args(episodes, seed)
    rule = stopping_rule(precision, certify_below)
    confidence = estimator.confidence
    anytime_items = getattr(estimator, "anytime_items", None)
    if anytime_items is None:
        raise ValueError(f"an anytime run needs a VMCEstimator or an AVFEstimator, got {estimator!r}")
    items, acceptance, scale, plan = anytime_items(sample, episodes, seed, score=score, theta=theta, plan=plan)
    is_avf = plan is not None
    if is_avf and hedge and certify_below is not None:
        run = run_hedged(vmc_items(sample, episodes, seed), plan, evaluate, episodes=episodes, seed=seed,
                         certify_below=certify_below, confidence=confidence)  # fmt: skip
        return EstimationRecord(estimator.name, run.initial_conditions, run.seeds, run.failure, run.estimate,
                                acceptance=run.acceptance, plan=run.plan)  # fmt: skip
    seeds = EpisodeSeeds(seed, episodes)
    sequence = BettingConfidenceSequence(confidence, scale.split)
    times = iter(check_schedule(episodes))
    next_check, c, stopped = next(times), [], "cap"
    low = high = 0.0
    start = 0
    while start < episodes and stopped == "cap":
        # The episodes go to the engine in segments that double (the x's and seeds are drawn as they are
        # read), so a run with a cap of 10^12 starts at once; a stop closes the segment, cancelling the rest.
        stop = min(episodes, start + max(BLOCK, start))
        outcomes: Iterator[Any] = iter(evaluate(items[start:stop], seeds[start:stop]))
        try:
            for outcome in outcomes:
                c.append(outcome)
                if len(c) < next_check:
                    continue
                t = len(c)
                new = failure_flags(c[sequence.episodes : t])
                sequence.update(y_of(new, None if acceptance is None else acceptance[sequence.episodes : t], plan))
                low_y, high_y = sequence.bounds()
                low, high = scale.low * low_y, min(1.0, scale.high * high_y)
                reason = rule(low, high)
                if reason is not None or t >= episodes:
                    stopped = reason or "done"
                    break
                next_check = next(times)
        finally:
            close = getattr(outcomes, "close", None)
            if close is not None:
                close()
        if len(c) < stop and stopped == "cap":
            raise RuntimeError(f"evaluate returned {len(c) - start} outcomes for {stop - start} episodes")
        start = stop
    stopped = "cap" if stopped == "done" else stopped
    failure = failure_flags(c)
    t = len(failure)
    if stopped == "cap" and t < episodes:
        raise RuntimeError(f"evaluate returned {t} outcomes for {episodes} episodes")
    executed = _executed_plan(plan, t) if is_avf else None
    if executed is not None:  # the lazily drawn plan's estimate, or the executed one's once all of it ran
        est: Estimate = (executed if t == episodes else plan).estimate(failure, confidence)
    else:
        est = vmc_estimate(failure, confidence)
    result = AnytimeResult(low, high, confidence, t, int(episodes), stopped, precision, certify_below,
                           estimate=math.sqrt(low * high))  # fmt: skip
    result.max_weight = scale.high if is_avf else None
    describe(result, "avf" if is_avf else "vmc", result.max_weight)
    est.anytime = result
    return EstimationRecord(estimator.name, items[:t], seeds[:t], failure, est,
                            acceptance=None if acceptance is None else acceptance[:t], plan=executed)  # fmt: skip
