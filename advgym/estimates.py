"""What a run of episodes says about the failure probability p: the :class:`Estimate` and its intervals.

Array-level estimators, free of simulation, so benchmarks can replay them against a stored outcome
pool and tests can check them against exact outcomes: :func:`vmc_estimate` (failure fraction with the
exact Clopper–Pearson interval) and :func:`importance_sampling_estimate` (the AVF estimator of
Algorithm 1 given its proposals' acceptance probabilities). :mod:`advgym.estimators` runs episodes
and calls these.

Example:
    >>> import numpy as np
    >>> from advgym.estimates import vmc_estimate
    >>> est = vmc_estimate(np.zeros(1000, dtype=bool))
    >>> est.p, round(est.ci_high, 5)
    (0.0, 0.00368)

"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import stats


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

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return asdict(self)

    def __str__(self) -> str:
        pct = round(100 * self.confidence)
        return (
            f"p = {self.p:.3g} ± {self.std_error:.2g} ({pct}% CI [{self.ci_low:.3g}, {self.ci_high:.3g}]; "
            f"{self.failures} failures in {self.episodes} episodes, {self.method})"
        )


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
    """
    c = np.asarray(failure, dtype=bool).ravel()
    n, k = len(c), int(c.sum())
    if n == 0:
        raise ValueError("vmc_estimate needs at least one episode, got an empty failure array")
    p = k / n
    low, high = clopper_pearson(k, n, confidence)
    warnings = [] if k else [f"no failures in {n} episodes: ci_high = {high:.3g} is the exact upper bound"]
    return Estimate(p, math.sqrt(p * (1 - p) / n), low, high, confidence, n, k, "vmc", warnings=warnings)


def _gamma_interval(p: float, var: float, step: float, confidence: float) -> tuple[float, float]:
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
    method: str = "avf",
) -> Estimate:
    """Run the AVF estimator on arrays: outcomes C_t of episodes from x_t ~ q, with q = h p_X / Z.

    Estimates p = E_{P_X}[C] by p̂ = Ẑ · mean_t(C_t / h(x_t)) — Algorithm 1's ``Z S / T`` — i.e. the
    importance weights are w_t = p_X/q = Ẑ / h(x_t) (Section 3.2). p̂ is unbiased when Ẑ is an
    unbiased estimate of Z = E_{P_X}[h] independent of the episodes (or exact) and h > 0 wherever the
    agent can fail. Its variance, by the delta method over the two independent means (exact for a
    product of independent means), is Z² Var(S̄) + S̄² Var(Ẑ) + Var(S̄) Var(Ẑ) with plug-in estimates.

    The interval is :func:`_gamma_interval` with that variance; the extra failure's weight is the
    largest failing weight, or, with no failures, the largest weight h can produce, Ẑ⁺ / h_min (Ẑ⁺ =
    Ẑ + z·se(Ẑ)). That zero-failure bound is rigorous up to Ẑ: p = E_q[w C] ≤ w_max · P_q(C = 1),
    and 0 failures in T bound P_q(C = 1) by ≈ -ln(δ/2) / T.

    Args:
        failure: C_t, shape (T,).
        acceptance: h(x_t) in (0, 1], shape (T,).
        normalizer: Ẑ (or the exact Z).
        normalizer_variance: Var(Ẑ), i.e. sample variance of h / m; 0 for an exact Z.
        min_acceptance: The smallest value h can take (the floor), for the zero-failure bound.
        confidence: Interval level.
        normalizer_samples: m, reported as is.
        proposal_draws: P_X draws of the rejection sampler, reported as is.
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
    z_crit = float(stats.norm.ppf(0.5 + confidence / 2))
    if k:
        w_star = float(fw.max())
    else:
        w_star = (z + z_crit * math.sqrt(normalizer_variance)) / min_acceptance
    low, high = _gamma_interval(p, var, w_star / t, confidence)
    ess = float(w.sum() ** 2 / (w * w).sum())
    ess_f = float(fw.sum() ** 2 / (fw * fw).sum()) if k else 0.0
    warnings = []
    if k == 0:
        warnings.append(
            f"no failures in {t} episodes: ci_high = {high:.3g} bounds p through the largest possible weight"
        )
    elif ess_f < 5.0:
        warnings.append(
            f"the estimate rests on {ess_f:.1f} effective failures ({k} failures, uneven weights): "
            "the interval may be unreliable; run more episodes"
        )
    if k >= 2 and fw.max() > 0.5 * fw.sum():
        warnings.append(f"one failure carries {fw.max() / fw.sum():.0%} of the estimate; the AVF misjudged its x")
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
        max_weight=w_star,
        normalizer=z,
        normalizer_samples=normalizer_samples,
        proposal_draws=proposal_draws,
        warnings=warnings,
    )
