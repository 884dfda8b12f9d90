"""What a training run directory says about a policy file in it: env, wrapper configuration, data and θ.

:class:`~advgym.AVFDataCallback` writes a run directory::

    <run>/model.zip                      the final agent (the training scripts save it)
    <run>/dataset/meta.json, shard-*.npz the FailureDataset; meta.json names env_id and env_config
    <run>/checkpoints/ckpt-*.zip         checkpoints, tagged with their θ in checkpoints/index.json
    <run>/evaluation.json                optional: {"env_config": {...}}, the P_X to evaluate under
                                         when it differs from the one trained on (written by hand or
                                         by examples/export_agent.py --eval-env-config)

so ``advgym-evaluate --policy <run>/model.zip`` (or a checkpoint) needs nothing else:
:func:`resolve_inputs` fills in the env id, ``gym.make`` keyword arguments, the data and, for a
listed checkpoint, the θ the AVF is queried at. A zip inside an rl-zoo3 run folder
(``logs/<algo>/<Env>_<n>/``, :mod:`advgym.data.zoo`) gives its env id (mapped to the advgym domain that
wraps it) and its observation normalisation instead; it has no training data, so the evaluation
makes continuation data (:mod:`advgym.data.continuation`).

Example:
    >>> from advgym.data.rundir import resolve_inputs
    >>> inputs = resolve_inputs("runs/cartpole/model.zip")  # doctest: +SKIP
    >>> inputs.env_id, inputs.env_config  # doctest: +SKIP
    ('advgym/CartPole-v0', {'hard_fraction': 0.05, 'horizon': 200})

"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from advgym.data.checkpoints import index_path, read_index
from advgym.data.dataset import atomic_write_json, read_meta
from advgym.data.zoo import ARGS_FILE, ZooRun, advgym_env_for, find_zoo_run
from advgym.engine.envs import EnvSpec
from advgym.engine.policies import check_policy_file
from advgym.wrappers import USER, WRAPPED_ENVS, EnvSource, UntrustedCodeError, domain_for
from advgym.wrappers.config import cut, loads_json, shown


@dataclass
class EvaluationInputs:
    """What is evaluated, and where its env and data came from."""

    policy: Path
    env_id: str
    env_config: dict[str, Any]
    run_dir: Path | None = None
    """The training run directory the policy sits in (None: a lone zip)."""
    data_dir: Path | None = None
    avf_path: Path | None = None
    theta: np.ndarray | None = None
    """θ the AVF is queried at (None: the final agent)."""
    theta_source: str = "final agent (progress 1, noise 0)"
    zoo: ZooRun | None = None
    """The rl-zoo3 run folder the policy sits in (its env id and ``vecnormalize.pkl``), if it does."""
    env_source: EnvSource = USER
    """Which data files named ``env_id`` and ``env_config`` (they may not choose code), or the user."""
    data_given: bool = False
    """Whether the user named ``data_dir`` (``--data``), rather than it being the run directory's ``dataset/``."""


def find_run_dir(policy: Path) -> Path | None:
    """Return the run directory of ``policy``: its directory or the parent of ``checkpoints/``, if it has data."""
    candidates = [policy.parent]
    if policy.parent.name == "checkpoints":
        candidates.append(policy.parent.parent)
    for candidate in candidates:
        if (candidate / "dataset" / "meta.json").is_file() or index_path(candidate / "checkpoints").is_file():
            return candidate
    return None


EVALUATION_FILE = "evaluation.json"
"""A run directory's optional evaluation configuration: ``{"env_config": {...}}``."""


def read_evaluation_config(path: Path) -> dict[str, Any]:
    """The ``env_config`` of a run's ``evaluation.json``, checked."""
    try:
        data = loads_json(path.read_text(), str(path))
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict) or not isinstance(data.get("env_config"), dict):
        raise ValueError(f'{path}: expected {{"env_config": {{...}}}}, got {shown(data)}')
    return dict(data["env_config"])


