"""Intervals and bounds for a failure probability: exact, gamma, and finite-sample bounds that assume nothing.

The arithmetic every estimator shares, free of simulation, so benchmarks can replay it against a stored
outcome pool and tests can check it against exact outcomes:

* :func:`clopper_pearson` — the exact binomial interval (VMC's).
* :func:`gamma_interval` — Fay & Feuer's (1997) interval for a weighted sum of rare events, with the
  "one more failure" of :func:`unseen_failure_weight` / :func:`tail_weight` (the importance-sampling methods').
* :func:`certified_upper_bound` — an upper bound on p for any AVF at any T, from
  :func:`betting_upper_bound` (Waudby-Smith & Ramdas 2023, "Estimating means of bounded random
  variables by betting", JRSS-B 86(1): the capital of a bettor who wagers against the mean being m
  grows past 1/δ with probability at most δ when m is the mean, Ville's inequality) and
  :func:`empirical_bernstein_upper_bound` (Maurer & Pontil 2009, COLT, Theorem 4: from the sample
  mean and variance alone). Both hold for *any* distribution on [0, 1] at a fixed sample size.

We implement the betting bound here (about 30 lines) rather than call ``confseq``: confseq's
``betting_ci`` searches a grid of ``breaks`` = 1000 candidate means, while the mean it would have to
resolve here is ~1e-5 of the range (a failure probability of 1e-4 with weights up to 10), so its
answer would be the first grid point; the capital is monotone in m, so a root finder gives the
bound exactly. (confseq also builds a C++ extension from source and pulls pytest into the install;
``expectation`` has no distribution for this Python.)

Example:
    >>> import numpy as np
    >>> from advgym.estimation.intervals import betting_upper_bound, clopper_pearson
    >>> round(betting_upper_bound(np.zeros(1000), delta=0.05), 4)  # no events in 1000: ≈ 3.4 / 1000
    0.0034
    >>> round(clopper_pearson(0, 1000)[1], 5)
    0.00368

"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize, special, stats

from advgym.estimation.base import Estimate

__all__ = [
    "TAIL_FACTOR",
    "betting_upper_bound",
    "certified_upper_bound",
    "check_confidence",
    "clopper_pearson",
    "empirical_bernstein_upper_bound",
    "failure_weight_warnings",
    "floor_rate_upper",
    "gamma_interval",
    "tail_weight",
    "unseen_failure_weight",
    "vmc_estimate",
]


#: The largest bet as a fraction of what keeps the capital non-negative (WSR's truncation c; any
#: c < 1 is valid). Chosen on Synthetic-v0, where the certified bound's median was 82 / 56 / 47 × p
#: for c = 0.5 / 0.75 / 0.9 (exact AVF, T = 1000; 8.6 / 6.1 / 5.3 × at T = 10,000); WSR use 1/2 or
#: 3/4 for general-purpose intervals. Near-Bernoulli data with a small mean, as here, favour large bets.
BET_TRUNCATION = 0.9


def betting_upper_bound(y: np.ndarray, delta: float, truncation: float = BET_TRUNCATION) -> float:
    """Upper confidence bound U with P(E[Y] > U) ≤ δ, for i.i.d. y_1..y_n in [0, 1].

    The bettor's capital against the mean being m is K_t(m) = Π_{i≤t} (1 - λ_i(m) (y_i - m)), with
    WSR's predictable plug-in bets λ_i = sqrt(2 ln(1/δ) / (n σ̂²_{i-1})) (σ̂² a running variance
    started at 1/4), truncated at ``truncation`` / (1 - m). If m is the mean, K is a non-negative
    martingale, so max_t K_t(m) ≥ 1/δ has probability at most δ (Ville); U is the smallest m at which
    that happens. K_t(m) is non-decreasing in m, so U is found by bisection.

    With no events (all y = 0) U ≈ ln(1/δ) / (0.9 n) — the rule of three; it then grows with the
    events seen, more slowly where their values are small (the bet adapts to the variance).
    """
    x = np.asarray(y, dtype=np.float64).ravel()
    if len(x) == 0:
        raise ValueError("betting_upper_bound needs at least one observation")
    if not 0.0 < delta < 1.0:
        raise ValueError(f"delta must be in (0, 1), got {delta!r}")
    if np.any(x < 0.0) or np.any(x > 1.0):
        raise ValueError("betting_upper_bound needs observations in [0, 1]; rescale them by their bound")
    n = len(x)
    t = np.arange(1, n + 1)
    mean = (0.5 + np.cumsum(x)) / (t + 1)
    prev_mean = np.concatenate([[0.5], mean[:-1]])
    var = (0.25 + np.cumsum((x - prev_mean) ** 2)) / (t + 1)
    prev_var = np.concatenate([[0.25], var[:-1]])
    target = math.log(1.0 / delta)
    plug_in = np.sqrt(2.0 * target / (n * prev_var))

    def log_capital(m: float) -> float:
        bet = np.minimum(plug_in, truncation / (1.0 - m))
        return float(np.cumsum(np.log1p(-bet * (x - m))).max())

    top = 1.0 - 1e-12
    if log_capital(top) < target:
        return 1.0
    low = float(x.mean())
    if log_capital(low) >= target:
        return low
    return float(optimize.brentq(lambda m: log_capital(m) - target, low, top, xtol=1e-16, rtol=1e-10))


def empirical_bernstein_upper_bound(mean: float, variance: float, n: int, delta: float) -> float:
    """Maurer & Pontil's (2009, Thm 4) bound: E[X] ≤ X̄ + sqrt(2 V ln(2/δ) / n) + 7 ln(2/δ) / (3 (n - 1)), w.p. ≥ 1 - δ.

    For i.i.d. X in [0, 1] with sample mean ``mean`` and unbiased sample variance ``variance`` of
    ``n`` ≥ 2 draws. Needs only the sums, so it bounds a mean that was accumulated in a stream.
    """
    if n < 2:
        raise ValueError(f"the empirical Bernstein bound needs n >= 2 draws, got {n}")
    log_term = math.log(2.0 / delta)
    return min(1.0, mean + math.sqrt(2.0 * max(variance, 0.0) * log_term / n) + 7.0 * log_term / (3.0 * (n - 1)))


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
    warnings = () if k else (f"no failures in {n} episodes: ci_high = {high:.3g} is the exact upper bound",)
    return Estimate(p, math.sqrt(p * (1 - p) / n), low, high, confidence, n, k, "vmc", warnings=warnings,
                    certified_high=high)  # fmt: skip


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
    :func:`betting_upper_bound` (Waudby-Smith & Ramdas 2023) on y = C h_min / h ∈ [0, 1]
    — and so does Z, the mean of h ∈ [0, 1] over the m normaliser draws
    (:func:`empirical_bernstein_upper_bound`); their product bounds p by a union bound,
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
