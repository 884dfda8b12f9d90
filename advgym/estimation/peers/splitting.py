"""Adaptive multilevel splitting on initial conditions: the peer method of Norden, O'Kelly & Sinha (2019).

Adaptive multilevel splitting (AMS; Cérou & Guyader 2007, "Adaptive multilevel splitting for rare
event analysis"; Norden, O'Kelly & Sinha, "Efficient black-box assessment of autonomous vehicle
safety", 2019, Algorithm 1) writes p = P(r ≤ 0) as a product of conditional probabilities of
nested levels of the episode's robustness r, each estimated from a population of particles:

1. Draw ``particles`` N initial conditions from P_X and run them.
2. Repeat: the level L is the K-th largest r (K = ``kill_fraction`` · N); if L ≤ 0, stop. Else
   every particle with r ≥ L is killed (K' ≥ K with ties) and replaced by a copy of a uniformly
   chosen survivor (r < L), which is then moved by ``moves`` steps of a Metropolis kernel that
   leaves P_X restricted to {r < L} invariant: a P_X-reversible proposal
   (:meth:`~advgym.estimation.peers.space.LatentSpace.propose`; a fresh episode seed each time, itself a draw
   from the law of the seed), accepted if its episode has r < L. The level's factor is (N - K') / N.
3. p̂ = Π_j (N - K'_j) / N × (failures among the final N) / N.

**It splits on initial conditions**: each move runs a whole new episode from its x; the env's
state is never saved or restored mid-episode, so it needs no simulator support beyond
(x, seed) → episode, and it runs on outcome pools as on live envs.

With exact conditional sampling the estimator is unbiased (Bréhier, Gazeau, Goudenège, Lelièvre
& Rousset 2016, generalised AMS); with a finite number of Metropolis moves it is consistent, its
bias shrinking as the moves mix. Its relative variance is, to first order in 1/N (Cérou & Guyader
2007, Thm 3), (Σ_j (1 - a_j) / a_j + (1 - b) / b) / N with a_j the levels' survival fractions and
b the final failure fraction; the interval is log-normal with that variance (it assumes the moves
mix, which the moves' acceptance rate in ``Estimate.details`` hints at). A run that
exhausts its cap (``episodes``) before reaching the failure level says so in its warnings: its p̂ then
counts only the particles that already fail and is biased low.

Example:
    >>> from advgym.estimation import RolloutOptions, SplittingEstimator
    >>> from advgym.wrappers.synthetic import ConstantActionPolicy
    >>> est = SplittingEstimator(particles=100).estimate(ConstantActionPolicy(0), "advgym/Synthetic-v0",
    ...                                                  episodes=10**6, rollout=RolloutOptions(workers=1,
    ...                                                  progress=False))
    >>> est.method
    'ams'

"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

from advgym.engine.episode import episode_seeds
from advgym.engine.sampling import Evaluator, check_run_args, failures_and_robustness, level_values
from advgym.estimation.base import (
    Estimate,
    EstimationError,
    EstimationRecord,
    Estimator,
    Seam,
    SplittingDetails,
)
from advgym.estimation.intervals import check_confidence
from advgym.estimation.peers.space import FiniteSpace, LatentSpace, seam_space

__all__ = ["AMS_ASSUMPTION", "SplittingEstimator"]

_STREAM = 51
AMS_ASSUMPTION = "a log-normal approximation with the first-order variance; assumes the Metropolis moves mix"


class SplittingEstimator(Estimator):
    """Adaptive multilevel splitting on initial conditions (see the module docstring): p with an interval.

    Args:
        particles: N, the population size (the cost is about N + levels · K · moves episodes).
        kill_fraction: K / N, the fraction of particles replaced at each level.
        moves: Metropolis steps (each one episode) per replaced particle and level.
        step: The initial pCN step s in the latent space (adapted per level towards a 30 % acceptance).
        max_episodes: A cap on the episodes of one run.
        replicas: Independent populations; with 2 or more the interval is Student's t on them.
        confidence: Of the interval.

    """

    name = "ams"

    def __init__(
        self,
        particles: int = 200,
        kill_fraction: float = 0.25,
        moves: int = 5,
        step: float = 0.5,
        max_episodes: int | None = None,
        replicas: int = 1,
        confidence: float = 0.95,
    ) -> None:
        check_run_args(particles, 0, name="particles")
        if not 0.0 < kill_fraction < 1.0 or int(kill_fraction * particles) < 1:
            raise EstimationError(
                f"kill_fraction must be in (0, 1) and kill at least one of {particles} particles, got {kill_fraction!r}"
            )
        check_run_args(moves, 0, name="moves")
        check_confidence(confidence)
        self.particles, self.kill_fraction, self.moves = int(particles), float(kill_fraction), int(moves)
        self.step, self.max_episodes, self.confidence = float(step), max_episodes, confidence
        check_run_args(replicas, 0, name="replicas")
        self.replicas = int(replicas)

    def minimum_episodes(self) -> int:
        """The fewest episodes a run spends: every replica's first level runs its N particles before any moves."""
        return self.particles * self.replicas

    def check_cap(self, episodes: int) -> None:
        """Refuse a cap below :meth:`minimum_episodes`, which a run cannot keep to."""
        if episodes < self.minimum_episodes():
            raise EstimationError(
                f"a cap of {episodes} episodes is below what ams spends before its first move: "
                f"{self.minimum_episodes()} episodes ({self.replicas} × {self.particles} particles)"
            )

    def run(self, seam: Seam, *, episodes: int | None = None, seed: int = 0) -> EstimationRecord:
        """Estimate p in the seam's space, ``seam.evaluate`` answering ``failure`` and ``robustness``.

        ``episodes`` caps the run (default: ``max_episodes``, else none). Episodes run with
        ``episode_seeds(seed, ·)`` in order; replica j draws from ``default_rng([seed, 51, j])``. With
        ``replicas`` R > 1, p̂ is the mean of R independent populations and the interval is Student's t
        on them (R - 1 degrees of freedom, lower end clipped at 0): it needs no mixing assumption, at R
        times the cost.
        """
        check_run_args(1, seed)
        space, evaluate = seam_space(seam), seam.evaluate
        cap = episodes or self.max_episodes or 10**9
        self.check_cap(cap)
        if self.replicas == 1:
            return self._population(space, evaluate, seed, cap, 0, 0)
        records = []
        used = 0
        for j in range(self.replicas):
            records.append(self._population(space, evaluate, seed, max(cap - used, 1), j, used))
            used += records[-1].estimate.episodes
        ps = np.array([r.estimate.p for r in records])
        p, se = float(ps.mean()), float(ps.std(ddof=1) / math.sqrt(len(ps)))
        t = float(stats.t.ppf(0.5 + self.confidence / 2, len(ps) - 1))
        details = [r.estimate.details for r in records]
        rates = [
            d.move_acceptance for d in details if isinstance(d, SplittingDetails) and d.move_acceptance is not None
        ]
        levels = tuple(lv for d in details if isinstance(d, SplittingDetails) for lv in d.levels)
        estimate = Estimate(
            p=p, std_error=se, ci_low=max(0.0, p - t * se), ci_high=min(1.0, p + t * se), confidence=self.confidence,
            episodes=used, failures=sum(r.estimate.failures for r in records), method=self.name,
            warnings=tuple(sorted({w for r in records for w in r.estimate.warnings})),
            assumption=f"Student's t on {len(ps)} independent populations",
            details=SplittingDetails(levels, float(np.mean(rates)) if rates else None),
        )  # fmt: skip
        return EstimationRecord(
            self.name,
            np.concatenate([r.initial_conditions for r in records]),
            np.concatenate([r.seeds for r in records]),
            np.concatenate([r.failure for r in records]),
            estimate,
            robustness=np.concatenate([r.robustness for r in records if r.robustness is not None]),
            labels=np.concatenate([r.labels for r in records if r.labels is not None]),
        )

    def _population(
        self, space: LatentSpace | FiniteSpace, evaluate: Evaluator, seed: int, cap: int, replica: int, start: int
    ) -> EstimationRecord:
        """One population of N particles (see the module docstring); its episodes' seeds start at ``start``."""
        rng = np.random.default_rng([seed, _STREAM, replica])
        n, kill = self.particles, int(self.kill_fraction * self.particles)
        log: dict[str, list[np.ndarray]] = {"items": [], "c": [], "r": [], "stage": [], "seeds": []}
        used = start

        def run_batch(states: np.ndarray, level: int) -> tuple[np.ndarray, np.ndarray]:
            nonlocal used
            items = space.items(states)
            seeds = episode_seeds(seed, len(items), start=used)
            c, r = failures_and_robustness(evaluate(items, seeds))
            used += len(items)
            # Copies: the population's arrays are updated in place below; the log keeps what ran.
            for key, value in (
                ("items", items),
                ("c", c),
                ("r", r),
                ("stage", np.full(len(c), level)),
                ("seeds", seeds),
            ):
                log[key].append(np.array(value, copy=True))
            return c, level_values(c, r)

        states = space.sample_p(n, rng)
        failure, value = run_batch(states, 0)
        factors: list[float] = []
        levels: list[float] = []
        accepted = proposed = 0
        step = self.step
        warnings: list[str] = []
        while True:
            level = float(np.sort(value)[n - kill])  # the K-th largest
            if level <= 0.0:
                break
            killed = value >= level
            survivors = np.flatnonzero(~killed)
            if len(survivors) == 0:  # every particle tied at the level: extinct
                factors.append(0.0)
                levels.append(level)
                failure[:] = False
                break
            if used - start + int(killed.sum()) * self.moves > cap:
                warnings.append(
                    f"stopped at level {level:.4g} > 0 after {used} episodes (cap {cap}): p̂ counts only the "
                    "particles that already fail and is biased low"
                )
                break
            factors.append(len(survivors) / n)
            levels.append(level)
            dead = np.flatnonzero(killed)
            parents = survivors[rng.integers(len(survivors), size=len(dead))]
            states[dead], value[dead], failure[dead] = states[parents], value[parents], failure[parents]
            level_accepted = 0
            for _ in range(self.moves):
                proposal, log_correction = space.propose(states[dead], rng, step)
                c, v = run_batch(proposal, len(levels))
                accept = (v < level) & (np.log(rng.random(len(dead))) < log_correction)
                rows = dead[accept]
                states[rows], value[rows], failure[rows] = proposal[accept], v[accept], c[accept]
                level_accepted += int(accept.sum())
            accepted += level_accepted
            proposed += len(dead) * self.moves
            rate = level_accepted / (len(dead) * self.moves)
            step = float(np.clip(step * math.exp(rate - 0.3), 0.01, 1.0))  # towards 30 % acceptance
        final = float(np.mean(failure))
        p = float(np.prod(factors) * final) if factors or final else 0.0
        rel_var = (sum((1 - a) / a for a in factors if a > 0) + ((1 - final) / final if final > 0 else 0.0)) / n
        z = float(stats.norm.ppf(0.5 + self.confidence / 2))
        if p > 0.0:
            spread = math.sqrt(math.log1p(rel_var))
            low, high = p * math.exp(-z * spread), min(1.0, p * math.exp(z * spread))
        else:
            # No particle fails: at most the levels' product times the Clopper-Pearson upper end of 0 in N.
            low, high = 0.0, float(np.prod(factors)) * (1.0 - (1.0 - self.confidence) ** (1.0 / n))
            warnings.append(f"no particle failed in {used} episodes: ci_high bounds p through the last level")
        estimate = Estimate(
            p=p,
            std_error=p * math.sqrt(rel_var),
            ci_low=low,
            ci_high=high,
            confidence=self.confidence,
            episodes=used - start,
            failures=int(np.concatenate(log["c"]).sum()),
            method=self.name,
            warnings=tuple(warnings),
            assumption=AMS_ASSUMPTION,
            details=SplittingDetails(tuple(levels), accepted / proposed if proposed else None),
        )
        return EstimationRecord(
            self.name,
            np.concatenate(log["items"]),
            np.concatenate(log["seeds"]),
            np.concatenate(log["c"]),
            estimate,
            robustness=np.concatenate(log["r"]),
            labels=np.concatenate(log["stage"]),
        )
