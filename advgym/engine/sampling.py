"""The seam every method runs on: a *sampler* of initial conditions and an *evaluator* of episodes.

Every adversary and estimator of advgym (and model selection, which estimates) is written against
two callables, so the same code runs on a live simulator, on a resumable episode log or on a stored
outcome pool:

* ``sample(n, rng) -> items``: n i.i.d. draws from P_X. Live, the items are rows of x
  (:meth:`~advgym.wrappers.InitialConditionWrapper.sample_initial_conditions`); a finite P_X may
  hand out anything it can evaluate, e.g. indices into a table of scenarios.
* ``evaluate(items, seeds) -> outcomes``: run the episodes (item i with episode seed i) and yield
  their outcomes in order: objects with a ``failure`` attribute
  (:class:`~advgym.engine.episode.EpisodeOutcome`) or plain failure flags. Closing the iterator early
  cancels what has not run. :meth:`advgym.engine.rollout.RolloutEngine.run` and
  :meth:`advgym.engine.episode_log.CachedEngine.run` are evaluators.
* ``score(items) -> f``: the AVF's failure probabilities at the items (for the AVF methods); live,
  ``lambda x: avf.predict(x, theta)``.

:func:`live` builds the three for a policy and an env; the friendly ``search(policy, env, ...)`` and
``estimate(policy, env, ...)`` methods are that plus the method's ``run``.

Example:
    >>> import numpy as np, advgym
    >>> from advgym.engine.sampling import failure_flags
    >>> failure_flags([True, False]).tolist()
    [True, False]

"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from advgym.common.defaults import MAX_PLANNED_EPISODES
from advgym.common.errors import SettingError
from advgym.engine.envs import EnvLike, get_initial_condition_wrapper
from advgym.engine.policies import PolicyLike
from advgym.engine.rollout import RolloutEngine
from advgym.wrappers.base import InitialConditionWrapper

Sampler = Callable[[int, np.random.Generator], np.ndarray]
"""``sample(n, rng)``: n i.i.d. draws from P_X (rows of x, or items a finite P_X can evaluate)."""
Evaluator = Callable[[np.ndarray, np.ndarray], Iterable[Any]]
"""``evaluate(items, seeds)``: the outcomes (``.failure``) or failure flags of those episodes, in order."""
Scorer = Callable[[np.ndarray], np.ndarray]
"""``score(items)``: the AVF's f at each item, probabilities in [0, 1]."""
ComponentSampler = Callable[[int, np.random.Generator], tuple[np.ndarray, np.ndarray]]
"""``sample_components(n, rng) -> (items, labels)``: n i.i.d. draws from P_X with the mixture component
each was drawn from (:meth:`~advgym.wrappers.InitialConditionWrapper.sample_components`), for the
stratified estimator."""

Theta = np.ndarray | Sequence[float] | None
"""θ, the features of the agent an AVF is queried for (:mod:`advgym.data.theta`); None: the final agent."""


class AVFLike(Protocol):
    """What the AVF methods use of an AVF (an :class:`advgym.AVF`): its failure probabilities at x for the agent θ."""

    def predict(self, x: np.ndarray, theta: Theta = None) -> np.ndarray: ...


class EngineLike(Protocol):
    """A running engine to reuse: a :class:`RolloutEngine` or an episode log's ``CachedEngine``."""

    @property
    def env(self) -> Any: ...

    @property
    def workers(self) -> int: ...

    def run(self, xs: np.ndarray, seeds: np.ndarray) -> Iterable[Any]: ...


def failure_flags(outcomes: Iterable[Any]) -> np.ndarray:
    """C of each outcome (an object with ``.failure`` or a flag), as a bool array."""
    return np.array([bool(getattr(o, "failure", o)) for o in outcomes], dtype=bool)


