"""What a run of episodes says about the failure probability p: the :class:`Estimate` and its intervals.

Array-level estimators, free of simulation, so benchmarks can replay them against a stored outcome
pool and tests can check them against exact outcomes: :func:`vmc_estimate` (failure fraction with the
exact Clopper–Pearson interval) and :func:`importance_sampling_estimate` (the AVF estimator of
Algorithm 1 given its proposals' acceptance probabilities). :mod:`advgym.estimation.estimators` runs episodes
and calls these.

Every estimate carries two upper ends. ``ci_high`` is the headline interval's: for the AVF
estimator it rests on an assumption (:data:`AVF_INTERVAL_ASSUMPTION`) and is measured to cover on
every committed pool and on the synthetic domain (``benchmarks/results/coverage.md``).
``certified_high`` (:func:`certified_upper_bound`) holds at the stated confidence for any AVF at
any T, including one that misses a failure region entirely, at the price of width when failures
are rare: with no failure seen it is ≈ w_max × VMC's rule of three, w_max ≈ 1 + 1/floor.

Example:
    >>> import numpy as np
    >>> from advgym.estimation.estimates import vmc_estimate
    >>> est = vmc_estimate(np.zeros(1000, dtype=bool))
    >>> est.p, round(est.ci_high, 5)
    (0.0, 0.00368)

"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import special, stats

from advgym.estimation.bounds import betting_upper_bound, empirical_bernstein_upper_bound


@dataclass
class Estimate:
    """A failure-probability estimate with its interval and the diagnostics that say how far to trust it."""

    p: float
    """The estimate of p."""
    std_error: float
    """Its estimated standard error."""
    ci_low: float
    ci_high: float
    """The ``confidence`` interval for p."""
    confidence: float
    episodes: int
    failures: int
    method: str
    effective_sample_size: float | None = None
    """(Σw)² / Σw² over all episodes (importance sampling only; None for VMC)."""
    failure_effective_sample_size: float | None = None
    """The same over the failing episodes: how many equally weighted failures the estimate is worth."""
    max_weight: float | None = None
    """The largest importance weight among failures (or the largest possible one, with no failures)."""
    normalizer: float | None = None
    """Z = E_{P_X}[h], the rejection sampler's acceptance rate (importance sampling only)."""
    normalizer_samples: int | None = None
    proposal_draws: int | None = None
    """Draws from P_X the rejection sampler made to propose the ``episodes`` initial conditions."""
    warnings: list[str] = field(default_factory=list)
    certified_high: float | None = None
    """An upper bound on p that holds with probability ≥ ``confidence`` for any AVF at this T, with no
    asymptotics (:func:`certified_upper_bound`; VMC: the Clopper–Pearson upper end). Wide when
    failures are rare: with none seen it is ≈ w_max × VMC's rule of three."""
    assumption: str | None = None
    """What the headline interval [ci_low, ci_high] rests on, in one line (None: nothing beyond
    independent episodes, as for VMC)."""
    anytime: Any = None
    """How an anytime-valid run (``precision=`` / ``certify_below=``) stopped: an
    :class:`advgym.estimation.anytime.AnytimeResult` with the confidence sequence's bounds (None: a fixed-T run)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return asdict(self)

    def __str__(self) -> str:
        pct = round(100 * self.confidence)
        certified = "" if self.certified_high is None else f"; certified p ≤ {self.certified_high:.3g}"
        return (
            f"p = {self.p:.3g} ± {self.std_error:.2g} ({pct}% CI [{self.ci_low:.3g}, {self.ci_high:.3g}]{certified}; "
            f"{self.failures} failures in {self.episodes} episodes, {self.method})"
        )


def failure_weight_warnings(episodes: int, failure_weights: np.ndarray, ci_high: float) -> list[str]:
    """What an importance-sampling estimate's failure weights say against its interval.

    No failures (``ci_high`` then bounds p through the largest possible weight), fewer than 5
    effective failures, or one failure carrying most of the estimate (the AVF misjudged its x).
    """
    fw = np.asarray(failure_weights, dtype=np.float64)
    k = len(fw)
    if k == 0:
        return [
            f"no failures in {episodes} episodes: ci_high = {ci_high:.3g} bounds p through the largest possible weight"
        ]
    warnings = []
    ess_f = float(fw.sum() ** 2 / (fw * fw).sum())
    if ess_f < 5.0:
        warnings.append(
            f"the estimate rests on {ess_f:.1f} effective failures ({k} failures, uneven weights): "
            "the interval may be unreliable; run more episodes"
        )
    if k >= 2 and fw.max() > 0.5 * fw.sum():
        warnings.append(f"one failure carries {fw.max() / fw.sum():.0%} of the estimate; the AVF misjudged its x")
    return warnings


def check_confidence(confidence: float) -> None:
    """Raise ValueError unless 0 < confidence < 1."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), e.g. 0.95; got {confidence!r}")


