"""Certify p < p₀ or p > p₀ with the AVF without waiting longer than Monte Carlo.

Why the AVF alone is slow at "p < p₀". Any importance-sampling certificate of p < p₀ that assumes
nothing about the AVF must rule out failures hidden where the proposal q samples *less* than P_X
does. Where q / p_X = h_min / Z (the floor) on a set of P_X-mass p₀, failures there show up once in
Z / (h_min p₀) episodes, so no valid bet can grow its capital faster than ≈ p₀ h_min / Z per episode
without a failure: ≈ w_max ln(1/δ) / p₀ episodes, against VMC's ln(1/δ) / p₀. (The argument holds
for any proposal: wherever q > p_X somewhere, q < p_X somewhere else.) So a certificate of p < p₀
should come from VMC episodes; what the AVF shortens is the certificate of p > p₀ (it sees
failures often, and with small weights).

The hedged run. One confidence sequence for p fed by two sources of episodes: VMC episodes
(y = C, mean p) and the AVF estimator's planned episodes (y = C h_min / h, mean p h_min / Z). Before
each batch of episodes (between two looks of :func:`~advgym.estimation.anytime.sequence.check_schedule`) the run picks
the source from what it has seen so far (:func:`next_source`): VMC while the data point to
"p < p₀" (which VMC certifies fastest), and while they point to "p > p₀" whichever source's
bettors on "p > p₀" have been growing faster per episode (a good AVF's; a misleading AVF is dropped
after a fair trial). Until the first failure p̂ = 0, so the run *is* VMC's own anytime run — same
episodes, same bets, but for a share 10⁻⁶ of δ given to Ẑ — and stops where VMC's does whenever
VMC certifies p < p₀ before it sees a failure. After a failure it may spend AVF episodes that VMC
would not have, so a run that ends "p < p₀" can take longer than VMC's on the same seed; how often
and by how much is measured (``benchmarks/hedged_certification.py``), not bounded.

Validity (the sequence holds at every t, so at the stop, whatever the allocation):

* Let F_{t-1} hold Ẑ's draws, the pilot and episodes 1..t-1. The source s_t of episode t is
  F_{t-1}-measurable, and given F_{t-1} and s_t, episode t is a fresh draw from P_X (VMC) or q
  (AVF): E[y_t | F_{t-1}] = μ_s(p) with μ_VMC = p and μ_AVF = p h_min / Z. h is fixed by the pilot,
  before any episode, and the weights y = C h_min / h lie in [0, 1] because h ≥ h_min (the floor).
* Upper side, null p ≥ m: each bettor multiplies its capital by 1 + λ (m_s - y_t) with m_VMC = m,
  m_AVF = m h_min / Z⁺ and λ = c / (1 - m_s) ∈ [0, 1 / (1 - m_s)], so the factor is ≥ 0 on [0, 1].
  On the event Z ≤ Z⁺, m_s ≤ μ_s, so E[factor | F_{t-1}] = 1 + λ (m_s - μ_s) ≤ 1: every bettor's
  capital is a non-negative supermartingale from 1, and so is their weighted average. The lower
  side is the mirror image (factors 1 + λ (y - m_s), λ = min(d / (1 - m_s), 1 / m_s),
  m_AVF = m h_min / Z⁻, no AVF bet where m h_min / Z⁻ ≥ 1); half its prior weight goes to bettors
  that stake d on both sources, half to bettors that stake 0 on VMC episodes (factor 1), each a
  supermartingale all the same. Rounding y up (upper) or down (lower) to its bin only lowers each factor.
* Ville's inequality: each side's mixture reaches 2 / δ' with probability ≤ δ' / 2 given F_0. Ẑ's
  two-sided empirical-Bernstein interval [Z⁻, Z⁺] (from the normaliser's m draws, made before any
  episode) fails with probability ≤ δ_Z = 10⁻⁶ δ; the sequence gets δ' = δ - δ_Z. So
  P(∃ t: p ∉ [low_t, high_t]) ≤ δ, and a decision at any stopping time is wrong with probability ≤ δ.

Example:
    >>> import numpy as np
    >>> from advgym.estimation.anytime import HedgedSequence
    >>> seq = HedgedSequence(0.95, avf_low=np.array([5.0]), avf_high=np.array([5.5]))
    >>> seq.add("vmc", np.zeros((1, 4326)))
    >>> low, high = seq.bounds()
    >>> bool(high[0] < 1e-3)  # VMC's own sequence certifies p < 1e-3 after 4326 failure-free episodes
    True

"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from functools import partial

import numpy as np

from advgym.engine.sampling import Evaluator, failure_flags
from advgym.estimation.anytime.blocks import BlockColumn, EpisodeSeeds, proposal_draws
from advgym.estimation.anytime.sequence import (
    BIN_VALUES,
    Scale,
    bettor_log_capital,
    bettor_log_weights,
    bin_counts,
    bin_down,
    bin_up,
    check_observations,
    check_schedule,
    normalizer_scale,
    solve_bound,
    weighted_logsumexp,
    y_of,
)
from advgym.estimation.anytime.stopping import anytime_result
from advgym.estimation.base import EstimationRecord
from advgym.estimation.intervals import check_confidence
from advgym.estimation.proposal import ProposalPlan

__all__ = [
    "NORMALIZER_SHARE",
    "HedgedSequence",
    "decide_runs",
    "hedged_looks",
    "hedged_scale",
    "next_source",
    "run_hedged",
]

NORMALIZER_SHARE = 1e-6
"""The share of δ given to Ẑ's interval: its m ≥ 10⁴ draws cost no episodes, so a tiny share widens it little,
and the sequence's own level moves by a factor 1 - 10⁻⁶ (ln-capital 10⁻⁶): in practice VMC's run to the episode."""
SOURCES = ("vmc", "avf")
TRUSTED_FAILURES = 10
"""From this many AVF failures on, the allocation follows the AVF's own estimate."""
AVF_TRIAL = 20
"""While the data point to p > p₀, the AVF runs this many episodes (or a tenth of VMC's) before it is judged."""


