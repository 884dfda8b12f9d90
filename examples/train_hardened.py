"""Train PPO with AVF-guided hardening: a fraction β of episodes start where the AVF says the agent fails.

Like ``train_cartpole.py``, plus :class:`advgym.AVFCurriculumCallback`: every ``refit_every`` steps
the AVF is refitted on the training episodes recorded so far, and from then on each episode starts,
with probability β, from a draw of q ∝ f^α · P_X instead of P_X. Writes a run directory:
``model.zip``, ``checkpoints/``, ``dataset/`` (with ``source``: 0 = P_X, 1 = AVF proposal),
``curriculum/`` (``refits.json``, the latest ``avf/``) and ``tb/`` (``advgym/curriculum/*``: the
failure rates on P_X and on proposal episodes, refit time, AVF held-out AUC).

    python examples/train_hardened.py --run-dir runs/hardened --seed 0
    python examples/train_hardened.py --beta 0 --run-dir runs/plain   # the same run without the curriculum

β = 0 is plain P_X training: the same episodes and weights as with ``AVFDataCallback`` alone
(``tests/test_curriculum.py`` checks it), so the two commands above are an ablation.
The PPO hyperparameters default to rl-zoo's for CartPole-v1; give others for other domains
(``--env-id advgym/Highway-v0 --n-steps 128 --gamma 0.8 --net-arch '[256, 256]' ...``). ≈ 2–3 minutes
on one core for CartPole.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from _common import json_option, new_run_dir, run, save_config
from stable_baselines3 import PPO

from advgym import AVFCurriculumCallback, AVFDataCallback, make_training_env


@dataclass
class Config:
    """Train a PPO agent with the AVF curriculum (AVF-guided hardening)."""

    env_id: str = field(default="advgym/CartPole-v0", metadata={"help": "registered advgym domain id"})
    env_config: str = field(default="{}", metadata={"help": "JSON gym.make keyword arguments of the domain"})
    run_dir: str = field(default="runs/hardened", metadata={"help": "output run directory"})
    total_timesteps: int = field(default=100_000, metadata={"help": "environment steps in total"})
    n_envs: int = field(default=8, metadata={"help": "sub-envs, exploration noise spread from 0 to max-noise"})
    max_noise: float = field(default=0.4, metadata={"help": "largest sub-env exploration noise"})
    seed: int = field(default=0, metadata={"help": "seed of envs, noise, PPO and the curriculum"})
    checkpoint_freq: int = field(default=20_000, metadata={"help": "timesteps between tagged checkpoints"})
    beta: float = field(default=0.25, metadata={"help": "fraction of episodes started from the AVF proposal"})
    alpha: float = field(default=1.0, metadata={"help": "exponent of the proposal q ∝ f^alpha P_X"})
    refit_every: int = field(default=10_000, metadata={"help": "timesteps between AVF refits"})
    min_failures: int = field(default=20, metadata={"help": "failures (and successes) needed for the first fit"})
    theta: str = field(default="final", metadata={"help": "AVF queried at the 'final' or the 'current' agent"})
    learning_rate: float = field(default=1e-3, metadata={"help": "PPO learning rate, annealed linearly to 0"})
    n_steps: int = field(default=32, metadata={"help": "PPO rollout steps per sub-env"})
    batch_size: int = field(default=256, metadata={"help": "PPO minibatch size"})
    n_epochs: int = field(default=20, metadata={"help": "PPO epochs per rollout"})
    gamma: float = field(default=0.98, metadata={"help": "discount factor"})
    gae_lambda: float = field(default=0.8, metadata={"help": "GAE lambda"})
    net_arch: str = field(default="[64, 64]", metadata={"help": "JSON hidden layer sizes of the policy and value nets"})


def main(config: Config) -> Path:
    torch.set_num_threads(1)
    run_dir = Path(config.run_dir)
    new_run_dir(run_dir)
    save_config(config, run_dir)
    levels = [config.max_noise * i / max(config.n_envs - 1, 1) for i in range(config.n_envs)]
    env = make_training_env(
        config.env_id,
        n_envs=config.n_envs,
        noise_levels=levels,
        seed=config.seed,
        env_kwargs=json_option(config.env_config, "--env-config"),
    )
    hidden = json_option(config.net_arch, "--net-arch")
    if not (isinstance(hidden, list) and all(isinstance(h, int) and h > 0 for h in hidden)):
        raise ValueError(f"--net-arch must be a JSON list of positive layer sizes, got {config.net_arch!r}")
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        gae_lambda=config.gae_lambda,
        gamma=config.gamma,
        n_epochs=config.n_epochs,
        ent_coef=0.0,
        learning_rate=lambda progress_remaining: config.learning_rate * progress_remaining,
        clip_range=lambda progress_remaining: 0.2 * progress_remaining,
        policy_kwargs=dict(net_arch=dict(pi=hidden, vf=hidden)),
        tensorboard_log=str(run_dir / "tb"),
        seed=config.seed,
        device="cpu",
    )
    callback = AVFCurriculumCallback(
        AVFDataCallback(run_dir, checkpoint_freq=config.checkpoint_freq),
        beta=config.beta,
        alpha=config.alpha,
        refit_every=config.refit_every,
        min_failures=config.min_failures,
        theta=config.theta,
        seed=config.seed,
        verbose=1,
    )
    try:
        model.learn(config.total_timesteps, callback=callback)
    finally:
        callback.flush()  # keep what was recorded, even on Ctrl-C
    model.save(run_dir / "model.zip")
    (p_x, proposal), (failed_p_x, failed_proposal) = callback.episodes, callback.failures
    print(
        f"done: {p_x} episodes from P_X ({failed_p_x} failed), {proposal} from AVF proposals "
        f"({failed_proposal} failed), {len(callback.refits)} refits; run directory {run_dir}"
    )
    return run_dir


if __name__ == "__main__":
    run(main, Config)
