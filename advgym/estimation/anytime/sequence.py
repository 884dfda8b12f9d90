"""Anytime-valid evaluation: confidence sequences for p, and runs that stop once p is known well enough.

An interval re-checked after every batch of episodes is no longer a 95 % interval. A *confidence
sequence* is: its bounds [low_t, high_t] hold for every episode count t at once,
P(∃ t: p ∉ [low_t, high_t]) ≤ δ, so a run may stop whenever the bounds say so, or be resumed and
stopped later, and its bounds still hold (Howard, Ramdas, McAuliffe & Sekhon 2021, Ann. Statist.).

* :class:`BettingConfidenceSequence` — for the mean of i.i.d. y_t ∈ [0, 1], from the capital of
  bettors against each candidate mean (Waudby-Smith & Ramdas 2023, "Estimating means of bounded
  random variables by betting", JRSS-B, §4-5). VMC bets on y = C; the AVF estimator on
  y = C h_min / h, the weights the floor bounds (:func:`advgym.estimation.intervals.certified_upper_bound`
  does the same at a fixed T).
* :func:`advgym.estimation.anytime.run_sequence` — run an estimator's episodes in order until the sequence
  certifies a ρ-approximation (``precision``: high / low ≤ ρ²) or decides p < p₀ or p > p₀
  (``certify_below``), or the cap is reached; ``estimate(..., precision=ρ)`` and ``advgym-evaluate
  --precision`` run it.

What each method can certify. Both bounds hold for *any* AVF: nothing is assumed about where the
failures are. The price is the largest weight w_max = Ẑ / h_min (≈ 1 + 1/floor): an upper bound
valid for every distribution on [0, w_max] cannot rule out a failure of weight w_max it has not
seen, so with no failure seen the AVF estimator needs ≈ w_max × 4.4 / p₀ episodes to certify
p < p₀ where VMC needs ≈ 4.3 / p₀ (Clopper–Pearson at a fixed n: 3.7 / p₀; the sequence pays for
being valid at every n). The lower bound has no such limit, so a good proposal, which sees failures
often, certifies p > p₀, and a lower end for a precision, sooner. A faster certificate of p < p₀
than VMC's would have to assume that the AVF covers every failure region; this module makes none.

Why not ``confseq`` or ``expectation``. confseq's ``betting_cs`` searches a linear grid of
candidate means (1000 points on [0, 1]), and the means here are 1e-7..1e-2; it also keeps every
observation. ``expectation`` has no distribution for this Python (as :mod:`advgym.estimation.intervals` found).
Here the capital is a sum over a fixed mixture of constant bets, so it depends on the data only
through the counts of y in log-spaced bins (:data:`BIN_RATIO`) — constant memory over 10⁶ episodes,
and exact for VMC's 0/1 outcomes — and each bound is found by bisection on log m.

Example:
    >>> import numpy as np
    >>> from advgym.estimation.anytime import BettingConfidenceSequence
    >>> cs = BettingConfidenceSequence(confidence=0.95)
    >>> cs.update(np.zeros(1000))
    >>> low, high = cs.bounds()
    >>> low, round(high * 1000, 2)  # no failure in 1000 episodes: just under ln(2 · 2 / 0.05) / 1000 = 4.38e-3
    (0.0, 4.25)

"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial

import numpy as np

from advgym.estimation.intervals import check_confidence, empirical_bernstein_upper_bound
from advgym.estimation.proposal import ProposalPlan

__all__ = [
    "ANYTIME_NORMALIZER_EPISODES",
    "BIN_VALUES",
    "BLOCK",
    "SMALLEST_MEAN",
    "BettingConfidenceSequence",
    "Scale",
    "avf_scale",
    "bettor_log_capital",
    "bettor_log_weights",
    "bin_counts",
    "bin_down",
    "bin_up",
    "bounds_path",
    "check_observations",
    "check_schedule",
    "normalizer_scale",
    "solve_bound",
    "vmc_scale",
    "weighted_logsumexp",
    "y_of",
]

#: Upper bound: the bettors' stakes c, betting λ = c / (1 - m) that y falls below m; c = 1 (the whole
#: capital) carries half the prior weight, as it is the best bet while no failure is seen (its capital
#: after t zeros is (1 - m)^-t, the exact binomial tail), the rest share the other half.
UPPER_STAKES = (1.0, 0.8, 0.6, 0.4, 0.25, 0.12, 0.06)
UPPER_WEIGHTS = (0.5,) + (0.5 / 6,) * 6
#: Lower bound: λ = min(d / (1 - m), 1 / m) that y exceeds m. Kelly's bet for a mean r × m is
#: d = (r - 1) / (mean failing y): d from 0.25 (r = 1.25, VMC) to 2048 (weights 1e-3 of the largest).
LOWER_STAKES = tuple(0.25 * 2.0**k for k in range(14))
#: y is counted in bins with edges BIN_RATIO^-k: rounded up for the upper bound and down for the lower
#: (each only makes its bettor's capital smaller, so both stay valid); 0 and 1 are exact.
BIN_RATIO = 1.05
SMALLEST_MEAN = 1e-12
_N_EDGES = math.ceil(math.log(1 / SMALLEST_MEAN) / math.log(BIN_RATIO)) + 1
BIN_VALUES = np.concatenate([[0.0], BIN_RATIO ** -np.arange(_N_EDGES, dtype=np.float64)])
"""Bin values: 0, then 1, 1/r, 1/r², ..."""
#: The bounds are checked at episodes 1..20 and then each time the count grows by 5 % (and at the cap):
#: a stop comes at most 5 % after the episode where it could have, and checking less often is no less valid.
CHECK_GROWTH = 1.05
BLOCK = 4096
"""Episodes are planned in blocks of this many, each from its own stream, so a larger cap extends the plan."""
VMC_BLOCK_STREAM, AVF_BLOCK_STREAM = 12, 24
"""Streams of the anytime plans' blocks: block b from ``np.random.default_rng([seed, stream, b])``."""
ANYTIME_NORMALIZER_EPISODES = 10_000
"""Ẑ's default m is the fixed-T default for this T (≥ 10⁶ draws), whatever the cap, so a resumed run keeps its Ẑ."""


