"""Failure search: find an initial condition x on which the agent fails, in as few episodes as possible.

Three adversaries (Uesato et al., 2019, Sections 3.1 and 4.1, Algorithm 2, Appendix E.2):

* :class:`VMCAdversary` — x ~ P_X until a failure (expected cost 1/p episodes).
* :class:`PrioritizedReplayAdversary` — replay the x that failed during training (least
  exploration noise first, then most recent first), then fall back to VMC.
* :class:`AVFAdversary` — draw n candidates from P_X, run the one the AVF rates most likely to fail.

Proposing and simulating are separate: :meth:`Adversary.proposals` is a stream of x drawn from a
sampler, :meth:`Adversary.pool_proposals` a stream of indices into a finite outcome pool, and
:func:`run_search` runs any stream against any ``evaluate(xs, seeds) -> C`` (the rollout engine,
or a lookup). The count of episodes to the first failure is its position in proposal order, so it
does not depend on how many workers run episodes at once.

Example:
    >>> import advgym
    >>> from advgym.adversaries import VMCAdversary
    >>> from advgym.wrappers.synthetic import ConstantActionPolicy
    >>> result = VMCAdversary().search(ConstantActionPolicy(0), "advgym/Synthetic-v0", max_episodes=5000,
    ...                                seed=0, workers=1, progress=False)
    >>> result.found
    True

"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from itertools import islice
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from advgym.dataset import FailureDataset
from advgym.envs import EnvLike, get_initial_condition_wrapper
from advgym.rollout import RolloutEngine, episode_seeds

Sampler = Callable[[int, np.random.Generator], np.ndarray]
"""``sample(n, rng)``: n i.i.d. draws from P_X, shape (n, d)."""
Evaluate = Callable[[np.ndarray, np.ndarray], Iterable[Any]]
"""``evaluate(xs, seeds)``: the failure flags (or outcomes with ``.failure``) of those episodes, in order."""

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
    pool_index: int | None = None
    """With :meth:`Adversary.search_pool`: the first failure's index in the pool."""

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
            "pool_index": self.pool_index,
        }


