"""Real rl-zoo3-style run folders for the tests: trained with SB3, laid out and written as rl-zoo3 writes them.

``python -m rl_zoo3.train --algo ppo --env CartPole-v1 -f logs`` (rl-zoo3 2.9, ``exp_manager.py``) writes::

    logs/ppo/CartPole-v1_1/CartPole-v1.zip                 model.save()
    logs/ppo/CartPole-v1_1/CartPole-v1/args.yml            yaml.dump(OrderedDict(sorted(vars(args).items())))
    logs/ppo/CartPole-v1_1/CartPole-v1/config.yml          yaml.dump(OrderedDict(sorted(hyperparams.items())))
    logs/ppo/CartPole-v1_1/CartPole-v1/vecnormalize.pkl    VecNormalize.save(), when ``normalize`` is set

:func:`train_zoo_run` trains the model for real (SB3, a tiny network, a few hundred steps) in the env
rl-zoo3 would build (``make_vec_env`` with the run's ``env_kwargs``, ``VecNormalize`` around it when
``normalize`` is set) and writes those files the same way.
"""

from __future__ import annotations

import importlib
from collections import OrderedDict
from pathlib import Path
from typing import Any

import yaml
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

ALGOS = {
    "ppo": ("stable_baselines3", "PPO"), "a2c": ("stable_baselines3", "A2C"), "dqn": ("stable_baselines3", "DQN"),
    "sac": ("stable_baselines3", "SAC"), "td3": ("stable_baselines3", "TD3"), "ddpg": ("stable_baselines3", "DDPG"),
    "tqc": ("sb3_contrib", "TQC"), "qrdqn": ("sb3_contrib", "QRDQN"), "trpo": ("sb3_contrib", "TRPO"),
    "ars": ("sb3_contrib", "ARS"), "ppo_lstm": ("sb3_contrib", "RecurrentPPO"),
}  # fmt: skip
"""rl-zoo3's algorithm names (``rl_zoo3.utils.ALGOS``) -> the class that trains them."""


def algorithm_class(algo: str) -> Any:
    """The SB3 / sb3-contrib class of rl-zoo3's ``algo``."""
    package, name = ALGOS[algo]
    return getattr(importlib.import_module(package), name)


def train_zoo_run(
    root: Path,
    algo: str = "ppo",
    env_id: str = "CartPole-v1",
    *,
    n_timesteps: int = 256,
    normalize: bool = False,
    env_kwargs: dict[str, Any] | None = None,
    seed: int = 0,
    hyperparams: dict[str, Any] | None = None,
) -> Path:
    """Train ``algo`` on ``env_id`` for ``n_timesteps`` and write rl-zoo3's run folder under ``root/logs``.

    Returns the model zip, ``root/logs/<algo>/<env>_1/<env>.zip`` (``<env>``: the id with ``/`` as ``-``).
    """
    name = env_id.replace("/", "-")  # rl-zoo3's EnvironmentName: ALE/Pong-v5 -> ALE-Pong-v5
    run = root / "logs" / algo / f"{name}_1"
    stats = run / name
    stats.mkdir(parents=True)
    venv = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=dict(env_kwargs or {}))
    if normalize:
        venv = VecNormalize(venv, gamma=0.99)
    policy = "MlpLstmPolicy" if algo == "ppo_lstm" else "LinearPolicy" if algo == "ars" else "MlpPolicy"
    kwargs: dict[str, Any] = dict(hyperparams or {})
    small = {"n_steps": 64, "batch_size": 64} if algo in ("ppo", "ppo_lstm", "trpo") else {}
    if algo in ("dqn", "qrdqn", "sac", "td3", "ddpg", "tqc"):
        small = {"learning_starts": 64, "buffer_size": 1000}
    if algo == "a2c":
        small = {"n_steps": 8}
    if algo == "ars":
        small = {"n_delta": 2, "n_top": 1}
    net = {} if algo == "ars" else {"net_arch": [8]}
    if algo == "ppo_lstm":
        net = {"net_arch": [8], "lstm_hidden_size": 8}
    model = algorithm_class(algo)(policy, venv, seed=seed, device="cpu", policy_kwargs=net, **{**small, **kwargs})
    model.learn(n_timesteps)
    model.save(run / f"{name}.zip")
    if normalize:
        assert isinstance(venv, VecNormalize)
        venv.save(str(stats / "vecnormalize.pkl"))
    args = {"algo": algo, "env": env_id, "env_kwargs": env_kwargs, "seed": seed, "n_timesteps": n_timesteps,
            "log_folder": str(root / "logs"), "device": "auto", "vec_env": "dummy", "eval_freq": -1}  # fmt: skip
    (stats / "args.yml").write_text(yaml.dump(OrderedDict(sorted(args.items()))))
    config = {"normalize": normalize, "n_timesteps": float(n_timesteps), "policy": policy,
              "policy_kwargs": repr(net) if net else None, **small, **kwargs}  # fmt: skip
    config = {k: v for k, v in config.items() if v is not None}
    (stats / "config.yml").write_text(yaml.dump(OrderedDict(sorted(config.items()))))
    return run / f"{name}.zip"
