"""Risk estimation: an agent's failure probability p = P(C = 1), x ~ P_X, with an honest error bar.

Two estimators (Uesato et al., 2019, Section 3.2 and Algorithm 1):

* :class:`VMCEstimator` — vanilla Monte Carlo: the failure fraction of episodes from x ~ P_X.
* :class:`AVFEstimator` — importance sampling with the proposal q ∝ f(x)^α p_X(x) built from an
  AVF f, sampled by rejection from P_X; unbiased for *any* f.

Both also work on arrays (:func:`vmc_estimate`, :func:`importance_sampling_estimate`,
``estimate_pool``), so benchmarks can replay them against a stored outcome pool by lookup.

Example:
    >>> import numpy as np
    >>> from advgym.estimators import vmc_estimate
    >>> est = vmc_estimate(np.zeros(1000, dtype=bool))
    >>> est.p, round(est.ci_high, 5)
    (0.0, 0.00368)

"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from advgym.envs import EnvLike, get_initial_condition_wrapper, make_env
from advgym.rollout import RolloutEngine, episode_seeds

Sampler = Callable[[int, np.random.Generator], np.ndarray]
"""``sample(n, rng)``: n i.i.d. draws from P_X (rows of x, or indices into an outcome pool)."""

# Independent random streams derived from the user's seed: np.random.default_rng([seed, stream]).
_VMC_STREAM, _PILOT_STREAM, _PROPOSAL_STREAM, _NORMALIZER_STREAM = 11, 21, 22, 23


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


# -- on arrays -------------------------------------------------------------------------------------
def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), e.g. 0.95; got {confidence!r}")


def clopper_pearson(failures: int, episodes: int, confidence: float = 0.95) -> tuple[float, float]:
    """Return the exact (Clopper–Pearson, 1934) binomial interval; with 0 failures its top is 1 - (δ/2)^(1/n)."""
    _check_confidence(confidence)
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
    _check_confidence(confidence)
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


# -- the proposal q ∝ h p_X ------------------------------------------------------------------------
@dataclass(frozen=True)
class Proposal:
    """h(x) = min(max(f(x)^α, ε), cap) / cap: the rejection sampler's acceptance probability.

    Any h that is fixed before the episodes and positive gives an unbiased estimator, so ε and cap
    may be chosen from a pilot sample of P_X: ε = floor · E_pilot[f^α] keeps q ≥ (ε / Z) p_X
    everywhere (weights at most Z / h_min ≈ 1 + 1/floor), cap = max_pilot max(f^α, ε) raises the
    acceptance rate when f is small everywhere (values above cap are clipped, which only flattens q).
    """

    alpha: float
    epsilon: float
    cap: float

    def __call__(self, f: np.ndarray) -> np.ndarray:
        g = np.maximum(np.power(f, self.alpha), self.epsilon)
        return np.minimum(g, self.cap) / self.cap

    @property
    def min_acceptance(self) -> float:
        return min(self.epsilon, self.cap) / self.cap


@dataclass(frozen=True)
class ProposalPlan:
    """Everything the AVF estimator fixes before any episode runs."""

    initial_conditions: np.ndarray
    """The T proposals x_t ~ q (or pool indices)."""
    acceptance: np.ndarray
    """h(x_t)."""
    proposal: Proposal
    normalizer: float
    """Ẑ, the mean of h over ``normalizer_samples`` fresh draws from P_X."""
    normalizer_variance: float
    normalizer_samples: int
    proposal_draws: int

    def estimate(self, failure: np.ndarray, confidence: float = 0.95) -> Estimate:
        """:func:`importance_sampling_estimate` for the outcomes C_t of the planned episodes."""
        return importance_sampling_estimate(
            failure,
            self.acceptance,
            self.normalizer,
            self.normalizer_variance,
            min_acceptance=self.proposal.min_acceptance,
            confidence=confidence,
            normalizer_samples=self.normalizer_samples,
            proposal_draws=self.proposal_draws,
        )


def rejection_sample(
    sample: Sampler,
    accept: Callable[[np.ndarray], np.ndarray],
    n: int,
    rng: np.random.Generator,
    batch_size: int = 65536,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Draw ``n`` items from q ∝ accept · P_X by rejection (Bucklew 2004, §1.2.2; the paper's Prop. 3.3).

    Each item y ~ P_X is kept with probability ``accept(y)`` ≤ 1, in draw order until ``n`` are kept.

    Returns:
        (items, their acceptance probabilities, number of P_X draws up to the n-th acceptance).

    """
    kept: list[np.ndarray] = []
    kept_h: list[np.ndarray] = []
    accepted = draws = 0
    while accepted < n:
        rate = (accepted + 1) / (draws + 1) if draws else 0.01
        size = int(min(max(1.2 * (n - accepted) / rate, 256), batch_size))
        items = sample(size, rng)
        h = accept(items)
        keep = rng.random(size) < h
        idx = np.flatnonzero(keep)[: n - accepted]
        draws += size if accepted + keep.sum() < n else int(idx[-1]) + 1
        kept.append(items[idx])
        kept_h.append(h[idx])
        accepted += len(idx)
        if draws > 10**10:
            raise RuntimeError("rejection sampling made 1e10 draws; the acceptance probability is ~0")
    return np.concatenate(kept), np.concatenate(kept_h), draws


