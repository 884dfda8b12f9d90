"""Train DQN on highway-env's own ``highway-fast-v0`` exactly as highway-env documents it, with no advgym code.

This is what a highway-env user has before they try advgym: a bare SB3 ``model.zip`` trained on
``gymnasium.make("highway-fast-v0")`` with highway-env's recipe (its ``scripts/sb3_highway_dqn.py``:
``MlpPolicy`` net [256, 256], lr 5e-4, buffer 15,000, learning from step 200, batch 32, γ 0.8, one
gradient step per env step, target update every 50 steps). Nothing is recorded during training: the
evaluation later finds the policy's failures on its own.

    python examples/train_stock_highway_dqn.py --out examples/agents/highway_fast_dqn_s0 --seed 0

A checkpoint ``model.zip`` is written every ``--save-every`` steps, so an interrupted run keeps its
last one. Evaluate the result on the env it was trained on:

    advgym-evaluate --policy examples/agents/highway_fast_dqn_s0/model.zip --env highway-fast-v0
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-env's ids)
import torch
from _common import json_option, run
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import CheckpointCallback


@dataclass
class Config:
    """Train DQN on gymnasium.make("highway-fast-v0") with highway-env's documented recipe."""

    out: str = field(default="runs/highway_fast_dqn", metadata={"help": "output folder (model.zip, train.json)"})
    total_timesteps: int = field(default=20_000, metadata={"help": "environment steps in total"})
    seed: int = field(default=0, metadata={"help": "seed of the env and of DQN"})
    save_every: int = field(default=2_000, metadata={"help": "steps between checkpoint saves of model.zip"})
    env_config: str = field(default="{}", metadata={"help": "JSON config passed to gym.make (none: the stock env)"})


def main(config: Config) -> Path:
    torch.set_num_threads(1)
    env_config = json_option(config.env_config, "--env-config")
    if not isinstance(env_config, dict):
        raise ValueError(f"--env-config must be a JSON object (highway-env's config), got {config.env_config!r}")
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    env = gym.make("highway-fast-v0", config=env_config) if env_config else gym.make("highway-fast-v0")
    env.reset(seed=config.seed)
    model = DQN(
        "MlpPolicy",
        env,
        policy_kwargs=dict(net_arch=[256, 256]),
        learning_rate=5e-4,
        buffer_size=15_000,
        learning_starts=200,
        batch_size=32,
        gamma=0.8,
        train_freq=1,
        gradient_steps=1,
        target_update_interval=50,
        seed=config.seed,
        device="cpu",
        verbose=0,
    )
    checkpoints = CheckpointCallback(config.save_every, str(out / "checkpoints"), name_prefix="dqn")
    try:
        model.learn(config.total_timesteps, callback=checkpoints)
    except KeyboardInterrupt:
        print(f"interrupted at {model.num_timesteps} steps: the last checkpoint is in {out / 'checkpoints'}")
        raise
    model.save(out / "model.zip")
    record = {**asdict(config), "env_id": "highway-fast-v0", "env_config": env_config, "steps": model.num_timesteps}
    (out / "train.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"done: {model.num_timesteps} steps, {out / 'model.zip'}")
    return out


if __name__ == "__main__":
    run(main, Config)