def bin_up(y: np.ndarray) -> np.ndarray:
    """Each y's bin, its value rounded up (0 stays 0): the upper side's counts."""
    k = np.floor(-np.log(np.maximum(y, SMALLEST_MEAN)) / math.log(BIN_RATIO) + 1e-9).astype(np.int64)
    return np.where(y > 0, 1 + np.minimum(k, _N_EDGES - 1), 0)


def bin_down(y: np.ndarray) -> np.ndarray:
    """Each y's bin, its value rounded down (below the smallest bin: 0): the lower side's counts."""
    k = np.ceil(-np.log(np.maximum(y, SMALLEST_MEAN)) / math.log(BIN_RATIO) - 1e-9).astype(np.int64)
    return np.where((y > 0) & (k < _N_EDGES), 1 + k, 0)


def weighted_logsumexp(a: np.ndarray, log_w: np.ndarray) -> np.ndarray:
    """The log of Σ exp(a + log_w) over the last axis (-inf where every term is)."""
    b = a + log_w
    top = np.max(b, axis=-1)
    safe = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(divide="ignore"):
        return safe + np.log(np.sum(np.exp(b - safe[..., None]), axis=-1))


def bettor_log_capital(m: np.ndarray, counts: np.ndarray, values: np.ndarray, upper: bool) -> np.ndarray:
    """Each bettor's log capital against mean m (last axis: the bettors), for each row of ``counts``."""
    mm = m[..., None, None]
    if upper:
        c = np.asarray(UPPER_STAKES)[:, None]
        arg = (1.0 - (1.0 - c) * mm - c * values) / (1.0 - mm)
    else:
        d = np.asarray(LOWER_STAKES)[:, None]
        bet = np.minimum(d / (1.0 - mm), 1.0 / mm)
        arg = 1.0 + bet * (values - mm)
    # A factor 0 (a bettor who staked everything and lost) is ln 1e-300 ≈ -690 per such round: capital ~0.
    terms = np.log(np.maximum(arg, 1e-300))
    return np.einsum("...gb,...b->...g", terms, counts.astype(np.float64))


def bettor_log_weights(upper: bool) -> np.ndarray:
    """The log prior weights of the upper or lower side's bettors."""
    if upper:
        return np.log(np.asarray(UPPER_WEIGHTS))
    return np.full(len(LOWER_STAKES), -math.log(len(LOWER_STAKES)))


def _log_capital(m: np.ndarray, counts: np.ndarray, values: np.ndarray, upper: bool) -> np.ndarray:
    """The log of the mixture capital against mean m, for each row of ``counts`` (observations per bin ``values``)."""
    return weighted_logsumexp(bettor_log_capital(m, counts, values, upper), bettor_log_weights(upper))


