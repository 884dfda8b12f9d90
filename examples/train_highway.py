"""Train PPO (or DQN) on advgym/Highway-v0, recording (x, θ, C) of every training episode with AVFDataCallback.

Writes a run directory: ``model.zip`` (the final agent), ``checkpoints/`` (tagged with their training
progress), ``dataset/`` (the training-time FailureDataset) and ``tb/`` (TensorBoard).

    python examples/train_highway.py --run-dir runs/highway --seed 0

PPO trains at ≈ 220 steps/s here (TensorBoard ``time/fps``, 4 envs; highway-env itself is the
bottleneck), so the committed 80k-step run takes 6–7 minutes on a quiet machine; the
hyperparameters (n_steps 512 per update, lr 5e-4, γ 0.8) are the ones that learn highway-fast quickly.

``--algo dqn`` trains DQN with highway-env's own recipe (its ``scripts/sb3_highway_dqn.py``: net
[256, 256], lr 5e-4, buffer 15k, batch 32, γ 0.8, target update every 50 steps, learning from step
200), one gradient step per vectorised step (so per ``n_envs`` env steps); its ε-greedy exploration
comes on top of each sub-env's noise. No ``--continue-training`` for DQN (its replay buffer is not kept).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from _common import json_option, new_run_dir, run, save_config
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.utils import LinearSchedule

from advgym import AVFDataCallback, make_training_env


@dataclass
class Config:
    """Train a highway driving agent with PPO and record its training-time crashes."""

    run_dir: str = field(default="runs/highway", metadata={"help": "output run directory"})
    total_timesteps: int = field(default=40_000, metadata={"help": "environment steps (policy decisions) in total"})
    n_envs: int = field(default=4, metadata={"help": "sub-envs, exploration noise spread from 0 to max-noise"})
    max_noise: float = field(default=0.4, metadata={"help": "largest sub-env exploration noise (ε)"})
    seed: int = field(default=0, metadata={"help": "seed of envs, noise and PPO"})
    checkpoint_freq: int = field(default=5_000, metadata={"help": "timesteps between tagged checkpoints"})
    anneal_lr: bool = field(default=True, metadata={"help": "decay the learning rate linearly to 0 over the run"})
    gamma: float = field(default=0.8, metadata={"help": "PPO discount (0.8: about 5 s of look-ahead at 1 Hz)"})
    env_config: str = field(
        default="{}", metadata={"help": "JSON domain configuration, e.g. '{\"collision_reward\": -5}'"}
    )
    algo: str = field(default="ppo", metadata={"help": "ppo, or dqn (highway-env's own recipe)"})
    continue_training: bool = field(
        default=False, metadata={"help": "continue from <run-dir>/model.zip, appending to its dataset"}
    )


def main(config: Config) -> Path:
    torch.set_num_threads(1)
    if config.algo not in ("ppo", "dqn"):
        raise ValueError(f"--algo must be ppo or dqn, got {config.algo!r}")
    if config.algo == "dqn" and config.continue_training:
        raise ValueError("--continue-training is PPO only: a DQN run does not keep its replay buffer")
    run_dir = Path(config.run_dir)
    if not config.continue_training:
        new_run_dir(run_dir)
    save_config(config, run_dir)
    levels = [config.max_noise * i / max(config.n_envs - 1, 1) for i in range(config.n_envs)]
    env = make_training_env(
        "advgym/Highway-v0",
        n_envs=config.n_envs,
        noise_levels=levels,
        seed=config.seed,
        env_kwargs=json_option(config.env_config, "--env-config"),
    )
    if config.continue_training:
        model = PPO.load(run_dir / "model.zip", env=env, device="cpu")
        callback = AVFDataCallback(run_dir, flush_every=100, checkpoint_freq=config.checkpoint_freq, append=True)
        callback._last_checkpoint = model.num_timesteps
        try:
            model.learn(config.total_timesteps, callback=callback, reset_num_timesteps=False)
        finally:
            callback.flush()
        model.save(run_dir / "model.zip")
        print(f"continued to {model.num_timesteps} steps: {callback.episodes} more episodes in {run_dir}")
        return run_dir
    model: DQN | PPO
    if config.algo == "dqn":
        model = DQN(
            "MlpPolicy",
            env,
            learning_rate=LinearSchedule(5e-4, 0.0, 1.0) if config.anneal_lr else 5e-4,
            buffer_size=15_000,
            learning_starts=200,
            batch_size=32,
            gamma=config.gamma,
            train_freq=1,
            gradient_steps=1,
            target_update_interval=50,
            policy_kwargs=dict(net_arch=[256, 256]),
            tensorboard_log=str(run_dir / "tb"),
            seed=config.seed,
            device="cpu",
        )
    else:
        model = PPO(
            "MlpPolicy",
            env,
            n_steps=512 // config.n_envs,
            batch_size=64,
            n_epochs=10,
            learning_rate=LinearSchedule(5e-4, 0.0, 1.0) if config.anneal_lr else 5e-4,
            gamma=config.gamma,
            policy_kwargs=dict(net_arch=dict(pi=[256, 256], vf=[256, 256])),
            tensorboard_log=str(run_dir / "tb"),
            seed=config.seed,
            device="cpu",
        )
    callback = AVFDataCallback(run_dir, flush_every=100, checkpoint_freq=config.checkpoint_freq)
    try:
        model.learn(config.total_timesteps, callback=callback)
    finally:
        callback.flush()  # keep what was recorded, even on Ctrl-C
    model.save(run_dir / "model.zip")
    print(f"done: {callback.episodes} episodes, {callback.failures} failures recorded in {run_dir}")
    return run_dir


if __name__ == "__main__":
    run(main, Config)
