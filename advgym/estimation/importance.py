"""The AVF estimator (Algorithm 1): importance sampling with q ∝ max(f^α, ε) p_X from an AVF f.

:class:`AVFEstimator` fixes its plan (:class:`~advgym.estimation.proposal.ProposalPlan`: the proposals,
drawn by rejection from P_X, and the normaliser Ẑ) before any episode, runs it on the seam, and
estimates p with :func:`~advgym.estimation.proposal.importance_sampling_estimate`; its anytime-valid
mode (:meth:`AVFEstimator.run_anytime`) bets on the same weights, or, to certify p < p₀, hedges with
VMC's episodes (:func:`~advgym.estimation.anytime.run_hedged`).

Example:
    >>> import numpy as np
    >>> from advgym.estimation import AVFEstimator, Seam
    >>> sample = lambda n, rng: rng.random((n, 1))  # P_X: uniform on [0, 1]
    >>> evaluate = lambda xs, seeds: xs[:, 0] > 0.99  # p = 0.01
    >>> seam = Seam(sample, evaluate, score=lambda xs: np.clip(xs[:, 0] - 0.9, 0.001, 1.0))
    >>> est = AVFEstimator(None).run(seam, episodes=400, seed=0).estimate
    >>> est.method, bool(est.ci_low < 0.01 < est.ci_high)
    ('avf', True)

"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from advgym.engine.episode import episode_seeds
from advgym.engine.sampling import (
    AVFLike,
    Sampler,
    Scorer,
    check_run_args,
    checked_probabilities,
    run_episodes,
)
from advgym.estimation.anytime.blocks import BlockRows
from advgym.estimation.anytime.hedged import run_hedged
from advgym.estimation.anytime.sequence import ANYTIME_NORMALIZER_EPISODES, AVF_BLOCK_STREAM, BLOCK, avf_scale
from advgym.estimation.anytime.stopping import run_sequence, stopping_rule, vmc_items
from advgym.estimation.base import EstimationError, EstimationRecord, Estimator, Plan, Seam
from advgym.estimation.intervals import check_confidence
from advgym.estimation.proposal import Proposal, ProposalPlan, check_alpha, rejection_sample
from advgym.estimation.vmc import VMCEstimator

__all__ = ["AVFEstimator"]

# Independent random streams derived from the user's seed: np.random.default_rng([seed, stream]).
_PILOT_STREAM, _PROPOSAL_STREAM, _NORMALIZER_STREAM = 21, 22, 23


NORMALIZER_FLOOR = 100_000
"""The least P_X draws of the AVF estimator's normalising constant when its T is fixed in advance."""