def solve_bound(log_capital: Callable[[np.ndarray], np.ndarray], runs: int, target: float, upper: bool,
                iterations: int = 18) -> np.ndarray:  # fmt: skip
    """Each run's bound: where ``log_capital(m)`` (one value per run) crosses ``target``, by bisection on ln m.

    Upper: the capital grows with m, the bound is the smallest m it rejects (rounded up); lower: it
    falls with m, the bound is the largest m it rejects (rounded down). The one search behind
    :class:`BettingConfidenceSequence`, :func:`bounds_path` and the hedged sequence.
    """
    lo = np.full(runs, math.log(SMALLEST_MEAN))
    hi = np.full(runs, math.log1p(-1e-12))
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        rejected = log_capital(np.exp(mid)) >= target
        if upper:
            hi, lo = np.where(rejected, mid, hi), np.where(rejected, lo, mid)
        else:
            lo, hi = np.where(rejected, mid, lo), np.where(rejected, hi, mid)
    if upper:
        return np.where(log_capital(np.exp(hi)) >= target, np.exp(hi), 1.0)
    return np.where(log_capital(np.exp(lo)) >= target, np.exp(lo), 0.0)


def check_observations(v: np.ndarray) -> None:
    """Refuse observations outside [0, 1] (or not finite): the sequences bet on a mean in [0, 1]."""
    if v.size and (not np.all(np.isfinite(v)) or v.min() < 0.0 or v.max() > 1.0):
        raise ValueError("a confidence sequence for a mean in [0, 1] needs observations in [0, 1]")


