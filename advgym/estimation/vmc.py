"""Vanilla Monte Carlo: the failure fraction of episodes from x ~ P_X, with the exact Clopper–Pearson interval.

:class:`VMCEstimator` runs it (fixed T, or anytime-valid to a precision or a decision);
:func:`~advgym.estimation.intervals.vmc_estimate` is its arithmetic on outcomes.

Example:
    >>> from advgym.estimation import RolloutOptions, VMCEstimator
    >>> from advgym.wrappers.synthetic import ConstantActionPolicy
    >>> est = VMCEstimator().estimate(ConstantActionPolicy(0), "advgym/Synthetic-v0", episodes=500,
    ...                               rollout=RolloutOptions(workers=1, progress=False))
    >>> est.episodes, est.method
    (500, 'vmc')

"""

from __future__ import annotations

import numpy as np

from advgym.engine.episode import episode_seeds
from advgym.engine.sampling import Sampler, check_run_args, run_episodes
from advgym.estimation.anytime.sequence import vmc_scale
from advgym.estimation.anytime.stopping import run_sequence, stopping_rule, vmc_items
from advgym.estimation.base import EstimationError, EstimationRecord, Estimator, Seam
from advgym.estimation.intervals import check_confidence, vmc_estimate

__all__ = ["VMCEstimator"]

_VMC_STREAM = 11  # items from np.random.default_rng([seed, 11])


class VMCEstimator(Estimator):
    """Vanilla Monte Carlo: run ``episodes`` episodes from x ~ P_X and report the failure fraction.

    Estimates p = P(C = 1) without assumptions beyond independent episodes; the interval is the exact
    Clopper–Pearson one (:func:`vmc_estimate`). With p ≈ 1e-3 it needs ≈ 3/p episodes to see any
    failure at 95% confidence (Section 4.2 of the paper).
    """

    name = "vmc"

    def __init__(self, confidence: float = 0.95) -> None:
        check_confidence(confidence)
        self.confidence = confidence

    def run(self, seam: Seam, *, episodes: int, seed: int = 0, seed_start: int = 0) -> EstimationRecord:
        """Draw ``episodes`` items with ``seam.sample``, run them with ``seam.evaluate`` and estimate p.

        The items come from ``np.random.default_rng([seed, 11])``; episode i runs with
        ``episode_seeds(seed, episodes, start=seed_start)[i]``.
        """
        check_run_args(episodes, seed, planned=True)
        sample = _sampler(seam)
        items = sample(int(episodes), np.random.default_rng([seed, _VMC_STREAM]))
        seeds = episode_seeds(seed, int(episodes), start=seed_start)
        c = run_episodes(seam.evaluate, items, seeds)
        return EstimationRecord(self.name, items, seeds, c, vmc_estimate(c, self.confidence))

    def run_anytime(
        self, seam: Seam, *, episodes: int, seed: int = 0, precision: float | None = None,
        certify_below: float | None = None,
    ) -> EstimationRecord:  # fmt: skip
        """VMC's episodes in order until its confidence sequence meets ``precision`` ρ or ``certify_below`` p₀.

        The episodes are :func:`~advgym.estimation.anytime.vmc_items`, a prefix of one sequence for any cap;
        :func:`~advgym.estimation.anytime.run_sequence` runs them.
        """
        check_run_args(episodes, seed)
        stopping_rule(precision, certify_below)  # a bad target is refused before any draw
        items = vmc_items(_sampler(seam), episodes, seed)
        return run_sequence(self.name, seam.evaluate, items, None, vmc_scale(), episodes=episodes, seed=seed,
                            precision=precision, certify_below=certify_below, confidence=self.confidence)  # fmt: skip


def _sampler(seam: Seam) -> Sampler:
    if seam.sample is None:
        raise EstimationError("VMC draws from P_X: the seam needs sample (sample(n, rng))")
    return seam.sample
