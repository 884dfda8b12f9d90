"""Train PPO on your own env, with plain SB3: ``python train_drift.py drift.zip [steps]``."""

import sys

import drift_env  # noqa: F401  (registers Drift-v0 and its domain)
import gymnasium as gym
import torch
from stable_baselines3 import PPO

if __name__ == "__main__":
    out, steps = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 20_000
    torch.set_num_threads(1)
    model = PPO("MlpPolicy", gym.make("Drift-v0"), seed=0, device="cpu")
    model.learn(steps)
    model.save(out)
