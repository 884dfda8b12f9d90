"""Run episodes at exact initial conditions and seeds, in parallel, streaming outcomes in input order.

Every adversary and estimator in advgym reduces to "run the policy from these initial conditions x
with these seeds and tell me which episodes failed". :class:`RolloutEngine` does that with a pool of
worker processes (one per CPU core by default); each worker builds its env and loads its policy
once. Episode ``i`` is fully determined by ``(x_i, seed_i)`` and the policy, so the outcomes do not
depend on the number of workers. :meth:`RolloutEngine.run` yields outcomes in input order as soon
as they (and all before them) are done, so a failure search can stop at its first failure and an
evaluation can persist each outcome as it arrives.

Example:
    >>> import advgym
    >>> from advgym.engine.rollout import run_episodes
    >>> from advgym.engine.episode import episode_seeds
    >>> xs = [[0.0, 0.0, 0.05, 0.0], [0.0, 0.6, 0.06, 0.6]]
    >>> balance = lambda obs: int(obs[2] + 0.5 * obs[3] > 0)
    >>> outcomes = run_episodes(balance, "advgym/CartPole-v0", xs, episode_seeds(0, 2), workers=1, progress=False)
    >>> [(o.failure, o.length) for o in outcomes]
    [(False, 200), (True, 91)]

"""

from __future__ import annotations

import inspect
import multiprocessing
import os
import pickle
import signal
import sys
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from advgym.common.parent_death import exit_with_parent
from advgym.engine.envs import EnvLike, EnvSpec, env_name, env_spec, get_initial_condition_wrapper, make_env
from advgym.engine.episode import (
    EpisodeOutcome,
    Task,
    WorkerError,
    one_torch_thread,
    run_tasks,
)
from advgym.engine.policies import Policy, load_policy
from advgym.engine.ray_backend import RayBackend

__all__ = [
    "Backend",
    "InProcessBackend",
    "ProcessBackend",
    "RolloutEngine",
    "run_episodes",
]


DEFAULT_BATCH_SIZE = 16
"""Episodes a worker runs side by side, with one batched forward pass per step, where the policy batches."""


def _envs_for(
    envs: list[gym.Env], make: Callable[[], gym.Env] | None, policy: Policy, tasks: int, batch: int
) -> list[gym.Env]:
    """The envs to run ``tasks`` episodes in: up to ``batch`` where the policy batches (made as needed), else one."""
    want = min(tasks, batch) if make is not None and policy.batched else 1
    while len(envs) < want:
        assert make is not None
        envs.append(make())
    return envs[: max(want, 1)]


# -- backends --------------------------------------------------------------------------------------
class Backend(Protocol):
    """Where episodes run. ``submit`` takes a small chunk of tasks and returns a future of their outcomes.

    The engine keeps at most ``max_in_flight`` chunks submitted and consumes them in order, so a
    backend only has to run chunks; ordering, streaming and early stopping are the engine's. A
    backend is built as ``Backend(policy, env_spec, workers)``: :class:`ProcessBackend` here,
    :class:`~advgym.engine.ray_backend.RayBackend` for ``backend="ray"``.
    """

    workers: int
    max_in_flight: int

    def submit(self, tasks: list[Task]) -> Future[list[EpisodeOutcome]]: ...

    def close(self) -> None: ...


class InProcessBackend:
    """Runs each chunk synchronously in the caller's process (``workers=1``): no start-up cost."""

    max_in_flight = 1

    def __init__(self, policy: Policy, env: gym.Env, make: Callable[[], gym.Env] | None = None, batch: int = 1) -> None:
        self.workers = 1
        self._policy = policy
        self._envs = [env]
        self._make, self._batch = make, batch

    def submit(self, tasks: list[Task]) -> Future[list[EpisodeOutcome]]:
        future: Future[list[EpisodeOutcome]] = Future()
        previous = one_torch_thread()  # as in the workers, so results do not depend on the worker count
        try:
            envs = _envs_for(self._envs, self._make, self._policy, len(tasks), self._batch)
            future.set_result(run_tasks(self._policy, envs, tasks))
        except BaseException as e:
            future.set_exception(e)
        finally:
            if previous is not None:
                import torch

                torch.set_num_threads(previous)
        return future

    def close(self) -> None:
        pass


_worker_state: tuple[Policy, list[gym.Env], EnvSpec, int] | None = None


