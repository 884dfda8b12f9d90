"""The estimator extension point: :class:`Estimator`, what it runs on (:class:`Seam`) and what it returns.

Every estimator says how it draws initial conditions and weighs their episodes, in one method,
``run(seam, *, episodes, seed)``: it draws with ``seam.sample(n, rng)`` (or moves in ``seam.space``),
runs the episodes with ``seam.evaluate(items, seeds)`` and returns an :class:`EstimationRecord`
(every episode in order, its outcome, and the :class:`Estimate`). The base class writes the rest
once: :meth:`Estimator.estimate` runs ``run`` on a live engine for a policy and an env, with the
rollout options of :class:`RolloutOptions`; benchmarks and tests call ``run`` on a stored outcome
pool instead (:class:`Seam` of the pool's lookups).

An :class:`Estimate` is frozen: p̂, its interval, the certified bound, what the interval rests on,
and what only one method has in one typed field, ``details`` (:class:`WeightDetails` for the
importance-sampling methods, :class:`SplittingDetails` for splitting); an anytime-valid run's
bounds are in ``anytime`` (:class:`~advgym.estimation.base.AnytimeResult`).

Example:
    >>> from advgym.estimation import VMCEstimator
    >>> from advgym.wrappers.synthetic import ConstantActionPolicy
    >>> est = VMCEstimator().estimate(ConstantActionPolicy(0), "advgym/Synthetic-v0", episodes=500,
    ...                               rollout=RolloutOptions(workers=1, progress=False))
    >>> est.episodes, est.method
    (500, 'vmc')

"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from advgym.engine.envs import EnvLike
from advgym.engine.episode import EpisodeOutcome
from advgym.engine.policies import PolicyLike
from advgym.engine.sampling import (
    AVFLike,
    ComponentSampler,
    EngineLike,
    Evaluator,
    Sampler,
    Scorer,
    Theta,
    avf_scorer,
    check_initial_condition_names,
    check_run_args,
    live,
    observed,
)
from advgym.wrappers.base import InitialConditionWrapper

__all__ = [
    "AnytimeResult",
    "Estimate",
    "EstimationError",
    "EstimationRecord",
    "Estimator",
    "PeerSpace",
    "Plan",
    "RolloutOptions",
    "Seam",
    "SplittingDetails",
    "UnsupportedTarget",
    "WeightDetails",
]


class EstimationError(ValueError):
    """A request an estimator cannot run (a one-line message naming the argument and the problem)."""


class UnsupportedTarget(EstimationError):
    """``precision`` or ``certify_below`` for an estimator without an anytime-valid mode."""


# -- the estimate --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WeightDetails:
    """What an importance-sampling estimate's weights say (the AVF estimators, cross-entropy)."""

    effective_sample_size: float
    """(Σw)² / Σw² over all episodes."""
    failure_effective_sample_size: float
    """The same over the failing episodes: how many equally weighted failures the estimate is worth."""
    max_weight: float | None
    """The largest importance weight among failures (or the largest possible one, with no failures)."""
    normalizer: float | None = None
    """Z = E_{P_X}[h], the rejection sampler's acceptance rate (the AVF estimator)."""
    normalizer_samples: int | None = None
    proposal_draws: int | None = None
    """Draws from P_X the rejection sampler made to propose the episodes' initial conditions."""


@dataclass(frozen=True)
class SplittingDetails:
    """What a multilevel-splitting run went through."""

    levels: tuple[float, ...]
    """The levels of robustness the run went through."""
    move_acceptance: float | None
    """The Metropolis moves' acceptance rate (None: no move was made)."""


