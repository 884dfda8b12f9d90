"""Failure search: find an initial condition x on which the agent fails, in as few episodes as possible.

Three adversaries (Uesato et al., 2019, Sections 3.1 and 4.1, Algorithm 2, Appendix E.2):

* :class:`VMCAdversary` — x ~ P_X until a failure (expected cost 1/p episodes).
* :class:`PrioritizedReplayAdversary` — replay the x that failed during training (least
  exploration noise first, then most recent first), then fall back to VMC.
* :class:`AVFAdversary` — draw n candidates from P_X, run the one the AVF rates most likely to fail.

Each runs on the seam of :mod:`advgym.engine.sampling`: :meth:`Adversary.proposals` is a stream of items
drawn with ``sample(n, rng)``, and :meth:`Adversary.run` runs it against ``evaluate(items, seeds)``
(the rollout engine, the resumable episode log, or a lookup in a stored outcome pool);
:meth:`Adversary.search` is ``run`` on a live engine. The count of episodes to the first failure is
its position in proposal order, so it does not depend on how many workers run episodes at once.

A finite P_X whose stored outcomes never change (an outcome pool) should hand out each entry at
most once per search (draw from the entries not yet evaluated), the analogue of the fresh episode
randomness every live episode gets; with ``lookahead=1`` each proposal is evaluated before the
next is drawn.

Example:
    >>> import advgym
    >>> from advgym.search.adversaries import VMCAdversary
    >>> from advgym.wrappers.synthetic import ConstantActionPolicy
    >>> result = VMCAdversary().search(ConstantActionPolicy(0), "advgym/Synthetic-v0", max_episodes=5000,
    ...                                seed=0, workers=1, progress=False)
    >>> result.found
    True

"""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from itertools import islice
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from advgym.data.dataset import FailureDataset
from advgym.engine.envs import EnvLike
from advgym.engine.episode import episode_seeds
from advgym.engine.policies import PolicyLike
from advgym.engine.sampling import (
    AVFLike,
    EngineLike,
    Evaluator,
    Sampler,
    Scorer,
    Theta,
    avf_scorer,
    check_initial_condition_names,
    check_run_args,
    checked_probabilities,
    live,
)
from advgym.wrappers.base import InitialConditionWrapper

_ADVERSARY_STREAM = 31  # proposals use np.random.default_rng([seed, _ADVERSARY_STREAM])