def _init_worker(policy: Policy, spec: EnvSpec, batch: int, owner_pid: int) -> None:
    global _worker_state
    exit_with_parent(owner_pid)  # a SIGKILLed evaluation leaves no worker behind
    import advgym  # noqa: F401  (registers the advgym/* ids in this process)

    # Ctrl-C is the caller's to handle: it cancels the run and closes the pool.
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    _ = policy.model  # load the model once per worker (None for a plain callable)
    one_torch_thread()
    _worker_state = (policy, [spec.make()], spec, batch)


def _run_chunk(tasks: list[Task]) -> list[EpisodeOutcome]:
    assert _worker_state is not None, "worker not initialised"
    policy, envs, spec, batch = _worker_state
    return run_tasks(policy, _envs_for(envs, spec.make, policy, len(tasks), batch), tasks)


class ProcessBackend:
    """A pool of ``workers`` processes (forkserver on Linux, spawn elsewhere), started on first use."""

    def __init__(self, policy: Policy, spec: EnvSpec, workers: int, batch: int = 1) -> None:
        self.workers = workers
        self.max_in_flight = 2 * workers
        try:
            pickle.dumps(policy)
        except Exception as e:
            raise ValueError(
                f"policy {policy!r} cannot be sent to worker processes (not picklable: {e}); "
                "pass a module-level function or an SB3 model/zip, or use workers=1"
            ) from e
        self._initargs = (policy, spec, batch)
        self._executor: ProcessPoolExecutor | None = None

    def _pool(self) -> ProcessPoolExecutor:
        if self._executor is None:
            context: multiprocessing.context.BaseContext
            if "forkserver" in multiprocessing.get_all_start_methods():
                context = multiprocessing.get_context("forkserver")
                # Import the heavy modules once in the fork server instead of once per worker (torch
                # alone takes seconds); importing is safe before a fork, running torch ops is not.
                preload = ["__main__", "advgym.engine.rollout"]
                if "stable_baselines3" in sys.modules:  # torch._dynamo is imported by the first SB3 load (≈ 3 s)
                    preload += ["stable_baselines3", "torch._dynamo"]
                context.set_forkserver_preload(preload)
            else:
                context = multiprocessing.get_context("spawn")
            self._executor = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=context,
                initializer=_init_worker,
                initargs=(*self._initargs, os.getpid()),
            )
        return self._executor

    def submit(self, tasks: list[Task]) -> Future[list[EpisodeOutcome]]:
        return self._pool().submit(_run_chunk, tasks)

    def worker_pids(self) -> list[int]:
        """Process ids of the running workers (empty before the first run and after close)."""
        if self._executor is None:
            return []
        processes = getattr(self._executor, "_processes", None) or {}
        return sorted(int(pid) for pid in processes)

    def death(self) -> tuple[str, str]:
        """How the first dead worker ended and what to do: ``("killed by SIGKILL: out of memory, ...", "")``."""
        processes = (getattr(self._executor, "_processes", None) or {}).values()
        codes = [p.exitcode for p in processes if p.exitcode not in (None, 0, -signal.SIGTERM)]  # SIGTERM: the pool's
        see = "run with workers=1 (--workers 1) to see any error in the main process"
        if not codes:
            return "crash, out of memory or a failing env/policy set-up", see
        if codes[0] == -signal.SIGKILL:
            return "killed by SIGKILL: out of memory, or killed from outside", ""
        how = f"killed by {signal.Signals(-codes[0]).name}" if codes[0] < 0 else f"exit code {codes[0]}"
        return f"{how}: a crash in the env or policy, or in their set-up; a worker's own message is printed above", see

    def close(self, timeout: float = 30.0) -> None:
        """Cancel queued chunks, let running ones finish for up to ``timeout`` s, then kill the workers."""
        if self._executor is None:
            return
        processes = list((getattr(self._executor, "_processes", None) or {}).values())
        self._executor.shutdown(wait=False, cancel_futures=True)
        deadline = time.monotonic() + timeout
        for process in processes:
            process.join(max(deadline - time.monotonic(), 0.0))
        for process in processes:
            if process.is_alive():
                process.kill()
                process.join()
        self._executor.shutdown(wait=True)
        self._executor = None


