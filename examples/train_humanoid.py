"""Train PPO to stand on advgym/HumanoidStand-v0, recording (x, θ, C) with AVFDataCallback.

Writes a run directory: ``model.zip`` (+ ``model.obs_norm.npz``), tagged ``checkpoints/``, the
training-time ``dataset/`` and the TensorBoard log ``tb/``. Resumable: run the same command again
after an interruption and it continues from the last saved state (``resume/``).

    python examples/train_humanoid.py --run-dir runs/humanoid --total-timesteps 3000000

To train a finished run longer, run it again with a larger ``--total-timesteps``: the recorded
episodes' and checkpoints' θ progress is rescaled to the new length (``rescale_progress``). The
learning-rate schedule is the command line's, not the run's: to go on from an annealed run give a
small rate and ``--anneal-from`` at the old length (``--learning-rate 5e-5 --anneal-from 6000000``),
or it restarts at 3e-4.

``--curriculum-beta β`` adds AVF-guided hardening (:class:`advgym.AVFCurriculumCallback`, as in
``train_hardened.py``): every ``--curriculum-refit-every`` steps the AVF is refitted on the episodes
recorded so far and a fraction β of the next episodes start from q ∝ f^α·P_X (α:
``--curriculum-alpha``, default 1); ``dataset/`` records the source of each x and
``curriculum/refits.json`` each refit. β = 0 (the default) is plain P_X training.

The recipe (45-dim observation, VecNormalize, PPO [256, 256] tanh, log_std_init -1) is the one that
learned to stand on this kind of machine (see ECOSYSTEM-NOTES); ≈ 1,000–1,500 steps/s on one core.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from _common import (
    drop_shards_after,
    json_option,
    load_vec_normalize,
    new_run_dir,
    run,
    save_config,
    save_vec_normalize,
)
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecNormalize

from advgym import AVFCurriculumCallback, AVFDataCallback, make_training_env
from advgym.data.callbacks import rescale_progress, save_obs_normalization
from advgym.data.dataset import read_meta


@dataclass
class Config:
    """Train a standing humanoid with PPO and record its training-time failures."""

    run_dir: str = field(default="runs/humanoid", metadata={"help": "output run directory"})
    total_timesteps: int = field(default=3_000_000, metadata={"help": "environment steps in total"})
    n_envs: int = field(default=8, metadata={"help": "sub-envs (DummyVecEnv)"})
    max_noise: float = field(default=0.2, metadata={"help": "exploration noise spread over sub-envs from 0 to this"})
    seed: int = field(default=0, metadata={"help": "seed of envs, noise and PPO"})
    checkpoint_freq: int = field(default=250_000, metadata={"help": "timesteps between tagged checkpoints"})
    resume_every: int = field(default=100_000, metadata={"help": "timesteps between resumable saves"})
    learning_rate: float = field(default=3e-4, metadata={"help": "PPO learning rate"})
    anneal_from: int = field(
        default=0, metadata={"help": "timestep from which the learning rate decays linearly to 0 (0: constant)"}
    )
    env_config: str = field(
        default="{}", metadata={"help": "JSON domain configuration (a resumed run keeps its recorded one)"}
    )
    init_from: str = field(
        default="",
        metadata={"help": "start from this agent's model.zip (+ model.obs_norm.npz) instead of from scratch"},
    )
    vf_warmup: int = field(
        default=0,
        metadata={"help": "with --init-from: timesteps at the start in which only the value net learns"},
    )
    curriculum_beta: float = field(
        default=0.0,
        metadata={"help": "AVF-guided hardening: fraction of episodes started from q ∝ f^alpha·P_X (0: plain P_X)"},
    )
    curriculum_refit_every: int = field(
        default=250_000, metadata={"help": "with --curriculum-beta: timesteps between AVF refits"}
    )
    curriculum_alpha: float = field(
        default=1.0, metadata={"help": "with --curriculum-beta: exponent of the proposal q ∝ f^alpha·P_X"}
    )


class LearningRate:
    """``learning_rate`` until timestep ``anneal_from``, then linear decay to 0 at ``total_timesteps``."""

    def __init__(self, learning_rate: float, anneal_from: int, total_timesteps: int) -> None:
        self.learning_rate, self.anneal_from, self.total_timesteps = learning_rate, anneal_from, total_timesteps

    def __call__(self, progress_remaining: float) -> float:
        timestep = (1.0 - progress_remaining) * self.total_timesteps
        if self.anneal_from <= 0 or timestep <= self.anneal_from:
            return self.learning_rate
        remaining = max(self.total_timesteps - timestep, 0.0)
        return self.learning_rate * remaining / (self.total_timesteps - self.anneal_from)


class ValueWarmup(BaseCallback):
    """Keep the policy fixed for the first ``timesteps`` while the value net (and return statistics) adapt.

    A run started from a trained agent (``--init-from``) has a value net fitted to the old reward and
    the old return normalisation; until it is refitted its advantages are mostly its own error, and
    PPO steps on them move a good policy at random. Freezing the actor's parameters (Adam skips a
    parameter without a gradient) for a warm-up lets the critic catch up first.
    """

    def __init__(self, timesteps: int) -> None:
        super().__init__()
        self.timesteps, self.frozen = timesteps, False

    def _actor_parameters(self) -> list[torch.nn.Parameter]:
        policy = self.model.policy
        return [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters(), policy.log_std]

    def _on_training_start(self) -> None:
        if self.num_timesteps < self.timesteps:
            for parameter in self._actor_parameters():
                parameter.requires_grad_(False)
            self.frozen = True
            print(f"value warm-up: the policy is fixed until {self.timesteps} timesteps")

    def _on_rollout_end(self) -> None:  # runs just before each PPO update
        if self.frozen and self.num_timesteps >= self.timesteps:
            for parameter in self._actor_parameters():
                parameter.requires_grad_(True)
            self.frozen = False
            print(f"value warm-up over at {self.num_timesteps} timesteps: the policy learns")

    def _on_step(self) -> bool:
        return True


class ResumeSaver(BaseCallback):
    """Every ``every`` steps save the model and VecNormalize statistics needed to continue training."""

    def __init__(self, resume_dir: Path, every: int, data_callback: AVFDataCallback) -> None:
        super().__init__()
        self.resume_dir, self.every, self.data_callback, self._last = resume_dir, every, data_callback, 0

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last >= self.every:
            self._last = self.num_timesteps
            self.save()
        return True

    def save(self) -> None:
        self.resume_dir.mkdir(parents=True, exist_ok=True)
        self.data_callback.flush()
        self.model.save(self.resume_dir / "model.zip")
        vec_normalize = self.model.get_vec_normalize_env()
        assert vec_normalize is not None
        save_vec_normalize(vec_normalize, self.resume_dir / "vec_normalize.npz")
        state = {"num_timesteps": self.num_timesteps, "last_checkpoint": self.data_callback._last_checkpoint}
        (self.resume_dir / "state.json").write_text(json.dumps(state))


def main(config: Config) -> None:
    torch.set_num_threads(1)
    run_dir = Path(config.run_dir)
    save_config(config, run_dir)
    resume_dir = run_dir / "resume"
    resuming = (resume_dir / "state.json").is_file()
    if not resuming:  # a new run; an interrupted one resumes from resume/ (its episodes after that are dropped)
        new_run_dir(run_dir)
    recorded = read_meta(run_dir / "dataset") if resuming else None
    # A resumed run continues under the P_X it was started with.
    env_config = recorded["env_config"] if recorded is not None else json_option(config.env_config, "--env-config")
    env = VecNormalize(
        make_training_env(
            "advgym/HumanoidStand-v0",
            n_envs=config.n_envs,
            noise_levels=np.linspace(0.0, config.max_noise, config.n_envs),
            seed=config.seed,
            env_kwargs=env_config,
        )
    )
    learning_rate = LearningRate(config.learning_rate, config.anneal_from, config.total_timesteps)
    data_callback = AVFDataCallback(run_dir, flush_every=500, checkpoint_freq=config.checkpoint_freq, append=resuming)
    data_callback.total_timesteps_override = config.total_timesteps
    if resuming:
        state = json.loads((resume_dir / "state.json").read_text())
        schedule = {"learning_rate": learning_rate, "lr_schedule": learning_rate}
        model = PPO.load(resume_dir / "model.zip", env=env, device="cpu", custom_objects=schedule)
        load_vec_normalize(env, resume_dir / "vec_normalize.npz")
        data_callback._last_checkpoint = state["last_checkpoint"]
        remaining = config.total_timesteps - state["num_timesteps"]
        print(f"resuming at {state['num_timesteps']} timesteps, {remaining} to go")
        # Episodes recorded after the last resumable save would be recorded twice: drop them.
        drop_shards_after(run_dir / "dataset", state["num_timesteps"])
        if recorded["total_timesteps"] != config.total_timesteps:  # a longer run
            rescale_progress(run_dir, config.total_timesteps)
    elif config.init_from:
        # A new run (its own dataset, θ progress from 0) that starts from a trained agent's weights
        # and observation statistics; the return statistics start afresh (the reward may differ).
        schedule = {"learning_rate": learning_rate, "lr_schedule": learning_rate}
        model = PPO.load(config.init_from, env=env, device="cpu", custom_objects=schedule)
        model.tensorboard_log = str(run_dir / "tb")
        load_obs_normalization(env, config.init_from)
        model.num_timesteps = 0
        remaining = config.total_timesteps
    else:
        model = PPO(
            "MlpPolicy",
            env,
            n_steps=512,
            batch_size=512,
            n_epochs=10,
            learning_rate=learning_rate,
            policy_kwargs=dict(
                net_arch=dict(pi=[256, 256], vf=[256, 256]), activation_fn=torch.nn.Tanh, log_std_init=-1
            ),
            tensorboard_log=str(run_dir / "tb"),
            seed=config.seed,
            device="cpu",
        )
        remaining = config.total_timesteps
    saver = ResumeSaver(resume_dir, config.resume_every, data_callback)
    recorder: BaseCallback = data_callback
    if config.curriculum_beta > 0:
        # AVF-guided hardening (as in train_hardened.py); a resumed run refits on its recorded data.
        recorder = AVFCurriculumCallback(
            data_callback,
            beta=config.curriculum_beta,
            alpha=config.curriculum_alpha,
            refit_every=config.curriculum_refit_every,
            seed=config.seed,
            verbose=1,
        )
    callbacks: list[BaseCallback] = [recorder, saver]
    if config.vf_warmup > 0:
        if not config.init_from:
            raise ValueError("--vf-warmup needs --init-from: a new agent has no policy worth keeping fixed")
        callbacks.append(ValueWarmup(config.vf_warmup))
    try:
        if remaining > 0:
            model.learn(remaining, callback=CallbackList(callbacks), reset_num_timesteps=False)
    finally:
        data_callback.flush()
        saver.save()
    model.save(run_dir / "model.zip")
    save_obs_normalization(env, run_dir / "model.zip")
    episodes, failures = data_callback.episodes, data_callback.failures
    print(f"done: {episodes} episodes, {failures} failures recorded; {dataclasses.asdict(config)}")


def load_obs_normalization(vec_normalize: VecNormalize, model_path: str) -> None:
    """Copy the observation statistics saved beside ``model_path`` into ``vec_normalize``."""
    stem = model_path[: -len(".zip")] if model_path.endswith(".zip") else model_path
    with np.load(f"{stem}.obs_norm.npz", allow_pickle=False) as data:
        vec_normalize.obs_rms.mean, vec_normalize.obs_rms.var = data["mean"].copy(), data["var"].copy()
        vec_normalize.obs_rms.count = 1e6  # a trained agent's statistics: let new data move them slowly


if __name__ == "__main__":
    run(main, Config)