def run_episodes(evaluate: Evaluator, items: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """C of every episode, in order, checking that ``evaluate`` answered all of them."""
    c = failure_flags(evaluate(items, seeds))
    if len(c) != len(items):
        raise RuntimeError(f"evaluate returned {len(c)} outcomes for {len(items)} episodes")
    return c


def observed(evaluate: Evaluator, on_outcome: Callable[[Any], None] | None) -> Evaluator:
    """``evaluate`` that also hands each outcome to ``on_outcome`` as it arrives."""
    if on_outcome is None:
        return evaluate

    def observed_evaluate(items: np.ndarray, seeds: np.ndarray) -> Iterator[Any]:
        for outcome in evaluate(items, seeds):
            on_outcome(outcome)
            yield outcome

    return observed_evaluate


def check_initial_condition_names(names: Sequence[str] | None, env_names: Sequence[str], what: str) -> None:
    """Raise a one-line ValueError unless ``what`` (an AVF, a dataset) was made on an env with ``env_names``.

    ``names`` None (an AVF that does not say) passes.
    """
    if names is not None and tuple(names) != tuple(env_names):
        raise ValueError(
            f"{what} was made on initial conditions {tuple(names)}, but the env has {tuple(env_names)}; "
            "use one recorded on this env"
        )


def check_run_args(episodes: int, seed: int, name: str = "episodes", *, planned: bool = False) -> None:
    """Raise a one-line :class:`~advgym.common.errors.SettingError` unless ``episodes`` > 0 and ``seed`` >= 0.

    The one check of a budget and a seed (a SettingError is a ValueError). With ``planned`` (a fixed budget whose
    episodes are all drawn before the first runs), ``episodes`` must also be at most
    :data:`~advgym.common.defaults.MAX_PLANNED_EPISODES` (:func:`check_planned_episodes`).
    """
    if not isinstance(episodes, (int, np.integer)) or isinstance(episodes, bool) or episodes < 1:
        raise SettingError(f"{{{name}}} must be a positive integer, got {episodes!r}", name)
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise SettingError(f"{{seed}} must be a non-negative integer, got {seed!r}", "seed")
    if planned:
        check_planned_episodes(episodes, name)


def check_planned_episodes(episodes: int, name: str = "episodes", *, targets: bool = True) -> None:
    """Refuse a fixed budget too large to plan, in one line, instead of allocating it or drawing it for ever.

    ``targets``: the message names precision and certify_below, which take any cap (not for continuation data).
    """
    if episodes > MAX_PLANNED_EPISODES:
        instead = (
            ", or a target ({precision} or {certify_below}), whose episodes are drawn as they run" if targets else ""
        )
        raise SettingError(
            f"{{{name}}} {episodes:,} is more than a fixed budget can plan (at most {MAX_PLANNED_EPISODES:,}: every "
            f"episode's x and seed are drawn before the first runs); give fewer{instead}",
            name,
            "precision",
            "certify_below",
        )


def avf_scorer(avf: AVFLike, theta: Theta = None) -> Scorer:
    """``score(x) = avf.predict(x, theta)``, checked: one probability in [0, 1] per row."""

    def score(x: np.ndarray) -> np.ndarray:
        return checked_probabilities(avf.predict(x, theta), len(x))

    return score


def checked_probabilities(f: Any, n: int) -> np.ndarray:
    """``f`` as a float64 vector of n probabilities, or a ValueError saying what the AVF returned."""
    f = np.asarray(f, dtype=np.float64).reshape(-1)
    if f.shape != (n,) or not np.all(np.isfinite(f)) or (n and (f.min() < 0.0 or f.max() > 1.0)):
        low = np.nanmin(f) if f.size else "n/a"
        high = np.nanmax(f) if f.size else "n/a"
        raise ValueError(f"the AVF must return {n} probabilities in [0, 1], got shape {f.shape}, range [{low}, {high}]")
    return f


@dataclass(frozen=True)
class LiveSeam:
    """The seam for a policy in an env: P_X of the env's wrapper and the engine's ``run``."""

    wrapper: InitialConditionWrapper
    """The env's :class:`~advgym.wrappers.InitialConditionWrapper`."""
    evaluate: Evaluator
    workers: int

    @property
    def sample(self) -> Sampler:
        """P_X: the wrapper's ``sample_initial_conditions``."""
        return self.wrapper.sample_initial_conditions

    @property
    def sample_components(self) -> ComponentSampler:
        """P_X with each draw's mixture component: the wrapper's ``sample_components``."""
        return self.wrapper.sample_components

    @property
    def initial_condition_names(self) -> tuple[str, ...]:
        return tuple(self.wrapper.initial_condition_names)


@contextlib.contextmanager
def live(
    policy: PolicyLike | None,
    env: EnvLike,
    *,
    workers: int | None = None,
    backend: str = "local",
    engine: EngineLike | None = None,
    progress: bool = False,
) -> Iterator[LiveSeam]:
    """Sampler and evaluator for ``policy`` in ``env``: a new :class:`RolloutEngine` (closed on exit), or ``engine``.

    ``engine`` is anything with ``env``, ``workers`` and ``run(xs, seeds)`` (a running engine or a
    :class:`~advgym.engine.episode_log.CachedEngine`); it is not closed here. ``progress`` shows the new
    engine's episode bar.
    """
    if engine is not None:
        yield LiveSeam(get_initial_condition_wrapper(engine.env), engine.run, engine.workers)
        return
    with RolloutEngine(policy, env, workers=workers, progress=progress, backend=backend) as eng:
        yield LiveSeam(get_initial_condition_wrapper(eng.env), eng.run, eng.workers)


def failures_and_robustness(outcomes: Any) -> tuple[np.ndarray, np.ndarray]:
    """(C, robustness) of each outcome, as arrays; for the methods that steer by robustness.

    ``outcomes`` is a record array with ``failure`` and ``robustness`` fields (an outcome pool's
    ``evaluate_robustness``) or an iterable of objects with those attributes
    (:class:`~advgym.engine.episode.EpisodeOutcome`). A missing robustness is a ValueError: the domain does
    not report one.
    """
    if isinstance(outcomes, np.ndarray) and outcomes.dtype.names and "robustness" in outcomes.dtype.names:
        return np.asarray(outcomes["failure"], dtype=bool), np.asarray(outcomes["robustness"], dtype=np.float64)
    rows = list(outcomes)
    r = [getattr(o, "robustness", None) for o in rows]
    if any(v is None for v in r):
        raise ValueError(
            "the episodes carry no robustness value (info['robustness']); the cross-entropy and splitting "
            "methods need a domain that reports one"
        )
    return np.array([bool(getattr(o, "failure", o)) for o in rows], dtype=bool), np.array(r, dtype=np.float64)


def level_values(failure: np.ndarray, robustness: np.ndarray) -> np.ndarray:
    """Robustness made exact for the failure set: ≤ 0 exactly where C = 1 (min(r, 0) there, > 0 elsewhere).

    A domain's robustness is ≤ 0 at every failure; where its margin is a proxy (highway's gap) an
    episode may reach 0 without failing, so successes are lifted to the smallest positive float.
    """
    c = np.asarray(failure, dtype=bool)
    r = np.asarray(robustness, dtype=np.float64)
    return np.where(c, np.minimum(r, 0.0), np.maximum(r, np.finfo(np.float64).tiny))
