"""A small env of your own, and the advgym domain that evaluates policies trained on it.

``DriftEnv`` is an ordinary Gymnasium env: a cart on a 2 m track drifts from a random start and
must be stopped before it runs off either end. ``DriftDomain`` adds what advgym needs: the initial
condition x, its distribution P_X (the env's own reset distribution) and the failure flag.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from advgym.wrappers import InitialConditionWrapper, register_domain
from gymnasium import spaces


class DriftEnv(gym.Env):
    """A cart at position p in [-1, 1] m with velocity v; push left, coast or push right (±1 m/s²).

    Reset: p ~ U[-0.8, 0.8] m, v ~ U[-1, 1] m/s. Each step of 0.05 s adds N(0, 0.02) m/s of
    gusts. Reward 1 per step on the track; the episode ends when |p| > 1 (off the track) or
    after 100 steps.
    """

    def __init__(self, gust: float = 0.02) -> None:
        self.gust = gust
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Discrete(3)
        self.state = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.state = self.np_random.uniform([-0.8, -1.0], [0.8, 1.0])
        return self.state.astype(np.float32), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        p, v = self.state
        v += 0.05 * (int(action) - 1) + self.np_random.normal(0.0, self.gust)
        p += 0.05 * v
        self.state = np.array([p, v])
        off_track = bool(abs(p) > 1.0)
        return self.state.astype(np.float32), 0.0 if off_track else 1.0, off_track, False, {}


class DriftDomain(InitialConditionWrapper):
    """``DriftEnv`` whose episodes start at x = (position, velocity); failure: it runs off the track."""

    def __init__(self, gust: float = 0.02, horizon: int = 100) -> None:
        super().__init__(gym.wrappers.TimeLimit(DriftEnv(gust=gust), max_episode_steps=horizon))
        self.gust, self.horizon = gust, horizon
        self.initial_condition_names = ("position", "velocity")
        self.initial_condition_units = ("m", "m/s")
        self.initial_condition_space = spaces.Box(np.array([-0.8, -1.0]), np.array([0.8, 1.0]), dtype=np.float64)

    def config(self) -> dict[str, Any]:
        return {"gust": self.gust, "horizon": self.horizon}

    def sample_initial_conditions(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform([-0.8, -1.0], [0.8, 1.0], size=(n, 2))  # what DriftEnv.reset draws

    def _reset_to(self, initial_condition: np.ndarray, seed: int | None) -> tuple[Any, dict]:
        _, info = self.env.reset(seed=seed)  # seeds the gusts
        self.env.unwrapped.state = initial_condition.copy()
        return initial_condition.astype(np.float32), info

    def _is_failure(self, obs: Any, terminated: bool, truncated: bool, info: dict) -> bool:
        return terminated  # off the track; reaching the time limit is a success


gym.register("Drift-v0", entry_point=DriftEnv, max_episode_steps=100)
register_domain("Drift-v0", DriftDomain)