def write_evaluation_config(run_dir: str | os.PathLike[str], env_config: dict[str, Any]) -> Path:
    """Write ``<run_dir>/evaluation.json``: evaluate the run's policies under ``env_config``."""
    path = Path(run_dir) / EVALUATION_FILE
    atomic_write_json(path, {"env_config": dict(env_config)})
    return path


def resolve_inputs(
    policy: str | os.PathLike[str],
    env: str | None = None,
    env_config: dict[str, Any] | None = None,
    data: str | os.PathLike[str] | None = None,
    avf: str | os.PathLike[str] | None = None,
    *,
    trust_code: bool = False,
) -> EvaluationInputs:
    """Fill in what is not given from the policy's run directory.

    The env configuration is ``env_config`` if given, else the run's ``evaluation.json``, else the
    one the dataset was recorded with.

    An env id or configuration read from a file (``meta.json``, ``evaluation.json``, rl-zoo3's ``args.yml`` or
    ``config.yml``) may name only registered ids and plain values: a ``"module:id"`` or an ``entry_point`` there is
    refused, unless ``trust_code`` says the files are trusted to choose the code the env runs.

    Raises:
        FileNotFoundError: the policy, data or AVF path does not exist.
        UntrustedCodeError: a file names a module or an entry point, and ``trust_code`` is False.
        ValueError: the env cannot be told, or the data was recorded on another env.

    """
    policy_path = Path(policy)
    check_policy_file(policy_path)
    run_dir = find_run_dir(policy_path.resolve())
    data_dir = Path(data) if data is not None else None
    if data_dir is None and run_dir is not None and (run_dir / "dataset" / "meta.json").is_file():
        data_dir = run_dir / "dataset"
    if data_dir is not None and data_dir.is_file():
        hint = f"pass its directory, {data_dir.parent}" if data_dir.name == "meta.json" else "pass its directory"
        raise NotADirectoryError(f"the data {data_dir} is a file; a dataset is a directory (meta.json, shards): {hint}")
    if data_dir is not None and not data_dir.is_dir():
        raise FileNotFoundError(f"dataset directory {data_dir} does not exist; pass the dataset/ of a training run")
    meta = read_meta(data_dir) if data_dir is not None else None
    meta_file = data_dir / "meta.json" if data_dir is not None else None
    data_env = meta.get("env_id") if meta is not None else None
    zoo = find_zoo_run(policy_path) if run_dir is None else None
    zoo_env = advgym_env_for(zoo.env_id) if zoo is not None and env is None and data_env is None else None
    zoo_kwargs = False  # whether the zoo run's env_kwargs make the config (then checked below, naming their file)
    zoo_kwargs_field = f"{zoo.env_kwargs_file}: env_kwargs" if zoo is not None else None
    if env is not None:  # a stock id (highway-fast-v0, Hopper-v5, one of register_domain's) -> its domain
        if env_config is None and zoo is not None and zoo.env_kwargs and env.rpartition(":")[2] == zoo.env_id:
            env_config, zoo_kwargs = dict(zoo.env_kwargs), True  # --env names the id the run trained on
        read = EnvSource(env_config=zoo_kwargs_field if zoo_kwargs and not trust_code else None)
        env, env_config = domain_for(env, env_config, source=read)  # from here on, the user's (checked) choice
    env_id = env or data_env or (zoo_env[0] if zoo_env is not None else None)
    id_field = None  # the file and field the env id was read from (None: the user's)
    if env is None and data_env is not None:
        id_field = f"{meta_file}: env_id"
    elif env is None and zoo is not None:
        id_field = f"{zoo.stats_dir / ARGS_FILE}: env"
    if env_id is None:
        raise ValueError(
            f"cannot tell which env {policy_path} was trained on: no run directory with dataset/meta.json beside it "
            "and no rl-zoo3 args.yml; pass --env ID (the id it was trained on, e.g. highway-fast-v0, with "
            "--env-config for the keyword arguments given to gym.make)"
        )
    if env_id.rpartition(":")[2] not in gym.registry:
        known = ", ".join(sorted(i for i in gym.registry if i.startswith("advgym/")))
        raise ValueError(
            f"unknown env id {shown(env_id)}; pass an id a domain wraps ({', '.join(WRAPPED_ENVS)}), an advgym id "
            f"({known}), or 'module:id' for an id your module registers with advgym.wrappers.register_domain"
        )
    if data_env is not None and data_env != env_id:
        raise ValueError(
            f"the dataset {data_dir} was recorded on {shown(data_env)}, not {env_id}; pass data from {env_id}"
        )
    config_field: str | None = None  # the file and field the configuration was read from (None: the user's)
    if env_config is not None:
        config = dict(env_config)
    elif run_dir is not None and (run_dir / EVALUATION_FILE).is_file():
        config = read_evaluation_config(run_dir / EVALUATION_FILE)
        config_field = f"{run_dir / EVALUATION_FILE}: env_config"
    elif zoo is not None:  # the domain's mapping of the stock env, with the env_kwargs the policy was trained with
        config = {**(zoo_env[1] if zoo_env is not None else {}), **zoo.env_kwargs}
        zoo_kwargs, config_field = bool(zoo.env_kwargs), zoo_kwargs_field
    else:
        config = dict((meta or {}).get("env_config") or {})
        config_field = f"{meta_file}: env_config" if meta is not None else None
    source = USER if trust_code else EnvSource(env_id=id_field, env_config=config_field)
    domain_for(env_id, config, source=source)  # a file naming code is refused now, before anything runs
    if zoo is not None and zoo_kwargs:
        _check_zoo_env_kwargs(zoo, env_id, config, source)
    avf_path = Path(avf) if avf is not None else None
    if avf_path is not None and not avf_path.exists():
        raise FileNotFoundError(f"AVF {avf_path} does not exist; pass a directory written by AVF.save")
    inputs = EvaluationInputs(policy_path, env_id, config, run_dir, data_dir, avf_path, zoo=zoo, env_source=source,
                              data_given=data is not None)  # fmt: skip
    if run_dir is not None and index_path(run_dir / "checkpoints").is_file():
        for entry in read_index(run_dir / "checkpoints"):
            if entry.path.resolve() == policy_path.resolve():
                inputs.theta = entry.theta
                inputs.theta_source = f"checkpoints/index.json (progress {entry.progress:g}, noise {entry.noise:g})"
    return inputs