def hedged_scale(plan: ProposalPlan, confidence: float, share: float = NORMALIZER_SHARE) -> Scale:
    """Z's two-sided empirical-Bernstein interval at ``share`` of δ, divided by h_min: p = scale × E[y_AVF]."""
    return normalizer_scale(plan, (1.0 - confidence) * share / 2, 1.0 - share)  # share / 2 of δ each side


class HedgedSequence:
    """A confidence sequence for p from VMC episodes and AVF episodes together, for R independent runs at once.

    Args:
        confidence: 1 - δ for the whole sequence (Ẑ's interval included).
        avf_low: Per run, Z⁻ / h_min (0 if Ẑ's lower end is 0): p ≥ avf_low × E[y_AVF] on Ẑ's event.
        avf_high: Per run, Z⁺ / h_min: p ≤ avf_high × E[y_AVF].
        split: The share of δ left for the sequence (1 - :data:`NORMALIZER_SHARE` with an AVF).

    """

    def __init__(
        self, confidence: float, avf_low: np.ndarray, avf_high: np.ndarray, split: float = 1.0 - NORMALIZER_SHARE
    ) -> None:
        check_confidence(confidence)
        self.confidence = confidence
        self.target = math.log(2.0 / ((1.0 - confidence) * split))
        """ln(2 / δ_sequence): the capital each side must reach to exclude a mean."""
        self.avf_high = np.asarray(avf_high, dtype=np.float64).reshape(-1)
        self.avf_low = np.asarray(avf_low, dtype=np.float64).reshape(-1)
        self.normalizer_over_floor = 0.5 * (self.avf_low + self.avf_high)
        runs, bins = len(self.avf_high), len(BIN_VALUES)
        self.counts = {(s, side): np.zeros((runs, bins), dtype=np.int64) for s in SOURCES for side in (True, False)}
        self.episodes = {s: np.zeros(runs, dtype=np.int64) for s in SOURCES}
        self.sums = {s: np.zeros(runs) for s in SOURCES}
        self.failures = {s: np.zeros(runs, dtype=np.int64) for s in SOURCES}
        self.low, self.high = np.zeros(runs), np.ones(runs)

    def add(self, source: str, y: np.ndarray, rows: np.ndarray | None = None) -> None:
        """Add each row of ``y`` (one run's new episodes from ``source``, in order) to run ``rows[i]``."""
        v = np.atleast_2d(np.asarray(y, dtype=np.float64))
        rows = np.arange(len(v)) if rows is None else np.asarray(rows)
        check_observations(v)
        for upper, binned in ((True, bin_up), (False, bin_down)):
            self.counts[source, upper][rows] += bin_counts(v, binned)
        self.episodes[source][rows] += v.shape[1]
        self.sums[source][rows] += v.sum(axis=1)
        self.failures[source][rows] += (v > 0).sum(axis=1)

    def estimate(self) -> np.ndarray:
        """p̂ per run: (Σ C over VMC episodes + Σ C Ẑ / h over AVF episodes) / episodes (0 before any)."""
        n = self.episodes["vmc"] + self.episodes["avf"]
        total = self.sums["vmc"] + self.sums["avf"] * self.normalizer_over_floor
        return np.where(n > 0, total / np.maximum(n, 1), 0.0)

    def _log_capital(self, m: np.ndarray, rows: np.ndarray, upper: bool) -> np.ndarray:
        parts = {}
        for source in SOURCES:
            counts = self.counts[source, upper][rows]
            used = np.flatnonzero(counts.any(axis=0))
            if used.size == 0:
                parts[source] = np.zeros((len(rows), len(bettor_log_weights(upper))))
                continue
            if source == "vmc":
                parts[source] = bettor_log_capital(m, counts[:, used], BIN_VALUES[used], upper)
                continue
            scale = (self.avf_high if upper else self.avf_low)[rows]
            with np.errstate(divide="ignore"):
                m_y = m / scale
            bets = np.isfinite(m_y) & (m_y < 1.0)  # the lower side makes no AVF bet where its null allows any y
            m_y = np.where(bets, m_y, 0.5)
            parts[source] = bets[:, None] * bettor_log_capital(m_y, counts[:, used], BIN_VALUES[used], upper)
        joint = parts["vmc"] + parts["avf"]
        if upper:
            return weighted_logsumexp(joint, bettor_log_weights(True))
        # Lower side: half the weight on bettors that stake alike on both sources, half on bettors that sit out
        # the VMC episodes (a stake sized for the AVF's small weights would lose on every VMC zero).
        half = bettor_log_weights(False) - math.log(2.0)
        return weighted_logsumexp(np.concatenate([joint, parts["avf"]], axis=-1), np.concatenate([half, half]))

    def growth(self, source: str, p0: float, rows: np.ndarray) -> np.ndarray:
        """Per run, the best lower-side bettor's log capital against p₀ per episode of ``source`` (−inf before any)."""
        counts = self.counts[source, False][rows]
        n = self.episodes[source][rows]
        used = np.flatnonzero(counts.any(axis=0))
        if used.size == 0:
            return np.full(len(rows), -math.inf)
        m = np.full(len(rows), p0) if source == "vmc" else p0 / self.avf_low[rows]
        ok = np.isfinite(m) & (m < 1.0)
        log_k = bettor_log_capital(np.where(ok, m, 0.5), counts[:, used], BIN_VALUES[used], False).max(axis=-1)
        return np.where(ok & (n > 0), log_k / np.maximum(n, 1), -math.inf)

    def bounds(self, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) for p per run in ``rows`` (default all), intersected with every earlier call's."""
        rows = np.arange(len(self.low)) if rows is None else np.asarray(rows)
        for upper in (True, False):
            bound = solve_bound(partial(self._log_capital, rows=rows, upper=upper), len(rows), self.target, upper)
            if upper:
                self.high[rows] = np.minimum(self.high[rows], bound)
            else:
                self.low[rows] = np.maximum(self.low[rows], bound)
        return self.low[rows], self.high[rows]