def clopper_pearson(failures: int, episodes: int, confidence: float = 0.95) -> tuple[float, float]:
    """Return the exact (Clopper–Pearson, 1934) binomial interval; with 0 failures its top is 1 - (δ/2)^(1/n)."""
    check_confidence(confidence)
    delta = 1.0 - confidence
    low = 0.0 if failures == 0 else float(stats.beta.ppf(delta / 2, failures, episodes - failures + 1))
    high = 1.0 if failures == episodes else float(stats.beta.ppf(1 - delta / 2, failures + 1, episodes - failures))
    return low, high


def vmc_estimate(failure: np.ndarray, confidence: float = 0.95) -> Estimate:
    """VMC on outcomes C_1..C_n of episodes from x ~ P_X: p̂ = mean(C), exact Clopper–Pearson interval.

    Unbiased, assuming the episodes are independent draws from P_X; std_error = sqrt(p̂(1 - p̂)/n).
    ``certified_high`` is ``ci_high``: the Clopper–Pearson upper end is already an exact bound (at
    1 - δ/2 one-sided, so it holds with probability ≥ ``confidence``).
    """
    c = np.asarray(failure, dtype=bool).ravel()
    n, k = len(c), int(c.sum())
    if n == 0:
        raise ValueError("vmc_estimate needs at least one episode, got an empty failure array")
    p = k / n
    low, high = clopper_pearson(k, n, confidence)
    warnings = [] if k else [f"no failures in {n} episodes: ci_high = {high:.3g} is the exact upper bound"]
    return Estimate(p, math.sqrt(p * (1 - p) / n), low, high, confidence, n, k, "vmc", warnings=warnings,
                    certified_high=high)  # fmt: skip


def gamma_interval(p: float, var: float, step: float, confidence: float) -> tuple[float, float]:
    """Fay & Feuer (1997) gamma interval for a weighted sum of rare events, here with variance ``var``.

    The lower end is the δ/2 quantile of the gamma distribution with mean p and variance var; the
    upper end the 1 - δ/2 quantile of the one with mean p + step and variance var + step², as if
    one more failure of weight ``step`` had been seen. With equal weights this is the exact Poisson
    (Garwood) interval; with many failures it tends to the normal one.
    """
    delta = 1.0 - confidence
    if p <= 0.0:
        low = 0.0
    elif var <= 0.0:
        low = p
    else:
        low = float(stats.gamma.ppf(delta / 2, p * p / var, scale=var / p))
    mean, v = p + step, var + step * step
    high = float(stats.gamma.ppf(1 - delta / 2, mean * mean / v, scale=v / mean))
    return max(low, 0.0), min(high, 1.0)


#: The headline interval's "one more failure" may weigh up to this many times the heaviest failure
#: seen. Chosen on a model of the tail, not on the pools: when the failures' share of p is spread
#: evenly over log-weight (a Pareto tail of index 1 for the weights q samples) between the lightest
#: failure and one 10-1000× heavier, with 3-100 expected failures, 5 is the smallest of 1, 2, 3, 5, 8
#: whose interval covers in ≥ 95 % of trials (1 gives 68-97 %, 3 gives 90-99 %, 5 gives 96.3-99.7 %);
#: a heavier tail over a 1000× range needs 8. ``python benchmarks/coverage.py --tail-model`` makes
#: the table (benchmarks/results/coverage_tail_model.md).
TAIL_FACTOR = 5.0

AVF_INTERVAL_ASSUMPTION = (
    "assumes the AVF covers the failure regions (an unseen failure weighs at most 5x the heaviest seen, "
    "and below the AVF's floor failures follow its calibration trend); certified_high assumes nothing"
)