@dataclass(frozen=True)
class AnytimeResult:
    """How an anytime-valid run ended: the sequence's bounds when it stopped, and why it stopped."""

    low: float
    high: float
    """The confidence sequence for p at the stop: [low, high] holds at ``confidence``, stopping time and all."""
    confidence: float
    episodes: int
    cap: int
    stopped: str
    """``"precision"`` (high / low ≤ ρ²), ``"below"`` (high < p₀), ``"above"`` (low > p₀) or ``"cap"``."""
    precision: float | None = None
    certify_below: float | None = None
    estimate: float | None = None
    """sqrt(low · high): within a factor sqrt(high / low) of every p in the sequence (ρ with ``precision``)."""
    decision: str | None = None
    """With ``certify_below``: ``"p < p0"``, ``"p > p0"`` or ``"undecided"``."""
    message: str = ""
    """One line: what was certified, when and why the run stopped."""
    valid_for: str = ""
    """What the bounds rest on."""
    max_weight: float | None = None
    """The AVF estimator's largest possible weight, Ẑ⁺ / h_min, which the upper bound pays (None for VMC)."""
    notes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "notes", tuple(self.notes))

    @property
    def reached_cap(self) -> bool:
        """Whether the run stopped at its cap, the target not met (more episodes may meet it)."""
        return self.stopped == "cap"


@dataclass(frozen=True)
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
    warnings: tuple[str, ...] = ()
    certified_high: float | None = None
    """An upper bound on p that holds with probability ≥ ``confidence`` for any AVF at this T, with no
    asymptotics (:func:`~advgym.estimation.intervals.certified_upper_bound`; VMC: the Clopper–Pearson upper
    end). Wide when failures are rare: with none seen it is ≈ w_max × VMC's rule of three."""
    assumption: str | None = None
    """What the headline interval [ci_low, ci_high] rests on, in one line (None: nothing beyond
    independent episodes, as for VMC)."""
    details: WeightDetails | SplittingDetails | None = None
    """What only this method has (None: VMC, nothing beyond the fields above)."""
    anytime: AnytimeResult | None = None
    """How an anytime-valid run (``precision=`` / ``certify_below=``) stopped, with the confidence sequence's
    bounds (None: a fixed-T run)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "warnings", tuple(self.warnings))

    def replace(self, **changes: object) -> Estimate:
        """A copy with ``changes`` (``warnings`` extends the warnings instead of replacing them)."""
        extra = changes.pop("warnings", ())
        assert isinstance(extra, Sequence)
        return dataclasses.replace(self, warnings=(*self.warnings, *extra), **changes)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, object]:
        """JSON-able form: the fields, with ``details``' fields after ``method`` (None where the method has none)."""
        head = ("p", "std_error", "ci_low", "ci_high", "confidence", "episodes", "failures", "method")
        out: dict[str, object] = {name: getattr(self, name) for name in head}
        weights = self.details if isinstance(self.details, WeightDetails) else None
        out.update({name: None if weights is None else getattr(weights, name) for name in _WEIGHT_FIELDS})
        out.update(warnings=list(self.warnings), certified_high=self.certified_high, assumption=self.assumption)
        if isinstance(self.details, SplittingDetails):
            out.update(levels=list(self.details.levels), move_acceptance=self.details.move_acceptance)
        out["anytime"] = None if self.anytime is None else {**dataclasses.asdict(self.anytime),
                                                             "notes": list(self.anytime.notes)}  # fmt: skip
        return out

    def __str__(self) -> str:
        pct = round(100 * self.confidence)
        certified = "" if self.certified_high is None else f"; certified p ≤ {self.certified_high:.3g}"
        return (
            f"p = {self.p:.3g} ± {self.std_error:.2g} ({pct}% CI [{self.ci_low:.3g}, {self.ci_high:.3g}]{certified}; "
            f"{self.failures} failures in {self.episodes} episodes, {self.method})"
        )


_WEIGHT_FIELDS = tuple(f.name for f in dataclasses.fields(WeightDetails))


# -- what a run did --------------------------------------------------------------------------------------
class Plan(Protocol):
    """What an estimator fixed for its episodes (their proposals and weights), to re-estimate p from outcomes."""

    @property
    def weights(self) -> np.ndarray:
        """Each episode's importance weight w_t, so that p̂ = mean(w_t C_t), in episode order."""
        ...

    def estimate(self, failure: np.ndarray, confidence: float = 0.95) -> Estimate:
        """The estimate the outcomes ``failure`` of (a prefix of) the planned episodes give."""
        ...

    def running_p(self, failure: np.ndarray) -> np.ndarray:
        """p̂ after each episode (entry t - 1: the first t episodes' point estimate)."""
        ...


