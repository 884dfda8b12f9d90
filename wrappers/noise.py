"""Exploration noise whose level θ records: Gaussian on Box actions, ε-random on Discrete ones."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class ExplorationNoise(gym.Wrapper):
    """Perturb the agent's actions with exploration noise of a fixed ``level`` in [0, 1].

    * Box actions: add Gaussian noise with standard deviation ``level`` times half the action range
      (so level 0.4 is the paper's σ = 0.4 on actions scaled to [-1, 1]), then clip to the bounds.
    * Discrete actions: with probability ``level`` replace the action by a uniformly random one.

    Noise is drawn from a generator seeded at ``reset(seed=...)``, so episodes stay reproducible.
    Every step and reset reports ``info["exploration_noise"] = level``.
    """

    def __init__(self, env: gym.Env, level: float) -> None:
        if not isinstance(level, (int, float)) or not 0.0 <= float(level) <= 1.0:
            raise ValueError(f"exploration noise level must be a number in [0, 1], got {level!r}")
        if not isinstance(env.action_space, (spaces.Box, spaces.Discrete)):
            raise TypeError(f"ExplorationNoise supports Box and Discrete actions, got {env.action_space}")
        super().__init__(env)
        self.level = float(level)
        self._rng = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng([seed, 0x5EED])
        obs, info = self.env.reset(seed=seed, options=options)
        info = dict(info)
        info["exploration_noise"] = self.level
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        space = self.env.action_space
        if self.level > 0.0:
            if isinstance(space, spaces.Box):
                half_range = (space.high - space.low) / 2.0
                noisy = np.asarray(action) + self._rng.normal(0.0, self.level, size=space.shape) * half_range
                action = np.clip(noisy, space.low, space.high).astype(space.dtype)
            elif isinstance(space, spaces.Discrete) and self._rng.random() < self.level:
                action = int(space.start + self._rng.integers(space.n))
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["exploration_noise"] = self.level
        return obs, reward, terminated, truncated, info
