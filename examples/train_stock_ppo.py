"""Train PPO on a stock env by its own id (``InvertedDoublePendulum-v5``, ``highway-fast-v0``), recording its training.

The agent trains on exactly the env ``gymnasium.make(env_id, ...)`` builds: ``make_training_env`` makes it
as its advgym domain, which is that env with its start made explicit, so every training episode's x (drawn
from the env's own reset distribution), θ and failure C are recorded by ``AVFDataCallback``. The run
directory then evaluates as any other, with the training data and no continuation episodes:

    python examples/train_stock_ppo.py --env-id InvertedDoublePendulum-v5 --run-dir runs/idp_ppo_s0 --seed 0
    advgym-evaluate --policy runs/idp_ppo_s0/model.zip

PPO takes SB3's defaults unless ``--ppo-kwargs`` (JSON) says otherwise. The run saves a tagged checkpoint
every ``--checkpoint-freq`` steps; run the same command again after an interruption and it resumes from
the last one (the episodes recorded after it are dropped and recorded again, so none is counted twice; the
resumed run is a valid run of the recipe, not bit-identical to an uninterrupted one).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
from _common import drop_shards_after, json_option, new_run_dir, run, save_config
from stable_baselines3 import PPO

from advgym import AVFDataCallback, make_training_env
from advgym.data.callbacks import rescale_progress
from advgym.data.checkpoints import index_path, read_index
from advgym.data.dataset import read_meta


@dataclass
class Config:
    """Train PPO on a stock env (as gymnasium.make builds it) and record its training-time failures."""

    env_id: str = field(default="InvertedDoublePendulum-v5", metadata={"help": "the stock env id"})
    env_config: str = field(default="{}", metadata={"help": "JSON keyword arguments of gym.make (highway: config)"})
    run_dir: str = field(default="runs/idp_ppo", metadata={"help": "output run directory"})
    total_timesteps: int = field(default=200_000, metadata={"help": "environment steps in total"})
    n_envs: int = field(default=1, metadata={"help": "sub-envs, exploration noise spread from 0 to max-noise"})
    max_noise: float = field(default=0.0, metadata={"help": "largest sub-env exploration noise (Gaussian σ, ε)"})
    ppo_kwargs: str = field(default="{}", metadata={"help": "JSON keyword arguments of PPO (default: SB3's)"})
    seed: int = field(default=0, metadata={"help": "seed of envs, noise and PPO"})
    checkpoint_freq: int = field(default=20_000, metadata={"help": "timesteps between tagged (resumable) checkpoints"})


def main(config: Config) -> Path:
    torch.set_num_threads(1)
    run_dir = Path(config.run_dir)
    env_config, ppo_kwargs = (
        json_option(config.env_config, "--env-config"),
        json_option(config.ppo_kwargs, "--ppo-kwargs"),
    )
    if not isinstance(env_config, dict) or not isinstance(ppo_kwargs, dict):
        raise ValueError("--env-config and --ppo-kwargs must be JSON objects")
    checkpoints = run_dir / "checkpoints"
    resume_from = read_index(checkpoints)[-1] if index_path(checkpoints).is_file() else None
    if resume_from is None:
        new_run_dir(run_dir)
    elif (run_dir / "model.zip").exists():
        raise ValueError(f"{run_dir} holds a finished run (model.zip): give a new --run-dir")
    save_config(config, run_dir)
    levels = [config.max_noise * i / max(config.n_envs - 1, 1) for i in range(config.n_envs)]
    env = make_training_env(
        config.env_id, n_envs=config.n_envs, noise_levels=levels, seed=config.seed, env_kwargs=env_config
    )
    callback = AVFDataCallback(
        run_dir, flush_every=100, checkpoint_freq=config.checkpoint_freq, append=bool(resume_from)
    )
    callback.total_timesteps_override = config.total_timesteps
    if resume_from is not None:
        model = PPO.load(checkpoints / resume_from.name, env=env, device="cpu")
        drop_shards_after(run_dir / "dataset", resume_from.timesteps)
        if read_meta(run_dir / "dataset")["total_timesteps"] != config.total_timesteps:  # a longer run
            rescale_progress(run_dir, config.total_timesteps)
        callback._last_checkpoint = resume_from.timesteps
        print(f"resuming at {resume_from.timesteps} timesteps from {resume_from.name}")
    else:
        model = PPO("MlpPolicy", env, seed=config.seed, device="cpu", **ppo_kwargs)
    try:
        model.learn(config.total_timesteps - model.num_timesteps, callback=callback, reset_num_timesteps=False)
    finally:
        callback.flush()  # keep what was recorded, even on Ctrl-C
    model.save(run_dir / "model.zip")
    record = {"steps": model.num_timesteps, "episodes": callback.episodes, "failures": callback.failures}
    (run_dir / "train.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"done: {model.num_timesteps} steps; {callback.episodes} episodes, {callback.failures} failures recorded")
    return run_dir


if __name__ == "__main__":
    run(main, Config)
