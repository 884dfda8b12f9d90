"""Run the rollout engine's episodes on a Ray cluster: the same outcomes, on as many machines as you have.

``RolloutEngine(..., backend="ray")`` (and so every adversary, estimator and
:func:`~advgym.estimation.selection.select_most_reliable` given such an engine or ``backend="ray"``) sends its
chunks of episodes to a pool of Ray actors instead of local processes. Each actor builds the env and
loads the policy once, runs with one torch thread, and runs the chunks it is given; the engine still
orders the outcomes by episode index, so results are identical to ``backend="local"`` for the same
``(x, seed)`` list, whatever the number of workers or machines.

A worker that dies (its process crashes, its node goes away, ``ray.kill`` is called on it) loses only
the chunks it was running: each of them is re-run whole on a fresh actor, and its outcomes are taken
from that run alone. No outcome is lost or counted twice, by construction: a chunk's outcomes reach
the engine only through the chunk's one future, which is resolved once, with the list returned by
one successful attempt (a dead actor's attempt returns nothing, not a partial list), and the engine
yields each chunk's outcomes once, in index order.

Running on an existing Ray cluster:

1. Install the same advgym (``pip install 'advgym[ray]'``, same versions of torch, SB3, gymnasium
   and the simulators) on every node; the actors import ``advgym``, which registers the
   ``advgym/*`` env ids in each worker process. A custom env must be importable on every node too
   (pass a module-level factory, or register its id in a module the actors import).
2. Start the cluster: ``ray start --head`` on one machine, then
   ``ray start --address=HEAD_IP:6379`` on each of the others.
3. On the head node, run the evaluation with ``--backend ray --ray-address auto`` (or in Python
   ``init_ray("auto")`` before building the engine, or set ``RAY_ADDRESS``), with ``--workers``
   set to the number of CPUs to use across the cluster (one actor per CPU). A policy given as a
   ``.zip`` path is read on the driver and shipped to the actors, so it need not exist on the
   other nodes.

Without an address, :func:`init_ray` starts a private local Ray instance with ``workers`` CPUs.
Ray runs its workers 15 nice levels below the driver; on a machine busy with other work, start the
driver with ``RAY_worker_niceness=0`` in the environment to run them at its own priority.

Example:
    >>> from advgym.engine.rollout import RolloutEngine
    >>> from advgym.engine.episode import episode_seeds
    >>> with RolloutEngine("ppo.zip", "advgym/CartPole-v0", workers=8, backend="ray") as engine:  # doctest: +SKIP
    ...     outcomes = list(engine.run(xs, episode_seeds(0, len(xs))))

"""

from __future__ import annotations

import copy
import os
import queue
import threading
import warnings
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from advgym.engine.envs import EnvSpec
from advgym.engine.episode import EpisodeOutcome, Task, WorkerError, one_torch_thread, run_episode
from advgym.engine.policies import Policy

INSTALL_HINT = "install it with pip install 'advgym[ray]', or use backend='local'"


def _import_ray() -> Any:
    """Import Ray, or raise a one-line ImportError saying how to install it."""
    try:
        import ray
    except ImportError as e:
        raise ImportError(f"backend='ray' needs Ray, which cannot be imported ({e}); {INSTALL_HINT}") from None
    return ray


def init_ray(address: str | None = None, workers: int | None = None) -> int:
    """Connect to the Ray cluster at ``address``, or start a local Ray instance; do nothing if connected.

    Args:
        address: ``"auto"`` (the cluster started on this machine with ``ray start --head``),
            ``"HOST:6379"``, or ``"ray://HOST:10001"`` (Ray Client). Default: the ``RAY_ADDRESS``
            environment variable if set, else a new private local instance (also when a cluster runs
            on this machine: connect to that one with ``"auto"``).
        workers: CPUs of the local instance (default: all); ignored when connecting to a cluster.

    Returns:
        The number of CPUs in the cluster Ray is connected to.

    Raises:
        ImportError: if Ray is not installed.
        WorkerError: if a local instance did not start, twice (its raylet missed the start-up deadline).

    """
    ray = _import_ray()
    if not ray.is_initialized():
        address = address or os.environ.get("RAY_ADDRESS") or None
        if address is not None:
            ray.init(address=address)
        else:
            _start_local_ray(ray, workers)
    return int(ray.cluster_resources().get("CPU", 0))


LOCAL_START_ATTEMPTS = 2
"""Tries to start a local Ray instance: its raylet can miss its start-up deadline on a busy machine."""