@dataclass
class SearchResult:
    """The outcome of a failure search."""

    found: bool
    initial_condition: np.ndarray | None
    """The first failing x (None if none was found)."""
    seed: int | None
    """Its episode seed: ``(initial_condition, seed)`` replays the failure."""
    episodes: int
    """Episodes to the first failure, counted in proposal order (all episodes run if none failed)."""
    wall_time_s: float
    failures: list[tuple[np.ndarray, int, int]] = field(default_factory=list)
    """Every failure met: (x, seed, episode number counted from 1)."""
    method: str = ""

    def __str__(self) -> str:
        if not self.found:
            return f"no failure in {self.episodes} episodes ({self.method}, {self.wall_time_s:.1f} s)"
        x = np.array2string(np.asarray(self.initial_condition), precision=4, separator=", ")
        return (
            f"failure after {self.episodes} episodes ({self.method}, {self.wall_time_s:.1f} s): "
            f"initial_condition={x}, seed={self.seed}; {len(self.failures)} failure(s) in all"
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {
            "found": self.found,
            "initial_condition": None if self.initial_condition is None else self.initial_condition.tolist(),
            "seed": self.seed,
            "episodes": self.episodes,
            "wall_time_s": self.wall_time_s,
            "failures": [{"initial_condition": x.tolist(), "seed": s, "episode": k} for x, s, k in self.failures],
            "method": self.method,
        }


def run_search(
    proposals: Iterable[Any],
    evaluate: Evaluator,
    seed: int,
    max_episodes: int,
    batch_size: int = 1,
    stop_at_first: bool = True,
    method: str = "",
    progress: bool = False,
) -> SearchResult:
    """Run proposals in order, ``batch_size`` at a time, until a failure or ``max_episodes``.

    Proposal ``k`` (from 0) runs with seed ``episode_seeds(seed, 1, start=k)``. ``evaluate`` gets a
    batch of proposals and their seeds and yields their failure flags in order; the search stops
    reading at the first failure (closing ``evaluate``'s iterator cancels the rest of the batch).
    With ``stop_at_first=False`` it runs all ``max_episodes`` and records every failure.
    """
    check_run_args(max_episodes, seed, "max_episodes")
    start = time.perf_counter()
    stream = iter(proposals)
    seed_buffer = np.zeros(0, dtype=np.int64)  # episode_seeds(seed, n) regrown by doubling: O(total) work
    failures: list[tuple[np.ndarray, int, int]] = []
    done = 0
    bar = tqdm(total=max_episodes, disable=not progress, desc=f"failure search ({method})", unit="ep")
    with bar:
        while done < max_episodes and not (failures and stop_at_first):
            batch = list(islice(stream, min(batch_size, max_episodes - done)))
            if not batch:
                break  # a finite stream (an exhausted pool) ended
            if done + len(batch) > len(seed_buffer):
                seed_buffer = episode_seeds(seed, max(2 * len(seed_buffer), done + len(batch), 1024))
            items, seeds = np.asarray(batch), seed_buffer[done : done + len(batch)]
            ran = 0
            results = iter(evaluate(items, seeds))
            try:
                for j, outcome in enumerate(results):
                    ran = j + 1
                    if bool(getattr(outcome, "failure", outcome)):
                        failures.append((np.array(items[j]), int(seeds[j]), done + j + 1))
                        if stop_at_first:
                            break
            finally:
                close = getattr(results, "close", None)
                if close is not None:
                    close()  # stops the engine's stream: episodes not yet started are cancelled
            if ran < len(batch) and not (failures and stop_at_first):
                raise RuntimeError(f"evaluate returned {ran} outcomes for {len(batch)} episodes")
            done += ran
            bar.update(ran)
    found = bool(failures)
    return SearchResult(
        found=found,
        initial_condition=failures[0][0] if found else None,
        seed=failures[0][1] if found else None,
        episodes=failures[0][2] if (found and stop_at_first) else done,
        wall_time_s=time.perf_counter() - start,
        failures=failures,
        method=method,
    )


class Adversary:
    """What every adversary shares: a proposal stream, run on the seam (:meth:`run`) or live (:meth:`search`)."""

    name = "adversary"

    def proposals(self, sample: Sampler, rng: np.random.Generator, score: Scorer | None = None) -> Iterator[Any]:
        """Yield items to try, in order, drawn with ``sample``; ``score`` is the AVF's f (AVF adversary only)."""
        raise NotImplementedError

    def _check(self, wrapper: InitialConditionWrapper) -> Adversary:
        """Check the adversary's inputs fit the env behind ``wrapper``; return the adversary to run there."""
        return self

    def _scorer(self, theta: Theta) -> Scorer | None:
        """The default ``score`` for :meth:`run` (None for adversaries that use no AVF)."""
        return None

    def run(
        self,
        sample: Sampler,
        evaluate: Evaluator,
        *,
        max_episodes: int,
        seed: int = 0,
        score: Scorer | None = None,
        theta: Theta = None,
        lookahead: int = 1,
        stop_at_first: bool = True,
        progress: bool = False,
    ) -> SearchResult:
        """Search with proposals drawn by ``sample`` and episodes run by ``evaluate`` (the seam).

        Args:
            sample: P_X (``sample(n, rng)``); the proposals use ``np.random.default_rng([seed, 31])``.
            evaluate: Runs episodes (``evaluate(items, seeds)``).
            max_episodes: Budget of episodes.
            seed: Fixes the proposals and every episode seed (proposal k runs with
                ``episode_seeds(seed, k + 1)[k]``).
            score: The AVF's f at each item (AVF adversary; default: its AVF at ``theta``).
            theta: The agent's θ for the AVF (None: the final agent); ignored with ``score``.
            lookahead: Proposals sent to ``evaluate`` at once.
            stop_at_first: Stop at the first failure (else use the whole budget and report all failures).
            progress: Show a progress bar.

        """
        rng = np.random.default_rng([seed, _ADVERSARY_STREAM])
        stream = self.proposals(sample, rng, self._scorer(theta) if score is None else score)
        return run_search(stream, evaluate, seed, max_episodes, max(int(lookahead), 1), stop_at_first, self.name,
                          progress)  # fmt: skip

    def search(
        self,
        policy: PolicyLike,
        env: EnvLike,
        *,
        max_episodes: int = 10_000,
        seed: int = 0,
        workers: int | None = None,
        theta: Theta = None,
        progress: bool = True,
        engine: EngineLike | None = None,
        stop_at_first: bool = True,
        lookahead: int | None = None,
        backend: str = "local",
    ) -> SearchResult:
        """Search for a failure of ``policy`` in ``env`` within ``max_episodes`` episodes (:meth:`run`, live).

        Args:
            policy: An SB3 model, a path to an SB3 ``.zip`` or a callable ``obs -> action``.
            env: An env id, a zero-argument factory or an env with an InitialConditionWrapper.
            max_episodes: Budget of episodes.
            seed: Fixes the proposals and every episode seed.
            workers: Worker processes (default: one per core); ignored when ``engine`` is given.
            theta: The agent's features for the AVF (None: the final agent).
            progress: Show a progress bar.
            engine: A running :class:`~advgym.engine.rollout.RolloutEngine` (or a caching one), reused, not closed here.
            stop_at_first: Stop at the first failure (else use the whole budget and report all failures).
            lookahead: Proposals sent to the engine at once; default 4 × workers (1 with one worker).
            backend: Where a new engine runs episodes: ``"local"`` or ``"ray"`` (ignored with ``engine``).

        """
        check_run_args(max_episodes, seed, "max_episodes")
        with live(policy, env, workers=workers, backend=backend, engine=engine) as seam:
            adversary = self._check(seam.wrapper)
            batch = lookahead or (4 * seam.workers if seam.workers > 1 else 1)
            return adversary.run(seam.sample, seam.evaluate, max_episodes=max_episodes, seed=seed, theta=theta,
                                 lookahead=batch, stop_at_first=stop_at_first, progress=progress)  # fmt: skip


class VMCAdversary(Adversary):
    """Vanilla Monte Carlo: x ~ P_X, i.i.d., until a failure; the expected cost is 1/p episodes."""

    name = "vmc"

    def proposals(self, sample: Sampler, rng: np.random.Generator, score: Scorer | None = None) -> Iterator[Any]:
        while True:
            batch = sample(1024, rng)
            if len(batch) == 0:
                return  # a finite P_X with nothing left
            yield from batch


class PrioritizedReplayAdversary(Adversary):
    """Replay the initial conditions that failed during training, then fall back to VMC (paper 4.1, E.2).

    Order: the episodes of the actor with the least exploration noise first and, within a noise
    level, the most recent first (by timestep, else training progress, else row order). Each is
    run once, with a fresh episode seed; when the list is used up, x ~ P_X as in VMC. (An agent
    can learn to handle exactly the training failures, so the list alone may never fail.)

    Args:
        dataset: The :class:`~advgym.data.dataset.FailureDataset` recorded during training.

    """

    name = "prioritized_replay"

    def __init__(self, dataset: FailureDataset) -> None:
        if not isinstance(dataset, FailureDataset):
            raise ValueError(f"dataset must be an advgym.FailureDataset (FailureDataset.load(path)), got {dataset!r}")
        self.dataset = dataset
        rows = np.flatnonzero(dataset.failure)
        names = dataset.theta_names
        noise = dataset.theta[rows, names.index("noise")] if "noise" in names else np.zeros(len(rows))
        timestep = np.asarray(dataset.timestep)[rows]
        if np.any(timestep != 0):
            recency = timestep.astype(np.float64)
        elif "progress" in names:
            recency = dataset.theta[rows, names.index("progress")]
        else:
            recency = np.zeros(len(rows))
        order = np.lexsort((-rows, -recency, noise))  # primary key last: noise ascending, then newest
        self.replay_list = dataset.x[rows[order]]
        """The training failures' x, in the order they are replayed."""
        self.replay_items: np.ndarray = self.replay_list
        """What :meth:`proposals` yields for the list: its x (see :meth:`with_replay_items`)."""

    def with_replay_items(self, items: np.ndarray) -> PrioritizedReplayAdversary:
        """A copy that proposes ``items`` for the replay list: e.g. the list's rows in a table of stored outcomes."""
        copy = PrioritizedReplayAdversary.__new__(PrioritizedReplayAdversary)
        copy.__dict__.update(self.__dict__)
        copy.replay_items = np.asarray(items)
        return copy

    def _check(self, wrapper: InitialConditionWrapper) -> Adversary:
        names = tuple(wrapper.initial_condition_names)
        check_initial_condition_names(self.dataset.initial_condition_names, names, "the training dataset")
        inside = np.array([wrapper.initial_condition_space.contains(x) for x in self.replay_list], dtype=bool)
        if inside.all():
            return self
        message = f"skipping {int((~inside).sum())} training failures outside the env's initial-condition space"
        warnings.warn(message, stacklevel=4)
        return self.with_replay_items(self.replay_list[inside])

    def proposals(self, sample: Sampler, rng: np.random.Generator, score: Scorer | None = None) -> Iterator[Any]:
        yield from self.replay_items
        yield from VMCAdversary().proposals(sample, rng)


class AVFAdversary(Adversary):
    """Algorithm 2: draw ``n_candidates`` x ~ P_X, run the one with the highest f(x, θ), repeat.

    With f = f* each episode fails with probability E[f*(argmax)], so the episodes to the first
    failure are geometric with that mean's inverse.

    Args:
        avf: Any object with ``predict(x, theta=None)`` (an :class:`advgym.AVF`); None when every
            :meth:`run` is given ``score``.
        n_candidates: n (the paper uses 1000 on Driving, 10 000 on Humanoid).

    """

    name = "avf"

    def __init__(self, avf: AVFLike | None, n_candidates: int = 1000) -> None:
        if avf is not None and not callable(getattr(avf, "predict", None)):
            raise ValueError(f"avf must have a predict(x, theta=None) method (an advgym.AVF), got {avf!r}")
        if not isinstance(n_candidates, (int, np.integer)) or n_candidates < 1:
            raise ValueError(f"n_candidates must be a positive integer, got {n_candidates!r}")
        self.avf, self.n_candidates = avf, int(n_candidates)

    def _check(self, wrapper: InitialConditionWrapper) -> Adversary:
        names = getattr(self.avf, "initial_condition_names", None)
        check_initial_condition_names(names, wrapper.initial_condition_names, "the AVF")
        return self

    def _scorer(self, theta: Theta) -> Scorer | None:
        if self.avf is None:
            raise ValueError("this AVFAdversary has no AVF; pass score= (the AVF's f at each item)")
        return avf_scorer(self.avf, theta)

    def proposals(self, sample: Sampler, rng: np.random.Generator, score: Scorer | None = None) -> Iterator[Any]:
        if score is None:
            raise ValueError("the AVF adversary needs score (the AVF's f at each item)")
        while True:
            candidates = sample(self.n_candidates, rng)
            if len(candidates) == 0:
                return  # a finite P_X with nothing left
            yield candidates[int(np.argmax(checked_probabilities(score(candidates), len(candidates))))]