def _checked(f: np.ndarray, n: int) -> np.ndarray:
    f = np.asarray(f, dtype=np.float64).reshape(-1)
    if f.shape != (n,) or not np.all(np.isfinite(f)) or f.min() < 0.0 or f.max() > 1.0:
        raise ValueError(
            f"the AVF must return {n} probabilities in [0, 1], got shape {f.shape}, range "
            f"[{np.nanmin(f) if f.size else 'n/a'}, {np.nanmax(f) if f.size else 'n/a'}]"
        )
    return f


def _run_failures(
    policy: Any,
    env: Any,
    xs: np.ndarray,
    seeds: np.ndarray,
    workers: int | None,
    progress: bool,
    engine: Any,
    on_outcome: Callable[[Any], None] | None,
) -> np.ndarray:
    """Run the episodes (through ``engine`` or a new RolloutEngine) and return C in input order."""

    def outcomes(eng: Any) -> Iterator[Any]:
        for outcome in eng.run(xs, seeds):
            if on_outcome is not None:
                on_outcome(outcome)
            yield outcome

    if engine is not None:
        return np.array([o.failure for o in outcomes(engine)], dtype=bool)
    with RolloutEngine(policy, env, workers=workers, progress=progress) as eng:
        return np.array([o.failure for o in outcomes(eng)], dtype=bool)


def _domain_sampler(env: EnvLike, engine: Any) -> Sampler:
    wrapper = get_initial_condition_wrapper(engine.env if engine is not None else make_env(env))
    return wrapper.sample_initial_conditions


def _check_run_args(episodes: int, seed: int) -> None:
    if not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")


# -- the estimators --------------------------------------------------------------------------------
class VMCEstimator:
    """Vanilla Monte Carlo: run ``episodes`` episodes from x ~ P_X and report the failure fraction.

    Estimates p = P(C = 1) without assumptions beyond independent episodes; the interval is the exact
    Clopper–Pearson one (:func:`vmc_estimate`). With p ≈ 1e-3 it needs ≈ 3/p episodes to see any
    failure at 95% confidence (Section 4.2 of the paper).
    """

    def __init__(self, confidence: float = 0.95) -> None:
        _check_confidence(confidence)
        self.confidence = confidence

    def estimate(
        self,
        policy: Any,
        env: EnvLike,
        episodes: int,
        seed: int = 0,
        workers: int | None = None,
        theta: Any = None,
        progress: bool = True,
        engine: Any = None,
        on_outcome: Callable[[Any], None] | None = None,
        *,
        seed_start: int = 0,
    ) -> Estimate:
        """Estimate p for ``policy`` in ``env``; ``theta`` is accepted for a uniform signature and ignored."""
        _check_run_args(episodes, seed)
        xs = _domain_sampler(env, engine)(episodes, np.random.default_rng([seed, _VMC_STREAM]))
        seeds = episode_seeds(seed, episodes, start=seed_start)
        c = _run_failures(policy, env, xs, seeds, workers, progress, engine, on_outcome)
        return vmc_estimate(c, self.confidence)

    def estimate_pool(self, failure: np.ndarray, episodes: int, seed: int = 0) -> Estimate:
        """VMC against an outcome pool (P_X = uniform over it): ``episodes`` lookups with replacement."""
        c = np.asarray(failure, dtype=bool)
        idx = np.random.default_rng([seed, _VMC_STREAM]).integers(len(c), size=episodes)
        return vmc_estimate(c[idx], self.confidence)


