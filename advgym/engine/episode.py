"""One episode at an exact initial condition and seed: what runs it, what it gives, how seeds are derived.

This is the unit every rollout backend runs (:mod:`advgym.engine.rollout` in local processes,
:mod:`advgym.engine.ray_backend` on a cluster), so it depends on neither: a backend imports this module,
and :mod:`advgym.engine.rollout`, the public home of these names, re-exports them.

Example:
    >>> import advgym
    >>> from advgym.engine.envs import make_env
    >>> balance = lambda obs: int(obs[2] + 0.5 * obs[3] > 0)
    >>> outcome = run_episode(balance, make_env("advgym/CartPole-v0"), [0.0, 0.6, 0.06, 0.6], seed=1)
    >>> outcome.failure, outcome.length
    (True, 91)

"""

from __future__ import annotations

import sys
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from advgym.engine.policies import Policy

__all__ = ["EpisodeOutcome", "Task", "WorkerError", "episode_seeds", "one_torch_thread", "run_episode", "run_tasks"]

Task = tuple[int, np.ndarray, int]
"""One episode to run: ``(index, initial_condition, seed)``."""


class WorkerError(RuntimeError):
    """The processes running the episodes died or could not start: not an error of the policy or env.

    A worker killed (out of memory, by hand) or crashed, a Ray node lost, a Ray instance that did
    not start. Episodes that finished before it are kept (an evaluation's episode log has them), so
    running the same evaluation again resumes.

    Attributes:
        reason: What happened, e.g. ``"a rollout worker process died (killed by SIGKILL: ...)"``.
        episodes: ``(first, last)``: the episodes being run when it happened, if known.
        where: What ``episodes`` number, e.g. ``"on advgym/CartPole-v0"`` (indexes of the request).
        hint: What to do about it, or ``""``.

    """

    def __init__(self, reason: str, episodes: tuple[int, int] | None = None, where: str = "", hint: str = "") -> None:
        self.reason, self.episodes, self.where, self.hint = reason, episodes, where, hint
        span = "" if episodes is None else f" while running episodes {episodes[0]}..{episodes[1]}"
        super().__init__(f"{reason}{span}{' ' + where if where else ''}{'; ' + hint if hint else ''}")