def bin_counts(v: np.ndarray, binned: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Per row of ``v`` (runs × new observations), how many fell in each bin of :data:`BIN_VALUES`."""
    bins = len(BIN_VALUES)
    offset = np.arange(len(v))[:, None] * bins
    return np.bincount((offset + binned(v)).ravel(), minlength=len(v) * bins).reshape(len(v), bins)


class _Sequences:
    """R independent betting confidence sequences at once, one per row: what both public forms run.

    :class:`BettingConfidenceSequence` is one row of it, updated as episodes come; :func:`bounds_path`
    runs many rows over stored observations. Their bounds are the same computation, so a benchmark's
    trials stop where a live run on the same episodes stops.
    """

    def __init__(self, runs: int, confidence: float, split: float) -> None:
        check_confidence(confidence)
        if not 0.0 < split <= 1.0:
            raise ValueError(f"split must be in (0, 1], got {split!r}")
        self.target = math.log(2.0 / ((1.0 - confidence) * split))
        """ln(2 / δ_sequence): the capital each side must reach to exclude a mean."""
        self.up = np.zeros((runs, len(BIN_VALUES)), dtype=np.int64)
        self.down = np.zeros_like(self.up)
        self.episodes = 0
        self.low, self.high = np.zeros(runs), np.ones(runs)

    def update(self, v: np.ndarray) -> None:
        """Add each row's new observations (runs × n, in order)."""
        check_observations(v)
        self.up += bin_counts(v, bin_up)
        self.down += bin_counts(v, bin_down)
        self.episodes += v.shape[1]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Each row's (low, high) after the observations so far, intersected with every earlier call's."""
        if self.episodes == 0:
            return self.low, self.high
        for counts, upper in ((self.up, True), (self.down, False)):
            used = np.flatnonzero(counts.any(axis=0))
            capital = partial(_log_capital, counts=counts[:, used], values=BIN_VALUES[used], upper=upper)
            bound = solve_bound(capital, len(counts), self.target, upper)
            if upper:
                self.high = np.minimum(self.high, bound)
            else:
                self.low = np.maximum(self.low, bound)
        return self.low, self.high


class BettingConfidenceSequence:
    """A confidence sequence for the mean μ of i.i.d. y_1, y_2, ... ∈ [0, 1], valid at every t at once.

    Each bettor against a candidate mean m stakes a fixed fraction of its capital on every round:
    K_t(m) = Π_{i≤t} (1 + λ (m - y_i)) for the upper bound (λ = c / (1 - m), c in
    :data:`UPPER_STAKES`) and Π (1 + λ (y_i - m)) for the lower (:data:`LOWER_STAKES`). If m = μ each
    is a non-negative martingale from 1, and so is their weighted average, so it reaches 2/δ at any
    time with probability at most δ/2 (Ville's inequality); every m at which it has is excluded.
    That is Waudby-Smith & Ramdas's (2023) "diversified" betting confidence sequence, §5.6, with the
    bets fixed in advance, so the capital depends only on how many y fell in each bin. The returned
    bounds are the running intersection (the largest lower and smallest upper bound seen at any
    :meth:`bounds` call), which holds whenever every one of them does.

    With no events the upper bound is just under ln(4 / δ) / t (4.3 / t at 95 %): the c = 1 bettor's capital
    is (1 - m)^-t, at half the prior weight.

    Args:
        confidence: 1 - δ, shared equally by the two sides.
        split: The share of δ this sequence may spend (the rest goes elsewhere, e.g. to Ẑ's bound).

    """

    def __init__(self, confidence: float = 0.95, split: float = 1.0) -> None:
        self._run = _Sequences(1, confidence, split)
        self.confidence = confidence
        self.target = self._run.target
        """ln(2 / δ_sequence): the capital each side must reach to exclude a mean."""

    @property
    def episodes(self) -> int:
        """The observations so far."""
        return self._run.episodes

    def update(self, y: Iterable[float] | np.ndarray) -> None:
        """Add observations y ∈ [0, 1], in order."""
        self._run.update(np.asarray(y, dtype=np.float64).reshape(1, -1))

    def bounds(self) -> tuple[float, float]:
        """(low, high) for μ after the observations so far, intersected with every earlier call's."""
        low, high = self._run.bounds()
        return float(low[0]), float(high[0])


def check_schedule(cap: int) -> np.ndarray:
    """The episode counts at which a run checks its bounds: 1..20, then +5 % each time, and ``cap``."""
    times, t = [], 1
    while t < cap:
        times.append(t)
        t = max(t + 1, math.ceil(t * CHECK_GROWTH))
    times.append(int(cap))
    return np.asarray(times, dtype=np.int64)


def bounds_path(y: np.ndarray, times: np.ndarray, confidence: float = 0.95, split: float = 1.0) -> np.ndarray:
    """The sequence's (low, high) for the mean at each of ``times`` (running intersection), for rows of y.

    ``y`` is (T,) or (R, T): R independent runs at once (the benchmarks' trials); the result is
    (len(times), 2) or (R, len(times), 2): each row's :class:`BettingConfidenceSequence` updated up
    to each time and asked for its bounds (the same computation, on all rows at once).
    """
    v = np.atleast_2d(np.asarray(y, dtype=np.float64))
    sequences = _Sequences(len(v), confidence, split)
    out = np.zeros((len(v), len(times), 2))
    start = 0
    for j, t in enumerate(times):
        sequences.update(v[:, start:t])
        start = int(t)
        out[:, j, 0], out[:, j, 1] = sequences.bounds()
    return out[0] if np.ndim(y) == 1 else out


# -- from the mean of y to p -------------------------------------------------------------------------
@dataclass(frozen=True)
class Scale:
    """p = scale × E[y]: VMC's y is C itself (scale 1); the AVF estimator's y = C h_min / h, p = Z E[y] / h_min."""

    low: float
    high: float
    split: float
    """The share of δ left for the sequence on y."""


def vmc_scale() -> Scale:
    return Scale(1.0, 1.0, 1.0)


def avf_scale(plan: ProposalPlan, confidence: float) -> Scale:
    """Z's two-sided empirical Bernstein interval over the m normaliser draws (δ/10), divided by h_min.

    Ẑ's draws are made before any episode and never change, so its fixed-m interval holds at every t.
    """
    return normalizer_scale(plan, (1.0 - confidence) / 20, 0.9)  # δ/20 each side


def normalizer_scale(plan: ProposalPlan, delta: float, split: float) -> Scale:
    """Z's two-sided empirical Bernstein interval at ``delta`` each side, divided by h_min; ``split`` left for y."""
    m, z = int(plan.normalizer_samples), float(plan.normalizer)
    variance = float(plan.normalizer_variance) * m  # the sample variance of h
    high = empirical_bernstein_upper_bound(z, variance, m, delta)
    low = 1.0 - empirical_bernstein_upper_bound(1.0 - z, variance, m, delta)
    h_min = float(plan.proposal.min_acceptance)
    return Scale(max(low, 0.0) / h_min, high / h_min, split)


def y_of(failure: np.ndarray, acceptance: np.ndarray | None, plan: ProposalPlan | None) -> np.ndarray:
    """The bet-on variable: C for VMC, C h_min / h for the AVF estimator."""
    c = np.asarray(failure, dtype=np.float64)
    if acceptance is None or plan is None:
        return c
    return c * (float(plan.proposal.min_acceptance) / np.asarray(acceptance, dtype=np.float64))
