r"""rl-zoo3 run folders: what ``python -m rl_zoo3.train`` wrote beside a model, read as rl-zoo3's ``enjoy`` reads it.

rl-zoo3 (``python -m rl_zoo3.train --algo ppo --env CartPole-v1 -f logs``) saves a run as::

    logs/ppo/CartPole-v1_1/CartPole-v1.zip       the final model (also best_model.zip, rl_model_<n>_steps.zip)
    logs/ppo/CartPole-v1_1/CartPole-v1/args.yml   the command's arguments: algo, env, env_kwargs, seed, ...
    logs/ppo/CartPole-v1_1/CartPole-v1/config.yml the hyperparameters: normalize, frame_stack, env_wrapper, ...
    logs/ppo/CartPole-v1_1/CartPole-v1/vecnormalize.pkl  VecNormalize statistics, when ``normalize`` is set

:func:`find_zoo_run` reads the two YAML files of the folder a model zip sits in, and
:func:`load_zoo_normalizer` turns ``vecnormalize.pkl`` into an
:class:`~advgym.engine.policies.ObservationNormalizer`, which applies it as ``enjoy`` does (observations
normalised and clipped with the saved statistics, which stay frozen; rewards untouched). The env id
rl-zoo3 trained on maps to the advgym domain that wraps it through
:data:`advgym.wrappers.WRAPPED_ENVS` (``CartPole-v1`` → ``advgym/CartPole-v0``).

Security: the YAML files are written by ``yaml.dump`` of Python objects (``!!python/...`` tags);
they are read with a safe loader that turns those tags into plain data and never imports or runs
anything. ``vecnormalize.pkl`` is a pickle: loading it, like loading an SB3 zip, runs code from the
file, so only load folders you trust. It is loaded only through SB3's ``VecNormalize.load``.

Example:
    >>> from pathlib import Path
    >>> from advgym.data.zoo import advgym_env_for, read_zoo_yaml
    >>> path = Path("/tmp/advgym-doctest-args.yml")
    >>> _ = path.write_text("!!python/object/apply:collections.OrderedDict\n- - - env\n    - CartPole-v1\n")
    >>> read_zoo_yaml(path)
    {'env': 'CartPole-v1'}
    >>> advgym_env_for("CartPole-v1")
    ('advgym/CartPole-v0', {})

"""

from __future__ import annotations

import ast
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from advgym.common.hashing import file_sha256, json_sha256
from advgym.engine.envs import EnvSpec
from advgym.engine.policies import ObservationNormalizer, Policy, load_policy
from advgym.wrappers import USER, WRAPPED_ENVS, EnvSource

__all__ = [
    "ZooRun",
    "advgym_env_for",
    "build_policy",
    "build_policy_for",
    "find_zoo_run",
    "load_zoo_normalizer",
    "policy_identity",
    "read_zoo_yaml",
]

ARGS_FILE, CONFIG_FILE, VECNORMALIZE_FILE = "args.yml", "config.yml", "vecnormalize.pkl"
UNSUPPORTED_HYPERPARAMETERS = ("frame_stack", "env_wrapper", "vec_env_wrapper")
"""config.yml keys that change the observations in ways advgym does not reproduce (it refuses them)."""


class _ZooLoader(yaml.SafeLoader):
    """A safe loader that reads rl-zoo3's ``!!python/...`` tags as plain data, importing nothing."""


def _python_object(loader: yaml.SafeLoader, suffix: str, node: yaml.Node) -> Any:
    if isinstance(node, yaml.SequenceNode):
        args = loader.construct_sequence(node, deep=True)
        state: dict[str, Any] = {}
    elif isinstance(node, yaml.MappingNode):
        mapping = loader.construct_mapping(node, deep=True)
        args, state = list(mapping.get("args", [])), dict(mapping.get("state") or {})
    else:
        return loader.construct_scalar(node)  # type: ignore[arg-type]
    if suffix.endswith("OrderedDict") or suffix == "dict":
        return dict(args[0]) if args else {}
    if len(args) == 1 and isinstance(args[0], (str, int, float)):  # a str subclass (e.g. an EnvironmentName)
        return args[0]
    return {"python_object": suffix, "args": args, "state": state}


for _tag in ("tag:yaml.org,2002:python/object/apply:", "tag:yaml.org,2002:python/object/new:"):
    _ZooLoader.add_multi_constructor(_tag, _python_object)
_ZooLoader.add_multi_constructor("tag:yaml.org,2002:python/", lambda loader, suffix, node: f"<python/{suffix}>")
_ZooLoader.add_constructor(
    "tag:yaml.org,2002:python/tuple", lambda loader, node: tuple(loader.construct_sequence(node))
)