@dataclass(frozen=True)
class EpisodeOutcome:
    """What one episode gave: its index in the request, its x and seed, C, return, length and robustness.

    ``robustness`` is the least ``info["robustness"]`` over the episode's reset and steps: how close
    it came to failing (≤ 0 at a failure, larger = farther); None where the domain reports none.
    """

    index: int
    initial_condition: np.ndarray = field(hash=False)
    seed: int
    failure: bool
    episode_return: float
    length: int
    robustness: float | None = None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, EpisodeOutcome):
            return NotImplemented
        return (self.index, self.seed, self.failure, self.episode_return, self.length, self.robustness) == (
            other.index,
            other.seed,
            other.failure,
            other.episode_return,
            other.length,
            other.robustness,
        ) and np.array_equal(self.initial_condition, other.initial_condition)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (x as a list of floats); ``robustness`` only when the episode has one."""
        out = {
            "index": int(self.index),
            "initial_condition": [float(v) for v in self.initial_condition],
            "seed": int(self.seed),
            "failure": bool(self.failure),
            "episode_return": float(self.episode_return),
            "length": int(self.length),
        }
        if self.robustness is not None:
            out["robustness"] = float(self.robustness)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EpisodeOutcome:
        """Inverse of :meth:`to_dict`."""
        return cls(
            index=int(d["index"]),
            initial_condition=np.asarray(d["initial_condition"], dtype=np.float64),
            seed=int(d["seed"]),
            failure=bool(d["failure"]),
            episode_return=float(d["episode_return"]),
            length=int(d["length"]),
            robustness=None if d.get("robustness") is None else float(d["robustness"]),
        )


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def episode_seeds(seed: int, n: int, start: int = 0) -> np.ndarray:
    """Per-episode seeds for episodes ``start .. start + n - 1``, derived from the master ``seed``.

    Episode ``i``'s seed depends only on ``(seed, i)``, not on ``n`` or ``start``, so asking for more
    episodes later extends the same sequence, at a cost independent of ``start``. The seed is the
    SplitMix64 output (Steele, Lea & Flood, 2014) for counter ``i`` under a key drawn from
    ``np.random.SeedSequence(seed)``, truncated to 32 bits (what every simulator's seeding takes),
    returned as ``int64``.

    Example:
        >>> episode_seeds(0, 3).tolist() == episode_seeds(0, 2).tolist() + episode_seeds(0, 1, start=2).tolist()
        True

    """
    if n < 0 or start < 0:
        raise ValueError(f"need n >= 0 and start >= 0, got n={n}, start={start}")
    key = np.random.SeedSequence(seed).generate_state(1, dtype=np.uint64)[0]
    with np.errstate(over="ignore"):
        z = key + (np.arange(start, start + n, dtype=np.uint64) + np.uint64(1)) * _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _MIX1
        z = (z ^ (z >> np.uint64(27))) * _MIX2
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(32)).astype(np.int64)


class _Tally:
    """The running C, return, length and robustness of one episode, from its reset info and each step."""

    def __init__(self, index: int, seed: int, info: dict[str, Any]) -> None:
        self.index, self.seed = int(index), int(seed)
        self.failure = bool(info.get("failure", False))
        self.robustness = info.get("robustness")
        self.episode_return = 0.0
        self.length = 0
        self.info = info

    def step(self, reward: Any, terminated: Any, truncated: Any, info: dict[str, Any]) -> bool:
        """Add one step; whether the episode is over."""
        self.episode_return += float(reward)
        self.length += 1
        self.failure = self.failure or bool(info.get("failure", False))
        if info.get("robustness") is not None:
            step_margin = float(info["robustness"])
            self.robustness = step_margin if self.robustness is None else min(float(self.robustness), step_margin)
        self.info = info
        return bool(terminated or truncated)

    def outcome(self) -> EpisodeOutcome:
        return EpisodeOutcome(
            index=self.index,
            initial_condition=np.array(self.info["initial_condition"], dtype=np.float64),
            seed=self.seed,
            failure=self.failure,
            episode_return=self.episode_return,
            length=self.length,
            robustness=None if self.robustness is None else float(self.robustness),
        )


def _start(policy: Policy | Any, env: gym.Env, task: Task) -> tuple[Any, _Tally]:
    index, initial_condition, seed = task
    obs, info = env.reset(seed=int(seed), options={"initial_condition": initial_condition})
    if isinstance(policy, Policy):
        policy.reset(int(seed))
    return obs, _Tally(index, seed, info)


def run_episode(
    policy: Policy | Any, env: gym.Env, initial_condition: Any, seed: int, index: int = 0
) -> EpisodeOutcome:
    """Run one episode of ``policy`` in ``env`` from exactly ``initial_condition`` with ``seed``.

    C is True if any step reported ``info["failure"]``; the robustness is the least
    ``info["robustness"]`` reported at the reset and the steps (None if none was).
    """
    obs, tally = _start(policy, env, (index, initial_condition, seed))
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        done = tally.step(reward, terminated, truncated, info)
    return tally.outcome()


def run_tasks(policy: Policy | Any, envs: Sequence[gym.Env], tasks: Sequence[Task]) -> list[EpisodeOutcome]:
    """Run ``tasks`` side by side in ``envs``, one batched forward pass per step; outcomes in the order of ``tasks``.

    Each env runs one episode at a time; when one ends, the next task starts in it. Every episode is the
    one :func:`run_episode` gives for its ``(x, seed)``: each env is reset with the episode's seed, and
    :meth:`Policy.act_batch` gives each row the action ``policy(obs)`` gives it (on any machine; see
    :mod:`advgym.engine.forward`). A policy that cannot batch (:attr:`Policy.batched` false) or a single
    env runs the tasks one after another in ``envs[0]``.
    """
    if len(envs) <= 1 or not (isinstance(policy, Policy) and policy.batched):
        return [run_episode(policy, envs[0], x, s, i) for i, x, s in tasks]
    queue = deque(tasks)
    outcomes: dict[int, EpisodeOutcome] = {}
    running: dict[int, tuple[Any, _Tally]] = {}  # env slot -> (its observation, its episode's tally)
    for slot in range(min(len(envs), len(queue))):
        running[slot] = _start(policy, envs[slot], queue.popleft())
    while running:
        slots = sorted(running)
        actions = policy.act_batch([running[slot][0] for slot in slots])
        for slot, action in zip(slots, actions, strict=True):
            tally = running[slot][1]
            obs, reward, terminated, truncated, info = envs[slot].step(action)
            if tally.step(reward, terminated, truncated, info):
                outcomes[tally.index] = tally.outcome()
                del running[slot]
                if queue:
                    running[slot] = _start(policy, envs[slot], queue.popleft())
            else:
                running[slot] = (obs, tally)
    return [outcomes[int(i)] for i, _, _ in tasks]


def one_torch_thread() -> int | None:
    """Set torch to one thread, if torch is in use, and return the previous count (None without torch).

    Every backend runs episodes with one torch thread, so results do not depend on where they ran;
    importing torch only to set this would cost seconds, so a process without torch is left alone.
    """
    torch = sys.modules.get("torch")
    if torch is None:
        return None
    previous = int(torch.get_num_threads())
    if previous != 1:
        torch.set_num_threads(1)
    return previous
