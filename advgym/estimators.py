"""Risk estimation: an agent's failure probability p = P(C = 1), x ~ P_X, with an honest error bar.

Two estimators (Uesato et al., 2019, Section 3.2 and Algorithm 1):

* :class:`VMCEstimator` — vanilla Monte Carlo: the failure fraction of episodes from x ~ P_X.
* :class:`AVFEstimator` — importance sampling with the proposal q ∝ f(x)^α p_X(x) built from an
  AVF f, sampled by rejection from P_X; unbiased for *any* f.

Both also work on arrays (:mod:`advgym.estimates`: :func:`vmc_estimate`,
:func:`importance_sampling_estimate`; and ``estimate_pool``), so benchmarks can replay them against
a stored outcome pool by lookup.

Example:
    >>> import advgym
    >>> from advgym.estimators import VMCEstimator
    >>> from advgym.wrappers.synthetic import ConstantActionPolicy
    >>> est = VMCEstimator().estimate(ConstantActionPolicy(0), "advgym/Synthetic-v0", episodes=500,
    ...                               workers=1, progress=False)
    >>> est.episodes, est.method
    (500, 'vmc')

"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from advgym.envs import EnvLike, get_initial_condition_wrapper, make_env
from advgym.estimates import Estimate, check_confidence, clopper_pearson, importance_sampling_estimate, vmc_estimate
from advgym.rollout import RolloutEngine, episode_seeds

__all__ = [
    "AVFEstimator",
    "Estimate",
    "Proposal",
    "ProposalPlan",
    "VMCEstimator",
    "clopper_pearson",
    "importance_sampling_estimate",
    "rejection_sample",
    "vmc_estimate",
]

Sampler = Callable[[int, np.random.Generator], np.ndarray]
"""``sample(n, rng)``: n i.i.d. draws from P_X (rows of x, or indices into an outcome pool)."""

# Independent random streams derived from the user's seed: np.random.default_rng([seed, stream]).
_VMC_STREAM, _PILOT_STREAM, _PROPOSAL_STREAM, _NORMALIZER_STREAM = 11, 21, 22, 23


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
    backend: str = "local",
) -> np.ndarray:
    """Run the episodes (through ``engine`` or a new RolloutEngine) and return C in input order."""

    def outcomes(eng: Any) -> Iterator[Any]:
        for outcome in eng.run(xs, seeds):
            if on_outcome is not None:
                on_outcome(outcome)
            yield outcome

    if engine is not None:
        return np.array([o.failure for o in outcomes(engine)], dtype=bool)
    with RolloutEngine(policy, env, workers=workers, progress=progress, backend=backend) as eng:
        return np.array([o.failure for o in outcomes(eng)], dtype=bool)


def _domain(env: EnvLike, engine: Any) -> Any:
    """Return the InitialConditionWrapper of the env the episodes run in (the engine's, if given)."""
    return get_initial_condition_wrapper(engine.env if engine is not None else make_env(env))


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
        check_confidence(confidence)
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
        backend: str = "local",
    ) -> Estimate:
        """Estimate p for ``policy`` in ``env``; ``theta`` is accepted for a uniform signature and ignored.

        ``backend`` (``"local"`` or ``"ray"``) is where a new engine runs the episodes (ignored with ``engine``).
        """
        _check_run_args(episodes, seed)
        xs = _domain(env, engine).sample_initial_conditions(episodes, np.random.default_rng([seed, _VMC_STREAM]))
        seeds = episode_seeds(seed, episodes, start=seed_start)
        c = _run_failures(policy, env, xs, seeds, workers, progress, engine, on_outcome, backend)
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
        check_confidence(confidence)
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
        *,
        backend: str = "local",
    ) -> Estimate:
        """Estimate p for ``policy`` in ``env``, the AVF queried at ``theta`` (None: the final agent).

        ``backend`` (``"local"`` or ``"ray"``) is where new engines run the episodes (ignored with ``engine``).
        """
        _check_run_args(episodes, seed)
        wrapper = _domain(env, engine)
        names = getattr(self.avf, "initial_condition_names", None)
        if names is not None and tuple(names) != tuple(wrapper.initial_condition_names):
            raise ValueError(
                f"the AVF was trained on initial conditions {tuple(names)}, "
                f"the env has {wrapper.initial_condition_names}"
            )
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
                backend=backend,
            )
            if vmc.failures >= self.safeguard_failures:
                vmc.method = "vmc (safeguard)"
                vmc.warnings.append(f"safeguard: VMC saw {vmc.failures} failures, so its estimate is reported")
                return vmc
        plan = self.plan(wrapper.sample_initial_conditions, lambda x: self.avf.predict(x, theta), episodes, seed)
        seeds = episode_seeds(seed, episodes)
        c = _run_failures(policy, env, plan.initial_conditions, seeds, workers, progress, engine, on_outcome, backend)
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