@dataclass(frozen=True)
class EstimationRecord:
    """What one run of an estimator did: every episode in order, its outcome, and the estimate."""

    method: str
    initial_conditions: np.ndarray
    """The items that ran (rows of x, or what the sampler hands out), in episode order."""
    seeds: np.ndarray
    failure: np.ndarray
    """C of each episode."""
    estimate: Estimate
    acceptance: np.ndarray | None = None
    """h(x_t): each proposal's probability under q, up to the normaliser Z (the AVF estimators)."""
    plan: Plan | None = None
    """The proposals and weights the episodes ran with (None: VMC, or a peer method)."""
    safeguard: EstimationRecord | None = None
    """The VMC half of a safeguarded AVF estimate."""
    robustness: np.ndarray | None = None
    """Each episode's robustness (the peer methods, which steer by it)."""
    labels: np.ndarray | None = None
    """What each episode belongs to: its stage (cross-entropy; -1 for the final one), its level (splitting) or
    its P_X component (the adaptive estimator)."""

    def running_p(self) -> np.ndarray:
        """p̂ after each episode: entry t - 1 is the estimate the first t episodes give (the point estimate only).

        VMC: the failure fraction so far; with a plan, the plan's (an importance-sampling plan:
        Ẑ · mean_{s ≤ t}(C_s / h_s); a staged design has none and says so).
        """
        if self.plan is None:
            return np.cumsum(self.failure) / np.arange(1, len(self.failure) + 1)
        return self.plan.running_p(self.failure)

    @property
    def first_failure(self) -> int | None:
        """Episodes up to and including the first failure (None: no failure)."""
        hits = np.flatnonzero(np.asarray(self.failure, dtype=bool))
        return int(hits[0]) + 1 if len(hits) else None


class PeerSpace(Protocol):
    """P_X as a space the peer methods move in (:mod:`advgym.estimation.peers.space`): states, their x, proposals."""

    dim: int
    finite: bool

    def sample_p(self, n: int, rng: np.random.Generator) -> np.ndarray: ...

    def features(self, states: np.ndarray) -> np.ndarray: ...

    def items(self, states: np.ndarray) -> np.ndarray: ...

    def propose(self, states: np.ndarray, rng: np.random.Generator, step: float) -> tuple[np.ndarray, np.ndarray]: ...


# -- what an estimator runs on -------------------------------------------------------------------------
@dataclass(frozen=True)
class Seam:
    """The sampler and evaluator an estimator runs on (:mod:`advgym.engine.sampling`), and what some need more.

    ``sample`` is P_X, ``evaluate`` runs episodes; ``score`` is the AVF's f at items (the AVF
    methods: None asks the estimator's own AVF), ``sample_components`` P_X with each draw's mixture
    component (the stratified estimator), ``space`` P_X as a space to move in (the peer methods;
    live, they make it from ``wrapper``).
    """

    sample: Sampler | None
    evaluate: Evaluator
    score: Scorer | None = None
    sample_components: ComponentSampler | None = None
    space: PeerSpace | None = None
    wrapper: InitialConditionWrapper | None = None
    """A live env's initial-condition wrapper (the peer methods make their space from it when ``space`` is None)."""


@dataclass(frozen=True)
class RolloutOptions:
    """How :meth:`Estimator.estimate` runs its episodes.

    ``engine`` reuses a running engine (not closed here: a :class:`~advgym.engine.rollout.RolloutEngine` or
    an episode log's ``CachedEngine``); else a new one runs on ``backend`` (``"local"`` or ``"ray"``) with
    ``workers`` (default: one per core). ``on_outcome`` sees each episode's outcome as it arrives.
    """

    workers: int | None = None
    backend: str = "local"
    progress: bool = True
    on_outcome: Callable[[EpisodeOutcome], None] | None = None
    engine: EngineLike | None = None


