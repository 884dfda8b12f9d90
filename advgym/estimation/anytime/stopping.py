"""Anytime-valid runs: an estimator's episodes in order until its confidence sequence meets a target.

:func:`run_sequence` runs a sequence of episodes (VMC's :func:`vmc_items`, or the AVF estimator's
plan) and reads the betting confidence sequence of :mod:`advgym.estimation.anytime.sequence` at its look
times, until :func:`stopping_rule` says stop; :meth:`VMCEstimator.run_anytime
<advgym.estimation.vmc.VMCEstimator.run_anytime>` and :meth:`AVFEstimator.run_anytime
<advgym.estimation.importance.AVFEstimator.run_anytime>` call it. The episodes are a prefix of one
sequence for every cap, so a resumed run reuses every logged episode.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Sequence

import numpy as np

from advgym.common.errors import SettingError
from advgym.engine.sampling import Evaluator, Sampler, failure_flags
from advgym.estimation.anytime.blocks import BlockColumn, BlockRows, EpisodeSeeds, proposal_draws
from advgym.estimation.anytime.sequence import (
    BLOCK,
    VMC_BLOCK_STREAM,
    BettingConfidenceSequence,
    Scale,
    check_schedule,
    y_of,
)
from advgym.estimation.base import AnytimeResult, Estimate, EstimationRecord
from advgym.estimation.intervals import vmc_estimate
from advgym.estimation.proposal import ProposalPlan

__all__ = ["VALID_FOR", "anytime_result", "executed_plan", "run_sequence", "stopping_rule", "vmc_items"]

Rule = Callable[[float, float], "str | None"]


def stopping_rule(precision: float | None, certify_below: float | None) -> Rule:
    """``rule(low, high)``: why to stop now ("precision", "below", "above"), or None to go on.

    The one check of an anytime target: exactly one of ρ > 1 and p₀ in (0, 1).
    """
    if (precision is None) == (certify_below is None):
        raise SettingError("give exactly one of {precision} (a factor rho > 1) and {certify_below} (a threshold p0)",
                           "precision", "certify_below")  # fmt: skip
    if precision is not None:
        if not 1.0 < precision < float("inf"):
            raise SettingError(f"{{precision}} must be a factor rho > 1 (e.g. 3: p known to within 3x), got "
                               f"{precision!r}", "precision")  # fmt: skip
        square = float(precision) ** 2
        return lambda low, high: "precision" if low > 0.0 and high <= square * low else None
    assert certify_below is not None
    if not 0.0 < certify_below < 1.0:
        raise SettingError(f"{{certify_below}} must be a threshold p0 in (0, 1), got {certify_below!r}",
                           "certify_below")  # fmt: skip
    p0 = float(certify_below)
    return lambda low, high: "below" if high < p0 else "above" if low > p0 else None


VALID_FOR = {
    "vmc": "independent episodes from P_X; nothing else",
    "avf": "independent episodes and Ẑ's draws; any AVF (nothing assumed about where the failures are: the floor "
    "bounds every weight)",
}


def anytime_result(
    low: float, high: float, confidence: float, episodes: int, cap: int, stopped: str, *,
    precision: float | None, certify_below: float | None, method: str, max_weight: float | None,
    valid_for: str | None = None, notes: Sequence[str] = (),
) -> AnytimeResult:  # fmt: skip
    """The :class:`~advgym.estimation.base.AnytimeResult` of a run: its decision, its one-line message, its notes."""
    pct = f"{100 * confidence:g} %"
    where = f"at episode {episodes} of {cap}"
    seq = f"[{low:.3g}, {high:.3g}]"
    estimate = math.sqrt(low * high)
    decision = None
    if certify_below is not None:
        p0 = f"{certify_below:.3g}"
        decision = {"below": "p < p0", "above": "p > p0"}.get(stopped, "undecided")
        if stopped == "below":
            message = f"certified: p < {p0} at {pct} (stopped {where}; confidence sequence {seq})"
        elif stopped == "above":
            message = f"certified: p > {p0} at {pct} (stopped {where}; confidence sequence {seq})"
        else:
            message = (f"undecided: p0 = {p0} is inside the {pct} confidence sequence {seq} after all "
                       f"{cap} episodes (the cap)")  # fmt: skip
    elif stopped == "precision":
        message = (f"p = {estimate:.3g} within a factor {precision:g} at {pct} (stopped {where}: "
                   f"the confidence sequence {seq} has high/low ≤ {precision:g}²)")  # fmt: skip
    else:
        ratio = "∞" if low == 0 else f"{math.sqrt(high / low):.3g}"
        message = (f"precision {precision:g} not reached in {cap} episodes (the cap): the {pct} "
                   f"confidence sequence {seq} is a factor {ratio} wide")  # fmt: skip
    all_notes = list(notes)
    if method != "vmc" and max_weight is not None:
        all_notes.append(
            f"valid for any AVF, at the price of the largest weight w_max = {max_weight:.3g}: with no failure seen, "
            f"certifying p < p0 takes ≈ {max_weight:.3g} × 4.4 / p0 episodes (VMC's sequence: 4.3 / p0); a faster "
            "answer would rest on the AVF covering every failure region, which these bounds do not assume"
        )
    all_notes.append(
        "the headline ci_low/ci_high is a fixed-T interval, not valid under optional stopping; use these bounds"
    )
    return AnytimeResult(low, high, confidence, episodes, cap, stopped, precision, certify_below, estimate=estimate,
                         decision=decision, message=message,
                         valid_for=valid_for or VALID_FOR.get(method, VALID_FOR["avf"]), max_weight=max_weight,
                         notes=tuple(all_notes))  # fmt: skip


def vmc_items(sample: Sampler, episodes: int, seed: int) -> BlockColumn:
    """VMC's first ``episodes`` items, in blocks (block b from ``default_rng([seed, 12, b])``): a prefix for any cap.

    Drawn as they are read (:class:`~advgym.estimation.anytime.blocks.BlockColumn`): ``vmc_items(...)[a:b]``
    draws only the blocks rows a..b-1 need.
    """
    return BlockRows(episodes, BLOCK, lambda b: (sample(BLOCK, np.random.default_rng([seed, VMC_BLOCK_STREAM, b])),)
                     ).column(0)  # fmt: skip


def executed_plan(plan: ProposalPlan, episodes: int) -> ProposalPlan:
    """``plan``'s first ``episodes`` episodes as arrays (a lazily drawn plan's P_X draws counted over its blocks)."""
    return dataclasses.replace(plan, initial_conditions=plan.initial_conditions[:episodes],
                               acceptance=plan.acceptance[:episodes],
                               proposal_draws=proposal_draws(plan.acceptance, plan.proposal_draws))  # fmt: skip


def run_sequence(
    method: str,
    evaluate: Evaluator,
    items: np.ndarray | BlockColumn,
    plan: ProposalPlan | None,
    scale: Scale,
    *,
    episodes: int,
    seed: int,
    precision: float | None,
    certify_below: float | None,
    confidence: float,
) -> EstimationRecord:
    """Run ``items`` in order until the confidence sequence meets the target, or ``episodes`` (the cap).

    The target is ``precision`` ρ (stop when high / low ≤ ρ²; the estimate sqrt(low · high) is then
    within a factor ρ of p) or ``certify_below`` p₀ (stop when high < p₀ or low > p₀). The bounds
    are checked at :func:`~advgym.estimation.anytime.sequence.check_schedule`; at a stop the evaluator's
    iterator is closed, which cancels the episodes not yet run. The episodes are a prefix of the same
    sequence for every cap (:func:`vmc_items`, the AVF estimator's ``anytime_plan``), so a run resumed
    from an episode log with a tighter ρ or a larger cap reuses every logged episode and its bounds stay
    valid (the sequence holds at every t, including after a look that said "go on"). With a ``plan``
    (the AVF estimator's), the bet is on y = C h_min / h and ``scale`` turns its mean into p.

    Returns:
        An :class:`~advgym.estimation.base.EstimationRecord` of the episodes run; its estimate (the
        ordinary fixed-T one of those episodes) carries the :class:`~advgym.estimation.base.AnytimeResult`.

    """
    rule = stopping_rule(precision, certify_below)
    acceptance = None if plan is None else plan.acceptance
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
        outcomes: Iterator[object] = iter(evaluate(items[start:stop], seeds[start:stop]))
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
    executed = None if plan is None else executed_plan(plan, t)
    if plan is not None and executed is not None:  # the lazily drawn plan's estimate, or the executed one's
        est: Estimate = (executed if t == episodes else plan).estimate(failure, confidence)
    else:
        est = vmc_estimate(failure, confidence)
    max_weight = scale.high if plan is not None else None
    result = anytime_result(low, high, confidence, t, int(episodes), stopped, precision=precision,
                            certify_below=certify_below, method="vmc" if plan is None else "avf",
                            max_weight=max_weight)  # fmt: skip
    return EstimationRecord(method, items[:t], seeds[:t], failure, dataclasses.replace(est, anytime=result),
                            acceptance=None if acceptance is None else acceptance[:t], plan=executed)  # fmt: skip
