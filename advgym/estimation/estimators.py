"""Risk estimation: an agent's failure probability p = P(C = 1), x ~ P_X, with an honest error bar.

Two estimators (Uesato et al., 2019, Section 3.2 and Algorithm 1):

* :class:`VMCEstimator` — vanilla Monte Carlo: the failure fraction of episodes from x ~ P_X.
* :class:`AVFEstimator` — importance sampling with the proposal q ∝ f(x)^α p_X(x) built from an
  AVF f, sampled by rejection from P_X; unbiased for *any* f.

Each runs on the seam of :mod:`advgym.engine.sampling`: ``run(sample, evaluate, ...)`` draws its initial
conditions with ``sample(n, rng)``, runs them with ``evaluate(items, seeds)`` and returns an
:class:`EstimationRecord` (what ran, its outcomes, the proposal probabilities and the
:class:`Estimate`). ``estimate(policy, env, ...)`` is ``run`` on a live engine; benchmarks pass a
stored outcome pool as both sampler and evaluator. The arithmetic on outcomes is in
:mod:`advgym.estimation.estimates` (:func:`vmc_estimate`, :func:`importance_sampling_estimate`).

Example:
    >>> import advgym
    >>> from advgym.estimation.estimators import VMCEstimator
    >>> from advgym.wrappers.synthetic import ConstantActionPolicy
    >>> est = VMCEstimator().estimate(ConstantActionPolicy(0), "advgym/Synthetic-v0", episodes=500,
    ...                               workers=1, progress=False)
    >>> est.episodes, est.method
    (500, 'vmc')

"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from advgym.engine.envs import EnvLike
from advgym.engine.rollout import episode_seeds
from advgym.engine.sampling import (
    Evaluator,
    Sampler,
    Scorer,
    avf_scorer,
    check_initial_condition_names,
    check_run_args,
    checked_probabilities,
    live,
    observed,
    run_episodes,
)
from advgym.estimation.anytime import (
    avf_scale,
    vmc_scale,
)
from advgym.estimation.estimates import (
    Estimate,
    check_confidence,
    clopper_pearson,
    importance_sampling_estimate,
    vmc_estimate,
)
from advgym.estimation.proposal import EstimationRecord, Proposal, ProposalPlan, rejection_sample
from advgym.estimation.stopping import anytime_plan, run_anytime, vmc_items

__all__ = [
    "AVFEstimator",
    "Estimate",
    "EstimationRecord",
    "Proposal",
    "ProposalPlan",
    "VMCEstimator",
    "anytime_plan",
    "clopper_pearson",
    "importance_sampling_estimate",
    "rejection_sample",
    "run_anytime",
    "vmc_estimate",
    "vmc_items",
]

# Independent random streams derived from the user's seed: np.random.default_rng([seed, stream]).
_VMC_STREAM, _PILOT_STREAM, _PROPOSAL_STREAM, _NORMALIZER_STREAM = 11, 21, 22, 23


# -- the estimators --------------------------------------------------------------------------------
class VMCEstimator:
    """Vanilla Monte Carlo: run ``episodes`` episodes from x ~ P_X and report the failure fraction.

    Estimates p = P(C = 1) without assumptions beyond independent episodes; the interval is the exact
    Clopper–Pearson one (:func:`vmc_estimate`). With p ≈ 1e-3 it needs ≈ 3/p episodes to see any
    failure at 95% confidence (Section 4.2 of the paper).
    """

    name = "vmc"

    def __init__(self, confidence: float = 0.95) -> None:
        check_confidence(confidence)
        self.confidence = confidence

    def run(
        self, sample: Sampler, evaluate: Evaluator, *, episodes: int, seed: int = 0, seed_start: int = 0
    ) -> EstimationRecord:
        """Draw ``episodes`` items with ``sample``, run them with ``evaluate`` and estimate p (the seam).

        The items come from ``np.random.default_rng([seed, 11])``; episode i runs with
        ``episode_seeds(seed, episodes, start=seed_start)[i]``.
        """
        check_run_args(episodes, seed, planned=True)
        items = sample(int(episodes), np.random.default_rng([seed, _VMC_STREAM]))
        seeds = episode_seeds(seed, int(episodes), start=seed_start)
        c = run_episodes(evaluate, items, seeds)
        return EstimationRecord(self.name, items, seeds, c, vmc_estimate(c, self.confidence))

    def anytime_items(
        self,
        sample: Sampler,
        episodes: int,
        seed: int,
        *,
        score: Scorer | None = None,
        theta: Any = None,
        plan: ProposalPlan | None = None,
    ) -> tuple[Any, None, Any, None]:
        """What :func:`~advgym.estimation.stopping.run_anytime` runs: (items, no acceptance, the scale, no plan).

        ``score``, ``theta`` and ``plan`` are the AVF estimator's, accepted for a uniform signature and ignored.
        """
        return vmc_items(sample, episodes, seed), None, vmc_scale(), None

    def estimate(
        self,
        policy: Any,
        env: EnvLike,
        *,
        episodes: int,
        seed: int = 0,
        workers: int | None = None,
        theta: Any = None,
        progress: bool = True,
        engine: Any = None,
        on_outcome: Callable[[Any], None] | None = None,
        backend: str = "local",
        precision: float | None = None,
        certify_below: float | None = None,
    ) -> Estimate:
        """Estimate p for ``policy`` in ``env`` (:meth:`run` on a live engine).

        ``theta`` is accepted for a signature uniform with the AVF estimator's and ignored; ``engine``
        reuses a running engine (not closed here), else a new one runs on ``backend`` (``"local"`` or
        ``"ray"``) with ``workers``. With ``precision`` ρ or ``certify_below`` p₀ the run is anytime-valid
        (:func:`run_anytime`): ``episodes`` is the cap, and ``Estimate.anytime`` says
        when and why it stopped.
        """
        with live(policy, env, workers=workers, backend=backend, engine=engine, progress=progress) as seam:
            evaluate = observed(seam.evaluate, on_outcome)
            if precision is not None or certify_below is not None:
                return run_anytime(self, seam.sample, evaluate, episodes=episodes, seed=seed, precision=precision,
                                   certify_below=certify_below).estimate  # fmt: skip
            return self.run(seam.sample, evaluate, episodes=episodes, seed=seed).estimate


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

    Two upper ends (:func:`importance_sampling_estimate`). The headline interval [ci_low, ci_high]
    allows for failures the AVF under-rates (rare under q, heavy, mostly unseen) through its "one
    more failure" — up to 5× the heaviest failure seen, and below the AVF's floor what its
    calibration trend allows — and so rests on the AVF covering the failure regions
    (``Estimate.assumption``). Measured over 500 trials per cell (``benchmarks/results/coverage.md``),
    it covers p in 96.8-99.8 % on every committed agent's pool at its 3-approximation budget and 4×
    that, and in 95.8-100 % on Synthetic-v0 with an exact, a blurred, a misplaced and a constant AVF;
    where the AVF misses a failure mode (9 % of p) it falls to 80 % at T = 3000.
    ``certified_high`` (:func:`~advgym.estimation.estimates.certified_upper_bound`, a betting bound on the
    weights the floor bounds) holds for any AVF at any T, and is wide when failures are rare. The
    ``warnings`` flag few effective failures and dominant weights.

    Args:
        avf: Any object with ``predict(x, theta=None)`` returning probabilities in [0, 1].
        alpha: The exponent α of the proposal.
        floor: ε as a fraction of E_{P_X}[f^α] (0 gives the paper's estimator, unbiased only where f > 0).
        normalizer_samples: m; default from the pilot: enough that Ẑ adds at most 1/11 of p̂'s variance
            (:meth:`default_normalizer_samples`).
        pilot_samples: P_X draws that fix ε and the cap.
        confidence: Interval level.
        safeguard: Section 4.4's safeguard: spend half the episodes on VMC and report VMC's estimate
            if it saw at least ``safeguard_failures`` failures (at most 2× worse than either alone;
            the data-dependent choice makes the result only approximately unbiased).
        batch_size: AVF evaluations per call.

    """

    name = "avf"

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
        if avf is not None and not callable(getattr(avf, "predict", None)):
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

    def scores(self, score: Scorer, items: np.ndarray) -> np.ndarray:
        """The AVF's f at each of ``items`` (``score`` in batches of ``batch_size``), checked to be probabilities."""
        parts = [
            checked_probabilities(score(items[i : i + self.batch_size]), len(items[i : i + self.batch_size]))
            for i in range(0, len(items), self.batch_size)
        ]
        return np.concatenate(parts) if parts else np.zeros(0)

    def proposal(self, f_pilot: np.ndarray, reference: np.ndarray | None = None) -> Proposal:
        """Fix the acceptance function h from AVF values on a pilot sample of P_X.

        ``reference``: the AVF values whose mean of f^α fixes ε (default: ``f_pilot``); the adaptive
        estimator passes all of P_X's pilot when ``f_pilot`` is one component's share of it.
        """
        g = np.power(f_pilot, self.alpha)
        epsilon = self.floor * float(np.power(f_pilot if reference is None else reference, self.alpha).mean())
        cap = float(np.maximum(g, epsilon).max())
        if cap <= 0.0:
            raise ValueError("the AVF predicts 0 on every pilot draw; use floor > 0 with an AVF that is positive")
        return Proposal(self.alpha, epsilon, cap)

    @staticmethod
    def default_normalizer_samples(
        h_pilot: np.ndarray, episodes: int, f_pilot: np.ndarray | None = None, share: float = 1.0
    ) -> int:
        """Return m, the P_X draws of Ẑ: as many as p̂'s variance needs (with ``f_pilot``), at most 1e7.

        p̂ = Ẑ · mean(C / h) has relative variance ≈ v / T + u / m (the delta method; the two factors are
        independent), with u = Var_P(h) / Z² from the normaliser and v = Z · E_P[f / h] / p² − 1 from T
        episodes drawn from q = h p_X / Z, where C ~ Bernoulli(f): the AVF's f on the pilot stands in for
        the unknown C. m = 10 T u / v makes Ẑ's share of the variance at most 1/11 (the interval ≈ 5 %
        wider than with the exact Z), and at least max(T, 1000). Without ``f_pilot`` (a sequential run,
        whose T is not known in advance), or where the pilot gives no such v: a 2 % relative error of Ẑ, at
        least max(100 T, 1e5). Chosen from the pilot, before the normaliser's own draws, so Ẑ stays
        unbiased; the interval accounts for Ẑ's variance whatever m is.

        ``share``: the pilot is one component of P_X with that share, and Ẑ is the mean of h · 1[x in it]
        over m draws of all of P_X (the adaptive estimator's Ẑ_c), whose u is (1 + u_c) / share − 1.
        """
        z = float(h_pilot.mean())
        u = float(h_pilot.var()) / z**2 if z > 0 else 0.0
        u = u if share == 1.0 else (1.0 + u) / share - 1.0
        if f_pilot is not None and z > 0 and float(f_pilot.mean()) > 0:
            v = z * float((f_pilot / h_pilot).mean()) / float(f_pilot.mean()) ** 2 - 1.0
            if v > 1e-9:
                return int(min(max(math.ceil(10 * episodes * u / v), episodes, 1000), 10_000_000))
        return int(min(max(u / 0.02**2, 100 * episodes, 100_000), 10_000_000))

    def scorer(self, theta: Any = None) -> Scorer:
        """``score(x)``: this estimator's AVF at θ (None: the final agent)."""
        if self.avf is None:
            raise ValueError("this AVFEstimator has no AVF; pass score= (the AVF's f at each item)")
        return avf_scorer(self.avf, theta)

    def plan(self, sample: Sampler, score: Scorer, episodes: int, seed: int = 0) -> ProposalPlan:
        """Fix h from a pilot, draw ``episodes`` proposals from q and estimate Z (the seed fixes all three)."""
        check_run_args(episodes, seed, planned=True)
        f_pilot, h = self.pilot(sample, score, seed)
        items, acceptance, draws = rejection_sample(
            sample,
            lambda y: h(self.scores(score, y)),
            int(episodes),
            np.random.default_rng([seed, _PROPOSAL_STREAM]),
            batch_size=self.batch_size,
        )
        m = self.normalizer_samples or self.default_normalizer_samples(h(f_pilot), episodes, f_pilot)
        z, var_z, floor_mass, lowest = self.normalizer(sample, score, h, m, seed)
        return ProposalPlan(items, acceptance, h, z, var_z, m, draws, floor_mass, lowest)

    def pilot(self, sample: Sampler, score: Scorer, seed: int = 0) -> tuple[np.ndarray, Proposal]:
        """(f on the pilot draws, the acceptance function h they fix): the pilot of :meth:`plan` for ``seed``."""
        f_pilot = self.scores(score, sample(self.pilot_samples, np.random.default_rng([seed, _PILOT_STREAM])))
        return f_pilot, self.proposal(f_pilot)

    def normalizer(
        self, sample: Sampler, score: Scorer, h: Proposal, m: int, seed: int = 0
    ) -> tuple[float, float, float, float]:
        """(Ẑ = mean of h over m fresh P_X draws, its variance, their share at the floor, their smallest h)."""
        rng, total, total_sq, done = np.random.default_rng([seed, _NORMALIZER_STREAM]), 0.0, 0.0, 0
        floor, lowest, h_min = 0, 1.0, h.min_acceptance
        while done < m:
            hv = h(self.scores(score, sample(min(self.batch_size, m - done), rng)))
            total, total_sq, done = total + float(hv.sum()), total_sq + float((hv * hv).sum()), done + len(hv)
            floor, lowest = floor + int(np.sum(hv <= h_min * (1 + 1e-9))), min(lowest, float(hv.min()))
        z = total / m
        var_z = max(total_sq / m - z * z, 0.0) / max(m - 1, 1)  # sample variance of h, over m
        return z, var_z, floor / m, lowest

    def run(
        self,
        sample: Sampler,
        evaluate: Evaluator,
        *,
        episodes: int,
        seed: int = 0,
        score: Scorer | None = None,
        theta: Any = None,
        plan: ProposalPlan | None = None,
    ) -> EstimationRecord:
        """Plan ``episodes`` proposals from q ∝ h · P_X, run them with ``evaluate`` and estimate p (the seam).

        Args:
            sample: P_X (``sample(n, rng)``).
            evaluate: Runs episodes (``evaluate(items, seeds)``).
            episodes: T (with ``safeguard``, half go to VMC).
            seed: Fixes the pilot, the proposals, Ẑ and every episode seed.
            score: f at each item (default: this estimator's AVF at ``theta``).
            theta: The agent's θ for the AVF (None: the final agent); ignored with ``score``.
            plan: A plan made before by :meth:`plan` with the same arguments (e.g. to show running
                estimates while the episodes run); made here otherwise.

        """
        check_run_args(episodes, seed)
        score = self.scorer(theta) if score is None else score
        vmc = None
        if self.safeguard:
            n_vmc, episodes = episodes // 2, episodes - episodes // 2
            if n_vmc > 0:
                vmc = VMCEstimator(self.confidence).run(
                    sample, evaluate, episodes=n_vmc, seed=seed, seed_start=episodes
                )
                if vmc.estimate.failures >= self.safeguard_failures:
                    vmc.estimate.method = "vmc (safeguard)"
                    vmc.estimate.warnings.append(
                        f"safeguard: VMC saw {vmc.estimate.failures} failures, so its estimate is reported"
                    )
                    return vmc
        plan = self.plan(sample, score, episodes, seed) if plan is None else plan
        if len(plan.acceptance) != episodes:
            raise ValueError(f"the plan has {len(plan.acceptance)} episodes, expected {episodes}")
        seeds = episode_seeds(seed, episodes)
        c = run_episodes(evaluate, plan.initial_conditions, seeds)
        est = plan.estimate(c, self.confidence)
        if vmc is not None:
            est.method = "avf (safeguard)"
            est.warnings.append(
                f"safeguard: VMC saw {vmc.estimate.failures} failures in {vmc.estimate.episodes} episodes"
            )
        return EstimationRecord(
            self.name, plan.initial_conditions, seeds, c, est, acceptance=plan.acceptance, plan=plan, safeguard=vmc
        )

    def anytime_items(
        self,
        sample: Sampler,
        episodes: int,
        seed: int,
        *,
        score: Scorer | None = None,
        theta: Any = None,
        plan: ProposalPlan | None = None,
    ) -> tuple[Any, Any, Any, ProposalPlan]:
        """What :func:`~advgym.estimation.stopping.run_anytime` runs: (items, their h, the scale, the plan).

        The plan is :func:`~advgym.estimation.stopping.anytime_plan`'s unless given (at least ``episodes`` long).
        """
        if self.safeguard:
            raise ValueError("an anytime run does not take safeguard=True: its bounds hold for any AVF without it")
        score = self.scorer(theta) if score is None else score
        plan = anytime_plan(self, sample, score, episodes, seed) if plan is None else plan
        if len(plan.acceptance) < episodes:
            raise ValueError(f"the plan has {len(plan.acceptance)} episodes, fewer than the cap {episodes}")
        return plan.initial_conditions, plan.acceptance, avf_scale(plan, self.confidence), plan

    def estimate(
        self,
        policy: Any,
        env: EnvLike,
        *,
        episodes: int,
        seed: int = 0,
        workers: int | None = None,
        theta: Any = None,
        progress: bool = True,
        engine: Any = None,
        on_outcome: Callable[[Any], None] | None = None,
        backend: str = "local",
        precision: float | None = None,
        certify_below: float | None = None,
    ) -> Estimate:
        """Estimate p for ``policy`` in ``env``, the AVF queried at ``theta`` (None: the final agent).

        :meth:`run` on a live engine: ``engine`` reuses a running one (not closed here), else a new
        one runs on ``backend`` (``"local"`` or ``"ray"``) with ``workers``. With ``precision`` ρ or
        ``certify_below`` p₀ the run is anytime-valid (:func:`run_anytime`):
        ``episodes`` is the cap, and ``Estimate.anytime`` says when and why it stopped.
        """
        check_run_args(episodes, seed)
        with live(policy, env, workers=workers, backend=backend, engine=engine, progress=progress) as seam:
            check_initial_condition_names(
                getattr(self.avf, "initial_condition_names", None), seam.initial_condition_names, "the AVF"
            )
            evaluate = observed(seam.evaluate, on_outcome)
            if precision is not None or certify_below is not None:
                return run_anytime(self, seam.sample, evaluate, episodes=episodes, seed=seed, theta=theta,
                                   precision=precision, certify_below=certify_below).estimate  # fmt: skip
            return self.run(seam.sample, evaluate, episodes=episodes, seed=seed, theta=theta).estimate
