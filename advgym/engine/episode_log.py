"""The episode log: every finished episode of an evaluation, so an interrupted one resumes where it stopped.

Every adversary and estimator in advgym is deterministic given its seed: it asks for the same
episodes ``(x, seed)`` in the same order every time. So an evaluation is made resumable by logging
each finished episode and, on a rerun, answering the episodes already in the log from the log:

* :class:`EpisodeLog` — JSON lines, one per finished episode, written as it finishes, so a kill
  loses at most the episode being written (a half-written last line is dropped on the next open).
  Each record carries a ``digest`` chained to the one before it, so a record edited, duplicated,
  moved or removed from the middle is refused on the next open, naming its line.
* :class:`CachedEngine` — wraps a :class:`~advgym.engine.rollout.RolloutEngine`; its ``run(xs, seeds)``
  serves logged episodes from the log and runs only the rest, in input order, logging each. The
  adversaries and estimators take it as their ``engine=``.
* :func:`context_key` — what an outcome depends on besides (x, seed), so one log can be shared.

The fitted AVFs an evaluation reuses are cached apart, by :mod:`advgym.avf.cache`.

Example:
    >>> from advgym.engine.episode_log import EpisodeLog
    >>> log = EpisodeLog("/tmp/advgym-doctest-episodes.jsonl", truncate=True)
    >>> len(log)
    0

"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from advgym.common.hashing import json_sha256
from advgym.common.text import escape_control
from advgym.engine.episode import EpisodeOutcome, WorkerError
from advgym.engine.rollout import RolloutEngine
from advgym.wrappers.config import cut

RunningEstimate = Callable[[np.ndarray], tuple[float, float, float]]
"""``running(failures_so_far) -> (p, ci_low, ci_high)``, shown in a phase's progress bar."""

Key = tuple[str, tuple[float, ...], int]

CHAIN_START = json_sha256("advgym episode log, digest chain v1")[:32]
"""The ``digest`` the first record's is chained to."""


def record_digest(previous: str, entry: dict[str, Any]) -> str:
    """The ``digest`` of a record after one whose digest is ``previous``: SHA-256 of both, as sorted-key JSON.

    It covers every field of the record but ``digest`` itself, and, through ``previous``, every record
    before it in the file: a record edited, duplicated, moved or taken out of the middle breaks the chain at
    its line. It is a checksum anyone can recompute, not a signature: it detects edits and damage, and
    cannot stop someone who rewrites the chain on purpose.
    """
    return json_sha256([previous, {k: v for k, v in entry.items() if k != "digest"}])[:32]


def context_key(policy_sha256: str, env_id: str, env_config: dict[str, Any], deterministic: bool) -> str:
    """Name what an episode's outcome depends on besides (x, seed): the policy file, the env and the action mode."""
    return json_sha256([policy_sha256, env_id, env_config, bool(deterministic)])[:16]


# -- the episode log -------------------------------------------------------------------------------
def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _entry_problem(entry: Any) -> str | None:
    """What is wrong with one parsed line of the log (a field missing or of the wrong type), or None.

    Values are checked, not coerced: ``"failure": "false"`` would count as a failure under ``bool()``.
    """
    if not isinstance(entry, dict):
        return f"a record is a JSON object, got {type(entry).__name__}"
    checks: dict[str, tuple[Any, str]] = {
        "context": (lambda v: isinstance(v, str), "a string"),
        "initial_condition": (lambda v: isinstance(v, list) and v != [] and all(_is_number(c) and math.isfinite(c)
                                                                               for c in v), "a list of finite numbers"),
        "seed": (lambda v: _is_int(v) and v >= 0, "a non-negative integer"),
        "failure": (lambda v: isinstance(v, bool), "true or false"),
        "episode_return": (_is_number, "a number"),
        "length": (lambda v: _is_int(v) and v >= 0, "a non-negative integer"),
    }  # fmt: skip
    for name, (ok, expected) in checks.items():
        if name not in entry:
            return f'the record has no "{name}"'
        if not ok(entry[name]):
            return f'"{name}" must be {expected}, got {cut(json.dumps(entry[name]))}'
    if entry.get("robustness") is not None and not _is_number(entry["robustness"]):  # optional: not every domain's
        return f'"robustness" must be a number, got {cut(json.dumps(entry["robustness"]))}'
    return None


