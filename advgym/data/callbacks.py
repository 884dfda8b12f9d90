"""`AVFDataCallback`: record (x, θ, C) of every training episode, the data the AVF is fitted on.

This is the paper's continuation idea (Uesato et al. 2019, Section 3.3) made automatic: the
episodes an agent plays while it trains — weaker, noisier versions of the final agent — fail far
more often than the final agent, and their failures show where the final agent is weak. Add the
callback to ``model.learn(...)`` and the data is written as training goes, with no extra rollouts::

    env = make_training_env("advgym/CartPole-v0", n_envs=4, seed=0)
    model = PPO("MlpPolicy", env)
    model.learn(50_000, callback=AVFDataCallback("runs/cartpole", checkpoint_freq=10_000))
"""

from __future__ import annotations

import atexit
import json
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import ActionNoise, VectorizedActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize

from advgym.common.versions import build, versions
from advgym.data.checkpoints import CheckpointEntry, index_path, read_index, write_index
from advgym.data.dataset import (
    atomic_write_bytes,
    read_meta,
    read_shard,
    write_meta,
    write_shard,
)
from advgym.data.theta import THETA_NAMES, theta_index, theta_vector
from advgym.wrappers.noise import ExplorationNoise
from advgym.wrappers.registry import training_domain_for


class _TrainingEnvFactory:
    """Picklable factory for one training sub-env: ``Monitor(ExplorationNoise(gym.make(env_id)))``.

    A stock id whose domain is the env itself (``highway-fast-v0``, ``Hopper-v5``) is made as that domain
    (:func:`~advgym.wrappers.registry.training_domain_for`), so its episodes carry x and C.
    """

    def __init__(self, env_id: str, env_kwargs: dict[str, Any], noise_level: float) -> None:
        self.env_id, self.env_kwargs, self.noise_level = env_id, env_kwargs, noise_level

    def __call__(self) -> gym.Env:
        import advgym  # noqa: F401  (registers the advgym/* ids inside a worker process)

        env_id, env_kwargs = training_domain_for(self.env_id, self.env_kwargs)
        env = gym.make(env_id, **env_kwargs)
        return Monitor(ExplorationNoise(env, self.noise_level))


def make_training_env(
    env_id: str,
    n_envs: int = 1,
    noise_levels: Sequence[float] | None = None,
    seed: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    vec_env_cls: type[DummyVecEnv] | type[SubprocVecEnv] = DummyVecEnv,
) -> VecEnv:
    """Build a VecEnv whose sub-envs explore with different noise levels, as the paper's actors did.

    Args:
        env_id: a registered id, e.g. ``"advgym/CartPole-v0"``, or a stock id whose advgym domain is that env
            itself (``"highway-fast-v0"``, ``"InvertedDoublePendulum-v5"``): its sub-envs are that domain, so
            x is drawn from the stock reset distribution and every episode records x and C.
        n_envs: number of sub-envs.
        noise_levels: one :class:`~advgym.wrappers.ExplorationNoise` level per sub-env; default is
            evenly spread from 0 to 0.4 (the paper's σ range), so sub-env 0 is noise-free.
        seed: seeds sub-env i with ``seed + i`` (and its noise generator).
        env_kwargs: keyword arguments for ``gym.make`` (the domain's configuration).
        vec_env_cls: ``DummyVecEnv`` (default) or ``SubprocVecEnv``.
    """
    if not isinstance(n_envs, int) or n_envs < 1:
        raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
    levels = list(np.linspace(0.0, 0.4, n_envs) if noise_levels is None else noise_levels)
    if len(levels) != n_envs:
        raise ValueError(f"noise_levels has {len(levels)} entries for n_envs={n_envs}")
    factories: list[Callable[[], gym.Env]] = [
        _TrainingEnvFactory(env_id, dict(env_kwargs or {}), float(level)) for level in levels
    ]
    vec_env = vec_env_cls(factories)
    if seed is not None:
        vec_env.seed(seed)
    return vec_env


def algorithm_noise(model: Any) -> tuple[float, str] | None:
    """The exploration noise the algorithm itself adds, normalised to [0, 1], and its kind.

    DQN: the current ε (``model.exploration_rate``), kind ``"epsilon"``. TD3/DDPG (and SAC when
    given ``action_noise``): the action noise's mean σ, in SB3's [-1, 1] action scale, kind
    ``"gaussian"``. Other algorithms (PPO, A2C, SAC without action noise) explore through their
    stochastic policy, which is not recorded: None.
    """
    if hasattr(model, "exploration_rate") and hasattr(model, "exploration_schedule"):
        return float(model.exploration_rate), "epsilon"
    noise: ActionNoise | None = getattr(model, "action_noise", None)
    if isinstance(noise, VectorizedActionNoise):
        noise = noise.base_noise
    sigma = getattr(noise, "_sigma", None)
    if sigma is not None:
        return float(np.clip(np.mean(sigma), 0.0, 1.0)), "gaussian"
    return None