def run_search(
    proposals: Iterable[Any],
    evaluate: Evaluate,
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
    if not isinstance(max_episodes, (int, np.integer)) or max_episodes < 1:
        raise ValueError(f"max_episodes must be a positive integer, got {max_episodes!r}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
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
    """What every adversary shares: proposal streams and the two ways to run them."""

    name = "adversary"

    def proposals(self, sample: Sampler, rng: np.random.Generator, theta: Any = None) -> Iterator[np.ndarray]:
        """Yield initial conditions to try, in order, without end."""
        raise NotImplementedError

    def pool_proposals(
        self, candidates: np.ndarray, rng: np.random.Generator, theta: Any = None, scores: np.ndarray | None = None
    ) -> Iterator[int]:
        """Yield indices into the pool ``candidates`` (P_X = uniform over it), each at most once.

        An entry's stored outcome never changes, so trying it twice cannot help (this is the pool
        analogue of fresh episode randomness); the stream ends when the pool is used up.
        """
        raise NotImplementedError

    def _stream(self, wrapper: Any, rng: np.random.Generator, theta: Any) -> Iterator[np.ndarray]:
        """Return the proposals for the env behind ``wrapper``, checking the adversary's inputs fit it."""
        return self.proposals(wrapper.sample_initial_conditions, rng, theta)

    def search(
        self,
        policy: Any,
        env: EnvLike,
        max_episodes: int = 10_000,
        seed: int = 0,
        workers: int | None = None,
        theta: Any = None,
        progress: bool = True,
        engine: RolloutEngine | None = None,
        stop_at_first: bool = True,
        lookahead: int | None = None,
        backend: str = "local",
    ) -> SearchResult:
        """Search for a failure of ``policy`` in ``env`` within ``max_episodes`` episodes.

        Args:
            policy: An SB3 model, a path to an SB3 ``.zip`` or a callable ``obs -> action``.
            env: An env id, a zero-argument factory or an env with an InitialConditionWrapper.
            max_episodes: Budget of episodes.
            seed: Fixes the proposals and every episode seed.
            workers: Worker processes (default: one per core); ignored when ``engine`` is given.
            theta: The agent's features for the AVF (None: the final agent).
            progress: Show a progress bar.
            engine: A running :class:`~advgym.rollout.RolloutEngine` to reuse (not closed here).
            stop_at_first: Stop at the first failure (else use the whole budget and report all failures).
            lookahead: Proposals sent to the engine at once; default 4 × workers (1 with one worker).
            backend: Where a new engine runs episodes: ``"local"`` or ``"ray"`` (ignored with ``engine``).

        """
        eng = (
            engine
            if engine is not None
            else RolloutEngine(policy, env, workers=workers, progress=False, backend=backend)
        )
        try:
            rng = np.random.default_rng([seed, _ADVERSARY_STREAM])
            stream = self._stream(get_initial_condition_wrapper(eng.env), rng, theta)
            batch = lookahead or (4 * eng.workers if eng.workers > 1 else 1)
            return run_search(stream, eng.run, seed, max_episodes, batch, stop_at_first, self.name, progress)
        finally:
            if engine is None:
                eng.close()

    def search_pool(
        self,
        candidates: np.ndarray,
        failure: np.ndarray,
        max_episodes: int | None = None,
        seed: int = 0,
        seeds: np.ndarray | None = None,
        theta: Any = None,
        stop_at_first: bool = True,
        scores: np.ndarray | None = None,
    ) -> SearchResult:
        """Search an outcome pool by lookup: entry i is x = ``candidates[i]`` with stored outcome ``failure[i]``.

        ``seeds[i]`` (if given) is the entry's episode seed, reported with each failure. The
        episode count is the number of lookups, in proposal order. ``scores`` (AVF adversary only):
        the AVF's f at every entry, computed once and reused across searches (else computed here).
        """
        candidates = np.asarray(candidates, dtype=np.float64)
        failure = np.asarray(failure, dtype=bool)
        if candidates.ndim != 2 or failure.shape != (len(candidates),):
            raise ValueError(f"need candidates (N, d) and failure (N,), got {candidates.shape} and {failure.shape}")
        rng = np.random.default_rng([seed, _ADVERSARY_STREAM])
        stream = self.pool_proposals(candidates, rng, theta, scores)
        budget = len(candidates) if max_episodes is None else max_episodes
        result = run_search(stream, lambda idx, _: failure[idx], seed, budget, 256, stop_at_first, self.name)
        pool_seeds = np.full(len(candidates), -1, dtype=np.int64) if seeds is None else np.asarray(seeds)
        if result.found:
            result.pool_index = int(result.failures[0][0])
        result.failures = [(candidates[int(i)], int(pool_seeds[int(i)]), k) for i, _, k in result.failures]
        if result.found:
            result.initial_condition, result.seed = result.failures[0][0], result.failures[0][1]
        return result


class VMCAdversary(Adversary):
    """Vanilla Monte Carlo: x ~ P_X, i.i.d., until a failure; the expected cost is 1/p episodes."""

    name = "vmc"

    def proposals(self, sample: Sampler, rng: np.random.Generator, theta: Any = None) -> Iterator[np.ndarray]:
        while True:
            yield from sample(1024, rng)

    def pool_proposals(
        self, candidates: np.ndarray, rng: np.random.Generator, theta: Any = None, scores: np.ndarray | None = None
    ) -> Iterator[int]:
        # Without replacement: a uniformly random order of the pool, so the expected cost is (N + 1) / (F + 1).
        yield from (int(i) for i in rng.permutation(len(candidates)))


class PrioritizedReplayAdversary(Adversary):
    """Replay the initial conditions that failed during training, then fall back to VMC (paper 4.1, E.2).

    Order: the episodes of the actor with the least exploration noise first and, within a noise
    level, the most recent first (by timestep, else training progress, else row order). Each is
    run once, with a fresh episode seed; when the list is used up, x ~ P_X as in VMC. (An agent
    can learn to handle exactly the training failures, so the list alone may never fail.)

    Args:
        dataset: The :class:`~advgym.dataset.FailureDataset` recorded during training.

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

    def _stream(self, wrapper: Any, rng: np.random.Generator, theta: Any) -> Iterator[np.ndarray]:
        names = tuple(wrapper.initial_condition_names)
        if self.dataset.initial_condition_names != names:
            raise ValueError(
                f"the dataset's initial conditions {self.dataset.initial_condition_names} "
                f"do not match the env's {names}"
            )
        inside = np.array([wrapper.initial_condition_space.contains(x) for x in self.replay_list], dtype=bool)
        if not inside.all():
            message = f"skipping {int((~inside).sum())} training failures outside the env's initial-condition space"
            warnings.warn(message, stacklevel=3)
        return self.proposals(wrapper.sample_initial_conditions, rng, theta, self.replay_list[inside])

    def proposals(
        self, sample: Sampler, rng: np.random.Generator, theta: Any = None, replay_list: np.ndarray | None = None
    ) -> Iterator[np.ndarray]:
        yield from self.replay_list if replay_list is None else replay_list
        yield from VMCAdversary().proposals(sample, rng)

    def search_pool(  # type: ignore[override]
        self,
        candidates: np.ndarray,
        failure: np.ndarray,
        max_episodes: int | None = None,
        seed: int = 0,
        seeds: np.ndarray | None = None,
        theta: Any = None,
        stop_at_first: bool = True,
        replay_failure: np.ndarray | None = None,
    ) -> SearchResult:
        """Pool search: ``replay_failure[j]`` is the outcome of replaying ``replay_list[j]`` (run for real).

        The replay list is a fixed sequence, so its outcomes are simulated once per agent, with seeds
        ``episode_seeds(seed, len(replay_list))`` (what :meth:`search` uses); the VMC fallback then
        draws from the pool.
        """
        replay = np.asarray([] if replay_failure is None else replay_failure, dtype=bool).reshape(-1)
        if len(replay) != len(self.replay_list):
            raise ValueError(
                f"replay_failure needs the outcomes of all {len(self.replay_list)} replayed x, got {len(replay)}"
            )
        replay_seeds = episode_seeds(seed, len(replay))
        hits = [(self.replay_list[k], int(replay_seeds[k]), k + 1) for k in np.flatnonzero(replay)]
        budget = len(candidates) + len(replay) if max_episodes is None else max_episodes
        if (hits and stop_at_first) or budget <= len(replay):
            hits = hits[:1] if stop_at_first else [h for h in hits if h[2] <= budget]
            episodes = hits[0][2] if (hits and stop_at_first) else min(budget, len(replay))
            x, s = (hits[0][0], hits[0][1]) if hits else (None, None)
            return SearchResult(bool(hits), x, s, episodes, 0.0, hits, self.name)
        result = VMCAdversary().search_pool(
            candidates, failure, budget - len(replay), seed, seeds, theta, stop_at_first
        )
        result.failures = hits + [(x, s, k + len(replay)) for x, s, k in result.failures]
        result.episodes += len(replay)
        result.found = bool(result.failures)
        if result.found:
            result.initial_condition, result.seed = result.failures[0][0], result.failures[0][1]
            if hits:
                result.pool_index = None
        result.method = self.name
        return result


class AVFAdversary(Adversary):
    """Algorithm 2: draw ``n_candidates`` x ~ P_X, run the one with the highest f(x, θ), repeat.

    With f = f* each episode fails with probability E[f*(argmax)], so the episodes to the first
    failure are geometric with that mean's inverse. Candidates are scored in batches of
    ``score_batch`` AVF evaluations.

    Args:
        avf: Any object with ``predict(x, theta=None)`` (an :class:`advgym.AVF`).
        n_candidates: n (the paper uses 1000 on Driving, 10 000 on Humanoid).
        score_batch: AVF evaluations per call.

    """

    name = "avf"

    def __init__(self, avf: Any, n_candidates: int = 1000, score_batch: int = 65536) -> None:
        if not callable(getattr(avf, "predict", None)):
            raise ValueError(f"avf must have a predict(x, theta=None) method (an advgym.AVF), got {avf!r}")
        if not isinstance(n_candidates, (int, np.integer)) or n_candidates < 1:
            raise ValueError(f"n_candidates must be a positive integer, got {n_candidates!r}")
        self.avf, self.n_candidates, self.score_batch = avf, int(n_candidates), int(score_batch)

    def _stream(self, wrapper: Any, rng: np.random.Generator, theta: Any) -> Iterator[np.ndarray]:
        names = getattr(self.avf, "initial_condition_names", None)
        if names is not None and tuple(names) != tuple(wrapper.initial_condition_names):
            raise ValueError(f"the AVF was trained on {tuple(names)}, the env has {wrapper.initial_condition_names}")
        return self.proposals(wrapper.sample_initial_conditions, rng, theta)

    def _score(self, x: np.ndarray, theta: Any) -> np.ndarray:
        f = np.asarray(self.avf.predict(x, theta), dtype=np.float64).reshape(-1)
        if f.shape != (len(x),):
            raise ValueError(f"avf.predict returned shape {f.shape} for {len(x)} initial conditions")
        return f

    def proposals(self, sample: Sampler, rng: np.random.Generator, theta: Any = None) -> Iterator[np.ndarray]:
        n, groups = self.n_candidates, 1
        while True:  # score 1, 2, 4, ... rounds at once: short searches waste few AVF calls
            candidates = sample(groups * n, rng)
            best = self._score(candidates, theta).reshape(groups, n).argmax(axis=1)
            yield from candidates[np.arange(groups) * n + best]
            groups = min(2 * groups, max(1, self.score_batch // n))

    def pool_proposals(
        self, candidates: np.ndarray, rng: np.random.Generator, theta: Any = None, scores: np.ndarray | None = None
    ) -> Iterator[int]:
        if scores is None:
            scores = np.concatenate(
                [
                    self._score(candidates[i : i + self.score_batch], theta)
                    for i in range(0, len(candidates), self.score_batch)
                ]
            )
        f = np.asarray(scores, dtype=np.float64).reshape(-1)
        if f.shape != (len(candidates),):
            raise ValueError(f"scores has shape {f.shape}, expected ({len(candidates)},): one f per pool entry")
        return self._pool_stream(f, rng)

    def _pool_stream(self, f: np.ndarray, rng: np.random.Generator) -> Iterator[int]:
        available = np.arange(len(f))  # entries not yet run: available[:left]
        left = len(f)
        while left:
            pick = rng.choice(left, size=min(self.n_candidates, left), replace=False)
            j = int(pick[np.argmax(f[available[pick]])])
            yield int(available[j])
            left -= 1
            available[j], available[left] = available[left], available[j]