def _copies(env_like: EnvLike, env: gym.Env) -> Callable[[], gym.Env] | None:
    """How to build more copies of ``env`` in this process (None if it can be neither rebuilt nor remade)."""
    if isinstance(env_like, str):
        return EnvSpec(env_id=env_like).make
    if callable(env_like) and not isinstance(env_like, gym.Env):
        return lambda: make_env(env_like)
    spec = env.spec
    if spec is not None and all(w.kwargs is not None for w in spec.additional_wrappers):
        return EnvSpec(env_id=spec).make
    return None


def _make_backend(
    name: str, policy: Policy, env: gym.Env, spec: EnvSpec | None, workers: int, env_like: EnvLike, batch: int
) -> Backend:
    if name == "local":
        if workers > 1:
            assert spec is not None
            problem = _worker_problem(policy, spec)
            if problem is None:
                return ProcessBackend(policy, spec, workers, batch)
            _warn_in_process(workers, problem)
        return InProcessBackend(policy, env, _copies(env_like, env) if batch > 1 else None, batch)
    if name == "ray":
        assert spec is not None
        return RayBackend(policy, spec, workers)
    raise ValueError(f"unknown backend {name!r}; use 'local' (processes on this machine) or 'ray'")


# -- can worker processes start from here? ---------------------------------------------------------
# forkserver and spawn workers re-create the main module by running the main script again, as
# `__mp_main__` (CPython's multiprocessing.spawn), so that what the policy refers to in it can be
# unpickled there; the code under `if __name__ == "__main__":` does not run again. So the parent checks,
# before starting any worker, that a worker can do that: the main module is a module or a script file (not
# `python - < script.py`), or, where workers do not run it (an interactive session, `python -c`), nothing
# sent to them comes from it. A script that starts an evaluation outside the guard would start it again in
# each worker; a worker refuses that while it starts (:func:`refuse_while_starting_as_worker`).
_GUARD = 'if __name__ == "__main__":'
_warned_in_process = False


def _worker_problem(policy: Policy, spec: EnvSpec) -> str | None:
    """Why worker processes cannot start from this process, with the fix; None if they can."""
    main = sys.modules.get("__main__")
    if main is None or getattr(getattr(main, "__spec__", None), "name", None) is not None:
        return None  # run as a module (python -m): the workers import it by name
    path = getattr(main, "__file__", None)
    if path is not None:
        if os.path.isfile(path):
            return None
        return (
            f"the main script ({path}) is not a file that worker processes can run again; "
            f"save it to a file, with its code under `{_GUARD}`"
        )
    try:  # an interactive session or `python -c`: the workers do not re-create it
        refers_to_main = b"__main__" in pickle.dumps((policy, spec))
    except Exception:
        return None  # not picklable: ProcessBackend says so
    if refers_to_main:
        return "the policy or env is defined in __main__, which the workers cannot import; move it to a module"
    return None


def refuse_while_starting_as_worker() -> None:
    """Stop this process, with one line, if it is starting as a worker and its main script began an evaluation.

    A worker runs the main script again before it starts (see above); an evaluation there is one the
    script starts outside ``if __name__ == "__main__":``, which every worker would run in full. The worker
    exits instead (its parent then reports a dead worker), before any policy is loaded or episode run.
    """
    if getattr(multiprocessing.current_process(), "_inheriting", False):  # CPython's mark of a starting child
        sys.stderr.write(
            "advgym: a worker process ran the main script again and reached an evaluation outside "
            f"`{_GUARD}`; put the script's code under it (or pass workers=1)\n"
        )
        sys.stderr.flush()
        raise SystemExit(1)


def _caller_stacklevel() -> int:
    """The stacklevel of the first frame outside advgym (a warning points at the user's line that led to it)."""
    package = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    level, frame = 1, inspect.currentframe()
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(package + os.sep):
        level, frame = level + 1, frame.f_back
    return level - 1  # this function's own frame does not count


def _warn_in_process(workers: int, problem: str) -> None:
    """Say, once per process, that the episodes run here instead of in ``workers`` processes, and why."""
    global _warned_in_process
    if _warned_in_process:
        return
    _warned_in_process = True
    warnings.warn(
        f"advgym runs the episodes in this process, not in {workers} workers: {problem} to use workers "
        "(workers=1 silences this)",
        RuntimeWarning,
        stacklevel=_caller_stacklevel(),
    )