def next_source(seq: HedgedSequence, certify_below: float, rows: np.ndarray | None = None) -> np.ndarray:
    """The source of each run's next batch: VMC where the data point to p < p₀; where they point above, the faster one.

    "Point to": the AVF's own estimate once it has seen :data:`TRUSTED_FAILURES` failures (the more
    precise one when the AVF is good), else the pooled p̂ (0 before any failure, so the run starts
    as VMC's). Below, VMC: no proposal's episode tells more about p < p₀ than a VMC episode.
    Above, the source whose bettors on "p > p₀" have grown their capital faster per episode so far
    (:meth:`HedgedSequence.growth`), the AVF getting a fair trial first (:data:`AVF_TRIAL` episodes,
    or a tenth of VMC's); so a misleading AVF, whose episodes rarely fail, costs at most about a
    tenth of the episodes. The choice only affects how soon the run
    stops, never its validity.
    """
    rows = np.arange(len(seq.low)) if rows is None else np.asarray(rows)
    n_avf = seq.episodes["avf"][rows]
    avf_p = seq.sums["avf"][rows] * seq.normalizer_over_floor[rows] / np.maximum(n_avf, 1)
    trusted = seq.failures["avf"][rows] >= TRUSTED_FAILURES
    above = np.where(trusted, avf_p, seq.estimate()[rows]) > certify_below
    source = np.full(len(rows), "vmc", dtype=object)
    if above.any():
        pick = rows[above]
        faster = seq.growth("avf", certify_below, pick) >= seq.growth("vmc", certify_below, pick)
        n_avf, n_vmc = seq.episodes["avf"][pick], seq.episodes["vmc"][pick]
        trial = n_avf < np.maximum(AVF_TRIAL, n_vmc // 10)  # judged only after a fair trial
        source[above] = np.where(trial | faster, "avf", "vmc")
    return source


#: ``episodes_of(source, rows, first, n)``: the y of episodes first[i] .. first[i] + n - 1 of ``source``, for each
#: run rows[i] (one row per run).
Episodes = Callable[[str, np.ndarray, np.ndarray, int], np.ndarray]


def hedged_looks(
    seq: HedgedSequence, times: np.ndarray, certify_below: float, episodes_of: Episodes
) -> tuple[np.ndarray, np.ndarray]:
    """The hedged rule on ``seq``'s runs: before each look the source by :func:`next_source`, then the bounds.

    The one loop behind :func:`run_hedged` (one run, its episodes run as they are asked for) and
    :func:`decide_runs` (many runs, from stored outcomes). Returns per run the look it stopped at
    (-1 if undecided) and its decision ("p < p0", "p > p0", "undecided").
    """
    runs = len(seq.low)
    stop = np.full(runs, -1, dtype=np.int64)
    decision = np.full(runs, "undecided", dtype=object)
    active = np.ones(runs, dtype=bool)
    done = 0
    for look in times:
        want, done = int(look) - done, int(look)
        rows = np.flatnonzero(active)
        source = next_source(seq, certify_below, rows)
        for name in SOURCES:
            pick = rows[source == name]
            if pick.size:
                seq.add(name, episodes_of(name, pick, seq.episodes[name][pick], want), pick)
        low, high = seq.bounds(rows)
        for flag, label in ((high < certify_below, "p < p0"), (low > certify_below, "p > p0")):
            hit = rows[flag & active[rows]]
            decision[hit], stop[hit], active[hit] = label, look, False
        if not active.any():
            break
    return stop, decision


def decide_runs(
    vmc: np.ndarray, avf: np.ndarray, avf_low: np.ndarray, avf_high: np.ndarray, times: np.ndarray,
    certify_below: float, confidence: float = 0.95, split: float = 1.0 - NORMALIZER_SHARE,
) -> dict[str, np.ndarray]:  # fmt: skip
    """:func:`run_hedged`'s rule on R runs at once, from each run's VMC and AVF y streams (rows of ``vmc``, ``avf``).

    For benchmarks and tests on stored outcomes: y = C for VMC's episodes in order and C h_min / h
    for the AVF's, each (R, cap), read at the looks ``times`` (at most cap). Returns per run
    ``episodes`` (cap + 1 if undecided), ``decision`` ("p < p0", "p > p0", "undecided"), ``low`` and
    ``high`` at the stop, and the episodes of each source.
    """
    cap = vmc.shape[1]
    if len(times) and int(times[-1]) > cap:
        raise ValueError(f"the last look ({int(times[-1])}) is past the streams' {cap} episodes")
    seq = HedgedSequence(confidence, avf_low, avf_high, split)
    streams = {"vmc": vmc, "avf": avf}

    def episodes_of(source: str, rows: np.ndarray, first: np.ndarray, n: int) -> np.ndarray:
        return streams[source][rows[:, None], first[:, None] + np.arange(n)]

    stop, decision = hedged_looks(seq, times, certify_below, episodes_of)
    return {"episodes": np.where(stop < 0, cap + 1, stop), "decision": decision, "low": seq.low.copy(),
            "high": seq.high.copy(), "vmc_episodes": seq.episodes["vmc"].copy(),
            "avf_episodes": seq.episodes["avf"].copy()}  # fmt: skip


def run_hedged(
    method: str, vmc_items: np.ndarray | BlockColumn, plan: ProposalPlan, evaluate: Evaluator, *, episodes: int,
    seed: int, certify_below: float, confidence: float = 0.95,
) -> EstimationRecord:  # fmt: skip
    """Decide p < p₀ or p > p₀ on VMC and AVF episodes together (:class:`HedgedSequence`), up to ``episodes``.

    ``vmc_items`` are VMC's own anytime run's (:func:`advgym.estimation.anytime.vmc_items`;
    episode i with seed i), the AVF's are ``plan``'s in order (episode j with seed j), so a resumed
    run answers both from the episode log. The returned plan is ``plan`` restricted to the episodes
    in the order they ran, with each VMC episode's h set to Ẑ (weight 1), so its fixed-T estimate and
    running curves are the pooled unbiased estimate.
    """
    p0 = float(certify_below)
    scale = hedged_scale(plan, confidence)
    seq = HedgedSequence(confidence, np.array([scale.low]), np.array([scale.high]), scale.split)
    streams = {"vmc": vmc_items, "avf": plan.initial_conditions}  # both read by slices (drawn as they are read)
    seeds = EpisodeSeeds(seed, episodes)
    order: list[tuple[str, int, int]] = []  # (source, first, last) in run order
    failures: list[np.ndarray] = []

    def episodes_of(source: str, rows: np.ndarray, first: np.ndarray, n: int) -> np.ndarray:
        a = int(first[0])
        c = failure_flags(evaluate(streams[source][a : a + n], seeds[a : a + n]))
        if len(c) != n:
            raise RuntimeError(f"evaluate returned {len(c)} outcomes for {n} episodes")
        order.append((source, a, a + n))
        failures.append(c)
        return y_of(c, None if source == "vmc" else plan.acceptance[a : a + n], plan)[None, :]

    _, decision = hedged_looks(seq, check_schedule(episodes), p0, episodes_of)
    stopped = {"p < p0": "below", "p > p0": "above"}.get(str(decision[0]), "cap")
    low, high = float(seq.low[0]), float(seq.high[0])
    done = sum(b - a for _, a, b in order)
    failure = np.concatenate(failures) if failures else np.zeros(0, dtype=bool)
    items = np.concatenate([streams[s][a:b] for s, a, b in order])
    acceptance = np.concatenate(
        [np.full(b - a, plan.normalizer) if s == "vmc" else plan.acceptance[a:b] for s, a, b in order]
    )
    run_seeds = np.concatenate([seeds[a:b] for _, a, b in order])
    draws = proposal_draws(plan.acceptance, plan.proposal_draws)
    executed = dataclasses.replace(plan, initial_conditions=items, acceptance=acceptance, proposal_draws=draws)
    est = executed.estimate(failure, confidence)
    n_vmc, n_avf = int(seq.episodes["vmc"][0]), int(seq.episodes["avf"][0])
    result = anytime_result(low, high, confidence, done, int(episodes), stopped, precision=None, certify_below=p0,
                            method="vmc", max_weight=None)  # fmt: skip
    note = (
        f"valid for any AVF (the floor bounds every weight); hedged: {n_vmc} VMC episodes and {n_avf} AVF episodes in "
        "one confidence sequence (VMC while the data pointed to p < p0, the faster of the two while they pointed "
        "above), so until its first failure the run is VMC's own and stops where VMC's does"
    )
    result = dataclasses.replace(
        result, max_weight=scale.high, notes=(*result.notes, note),
        valid_for="independent episodes from P_X and from the AVF's proposal, and Ẑ's draws; any AVF (the floor "
        "bounds every weight)",
    )  # fmt: skip
    return EstimationRecord(method, items, run_seeds, failure, dataclasses.replace(est, anytime=result),
                            acceptance=acceptance, plan=executed)  # fmt: skip