def floor_rate_upper(
    failure: np.ndarray, acceptance: np.ndarray, min_acceptance: float, confidence: float = 0.95
) -> float:
    """Upper confidence limit of P(C = 1) where h = h_min (the AVF below its floor), from the AVF's calibration trend.

    Below its floor the proposal follows P_X and the AVF says nothing more, so the failure rate
    there is read off the trend of the episodes *above* the floor: logit P(C = 1 | h) = β0 + β1
    ln(h / h_min), fitted to them by Firth's (1993) penalised likelihood, which stays finite when the
    failures separate (King & Zeng 2001 for rare events), and extrapolated to the floor: the result is
    expit(β0 + z se(β0)), the 1 - δ/2 Wald limit at ln(h / h_min) = 0. A sharp, right AVF (failure
    rates falling fast with h) gives a tiny rate; a flat one a rate near the average; too few
    failures to fix the trend, a wide limit. The floor's own episodes are left out: with none of
    them failing they could only lower the limit (and a floor failure, once seen, already sets the
    interval's step to the largest weight). Without two acceptance levels above the floor there is
    no trend, and the limit is 1.
    """
    c = np.asarray(failure, dtype=bool).ravel()
    h = np.asarray(acceptance, dtype=np.float64).ravel()
    above = h > min_acceptance * (1 + 1e-9)
    y, x = c[above].astype(np.float64), np.log(h[above] / min_acceptance)
    t, k = len(y), int(y.sum())
    if k == 0 or np.ptp(x) <= 1e-12:
        return 1.0
    design = np.column_stack([np.ones(t), x])
    beta = np.array([math.log((k + 0.5) / (t - k + 0.5)), 0.0])
    try:
        for _ in range(100):
            pi = special.expit(design @ beta)
            w = pi * (1.0 - pi)
            cov = np.linalg.inv(design.T @ (design * w[:, None]))
            leverage = w * np.einsum("ij,jk,ik->i", design, cov, design)
            step = cov @ (design.T @ (y - pi + leverage * (0.5 - pi)))
            step *= min(1.0, 5.0 / max(float(np.abs(step).max()), 1e-300))  # damped Newton on the penalised score
            beta = beta + step
            if np.abs(step).max() < 1e-9:
                break
        pi = special.expit(design @ beta)
        cov = np.linalg.inv(design.T @ (design * (pi * (1.0 - pi))[:, None]))
    except np.linalg.LinAlgError:
        return 1.0  # no usable trend: assume nothing about the floor
    z = float(stats.norm.ppf(0.5 + confidence / 2))
    return float(special.expit(beta[0] + z * math.sqrt(max(float(cov[0, 0]), 0.0))))