def _check_zoo_env_kwargs(zoo: ZooRun, env_id: str, config: dict[str, Any], source: EnvSource) -> None:
    """Make ``env_id`` with the rl-zoo3 run's env_kwargs once: a bad one is refused now, naming its file."""
    try:
        EnvSpec(env_id=env_id, kwargs=config, source=source).make().close()
    except UntrustedCodeError:
        raise
    except (TypeError, ValueError) as e:
        reason = " ".join(str(e).split()).split(" was raised from the environment creator")[0]
        raise ValueError(
            f"{zoo.env_kwargs_file}: env_kwargs {shown(zoo.env_kwargs)} do not make {env_id} ({cut(reason)}); fix them "
            "there, or pass the env's configuration with --env-config"
        ) from e


def default_out_dir(inputs: EvaluationInputs, mode: str, seed: int, estimator: str = "avf") -> Path:
    """``advgym-out/<run>-<policy stem>-<mode>-seed<seed>`` (without ``<run>-`` for a lone zip).

    An estimator other than the default ``"avf"`` is named after the mode (``...-estimate-adaptive-seed0``),
    so its report does not overwrite the default estimator's.
    """
    stem = inputs.policy.name.removesuffix(".zip")
    run = inputs.run_dir if inputs.run_dir is not None else inputs.zoo.run_dir if inputs.zoo is not None else None
    prefix = f"{run.name}-" if run is not None else ""
    which = "" if estimator == "avf" else f"-{estimator}"
    return Path("advgym-out") / f"{prefix}{stem}-{mode}{which}-seed{seed}"