_NOT_A_DOMAIN = (
    "AVFDataCallback needs info['initial_condition'] and info['failure'] from an InitialConditionWrapper "
    "domain (e.g. gym.make('advgym/CartPole-v0')); the training env has neither"
)


class AVFDataCallback(BaseCallback):
    """Record x, θ and C of every finished training episode of every sub-env, exactly once.

    θ = (progress, noise): ``progress = num_timesteps / total_timesteps`` at the episode's end and
    the exploration-noise level in [0, 1]: ``info["exploration_noise"]`` (from
    :class:`~advgym.wrappers.ExplorationNoise`) combined with the algorithm's own noise where SB3
    has it (DQN's ε, TD3/DDPG action-noise σ; see :func:`algorithm_noise`). Two ε-noises combine as
    ``1 - (1 - a)(1 - b)``, two Gaussian ones as ``sqrt(a² + b²)``. For PPO, A2C and SAC, which
    explore by sampling their policy, only the wrapper's noise is recorded (0 without it).

    Files in ``save_dir``: ``dataset/`` (a :class:`~advgym.FailureDataset`: ``meta.json`` and
    ``shard-*.npz``, each written atomically every ``flush_every`` episodes and at the end of
    training), and with ``checkpoint_freq`` ``checkpoints/ckpt-<timesteps>.zip`` plus
    ``checkpoints/index.json`` tagging each with its θ. A crash loses at most the episodes since the
    last flush; the process's normal exit (including an uncaught Ctrl-C) flushes the rest.

    A run directory holds one run: a ``save_dir`` that already holds recorded episodes or
    checkpoints (another run's, or an interrupted one's) is refused when training starts, unless
    ``append=True`` says to add to them (a resumed run: then the domain must be the same).

    Logs ``advgym/failure_rate`` (over the last ``window`` episodes), ``advgym/episodes`` and
    ``advgym/failures`` to SB3's logger, so TensorBoard shows them.

    Args:
        save_dir: the run directory.
        flush_every: write a shard every this many recorded episodes.
        checkpoint_freq: save a tagged policy checkpoint every this many timesteps (None: never).
        window: episodes in the rolling failure rate.
        total_timesteps: override for the progress denominator (default: the ``learn`` call's).
        append: add to the episodes and checkpoints ``save_dir`` already holds instead of refusing it.
        verbose: SB3 verbosity.
    """

    def __init__(
        self,
        save_dir: str | Path,
        flush_every: int = 200,
        checkpoint_freq: int | None = None,
        window: int = 100,
        total_timesteps: int | None = None,
        append: bool = False,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if flush_every < 1:
            raise ValueError(f"flush_every must be >= 1, got {flush_every!r}")
        if checkpoint_freq is not None and checkpoint_freq < 1:
            raise ValueError(f"checkpoint_freq must be >= 1 or None, got {checkpoint_freq!r}")
        self.save_dir = Path(save_dir)
        self.dataset_dir = self.save_dir / "dataset"
        self.checkpoint_dir = self.save_dir / "checkpoints"
        self.flush_every = flush_every
        self.checkpoint_freq = checkpoint_freq
        self.total_timesteps_override = total_timesteps
        self.append = append
        self._checked_dir = False
        self._appending_to: dict[str, Any] | None = None
        self._recent: deque[bool] = deque(maxlen=window)
        self._pending: list[dict[str, Any]] = []
        self._returns: np.ndarray | None = None
        self._lengths: np.ndarray | None = None
        self._last_checkpoint = 0
        self._atexit_registered = False
        self.episodes = 0
        self.failures = 0
        self.meta: dict[str, Any] = {}
        self.source_of: Callable[[int, np.ndarray], int] | None = None
        """``source_of(i, x)``: the ``source`` (dataset.SOURCE_NAMES) of sub-env i's finished episode
        from x; set by :class:`~advgym.hardening.curriculum.AVFCurriculumCallback`. None: every x is from P_X (0)."""

    # -- SB3 hooks --------------------------------------------------------------------------------
    def _init_callback(self) -> None:
        if not self._checked_dir:  # once: a second learn() with this callback continues its own run
            self._check_save_dir()
            self._checked_dir = True
        self.dataset_dir.mkdir(parents=True, exist_ok=True)
        if self.checkpoint_freq is not None:
            self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        self._next_shard = len(list(self.dataset_dir.glob("shard-*.npz")))
        if not self._atexit_registered:
            atexit.register(self.flush)
            self._atexit_registered = True

    def _on_training_start(self) -> None:
        env = self.training_env
        n = env.num_envs
        self._returns, self._lengths = np.zeros(n), np.zeros(n, dtype=np.int64)
        if not env.env_method("has_wrapper_attr", "initial_condition_names", indices=[0])[0]:
            raise ValueError(_NOT_A_DOMAIN)
        spec = env.get_attr("spec", indices=[0])[0]
        names = env.env_method("get_wrapper_attr", "initial_condition_names", indices=[0])[0]
        config = env.env_method("get_wrapper_attr", "config", indices=[0])[0]
        self.meta = {
            "env_id": spec.id if spec is not None else None,
            "env_config": config(),
            "initial_condition_names": list(names),
            "theta_names": list(THETA_NAMES),
            "versions": versions(),
            "build": build(),
            "total_timesteps": self._total_timesteps(),
            "algorithm": type(self.model).__name__,
            "n_envs": n,
        }
        if self._appending_to is not None:
            for key in ("env_id", "env_config", "initial_condition_names"):
                if self._appending_to.get(key) != json.loads(json.dumps(self.meta[key], default=str)):
                    raise ValueError(
                        f"{self.dataset_dir / 'meta.json'} records {key} {self._appending_to.get(key)!r}, this run "
                        f"trains with {self.meta[key]!r}: append only the same domain's episodes (use a new save_dir)"
                    )
        write_meta(self.dataset_dir, self.meta)

    def _check_save_dir(self) -> None:
        """Refuse a ``save_dir`` holding another run's episodes or checkpoints, unless :attr:`append`."""
        shards = sorted(self.dataset_dir.glob("shard-*.npz")) if self.dataset_dir.is_dir() else []
        checkpoints = read_index(self.checkpoint_dir) if index_path(self.checkpoint_dir).is_file() else []
        if not shards and not checkpoints:
            return
        held = f"{len(shards)} shard(s) of recorded episodes and {len(checkpoints)} checkpoint(s)"
        if not self.append:
            raise ValueError(
                f"{self.save_dir} already holds a run ({held}): give a new or empty directory, or "
                "AVFDataCallback(..., append=True) to add this run's episodes to it"
            )
        if (self.dataset_dir / "meta.json").is_file():
            self._appending_to = read_meta(self.dataset_dir)
        if self.verbose >= 1:
            print(f"AVFDataCallback: appending to the {held} in {self.save_dir}")

    def _on_step(self) -> bool:
        assert self._returns is not None and self._lengths is not None
        dones, infos = self.locals["dones"], self.locals["infos"]
        self._returns += np.asarray(self.locals["rewards"], dtype=np.float64)
        self._lengths += 1
        for i in np.flatnonzero(dones):
            self._record(int(i), infos[i])
        if self.checkpoint_freq is not None and self.num_timesteps - self._last_checkpoint >= self.checkpoint_freq:
            self.save_checkpoint()
        return True

    def _on_training_end(self) -> None:
        self.flush()

    # -- recording --------------------------------------------------------------------------------
    def _total_timesteps(self) -> int:
        total = self.total_timesteps_override or getattr(self.model, "_total_timesteps", 0)
        return int(total or 0) or int(self.locals.get("total_timesteps") or 0) or 1

    def _noise(self, info: dict[str, Any]) -> float:
        wrapper = float(info.get("exploration_noise", 0.0))
        algo = algorithm_noise(self.model)
        if algo is None:
            return wrapper
        level, kind = algo
        combined = 1.0 - (1.0 - wrapper) * (1.0 - level) if kind == "epsilon" else math.hypot(wrapper, level)
        return float(min(combined, 1.0))

    def _record(self, i: int, info: dict[str, Any]) -> None:
        assert self._returns is not None and self._lengths is not None
        if "initial_condition" not in info or "failure" not in info:
            raise ValueError(_NOT_A_DOMAIN)
        monitor = info.get("episode")
        failure = bool(info["failure"])
        x = np.asarray(info["initial_condition"], dtype=np.float64)
        self._pending.append(
            {
                "x": x,
                "theta": theta_vector(min(self.num_timesteps / self._total_timesteps(), 1.0), self._noise(info)),
                "failure": failure,
                "episode_return": float(monitor["r"]) if monitor else float(self._returns[i]),
                "length": int(monitor["l"]) if monitor else int(self._lengths[i]),
                "timestep": self.num_timesteps,
                "env_index": i,
                "source": 0 if self.source_of is None else int(self.source_of(i, x)),
            }
        )
        self._returns[i], self._lengths[i] = 0.0, 0
        self.episodes += 1
        self.failures += failure
        self._recent.append(failure)
        self.logger.record("advgym/failure_rate", float(np.mean(self._recent)))
        self.logger.record("advgym/episodes", self.episodes)
        self.logger.record("advgym/failures", self.failures)
        if len(self._pending) >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        """Write the episodes recorded since the last flush as a new shard (atomic)."""
        if not self._pending:
            return
        arrays = {key: np.stack([row[key] for row in self._pending]) for key in self._pending[0]}
        write_shard(self.dataset_dir / f"shard-{self._next_shard:06d}.npz", arrays)
        self._next_shard += 1
        self._pending = []

    def save_checkpoint(self) -> Path:
        """Save the current policy as ``checkpoints/ckpt-<timesteps>.zip`` and tag it with its θ."""
        self._last_checkpoint = self.num_timesteps
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        path = self.checkpoint_dir / f"ckpt-{self.num_timesteps:09d}.zip"
        self.model.save(path)
        save_obs_normalization(self.model.get_vec_normalize_env(), path)
        entries = read_index(self.checkpoint_dir) if index_path(self.checkpoint_dir).is_file() else []
        progress = min(self.num_timesteps / self._total_timesteps(), 1.0)
        entries = [e for e in entries if e.name != path.name]  # a resumed run saves its checkpoint again
        write_index(self.checkpoint_dir, [*entries, CheckpointEntry(path.name, self.num_timesteps, progress)])
        return path


def rescale_progress(run_dir: str | Path, total_timesteps: int) -> int:
    """Recompute θ progress of a run directory's episodes and checkpoints for a new training length.

    Use it before continuing a run past the ``total_timesteps`` it was started with: progress was
    recorded as ``timestep / total_timesteps``, so without rescaling the old episodes would claim
    progress 1.0 where the longer run reaches only part of the way. Every shard (rewritten
    atomically), ``checkpoints/index.json`` and ``meta.json`` get ``min(timestep / total_timesteps, 1)``.
    Returns the number of episodes rescaled.
    """
    if not isinstance(total_timesteps, (int, np.integer)) or total_timesteps < 1:
        raise ValueError(f"total_timesteps must be a positive integer, got {total_timesteps!r}")
    run_dir = Path(run_dir)
    dataset_dir = run_dir / "dataset"
    meta = read_meta(dataset_dir)
    column = theta_index(meta["theta_names"], "progress")
    episodes = 0
    for shard in sorted(dataset_dir.glob("shard-*.npz")):
        arrays = read_shard(shard, meta)  # checked, with every array of the format (timestep included)
        arrays["theta"][:, column] = np.minimum(arrays["timestep"] / total_timesteps, 1.0)
        write_shard(shard, arrays)
        episodes += len(arrays["theta"])
    checkpoints = run_dir / "checkpoints"
    if index_path(checkpoints).is_file():
        entries = read_index(checkpoints)
        write_index(checkpoints, [replace(e, progress=min(e.timesteps / total_timesteps, 1.0)) for e in entries])
    write_meta(dataset_dir, {**meta, "total_timesteps": int(total_timesteps)})
    return episodes


def save_obs_normalization(vec_normalize: VecNormalize | None, model_path: str | Path) -> Path | None:
    """Write a VecNormalize's observation statistics beside ``model_path`` as ``<stem>.obs_norm.npz``.

    SB3 stores VecNormalize as a pickle; this file holds only arrays, so evaluation (see
    :func:`advgym.engine.policies.load_policy`) can normalise observations without unpickling anything.
    """
    if vec_normalize is None or not vec_normalize.norm_obs:
        return None
    rms = vec_normalize.obs_rms
    if isinstance(rms, dict):
        raise ValueError("dict observation spaces are not supported by save_obs_normalization")
    model_path = Path(model_path)
    stem = model_path.name[: -len(".zip")] if model_path.name.endswith(".zip") else model_path.name
    path = model_path.with_name(f"{stem}.obs_norm.npz")
    arrays = {
        "mean": rms.mean,
        "var": rms.var,
        "clip_obs": np.array(vec_normalize.clip_obs),
        "epsilon": np.array(vec_normalize.epsilon),
    }
    atomic_write_bytes(path, lambda f: np.savez(f, **arrays))
    return path