# -- the extension point ---------------------------------------------------------------------------------
class Estimator(ABC):
    """An estimator of the failure probability p: a subclass says how it draws and weighs (:meth:`run`).

    :meth:`estimate` runs :meth:`run` for a policy in an env; :meth:`run` is the method itself, on any
    :class:`Seam` (a live engine, an episode log, an outcome pool).
    """

    name: ClassVar[str]
    """The method's name (``Estimate.method``)."""
    confidence: float = 0.95
    avf: AVFLike | None = None
    """The AVF the method uses (None: none, or ``score`` on the seam)."""

    @abstractmethod
    def run(self, seam: Seam, *, episodes: int, seed: int = 0) -> EstimationRecord:
        """Run ``episodes`` episodes on ``seam`` (the seed fixes every draw and episode seed) and estimate p."""

    def run_anytime(
        self, seam: Seam, *, episodes: int, seed: int = 0, precision: float | None = None,
        certify_below: float | None = None,
    ) -> EstimationRecord:  # fmt: skip
        """Run until a confidence sequence meets the target (``episodes``: the cap); only VMC and the AVF estimator."""
        raise UnsupportedTarget(
            f"estimator {self.name} is a fixed-budget design; precision and certify_below run the confidence "
            "sequence of VMC or of the AVF estimator"
        )

    def plan_ahead(self, seam: Seam, *, episodes: int, seed: int = 0, anytime: bool = False) -> Plan | None:
        """What the episodes of a run (``anytime``: a run to a target) will be, fixed before any runs.

        Running estimates show it while they run; None for a design whose later episodes depend on earlier outcomes.
        """
        return None

    def execute(
        self, seam: Seam, *, episodes: int, seed: int = 0, precision: float | None = None,
        certify_below: float | None = None, plan: Plan | None = None,
    ) -> EstimationRecord:  # fmt: skip
        """:meth:`run`, or :meth:`run_anytime` with a target; ``plan`` is what :meth:`plan_ahead` fixed (or None)."""
        if plan is not None:
            raise EstimationError(f"estimator {self.name} fixes no plan ahead of its episodes")
        if precision is None and certify_below is None:
            return self.run(seam, episodes=episodes, seed=seed)
        return self.run_anytime(seam, episodes=episodes, seed=seed, precision=precision, certify_below=certify_below)

    def scorer(self, theta: Theta = None) -> Scorer | None:
        """The AVF's f at items for the agent at θ (None: the final agent), or None without an AVF."""
        return None if self.avf is None else avf_scorer(self.avf, theta)

    def estimate(
        self,
        policy: PolicyLike,
        env: EnvLike,
        *,
        episodes: int,
        seed: int = 0,
        theta: Theta = None,
        rollout: RolloutOptions | None = None,
        precision: float | None = None,
        certify_below: float | None = None,
    ) -> Estimate:
        """Estimate p for ``policy`` in ``env``: :meth:`run` on a live engine, the AVF queried at ``theta``.

        With ``precision`` ρ or ``certify_below`` p₀ the run is anytime-valid (:meth:`run_anytime`):
        ``episodes`` is the cap, and ``Estimate.anytime`` says when and why it stopped.
        """
        check_run_args(episodes, seed)
        options = RolloutOptions() if rollout is None else rollout
        with live(policy, env, workers=options.workers, backend=options.backend, engine=options.engine,
                  progress=options.progress) as running:  # fmt: skip
            names = getattr(self.avf, "initial_condition_names", None)
            check_initial_condition_names(names, running.initial_condition_names, "the AVF")
            seam = Seam(
                running.sample,
                observed(running.evaluate, options.on_outcome),
                score=self.scorer(theta),
                sample_components=running.sample_components,
                wrapper=running.wrapper,
            )
            return self.execute(
                seam, episodes=episodes, seed=seed, precision=precision, certify_below=certify_below
            ).estimate