class AVFEstimator:
    """The AVF estimator (Algorithm 1): importance sampling with q ∝ max(f^α, ε) p_X from an AVF f.

    Estimates p = E_{P_X}[C] for the agent at ``theta``. Proposals are drawn by rejection from P_X
    with acceptance h(x) (:class:`Proposal`); weights are w = Ẑ / h(x), with Ẑ the mean of h over
    ``normalizer_samples`` fresh P_X draws (Algorithm 1's Z, m ≫ T), so p̂ = Ẑ · mean(C / h).

    Unbiased for any f: h is a positive function fixed (from an independent pilot sample) before
    any episode runs, so E_q[C p_X/q] = p exactly for the true Z, and Ẑ is unbiased and independent
    of the episodes, so E[Ẑ S̄] = Z · p / Z = p. The floor is the defence against a wrong f: q never
    puts less than ε/Z times P_X's mass anywhere, which bounds every weight by ≈ 1 + 1/floor (so the
    variance is at most ≈ (1 + 1/floor) × VMC's) and keeps a zero-failure bound finite. We floor
    rather than mix in P_X (Hesterberg 1995) because a mixture's weight depends on Z non-linearly,
    and the plug-in Ẑ would then bias p̂. α = 1/2 is variance-optimal when f = f* (Prop. 3.2).

    The interval (:func:`importance_sampling_estimate`) is asymptotic. Where f under-rates part of
    the failure region, failures there are rare under q and carry large weights, and until some are
    seen the interval is too narrow: on Synthetic-v0 with an AVF bump three radii off the truth it
    covered 80% at T = 100 and ≈ 90% at T = 1000 (≥ 96% for the exact, a blurred and a constant
    AVF). The ``warnings`` flag few effective failures and dominant weights.

    Args:
        avf: Any object with ``predict(x, theta=None)`` returning probabilities in [0, 1].
        alpha: The exponent α of the proposal.
        floor: ε as a fraction of E_{P_X}[f^α] (0 gives the paper's estimator, unbiased only where f > 0).
        normalizer_samples: m; default from the pilot: 2% relative error of Ẑ, at least max(100 T, 1e5).
        pilot_samples: P_X draws that fix ε and the cap.
        confidence: Interval level.
        safeguard: Section 4.4's safeguard: spend half the episodes on VMC and report VMC's estimate
            if it saw at least ``safeguard_failures`` failures (at most 2× worse than either alone;
            the data-dependent choice makes the result only approximately unbiased).
        batch_size: AVF evaluations per call.

    """

    def __init__(
        self,
        avf: Any,
        alpha: float = 0.5,
        floor: float = 0.1,
        normalizer_samples: int | None = None,
        pilot_samples: int = 10_000,
        confidence: float = 0.95,
        safeguard: bool = False,
        safeguard_failures: int = 10,
        batch_size: int = 65536,
    ) -> None:
        if not callable(getattr(avf, "predict", None)):
            raise ValueError(f"avf must have a predict(x, theta=None) method (an advgym.AVF), got {avf!r}")
        if not alpha > 0.0:
            raise ValueError(f"alpha must be positive (0.5 is variance-optimal for an exact AVF), got {alpha!r}")
        if not floor >= 0.0:
            raise ValueError(f"floor must be >= 0 (a fraction of E[f^alpha], e.g. 0.1), got {floor!r}")
        _check_confidence(confidence)
        self.avf, self.alpha, self.floor = avf, float(alpha), float(floor)
        self.normalizer_samples, self.pilot_samples = normalizer_samples, int(pilot_samples)
        self.confidence, self.batch_size = confidence, int(batch_size)
        self.safeguard, self.safeguard_failures = safeguard, int(safeguard_failures)

    def _f(self, predict: Callable[[np.ndarray], np.ndarray], items: np.ndarray) -> np.ndarray:
        parts = [
            _checked(predict(items[i : i + self.batch_size]), len(items[i : i + self.batch_size]))
            for i in range(0, len(items), self.batch_size)
        ]
        return np.concatenate(parts) if parts else np.zeros(0)

    def proposal(self, f_pilot: np.ndarray) -> Proposal:
        """Fix the acceptance function h from AVF values on a pilot sample of P_X (or a whole pool)."""
        g = np.power(f_pilot, self.alpha)
        epsilon = self.floor * float(g.mean())
        cap = float(np.maximum(g, epsilon).max())
        if cap <= 0.0:
            raise ValueError("the AVF predicts 0 on every pilot draw; use floor > 0 with an AVF that is positive")
        return Proposal(self.alpha, epsilon, cap)

    @staticmethod
    def default_normalizer_samples(h_pilot: np.ndarray, episodes: int) -> int:
        """Return m: enough P_X draws for a 2% relative error of Ẑ by the pilot's variance, in [max(100 T, 1e5), 1e7].

        Chosen from the pilot, before the normaliser's own draws, so Ẑ stays unbiased.
        """
        mean = float(h_pilot.mean())
        needed = float(h_pilot.var()) / (0.02 * mean) ** 2 if mean > 0 else 0.0
        return int(min(max(needed, 100 * episodes, 100_000), 10_000_000))

    def plan(
        self, sample: Sampler, predict: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int = 0
    ) -> ProposalPlan:
        """Fix h from a pilot, draw ``episodes`` proposals from q and estimate Z (the seed fixes all three)."""
        pilot = sample(self.pilot_samples, np.random.default_rng([seed, _PILOT_STREAM]))
        f_pilot = self._f(predict, pilot)
        h = self.proposal(f_pilot)
        items, acceptance, draws = rejection_sample(
            sample,
            lambda y: h(self._f(predict, y)),
            episodes,
            np.random.default_rng([seed, _PROPOSAL_STREAM]),
            batch_size=self.batch_size,
        )
        m = self.normalizer_samples or self.default_normalizer_samples(h(f_pilot), episodes)
        rng, total, total_sq, done = np.random.default_rng([seed, _NORMALIZER_STREAM]), 0.0, 0.0, 0
        while done < m:
            hv = h(self._f(predict, sample(min(self.batch_size, m - done), rng)))
            total, total_sq, done = total + float(hv.sum()), total_sq + float((hv * hv).sum()), done + len(hv)
        z = total / m
        var_z = max(total_sq / m - z * z, 0.0) / max(m - 1, 1)  # sample variance of h, over m
        return ProposalPlan(items, acceptance, h, z, var_z, m, draws)

    def estimate(
        self,
        policy: Any,
        env: EnvLike,
        episodes: int,
        seed: int = 0,
        workers: int | None = None,
        theta: Any = None,
        progress: bool = True,
        engine: Any = None,
        on_outcome: Callable[[Any], None] | None = None,
    ) -> Estimate:
        """Estimate p for ``policy`` in ``env``, the AVF queried at ``theta`` (None: the final agent)."""
        _check_run_args(episodes, seed)
        sample = _domain_sampler(env, engine)
        names = getattr(self.avf, "initial_condition_names", None)
        wrapper_names = get_initial_condition_wrapper(
            engine.env if engine is not None else make_env(env)
        ).initial_condition_names
        if names is not None and tuple(names) != tuple(wrapper_names):
            raise ValueError(f"the AVF was trained on initial conditions {tuple(names)}, the env has {wrapper_names}")
        vmc = None
        if self.safeguard:
            n_vmc, episodes = episodes // 2, episodes - episodes // 2
            vmc = VMCEstimator(self.confidence).estimate(
                policy,
                env,
                n_vmc,
                seed,
                workers,
                progress=progress,
                engine=engine,
                on_outcome=on_outcome,
                seed_start=episodes,
            )
            if vmc.failures >= self.safeguard_failures:
                vmc.method = "vmc (safeguard)"
                vmc.warnings.append(f"safeguard: VMC saw {vmc.failures} failures, so its estimate is reported")
                return vmc
        plan = self.plan(sample, lambda x: self.avf.predict(x, theta), episodes, seed)
        seeds = episode_seeds(seed, episodes)
        c = _run_failures(policy, env, plan.initial_conditions, seeds, workers, progress, engine, on_outcome)
        est = plan.estimate(c, self.confidence)
        if vmc is not None:
            est.method = "avf (safeguard)"
            est.warnings.append(f"safeguard: VMC saw {vmc.failures} failures in {vmc.episodes} episodes")
        return est

    def estimate_pool(self, f_values: np.ndarray, failure: np.ndarray, episodes: int, seed: int = 0) -> Estimate:
        """Run the AVF estimator against an outcome pool (P_X = uniform over it), by lookup.

        ``f_values[i]`` is the AVF at pool entry i, ``failure[i]`` its stored outcome. h is fixed from
        the whole pool and Z = mean(h) over the pool is exact, so Var(Ẑ) = 0.
        """
        f = _checked(f_values, len(f_values))
        c = np.asarray(failure, dtype=bool)
        h = self.proposal(f)
        hp = h(f)
        idx, acceptance, draws = rejection_sample(
            lambda n, rng: rng.integers(len(f), size=n),
            lambda i: hp[i],
            episodes,
            np.random.default_rng([seed, _PROPOSAL_STREAM]),
            batch_size=self.batch_size,
        )
        return importance_sampling_estimate(
            c[idx],
            acceptance,
            float(hp.mean()),
            0.0,
            min_acceptance=h.min_acceptance,
            confidence=self.confidence,
            proposal_draws=draws,
        )