class EpisodeLog:
    """An append-only JSON-lines file of finished episodes, keyed by (context, x, seed).

    Each line: ``{"context", "phase", "episode", "initial_condition", "seed", "failure",
    "episode_return", "length", "digest"}``, and ``"robustness"`` where the domain reports one.
    ``context`` (see :func:`context_key`) makes one log safe to share between policies and envs: an
    episode is only ever answered for the same policy file, env configuration and action mode.
    ``digest`` (:func:`record_digest`) chains each record to the ones before it, in file order (the
    order episodes were appended, whatever the workers): reading a log checks the chain and refuses,
    naming the line, a record that does not follow from those before it. A log written before the
    digests existed is refused as a whole (its records cannot be checked); a new output directory, or
    deleting the file, runs its episodes again.

    Args:
        path: The log file (created with its directory if missing).
        truncate: Start an empty log instead of continuing the one at ``path``.

    """

    def __init__(self, path: str | os.PathLike[str], truncate: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._entries: dict[Key, dict[str, Any]] = {}
        self._last_digest = CHAIN_START
        if truncate or not self.path.exists():
            self.path.write_text("")
        else:
            self._read()
        self._file = open(self.path, "ab", buffering=0)  # held open for appends; see close()

    def _read(self) -> None:
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end < len(data):  # a line cut short by a kill: drop it, so the next append starts a fresh line
            with open(self.path, "r+b") as f:
                f.truncate(end)
        for number, line in enumerate(data[:end].decode("utf-8", errors="replace").splitlines(), start=1):
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(
                    f"{self.path} line {number} is not an episode record ({e}); delete the file to start over"
                ) from None
            problem = _entry_problem(entry) or self._chain_problem(entry)
            if problem is not None:
                raise ValueError(
                    f"{self.path} line {number}: {problem}; the log was changed since advgym wrote it: restore it, "
                    "or delete the file to run its episodes again"
                )
            self._last_digest = entry["digest"]
            self._entries[self._key(entry["context"], entry["initial_condition"], entry["seed"])] = entry

    def _chain_problem(self, entry: dict[str, Any]) -> str | None:
        """What breaks the digest chain at this record (see :func:`record_digest`), or None."""
        if "digest" not in entry:
            if not self._entries:  # the first record: a log from before the digests
                raise ValueError(
                    f"{self.path} was written by an advgym without the digests that make an edited record "
                    "detectable, so its records cannot be checked; evaluate into a new output directory, or delete "
                    "the file to run its episodes again"
                )
            return 'the record has no "digest"'
        if entry["digest"] != record_digest(self._last_digest, entry):
            return (
                "the record does not follow from the lines before it (its digest does not match): it was edited, "
                "duplicated or moved, or a line before it was removed"
            )
        return None

    @staticmethod
    def _key(context: str, initial_condition: Any, seed: Any) -> Key:
        return (str(context), tuple(float(v) for v in initial_condition), int(seed))

    def __len__(self) -> int:
        return len(self._entries)

    def lookup(self, context: str, initial_condition: Any, seed: int) -> EpisodeOutcome | None:
        """Return the logged outcome of episode (x, seed) in ``context`` (index 0), or None."""
        entry = self._entries.get(self._key(context, initial_condition, seed))
        if entry is None:
            return None
        return EpisodeOutcome(
            index=0,
            initial_condition=np.asarray(entry["initial_condition"], dtype=np.float64),
            seed=int(entry["seed"]),
            failure=bool(entry["failure"]),
            episode_return=float(entry["episode_return"]),
            length=int(entry["length"]),
            robustness=None if entry.get("robustness") is None else float(entry["robustness"]),
        )

    def append(self, context: str, phase: str, episode: int, outcome: EpisodeOutcome, initial_condition: Any) -> None:
        """Write one finished episode (``initial_condition`` as requested) to the OS, chained to the record before."""
        entry = {
            "context": context,
            "phase": phase,
            "episode": int(episode),
            "initial_condition": [float(v) for v in initial_condition],
            "seed": int(outcome.seed),
            "failure": bool(outcome.failure),
            "episode_return": float(outcome.episode_return),
            "length": int(outcome.length),
        }
        if outcome.robustness is not None:
            entry["robustness"] = float(outcome.robustness)
        digest = entry["digest"] = record_digest(self._last_digest, entry)
        line = memoryview((json.dumps(entry) + "\n").encode("utf-8"))
        try:  # unbuffered: what the OS refuses (a full disk) fails here, naming the file, and not again at close
            while line:
                line = line[self._file.write(line) or 0 :]
        except OSError as e:
            raise OSError(e.errno, e.strerror, str(self.path)) from e
        self._last_digest = digest
        self._entries[self._key(context, entry["initial_condition"], entry["seed"])] = entry

    def close(self) -> None:
        """Close the file (the log stays readable)."""
        self._file.close()

    def __enter__(self) -> EpisodeLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- the caching engine ----------------------------------------------------------------------------
class _Phase:
    """One named stage of an evaluation (e.g. ``"estimate/avf"``): its outcomes, in order, and its bar."""

    def __init__(
        self, name: str, total: int, running: RunningEstimate | None, progress: bool, status: str = ""
    ) -> None:
        self.name, self.running = name, running
        self.outcomes: list[EpisodeOutcome] = []
        self.failures = 0
        self.resumed = 0
        self._last_postfix = 0.0
        # A phase may name a checkpoint file (select/<name>): its control characters never reach the terminal raw.
        self.bar = tqdm(total=total, desc=escape_control(name), unit="ep", disable=not progress, dynamic_ncols=True,
                        postfix=status)  # fmt: skip

    def add(self, outcome: EpisodeOutcome, resumed: bool) -> None:
        self.outcomes.append(outcome)
        self.failures += bool(outcome.failure)
        self.resumed += resumed
        now = time.monotonic()
        if not self.bar.disable and (now - self._last_postfix > 0.5 or len(self.outcomes) == self.bar.total):
            self._last_postfix = now
            self.bar.set_postfix(self._postfix(), refresh=False)  # drawn by the update
        self.bar.update(1)

    def _postfix(self) -> dict[str, Any]:
        postfix: dict[str, Any] = {"failures": self.failures}
        if self.resumed:
            postfix["from_log"] = self.resumed
        if self.running is not None:
            p, low, high = self.running(np.array([o.failure for o in self.outcomes], dtype=bool))
            postfix["p"] = f"{p:.3g}"
            postfix["ci"] = f"[{low:.3g}, {high:.3g}]"
        return postfix

    def finish(self) -> None:
        """End the bar with the phase's final counts.

        A phase that stopped before its budget (a search at its first failure, an estimate that reached
        its precision) ends full at the episodes it ran, with the budget beside them, not at "7/500".
        """
        if not self.bar.disable:
            postfix = self._postfix()
            if self.bar.n < (self.bar.total or 0):
                postfix["budget"] = self.bar.total
                self.bar.total = self.bar.n
            self.bar.set_postfix(postfix, refresh=False)
        self.bar.close()  # draws the bar once more, as it ends


class CachedEngine:
    """A :class:`~advgym.engine.rollout.RolloutEngine` that answers episodes already in an :class:`EpisodeLog` from it.

    ``run(xs, seeds)`` yields outcomes in input order like the engine does; the episodes the log
    lacks run on the engine (in blocks, so workers stay busy) and are logged as they finish.
    Episodes are grouped into phases (:meth:`phase`), each with its own progress bar and ordered
    record of outcomes, from the log or fresh, in :attr:`records`.

    Args:
        engine: The running engine (not closed here).
        log: Where finished episodes are looked up and appended.
        context: :func:`context_key` of the engine's policy, env and action mode.
        progress: Show a progress bar per phase.

    """

    def __init__(self, engine: RolloutEngine, log: EpisodeLog, context: str, progress: bool = True) -> None:
        self.engine, self.log, self.context, self.progress = engine, log, context, progress
        self.records: dict[str, list[EpisodeOutcome]] = {}
        self.resumed_episodes = 0
        self.new_episodes = 0
        self._phase: _Phase | None = None

    @property
    def env(self) -> Any:
        """The engine's env (its InitialConditionWrapper gives P_X)."""
        return self.engine.env

    @property
    def workers(self) -> int:
        """The engine's worker count."""
        return self.engine.workers

    @contextlib.contextmanager
    def phase(self, name: str, total: int, running: RunningEstimate | None = None) -> Iterator[_Phase]:
        """Group the episodes run inside the ``with`` block under ``name`` (``total`` sizes the bar)."""
        # The first phase starts the worker processes (each imports torch and loads the policy: seconds).
        pids = getattr(self.engine.backend, "worker_pids", None)
        starting = self.engine.workers > 1 and callable(pids) and not pids()
        status = f"starting {self.engine.workers} worker processes" if starting else ""
        current = _Phase(name, total, running, self.progress, status)
        self._phase = current
        try:
            yield current
        except BaseException:
            current.bar.close()  # interrupted: the bar stays where the phase stopped
            raise
        else:
            current.finish()
        finally:
            self.records[name] = current.outcomes
            self._phase = None

    def run(self, initial_conditions: Any, seeds: Any) -> Iterator[EpisodeOutcome]:
        """Yield the outcome of episode ``i`` (x = ``initial_conditions[i]``, ``seeds[i]``) in order of ``i``."""
        xs = np.asarray(initial_conditions, dtype=np.float64)
        seed_array = np.asarray(list(seeds) if not isinstance(seeds, np.ndarray) else seeds)
        if xs.ndim != 2 or seed_array.shape != (len(xs),):
            raise ValueError(f"need initial_conditions (n, d) and n seeds, got {xs.shape} and {seed_array.shape}")
        i = 0
        while i < len(xs):
            cached = self.log.lookup(self.context, xs[i], int(seed_array[i]))
            if cached is not None:
                self.resumed_episodes += 1
                yield self._emit(replace(cached, index=i, initial_condition=xs[i]), True)
                i += 1
                continue
            j = i + 1  # a block of episodes the log lacks
            while j < len(xs) and self.log.lookup(self.context, xs[j], int(seed_array[j])) is None:
                j += 1
            block = self.engine.run(xs[i:j], seed_array[i:j])
            # The block's episode t is the phase's episode number `first + t` (as in the log's "episode").
            first = len(self._phase.outcomes) + 1 if self._phase is not None else i + 1
            try:
                for outcome in block:
                    k = i + outcome.index
                    phase = self._phase.name if self._phase is not None else ""
                    episode = len(self._phase.outcomes) + 1 if self._phase is not None else k + 1
                    self.log.append(self.context, phase, episode, outcome, xs[k])
                    self.new_episodes += 1
                    yield self._emit(
                        replace(outcome, index=k, initial_condition=xs[k]),
                        False,
                    )
            except WorkerError as e:
                if e.episodes is None:
                    raise
                where = f"of {self._phase.name}" if self._phase is not None else "of this run"
                lost = (first + e.episodes[0], first + e.episodes[1])
                raise WorkerError(e.reason, lost, where, e.hint) from e
            finally:
                close = getattr(block, "close", None)
                if close is not None:
                    close()  # stopping early cancels the episodes not yet started
            i = j

    def _emit(self, outcome: EpisodeOutcome, resumed: bool) -> EpisodeOutcome:
        if self._phase is not None:
            self._phase.add(outcome, resumed)
        return outcome
