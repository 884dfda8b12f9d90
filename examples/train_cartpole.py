"""Train PPO on advgym/CartPole-v0, recording (x, θ, C) of every training episode with AVFDataCallback.

Writes a run directory: ``model.zip`` (the final agent), ``checkpoints/`` (tagged with their training
progress, for model selection), ``dataset/`` (the training-time FailureDataset) and ``tb/``
(TensorBoard: ``tensorboard --logdir runs/cartpole/tb`` shows the ``advgym/*`` scalars).

    python examples/train_cartpole.py --run-dir runs/cartpole --seed 0

Hyperparameters are rl-zoo's for CartPole-v1. ≈ 1–2 minutes on one core.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from _common import new_run_dir, run, save_config
from stable_baselines3 import PPO

from advgym import AVFDataCallback, make_training_env


@dataclass
class Config:
    """Train a CartPole agent with PPO and record its training-time failures."""

    run_dir: str = field(default="runs/cartpole", metadata={"help": "output run directory"})
    total_timesteps: int = field(default=100_000, metadata={"help": "environment steps in total"})
    n_envs: int = field(default=8, metadata={"help": "sub-envs, exploration noise spread from 0 to max-noise"})
    max_noise: float = field(default=0.4, metadata={"help": "largest sub-env exploration noise (ε)"})
    seed: int = field(default=0, metadata={"help": "seed of envs, noise and PPO"})
    checkpoint_freq: int = field(default=20_000, metadata={"help": "timesteps between tagged checkpoints"})


def main(config: Config) -> Path:
    torch.set_num_threads(1)
    run_dir = Path(config.run_dir)
    new_run_dir(run_dir)
    save_config(config, run_dir)
    levels = [config.max_noise * i / max(config.n_envs - 1, 1) for i in range(config.n_envs)]
    env = make_training_env("advgym/CartPole-v0", n_envs=config.n_envs, noise_levels=levels, seed=config.seed)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=32,
        batch_size=256,
        gae_lambda=0.8,
        gamma=0.98,
        n_epochs=20,
        ent_coef=0.0,
        learning_rate=lambda progress_remaining: 1e-3 * progress_remaining,
        clip_range=lambda progress_remaining: 0.2 * progress_remaining,
        tensorboard_log=str(run_dir / "tb"),
        seed=config.seed,
        device="cpu",
    )
    callback = AVFDataCallback(run_dir, checkpoint_freq=config.checkpoint_freq)
    try:
        model.learn(config.total_timesteps, callback=callback)
    finally:
        callback.flush()  # keep what was recorded, even on Ctrl-C
    model.save(run_dir / "model.zip")
    print(f"done: {callback.episodes} episodes, {callback.failures} failures recorded in {run_dir}")
    return run_dir


if __name__ == "__main__":
    run(main, Config)