class AVFEstimator(Estimator):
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
    ``certified_high`` (:func:`~advgym.estimation.intervals.certified_upper_bound`, a betting bound on the
    weights the floor bounds) holds for any AVF at any T, and is wide when failures are rare. The
    ``warnings`` flag few effective failures and dominant weights.

    Args:
        avf: Any object with ``predict(x, theta=None)`` returning probabilities in [0, 1]; None when the
            seam carries the AVF's f (``Seam.score``).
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
        avf: AVFLike | None,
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
            raise EstimationError(f"avf must have a predict(x, theta=None) method (an advgym.AVF), got {avf!r}")
        check_alpha(alpha)
        if not floor >= 0.0:
            raise EstimationError(f"floor must be >= 0 (a fraction of E[f^alpha], e.g. 0.1), got {floor!r}")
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
            raise EstimationError("the AVF predicts 0 on every pilot draw; use floor > 0 with an AVF that is positive")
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
        wider than with the exact Z), and at least max(T, :data:`NORMALIZER_FLOOR`): where the AVF is
        miscalibrated (f a poor stand-in for C) fewer draws left Ẑ uncertain by over 10 % and the certified
        bound 3× wider on the committed CartPole agent. Without ``f_pilot`` (a sequential run,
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
                return int(min(max(math.ceil(10 * episodes * u / v), episodes, NORMALIZER_FLOOR), 10_000_000))
        return int(min(max(u / 0.02**2, 100 * episodes, 100_000), 10_000_000))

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

    def run(self, seam: Seam, *, episodes: int, seed: int = 0, plan: ProposalPlan | None = None) -> EstimationRecord:
        """Plan ``episodes`` proposals from q ∝ h · P_X, run them on ``seam`` and estimate p.

        Args:
            seam: P_X (``sample``), the episodes (``evaluate``) and the AVF's f (``score``; None: this
                estimator's AVF at the final agent).
            episodes: T (with ``safeguard``, half go to VMC).
            seed: Fixes the pilot, the proposals, Ẑ and every episode seed.
            plan: A plan made before by :meth:`plan` with the same arguments (e.g. to show running
                estimates while the episodes run); made here otherwise.

        """
        check_run_args(episodes, seed)
        sample = _sampler(seam)
        vmc = None
        if self.safeguard:
            n_vmc, episodes = episodes // 2, episodes - episodes // 2
            if n_vmc > 0:
                vmc = VMCEstimator(self.confidence).run(seam, episodes=n_vmc, seed=seed, seed_start=episodes)
                if vmc.estimate.failures >= self.safeguard_failures:
                    warning = f"safeguard: VMC saw {vmc.estimate.failures} failures, so its estimate is reported"
                    return dataclasses.replace(vmc, estimate=vmc.estimate.replace(method="vmc (safeguard)",
                                                                                  warnings=[warning]))  # fmt: skip
        plan = self.plan(sample, self._score(seam), episodes, seed) if plan is None else plan
        if len(plan.acceptance) != episodes:
            raise EstimationError(f"the plan has {len(plan.acceptance)} episodes, expected {episodes}")
        seeds = episode_seeds(seed, episodes)
        c = run_episodes(seam.evaluate, plan.initial_conditions, seeds)
        est = plan.estimate(c, self.confidence)
        if vmc is not None:
            est = est.replace(
                method="avf (safeguard)",
                warnings=[f"safeguard: VMC saw {vmc.estimate.failures} failures in {vmc.estimate.episodes} episodes"],
            )
        return EstimationRecord(
            self.name, plan.initial_conditions, seeds, c, est, acceptance=plan.acceptance, plan=plan, safeguard=vmc
        )

    def anytime_plan(self, sample: Sampler, score: Scorer, episodes: int, seed: int = 0) -> ProposalPlan:
        """The plan for an anytime run of up to ``episodes``: the same for every cap, up to its length.

        The pilot (so h) is :meth:`plan`'s; the proposals come in blocks (block b by rejection from
        ``default_rng([seed, 24, b])``, drawn as the episodes read them), and Ẑ's m does not depend on
        the cap (:data:`~advgym.estimation.anytime.sequence.ANYTIME_NORMALIZER_EPISODES`), so a resumed
        run with a larger cap reuses every episode.
        """
        f_pilot, h = self.pilot(sample, score, seed)

        def draw(b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            items, acceptance, draws = rejection_sample(sample, lambda y: h(self.scores(score, y)), BLOCK,
                                                        np.random.default_rng([seed, AVF_BLOCK_STREAM, b]),
                                                        batch_size=self.batch_size)  # fmt: skip
            return items, acceptance, np.array([draws])

        blocks = BlockRows(episodes, BLOCK, draw)
        m = self.normalizer_samples or self.default_normalizer_samples(h(f_pilot), ANYTIME_NORMALIZER_EPISODES)
        z, var_z, floor_mass, lowest = self.normalizer(sample, score, h, m, seed)
        return ProposalPlan(blocks.column(0), blocks.column(1), h, z, var_z, m, 0, floor_mass, lowest)  # type: ignore[arg-type]

    def run_anytime(
        self, seam: Seam, *, episodes: int, seed: int = 0, precision: float | None = None,
        certify_below: float | None = None, plan: ProposalPlan | None = None, hedge: bool = True,
    ) -> EstimationRecord:  # fmt: skip
        """The plan's episodes in order until the confidence sequence meets the target (``episodes``: the cap).

        The plan is :meth:`anytime_plan`'s unless given (at least ``episodes`` long). With
        ``certify_below`` the run is hedged (``hedge=True``, :func:`~advgym.estimation.anytime.run_hedged`):
        VMC episodes while the data point to p < p₀, the AVF's while they point above, in one confidence
        sequence, so it is VMC's own run until its first failure (an AVF alone needs ≈ w_max times VMC's
        episodes to certify p < p₀). ``hedge=False`` runs the AVF's episodes only.
        """
        check_run_args(episodes, seed)
        stopping_rule(precision, certify_below)  # a bad target is refused before any draw
        if self.safeguard:
            raise EstimationError("an anytime run does not take safeguard=True: its bounds hold for any AVF without it")
        sample = _sampler(seam)
        plan = self.anytime_plan(sample, self._score(seam), episodes, seed) if plan is None else plan
        if len(plan.acceptance) < episodes:
            raise EstimationError(f"the plan has {len(plan.acceptance)} episodes, fewer than the cap {episodes}")
        if hedge and certify_below is not None:
            return run_hedged(self.name, vmc_items(sample, episodes, seed), plan, seam.evaluate, episodes=episodes,
                              seed=seed, certify_below=certify_below, confidence=self.confidence)  # fmt: skip
        return run_sequence(self.name, seam.evaluate, plan.initial_conditions, plan, avf_scale(plan, self.confidence),
                            episodes=episodes, seed=seed, precision=precision, certify_below=certify_below,
                            confidence=self.confidence)  # fmt: skip

    def plan_ahead(self, seam: Seam, *, episodes: int, seed: int = 0, anytime: bool = False) -> ProposalPlan:
        """The plan :meth:`run` (``anytime``: :meth:`run_anytime`) makes for these arguments.

        With ``safeguard``, the plan of the AVF's half of the episodes.
        """
        sample, score = _sampler(seam), self._score(seam)
        if anytime:
            return self.anytime_plan(sample, score, episodes, seed)
        return self.plan(sample, score, episodes - (episodes // 2 if self.safeguard else 0), seed)

    def execute(
        self, seam: Seam, *, episodes: int, seed: int = 0, precision: float | None = None,
        certify_below: float | None = None, plan: Plan | None = None,
    ) -> EstimationRecord:  # fmt: skip
        """:meth:`run` or :meth:`run_anytime` with the ``plan`` :meth:`plan_ahead` fixed (None: made here)."""
        if plan is not None and not isinstance(plan, ProposalPlan):
            raise EstimationError(f"the AVF estimator runs a ProposalPlan, got {type(plan).__name__}")
        if precision is None and certify_below is None:
            return self.run(seam, episodes=episodes, seed=seed, plan=plan)
        return self.run_anytime(seam, episodes=episodes, seed=seed, precision=precision, certify_below=certify_below,
                                plan=plan)  # fmt: skip

    def _score(self, seam: Seam) -> Scorer:
        """The seam's f, else this estimator's AVF at the final agent."""
        if seam.score is not None:
            return seam.score
        score = self.scorer()
        if score is None:
            raise EstimationError("this AVFEstimator has no AVF; give the seam a score (the AVF's f at each item)")
        return score


def _sampler(seam: Seam) -> Sampler:
    if seam.sample is None:
        raise EstimationError("the AVF estimator draws from P_X: the seam needs sample (sample(n, rng))")
    return seam.sample
