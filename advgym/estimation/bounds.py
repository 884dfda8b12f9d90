"""Finite-sample upper confidence bounds for the mean of a bounded random variable.

Both hold for *any* distribution on [0, 1] at a fixed sample size, with no asymptotics and no
assumption on the shape of the distribution; :func:`advgym.estimation.estimates.certified_upper_bound` builds
the AVF estimator's certified bound from them.

* :func:`betting_upper_bound` — Waudby-Smith & Ramdas (2023), "Estimating means of bounded random
  variables by betting", JRSS-B 86(1): the capital of a bettor who wagers against the mean being
  m grows past 1/δ with probability at most δ when m is the mean (Ville's inequality), so every m at
  which it does is rejected.
* :func:`empirical_bernstein_upper_bound` — Maurer & Pontil (2009), "Empirical Bernstein bounds and
  sample variance penalization", COLT, Theorem 4: from the sample mean and variance alone.

We implement the betting bound here (about 30 lines) rather than call ``confseq``: confseq's
``betting_ci`` searches a grid of ``breaks`` = 1000 candidate means, while the mean it would have to
resolve here is ~1e-5 of the range (a failure probability of 1e-4 with weights up to 10), so its
answer would be the first grid point; the capital is monotone in m, so a root finder gives the
bound exactly. (confseq also builds a C++ extension from source and pulls pytest into the install;
``expectation`` has no distribution for this Python.)

Example:
    >>> import numpy as np
    >>> from advgym.estimation.bounds import betting_upper_bound
    >>> round(betting_upper_bound(np.zeros(1000), delta=0.05), 4)  # no events in 1000: ≈ 3.4 / 1000
    0.0034

"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize

__all__ = ["betting_upper_bound", "empirical_bernstein_upper_bound"]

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