def _start_local_ray(ray: Any, workers: int | None) -> None:
    """Start a private local Ray instance, once more if the first attempt fails; a ``WorkerError`` if both do."""
    for attempt in range(1, LOCAL_START_ATTEMPTS + 1):
        try:
            # "local": a new private instance, even if a cluster runs on this machine (that one is "auto").
            ray.init(address="local", num_cpus=workers, include_dashboard=False)
            return
        except (TypeError, ValueError):  # our own arguments: not a start-up failure
            raise
        except Exception as e:  # e.g. "The current node timed out during startup" under load
            problem = " ".join(str(e).split()) or type(e).__name__
            try:
                ray.shutdown()  # what the failed attempt started
            except Exception:
                pass
            if attempt == LOCAL_START_ATTEMPTS:
                raise WorkerError(
                    f"Ray could not start a local instance ({attempt} attempts; last: {problem})",
                    hint="the machine may be too busy: start one with `ray start --head` and pass --ray-address "
                    "auto (ray_address='auto'), or use --backend local",
                ) from e
            warnings.warn(f"Ray did not start ({problem}); trying once more", RuntimeWarning, stacklevel=3)


def portable_policy(policy: Policy) -> Policy:
    """Return ``policy`` such that it loads on any node: a model read from a file travels as the file's bytes."""
    if policy._path is None:  # a callable (pickled by value) or an in-memory model (pickled as its bytes)
        return policy
    portable = copy.copy(policy)
    portable._model_bytes = Path(policy._path).read_bytes()
    portable._algorithm = type(policy.model)
    portable._path = None
    portable._model = None
    return portable


class RolloutActor:
    """A Ray actor holding one env and one policy, running chunks of episodes (as the local workers do)."""

    def __init__(self, policy: Policy, spec: EnvSpec) -> None:
        import advgym  # noqa: F401  (registers the advgym/* ids in this worker process)

        _ = policy.model  # load the model once per actor (None for a plain callable)
        self._policy = policy
        self._env = spec.make()
        one_torch_thread()

    def run(self, tasks: list[Task]) -> list[EpisodeOutcome]:
        """Run the episodes ``(index, x, seed)`` in ``tasks`` and return their outcomes in that order."""
        one_torch_thread()  # again: a callable policy may import torch in its first episode
        return [run_episode(self._policy, self._env, x, s, i) for i, x, s in tasks]

    def pid(self) -> int:
        """Return the actor's process id (for tests and diagnostics)."""
        return os.getpid()


@dataclass
class _Chunk:
    tasks: list[Task]
    future: Future[list[EpisodeOutcome]]
    attempts: int = 0
    """Attempts started so far (one per actor it was sent to)."""


@dataclass
class _Slot:
    actor: Any
    generation: int = 0
    """Incremented each time the slot's actor is replaced, so a death is handled once."""
    running: int = 0