def certified_upper_bound(
    failure: np.ndarray,
    acceptance: np.ndarray,
    normalizer: float,
    normalizer_variance: float = 0.0,
    *,
    min_acceptance: float,
    normalizer_samples: int | None = None,
    normalizer_min_acceptance: float | None = None,
    confidence: float = 0.95,
) -> float:
    """An upper bound on p that holds with probability ≥ ``confidence`` for any AVF, at any T.

    p = Z μ with μ = E_q[C / h] (Section 3.2), and the floor bounds every ratio: C / h ∈ [0, 1 / h_min].
    So μ has a finite-sample upper bound from a bounded-variable method —
    :func:`advgym.estimation.bounds.betting_upper_bound` (Waudby-Smith & Ramdas 2023) on y = C h_min / h ∈ [0, 1]
    — and so does Z, the mean of h ∈ [0, 1] over the m normaliser draws
    (:func:`advgym.estimation.bounds.empirical_bernstein_upper_bound`); their product bounds p by a union bound,
    δ split as 0.1 δ for Z (unless it is exact) and the rest for μ. When the m draws saw no h below
    some b > h_min (an AVF that nowhere reaches its floor), the range shrinks to [0, 1 / b] and P_X's
    mass below b, at most ln(1 / (0.1 δ)) / m (the mass below the minimum of m draws), is added,
    with another 0.1 δ. Nothing is assumed
    about where the AVF puts the failures, so an AVF that misses a failure region entirely still
    gets a valid bound.

    It is wide in the rare regime: with no failure seen it is ≈ (Z / h_min) ln(1/δ) / (0.9 T), i.e.
    w_max × VMC's rule of three (w_max ≈ 1 + 1/floor), and it tightens as failures accumulate.
    With an exact Z (``normalizer_variance`` 0 and ``normalizer_samples`` None) all of δ goes to μ;
    with a variance but no sample count, Z's bound is the normal one (approximate).
    """
    delta = 1.0 - confidence
    if not min_acceptance > 0.0:
        return 1.0  # no floor: a weight can be arbitrarily large, and only p ≤ 1 is certain
    c = np.asarray(failure, dtype=bool).ravel()
    h = np.asarray(acceptance, dtype=np.float64).ravel()
    z, exact = float(normalizer), normalizer_samples is None and normalizer_variance == 0.0
    delta_z = 0.0 if exact else delta / 10
    m = 0 if normalizer_samples is None else int(normalizer_samples)
    b = min_acceptance
    if normalizer_min_acceptance is not None and m > 0:
        b = max(min_acceptance, normalizer_min_acceptance)
    delta_below = delta / 10 if b > min_acceptance * (1 + 1e-9) else 0.0
    below = math.log(1.0 / delta_below) / m if delta_below else 0.0
    if exact:
        z_high = z
    elif m == 0:
        z_high = z + float(stats.norm.ppf(1 - delta_z)) * math.sqrt(normalizer_variance)
    else:
        z_high = empirical_bernstein_upper_bound(z, normalizer_variance * m, m, delta_z)
    y = np.where(c & (h >= b), b / h, 0.0)
    mu_high = betting_upper_bound(np.minimum(y, 1.0), delta - delta_z - delta_below)
    return min(1.0, z_high * mu_high / b + below)


def tail_weight(failure_weights: np.ndarray, weights: np.ndarray) -> float:
    """The tail assumption's "one more failure": up to :data:`TAIL_FACTOR` × the heaviest failure weight seen.

    No heavier than the heaviest episode's weight, and never lighter than the heaviest failure. Needs a failure.
    """
    heaviest = float(np.max(failure_weights))
    return max(heaviest, min(TAIL_FACTOR * heaviest, float(np.max(weights))))


def unseen_failure_weight(
    failure: np.ndarray,
    acceptance: np.ndarray,
    normalizer: float,
    normalizer_variance: float = 0.0,
    *,
    min_acceptance: float,
    floor_mass: float | None = None,
    normalizer_min_acceptance: float | None = None,
    confidence: float = 0.95,
) -> tuple[float, float]:
    """(w*, w_max): the weight of the headline interval's "one more failure", and the largest possible weight.

    The rule of :func:`importance_sampling_estimate` (which see): with failures, the heaviest seen
    times :data:`TAIL_FACTOR` (no heavier than the heaviest episode), or what the floor region's
    calibration trend allows; with none, w_max = Ẑ⁺ / h_min.
    """
    c = np.asarray(failure, dtype=bool).ravel()
    h = np.asarray(acceptance, dtype=np.float64).ravel()
    t, z = len(c), float(normalizer)
    w = z / h
    z_crit = float(stats.norm.ppf(0.5 + confidence / 2))
    b = min_acceptance if normalizer_min_acceptance is None else max(min_acceptance, normalizer_min_acceptance)
    w_max = (z + z_crit * math.sqrt(normalizer_variance)) / b
    if not c.any():
        return w_max, w_max
    fw = w[c]
    w_star = tail_weight(fw, w)
    at_floor = h <= min_acceptance * (1 + 1e-9)
    a_floor = float(floor_mass) if floor_mass is not None else z * float(at_floor.sum()) / (t * min_acceptance)
    if a_floor > 0.0:
        rate = floor_rate_upper(c, h, min_acceptance, confidence)
        w_star = max(w_star, min(w_max, t * a_floor * rate))
    return w_star, w_max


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
    return Estimate(
        p,
        math.sqrt(var),
        low,
        high,
        confidence,
        t,
        k,
        method,
        effective_sample_size=ess,
        failure_effective_sample_size=ess_f,
        max_weight=float(fw.max()) if k else w_max,
        normalizer=z,
        normalizer_samples=normalizer_samples,
        proposal_draws=proposal_draws,
        warnings=warnings,
        certified_high=certified,
        assumption=AVF_INTERVAL_ASSUMPTION,
    )