# -- the engine ------------------------------------------------------------------------------------
class RolloutEngine:
    """Runs episodes of one policy in one env at given initial conditions and seeds.

    Args:
        policy: An SB3 model, a path to an SB3 ``.zip``, a callable ``obs -> action`` or a
            :class:`~advgym.engine.policies.Policy`.
        env: An env id, a zero-argument env factory or an env instance (see :mod:`advgym.engine.envs`).
        workers: Worker processes; default ``os.cpu_count()`` (with ``backend="ray"``: one actor per
            CPU of the cluster). ``1`` (or ``0``) runs episodes in this process, with no start-up cost.
        deterministic: Deterministic actions (default); otherwise sampled, seeded by each episode's seed.
        progress: Show a tqdm bar with the episode and failure counts.
        backend: ``"local"`` (processes on this machine) or ``"ray"`` (``advgym.engine.ray_backend``).
        chunk_size: Episodes per task sent to a worker; default chosen from the request size (small,
            so stopping early wastes little).
        batch_size: Episodes a worker runs side by side, with one batched forward pass per step
            (default :data:`DEFAULT_BATCH_SIZE`; 1: one episode at a time). Only a policy whose batched
            actions are exactly its one-by-one actions batches (:attr:`Policy.batched`: a deterministic
            MLP with ``Discrete`` actions, see :mod:`advgym.engine.forward`), so the outcomes do not depend
            on it. The extra envs are copies rebuilt from the env's id, factory or Gymnasium spec.

    Use it as a context manager (the worker pool is started on the first :meth:`run` and kept
    until :meth:`close`)::

        with RolloutEngine("ckpt.zip", "advgym/CartPole-v0") as engine:
            for outcome in engine.run(xs, seeds):
                if outcome.failure:
                    break

    Workers start with forkserver (spawn where there is none) and run the main script again, as any
    Python worker process does: a script keeps its code under ``if __name__ == "__main__":`` (a worker
    that reaches an evaluation outside it exits with one line saying so). Where workers could not run
    the main module again (a script read from stdin; a policy defined in an interactive session) the
    episodes run in this process, with one warning saying why.

    """

    def __init__(
        self,
        policy: Any,
        env: EnvLike,
        workers: int | None = None,
        deterministic: bool = True,
        progress: bool = True,
        backend: str = "local",
        *,
        chunk_size: int | None = None,
        batch_size: int | None = None,
    ) -> None:
        refuse_while_starting_as_worker()
        if backend not in ("local", "ray"):
            raise ValueError(f"unknown backend {backend!r}; use 'local' (processes on this machine) or 'ray'")
        # Ray with workers=None: one actor per CPU of the cluster (known once connected, below).
        cluster_wide = backend == "ray" and workers is None
        self.workers = (os.cpu_count() or 1) if workers is None else max(int(workers), 1)
        self.policy = load_policy(policy, deterministic=deterministic)
        self.env = make_env(env)
        self.env_name = env_name(self.env)
        self.policy.check_spaces(self.env)
        self._wrapper = get_initial_condition_wrapper(self.env)
        self.progress = progress
        self.chunk_size = chunk_size
        self.batch_size = DEFAULT_BATCH_SIZE if batch_size is None else max(int(batch_size), 1)
        spec = None
        if self.workers > 1 or backend != "local":  # other backends always run episodes elsewhere
            spec = EnvSpec(env_id=env) if isinstance(env, str) else env_spec(env)
        self._backend = _make_backend(
            backend, self.policy, self.env, spec, 0 if cluster_wide else self.workers, env, self.batch_size
        )
        self.workers = self._backend.workers

    @property
    def backend(self) -> Backend:
        """The backend running the episodes."""
        return self._backend

    def __enter__(self) -> RolloutEngine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the workers (waiting for the few episodes in flight)."""
        self._backend.close()

    def _chunk_size(self, n: int) -> int:
        if self.chunk_size is not None:
            return max(int(self.chunk_size), 1)
        batch = self.batch_size if self.policy.batched else 1
        if self._backend.workers <= 1:
            return 2 * batch if batch > 1 else 1  # two envs' worth of episodes per slot keeps the batch full
        if batch > 1:  # ~2 chunks per worker at least, at most two batches' worth each
            return int(min(2 * batch, max(1, -(-n // (2 * self._backend.workers)))))
        # ~16 chunks per worker at least, at most 8 episodes per chunk.
        return int(min(8, max(1, n // (16 * self._backend.workers))))

    def _tasks(self, initial_conditions: Any, seeds: Any) -> list[Task]:
        xs = np.asarray(initial_conditions, dtype=np.float64)
        seed_array = np.asarray(seeds)
        d = len(self._wrapper.initial_condition_names)
        if xs.ndim != 2 or xs.shape[1] != d:
            raise ValueError(f"initial_conditions has shape {xs.shape}, expected (n, {d}) for {self.env_name}")
        if seed_array.shape != (len(xs),):
            raise ValueError(
                f"seeds has shape {seed_array.shape}, expected ({len(xs)},): one seed per initial condition"
            )
        if len(xs) and (not np.issubdtype(seed_array.dtype, np.integer) or seed_array.min() < 0):
            raise ValueError(
                "seeds must be non-negative integers; derive them with advgym.engine.episode.episode_seeds(seed, n)"
            )
        space = self._wrapper.initial_condition_space
        bad = ~(np.isfinite(xs) & (xs >= space.low) & (xs <= space.high)).all(axis=1)
        for i in np.flatnonzero(bad)[:1]:
            try:
                self._wrapper.validate_initial_condition(xs[i])
            except ValueError as e:
                raise ValueError(f"initial_conditions[{i}]: {e}") from None
        return [(i, xs[i], int(seed_array[i])) for i in range(len(xs))]

    def _worker_died(self, chunk: list[Task]) -> WorkerError:
        """Close the broken backend; the one-line error for the episodes of ``chunk``."""
        how, hint = getattr(self._backend, "death", lambda: ("", ""))()
        self._backend.close()
        reason = f"a rollout worker process died ({how})" if how else "a rollout worker process died"
        return WorkerError(reason, (chunk[0][0], chunk[-1][0]), f"on {self.env_name}", hint)

    def run(
        self, initial_conditions: Sequence[Any] | np.ndarray, seeds: Iterable[int] | np.ndarray
    ) -> Iterator[EpisodeOutcome]:
        """Yield the outcome of episode ``i`` (from ``initial_conditions[i]`` with ``seeds[i]``) in order of ``i``.

        Breaking out of the loop cancels the episodes not yet started; the few in flight finish.

        Raises:
            ValueError: if the shapes are wrong, a seed is negative or an x lies outside the env's
                initial-condition space (checked before any episode runs).
            WorkerError: if a worker process dies (a ``RuntimeError``).

        """
        tasks = self._tasks(initial_conditions, list(seeds) if not isinstance(seeds, np.ndarray) else seeds)
        size = self._chunk_size(len(tasks))
        chunks = deque(tasks[i : i + size] for i in range(0, len(tasks), size))
        in_flight: deque[tuple[list[Task], Future[list[EpisodeOutcome]]]] = deque()
        failures = 0
        bar = tqdm(total=len(tasks), disable=not self.progress, desc=f"episodes ({self.env_name})", unit="ep")
        try:
            while chunks or in_flight:
                try:
                    while chunks and len(in_flight) < self._backend.max_in_flight:
                        chunk = chunks.popleft()
                        in_flight.append((chunk, self._backend.submit(chunk)))
                except BrokenProcessPool as e:  # the pool broke before this submit: an earlier chunk's worker died
                    raise self._worker_died(in_flight[0][0] if in_flight else chunk) from e
                chunk, future = in_flight.popleft()
                try:
                    outcomes = future.result()
                except BrokenProcessPool as e:
                    raise self._worker_died(chunk) from e
                for outcome in outcomes:
                    failures += outcome.failure
                    bar.update(1)
                    bar.set_postfix(failures=failures, refresh=False)
                    yield outcome
        finally:
            for _, future in in_flight:
                future.cancel()
            bar.close()


def run_episodes(
    policy: Any,
    env: EnvLike,
    initial_conditions: Sequence[Any] | np.ndarray,
    seeds: Iterable[int] | np.ndarray,
    **kwargs: Any,
) -> list[EpisodeOutcome]:
    """Run every episode and return the outcomes in input order; ``kwargs`` go to :class:`RolloutEngine`."""
    with RolloutEngine(policy, env, **kwargs) as engine:
        return list(engine.run(initial_conditions, seeds))