class RayBackend:
    """The rollout engine's Ray backend: a pool of ``workers`` :class:`RolloutActor` s (one CPU each).

    Chunks go to the actor with the fewest chunks queued (at most ``chunks_per_actor``, so an actor
    never waits for work); the rest wait here. A dispatcher thread owns all the state: :meth:`submit`
    and finished Ray calls only put events on its queue. A chunk whose actor dies is re-run whole on a
    fresh actor that replaces the dead one, up to ``max_attempts`` times; then its future fails with a
    ``RuntimeError`` (a chunk that kills every actor it touches is a bug to report, not to retry).

    Args:
        policy: The policy, as :class:`~advgym.engine.rollout.RolloutEngine` holds it.
        spec: How each actor builds its env.
        workers: Actors to start (each reserves one CPU of the cluster); 0: one per CPU of the cluster.
        address: The cluster to connect to if Ray is not yet initialised (see :func:`init_ray`).
        max_attempts: Attempts per chunk before giving up on it.
        chunks_per_actor: Chunks queued on an actor at once (2: the next one is there when one ends).

    """

    def __init__(
        self,
        policy: Policy,
        spec: EnvSpec,
        workers: int,
        *,
        address: str | None = None,
        max_attempts: int = 3,
        chunks_per_actor: int = 2,
    ) -> None:
        self._ray = _import_ray()
        if max_attempts < 1 or chunks_per_actor < 1:
            raise ValueError(
                f"need max_attempts >= 1 and chunks_per_actor >= 1, got {max_attempts}, {chunks_per_actor}"
            )
        self.max_attempts = max_attempts
        self.chunks_per_actor = chunks_per_actor
        cpus = init_ray(address, workers if workers > 0 else None)
        self.workers = int(workers) if workers > 0 else max(cpus, 1)  # 0: one actor per CPU of the cluster
        if cpus < self.workers:  # more actors would wait for a CPU, and the chunks sent to them with them
            warnings.warn(
                f"the Ray cluster has {cpus} CPUs but workers={self.workers}: starting {max(cpus, 1)} actors",
                stacklevel=2,
            )
            self.workers = max(cpus, 1)
        self.max_in_flight = chunks_per_actor * self.workers
        try:
            self._policy_ref = self._ray.put(portable_policy(policy))
        except Exception as e:
            raise ValueError(
                f"policy {policy!r} cannot be sent to Ray workers ({e}); pass an SB3 model/zip or a picklable callable"
            ) from e
        self._spec_ref = self._ray.put(spec)
        self._actor_class = self._ray.remote(num_cpus=1)(RolloutActor)
        self._events: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._slots: list[_Slot] = []
        self._pending: deque[_Chunk] = deque()
        self._running: dict[Any, tuple[_Slot, int, _Chunk]] = {}  # ObjectRef -> (slot, generation, chunk)
        self.restarts = 0
        """Actors replaced so far (after a death)."""

    # -- the engine's interface -----------------------------------------------------------------
    def submit(self, tasks: list[Task]) -> Future[list[EpisodeOutcome]]:
        """Queue a chunk of episodes; the future gives their outcomes in the order of ``tasks``."""
        future: Future[list[EpisodeOutcome]] = Future()
        if self._thread is None:
            self._start()
        self._events.put(("submit", _Chunk(list(tasks), future)))
        return future

    def close(self) -> None:
        """Stop the dispatcher and kill the actors; chunks not finished are cancelled (or fail, if running)."""
        if self._thread is None:
            return
        self._events.put(("close", None))
        self._thread.join()
        self._thread = None

    def actors(self) -> list[Any]:
        """Return the handles of the current actors (empty before the first run and after close)."""
        return [slot.actor for slot in self._slots]

    # -- the dispatcher thread ------------------------------------------------------------------
    def _start(self) -> None:
        self._slots = [_Slot(self._new_actor()) for _ in range(self.workers)]
        self._thread = threading.Thread(target=self._dispatch_loop, name="advgym-ray-dispatcher", daemon=True)
        self._thread.start()

    def _new_actor(self) -> Any:
        return self._actor_class.remote(self._policy_ref, self._spec_ref)

    def _dispatch_loop(self) -> None:
        while True:
            kind, item = self._events.get()
            if kind == "submit":
                self._pending.append(item)
            elif kind == "done":
                self._finish(item)
            else:
                self._shutdown()
                return
            self._dispatch()

    def _dispatch(self) -> None:
        while self._pending:
            slot = min(self._slots, key=lambda s: s.running)
            if slot.running >= self.chunks_per_actor:
                return
            chunk = self._pending.popleft()
            if chunk.attempts == 0 and not chunk.future.set_running_or_notify_cancel():
                continue  # cancelled by the engine (it stopped early) before it started
            chunk.attempts += 1
            ref = slot.actor.run.remote(chunk.tasks)
            slot.running += 1
            self._running[ref] = (slot, slot.generation, chunk)
            ref.future().add_done_callback(lambda _, ref=ref: self._events.put(("done", ref)))

    def _finish(self, ref: Any) -> None:
        entry = self._running.pop(ref, None)
        if entry is None:  # already failed by close
            return
        slot, generation, chunk = entry
        if generation == slot.generation:
            slot.running -= 1
        try:
            outcomes = self._ray.get(ref)
        except (self._ray.exceptions.RayActorError, self._ray.exceptions.ObjectLostError) as e:
            if isinstance(e, self._ray.exceptions.RayActorError):
                self._replace(slot, generation)
            if chunk.attempts < self.max_attempts:
                self._pending.appendleft(chunk)  # re-run whole; the dead attempt returned nothing
                return
            first, last = chunk.tasks[0][0], chunk.tasks[-1][0]
            error = WorkerError(
                f"Ray workers died {chunk.attempts} times (crash, out of memory, a failing env/policy set-up or a "
                "lost node)",
                (first, last),
                hint="run with backend='local', workers=1 (--backend local --workers 1) to see any error in the main "
                "process",
            )
            error.__cause__ = e
            chunk.future.set_exception(error)
            return
        except self._ray.exceptions.RayTaskError as e:  # the env or policy raised: the user's error, as is
            chunk.future.set_exception(e.as_instanceof_cause())
            return
        except Exception as e:
            chunk.future.set_exception(e)
            return
        assert [o.index for o in outcomes] == [t[0] for t in chunk.tasks], "actor returned other episodes"
        chunk.future.set_result(outcomes)

    def _replace(self, slot: _Slot, generation: int) -> None:
        """Replace the slot's actor if it is still the one that died (its other chunks fail alike)."""
        if generation != slot.generation:
            return
        self._ray.kill(slot.actor, no_restart=True)
        slot.actor = self._new_actor()
        slot.generation += 1
        slot.running = 0
        self.restarts += 1

    def _shutdown(self) -> None:
        for chunk in self._pending:
            if not chunk.future.cancel():
                chunk.future.set_exception(RuntimeError("the Ray backend was closed before these episodes ran"))
        for _, _, chunk in self._running.values():
            if not chunk.future.done():
                chunk.future.set_exception(RuntimeError("the Ray backend was closed while these episodes ran"))
        for slot in self._slots:
            self._ray.kill(slot.actor, no_restart=True)
        self._pending.clear()
        self._running.clear()
        self._slots = []