def read_zoo_yaml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read an rl-zoo3 ``args.yml`` or ``config.yml`` into a plain dict, safely (no code runs)."""
    try:
        data = yaml.load(Path(path).read_text(encoding="utf-8"), Loader=_ZooLoader)  # a SafeLoader subclass
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a YAML file rl-zoo3 writes ({' '.join(str(e).split())})") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of names to values, got {type(data).__name__}")
    return data


@dataclass(frozen=True)
class ZooRun:
    """One rl-zoo3 run folder ``logs/<algo>/<Env>_<n>/`` and what its files say."""

    run_dir: Path
    """``logs/<algo>/<Env>_<n>``: the models live here."""
    stats_dir: Path
    """``<run_dir>/<Env>``: args.yml, config.yml, vecnormalize.pkl."""
    algo: str
    """rl-zoo3's algorithm name (``ppo``, ``tqc``, ``qrdqn``, ...)."""
    env_id: str
    """The Gymnasium id rl-zoo3 trained on (``CartPole-v1``)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    hyperparams: dict[str, Any] = field(default_factory=dict)
    vecnormalize: Path | None = None
    """``vecnormalize.pkl`` when the run normalised observations."""
    env_kwargs_file: Path | None = None
    """The file ``env_kwargs`` came from (args.yml, or config.yml when the command gave none)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (for report.json)."""
        return {"run_dir": str(self.run_dir.resolve()), "stats_dir": str(self.stats_dir.resolve()),
                "algo": self.algo, "env_id": self.env_id, "env_kwargs": self.env_kwargs,
                "normalize": self.hyperparams.get("normalize", False),
                "vecnormalize": None if self.vecnormalize is None else str(self.vecnormalize.resolve())}  # fmt: skip


def _normalize_obs(value: Any, path: Path) -> bool:
    """Whether config.yml's ``normalize`` normalises observations.

    It is a bool or a string (``"{'norm_obs': True}"``, ``"dict(norm_obs=True)"``), which rl-zoo3
    ``eval``s; here it is read as literals only.
    """
    if not isinstance(value, str):
        return bool(value)
    text = value.strip()
    try:
        if text.startswith("dict(") and text.endswith(")"):
            call = ast.parse(text, mode="eval").body
            assert isinstance(call, ast.Call)
            kwargs = {k.arg: ast.literal_eval(k.value) for k in call.keywords}
        else:
            kwargs = ast.literal_eval(text)
    except (ValueError, SyntaxError) as e:
        raise ValueError(f"{path}: cannot read normalize = {value!r}; expected a bool or a dict of literals") from e
    if not isinstance(kwargs, dict):
        raise ValueError(f"{path}: cannot read normalize = {value!r}; expected a bool or a dict of literals")
    return bool(kwargs.get("norm_obs", True))


def find_zoo_run(policy: str | os.PathLike[str]) -> ZooRun | None:
    """The rl-zoo3 run folder a model zip sits in (a sub-folder of its directory holding ``args.yml``), or None.

    Raises:
        ValueError: the folder's files are unreadable, name no env, or ask for a recurrent policy or an
            observation wrapper (``frame_stack``, ``env_wrapper``) advgym does not apply.

    """
    run_dir = Path(policy).resolve().parent
    candidates = sorted(p.parent for p in run_dir.glob(f"*/{ARGS_FILE}"))
    if len(candidates) != 1:
        return None  # rl-zoo3 writes exactly one; anything else is not its layout
    stats = candidates[0]
    args = read_zoo_yaml(stats / ARGS_FILE)
    env_id, algo = args.get("env"), str(args.get("algo", run_dir.parent.name))
    if not isinstance(env_id, str):
        raise ValueError(f"{stats / ARGS_FILE} names no env (its 'env' entry is {env_id!r})")
    hyperparams = read_zoo_yaml(stats / CONFIG_FILE) if (stats / CONFIG_FILE).is_file() else {}
    for key in UNSUPPORTED_HYPERPARAMETERS:
        if hyperparams.get(key):
            raise ValueError(
                f"{stats / CONFIG_FILE} sets {key} = {hyperparams[key]!r}, which changes the observations and which "
                "advgym does not apply; evaluate a run trained without it"
            )
    vecnormalize = None
    if _normalize_obs(hyperparams.get("normalize", False), stats / CONFIG_FILE):
        vecnormalize = stats / VECNORMALIZE_FILE
        if not vecnormalize.is_file():
            raise FileNotFoundError(
                f"{stats / CONFIG_FILE} says the run normalised observations but {vecnormalize} does not exist"
            )
    # As enjoy: config.yml's env_kwargs, replaced by args.yml's when the command gave some.
    env_kwargs, source = hyperparams.get("env_kwargs") or {}, stats / CONFIG_FILE
    if args.get("env_kwargs") is not None:
        env_kwargs, source = args["env_kwargs"], stats / ARGS_FILE
    if not isinstance(env_kwargs, dict) or not all(isinstance(k, str) for k in env_kwargs):
        raise ValueError(f"{source}: env_kwargs must be a mapping of names to values, got {env_kwargs!r}")
    return ZooRun(run_dir, stats, algo, env_id, dict(env_kwargs), hyperparams, vecnormalize, source)


def advgym_env_for(env_id: str) -> tuple[str, dict[str, Any]]:
    """The advgym domain (id, ``gym.make`` keyword arguments) that wraps the stock env ``env_id``.

    Raises:
        ValueError: no advgym domain wraps ``env_id``.

    """
    if env_id.startswith("advgym/"):
        return env_id, {}
    if env_id not in WRAPPED_ENVS:
        known = ", ".join(f"{k} → {v[0]}" for k, v in WRAPPED_ENVS.items())
        raise ValueError(
            f"no advgym domain wraps {env_id!r} (the rl-zoo3 run's env); pass --env ID for one that does "
            f"({known}) or wrap the env in an advgym.wrappers.InitialConditionWrapper"
        )
    advgym_id, config = WRAPPED_ENVS[env_id]
    return advgym_id, dict(config)


def load_zoo_normalizer(path: str | os.PathLike[str], env: Any) -> ObservationNormalizer | None:
    """The observation normalisation in rl-zoo3's ``vecnormalize.pkl``, frozen (None if it normalises no observations).

    Loaded only through SB3's ``VecNormalize.load`` around ``env`` (whose observation shape it checks).
    The file is a pickle: loading it runs code from it, so only load files you trust.

    Raises:
        ValueError: the file is not a VecNormalize pickle, its shape does not fit ``env``, or it
            normalises a Dict observation.

    """
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = DummyVecEnv([lambda: env])
    try:
        normalize = VecNormalize.load(str(path), venv)
    except (AssertionError, ValueError) as e:
        raise ValueError(f"{path} does not fit the env's observations: {' '.join(str(e).split())}") from e
    except Exception as e:  # an unpickling error: not what SB3 wrote
        raise ValueError(f"cannot load {path} with VecNormalize.load ({type(e).__name__}: {e})") from e
    if not normalize.norm_obs:
        return None
    if isinstance(normalize.obs_rms, dict):
        raise ValueError(f"{path} normalises a Dict observation; advgym applies Box observation statistics only")
    rms = normalize.obs_rms
    return ObservationNormalizer(
        mean=np.asarray(rms.mean, dtype=np.float64), var=np.asarray(rms.var, dtype=np.float64),
        clip_obs=float(normalize.clip_obs), epsilon=float(normalize.epsilon),
    )  # fmt: skip


def build_policy(
    policy: Any,
    env: Any,
    *,
    deterministic: bool = True,
    device: str = "cpu",
    zoo: ZooRun | None = None,
) -> Policy:
    """The policy as every advgym path runs it: with everything its folder says, checked against ``env``.

    The one function behind the evaluation, the GIFs, the ``failures.csv`` commands and ``advgym-replay``,
    so a failure replays as it was met. For a path inside an rl-zoo3 run folder (``zoo``, else
    :func:`find_zoo_run`): ``vecnormalize.pkl``'s observation statistics, frozen, as rl-zoo3's ``enjoy``
    applies them (``VecNormalize`` with ``training=False``; reward normalisation does not touch what the
    policy sees); ``frame_stack`` and other wrappers of config.yml are refused by name (:func:`find_zoo_run`).
    For a path elsewhere, ``<name>.obs_norm.npz`` beside it (:func:`~advgym.policies.load_policy`).
    A model, a callable or a :class:`~advgym.policies.Policy` is taken as it is.

    Args:
        policy: A path to an SB3 ``.zip``, an SB3 model, a callable or a Policy.
        env: The env the policy will act in (a ``gym.Env``): its spaces are checked, and the statistics'
            shape against its observations.
        deterministic: Deterministic actions (else sampled, seeded per episode).
        device: Torch device for the model.
        zoo: The rl-zoo3 run the path is in, if already read.

    Raises:
        ValueError: the folder's files are unreadable or ask for what advgym does not apply, or the policy
            does not fit ``env``.

    """
    normalizer = None
    if isinstance(policy, (str, os.PathLike)):
        run = zoo if zoo is not None else find_zoo_run(policy)
        if run is not None and run.vecnormalize is not None:
            normalizer = load_zoo_normalizer(run.vecnormalize, env)
    built = load_policy(policy, deterministic=deterministic, device=device, obs_norm=normalizer)
    built.check_spaces(env)
    return built


def build_policy_for(
    policy: Any, env_id: str, env_config: dict[str, Any] | None = None, *, deterministic: bool = True,
    device: str = "cpu", source: EnvSource = USER,
) -> Policy:  # fmt: skip
    """:func:`build_policy` for ``gym.make(env_id, **env_config)`` (made to check the policy against, then closed).

    ``source`` says which data file named the env, if one did (it may not choose code).
    """
    try:
        env = EnvSpec(env_id=env_id, kwargs=dict(env_config or {}), source=source).make()
    except TypeError as e:
        raise ValueError(f"env {env_id} does not accept the configuration {env_config}: {e}") from e
    try:
        return build_policy(policy, env, deterministic=deterministic, device=device)
    finally:
        env.close()


def policy_identity(policy: str | os.PathLike[str], zoo: ZooRun | None) -> str:
    """What the episodes depend on about a policy file: its SHA-256, and that of rl-zoo3's statistics."""
    identity = file_sha256(policy)
    if zoo is not None and zoo.vecnormalize is not None:
        identity = json_sha256([identity, file_sha256(zoo.vecnormalize)])
    return identity
