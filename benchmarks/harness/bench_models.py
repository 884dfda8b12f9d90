"""The small PPO models, the simulator-alone loop and the table rows that the rollout benchmarks share."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3 import PPO

TRAIN_STEPS = {
    "advgym/CartPole-v0": 4096,
    "advgym/Highway-v0": 0,
    "advgym/HumanoidStand-v0": 0,
}  # untrained PPO drives (and crashes) too


def make_model(env_id: str, directory: Path, train_steps: dict[str, int] = TRAIN_STEPS) -> Path:
    """PPO with the default MlpPolicy (64x64), trained briefly so that CartPole episodes are long."""
    model = PPO("MlpPolicy", gym.make(env_id), n_steps=512, batch_size=64, seed=0, device="cpu")
    if train_steps.get(env_id, 0):
        model.learn(train_steps[env_id])
    path = directory / f"{env_id.replace('/', '_')}.zip"
    model.save(path)
    return path


def format_row(row: dict) -> str:
    """One result row as ``key=value`` pairs, floats to 3 significant digits."""
    return "  ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items())


def fixed_action_loop(env: gym.Env, xs: np.ndarray, seeds: np.ndarray, steps: list[int]) -> int:
    """The raw simulator alone: episode i replays ``steps[i]`` steps (the policy's length) of one fixed action."""
    action = env.action_space.sample() * 0  # a fixed action: zeros (Box) or action 0 (Discrete)
    total = 0
    for x, seed, n in zip(xs, seeds, steps, strict=True):
        env.reset(seed=int(seed), options={"initial_condition": x})
        for _ in range(n):
            _, _, terminated, truncated, _ = env.step(action)
            total += 1
            if terminated or truncated:
                env.reset(seed=int(seed), options={"initial_condition": x})
    return total
