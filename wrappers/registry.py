"""The one registry that maps an env id a policy was trained on to the advgym domain that evaluates it.

A policy trained on ``gym.make("highway-fast-v0", config={...})`` or ``gym.make("Hopper-v5")`` is
evaluated on a domain that *is* that env plus controllable initial conditions and a failure flag:
:data:`WRAPPED_ENVS` says which domain and with which keyword arguments, and the keyword arguments
the user gave ``gym.make`` are passed on. :func:`register_domain` adds a user's own env;
:func:`make_domain` builds the domain for any id.

Example:
    >>> from advgym.wrappers import domain_for, make_domain
    >>> domain_for("Hopper-v5", {"reset_noise_scale": 0.01})
    ('advgym/StockLocomotion-v0', {'env_id': 'Hopper-v5', 'reset_noise_scale': 0.01})
    >>> env = make_domain("highway-fast-v0", config={"vehicles_count": 10})
    >>> env.spec.id
    'advgym/StockHighway-v0'

"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
from advgym.wrappers.config import check_plain, check_positive, cut, shown

STOCK_HIGHWAY_IDS = (
    "highway-v0",
    "highway-fast-v0",
    "merge-v0",
    "merge-v1",
    "merge-generic-v0",
    "roundabout-v0",
    "roundabout-v1",
    "roundabout-generic-v0",
    "intersection-v0",
    "intersection-v2",
)
"""highway-env ids the ``advgym/StockHighway-v0`` domain takes (single agent, IDM/MOBIL traffic)."""

LOCOMOTION_IDS = (
    "Hopper-v5",
    "Walker2d-v5",
    "Ant-v5",
    "Humanoid-v5",
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v5",
)
"""Gymnasium MuJoCo ids the ``advgym/StockLocomotion-v0`` domain takes (those with an unhealthy termination)."""

NO_FAILURE = {
    env_id: f"{env_id} never terminates (it has no unhealthy state), so it has no failure for advgym to count"
    for env_id in ("HalfCheetah-v5", "Swimmer-v5", "HumanoidStandup-v5", "Reacher-v5", "Pusher-v5")
}
"""MuJoCo ids refused, and why. A failure predicate of your own (e.g. a flipped HalfCheetah) makes one a
domain: subclass :class:`~advgym.wrappers.InitialConditionWrapper` and :func:`register_domain` it."""

OWN_ENV_GUIDE = "docs/guide/your-own-env.md"
"""The guide that makes an env no domain wraps a domain of its own; every refusal of such an env names it."""

CUSTOM_DOMAIN_ID = "advgym/Custom-v0"
"""The id under which :func:`register_domain`'s domains are made (``entry_point`` among its kwargs)."""

WRAPPED_ENVS: dict[str, tuple[str, dict[str, Any]]] = {
    "CartPole-v0": ("advgym/CartPole-v0", {}),
    "CartPole-v1": ("advgym/CartPole-v0", {}),
    **{env_id: ("advgym/StockHighway-v0", {"env_id": env_id}) for env_id in STOCK_HIGHWAY_IDS},
    **{env_id: ("advgym/StockLocomotion-v0", {"env_id": env_id}) for env_id in LOCOMOTION_IDS},
}
"""Env id a policy was trained on -> (the advgym domain's id, the ``gym.make`` keyword arguments it needs).

The keyword arguments the user gave ``gym.make`` for the trained-on id are added to these
(:func:`domain_for`). The highway-env and MuJoCo domains are those envs themselves, with their own
reset distribution as P_X; the CartPole ids map to ``advgym/CartPole-v0`` with its own P_X and horizon.
"""


STOCK_ENV_DOMAINS = ("advgym/StockHighway-v0", "advgym/StockLocomotion-v0", CUSTOM_DOMAIN_ID)
"""Domains that are the trained-on env itself (its observation, reward, termination and reset distribution),
so an agent can train on them: ``advgym/CartPole-v0`` is not (its own P_X and horizon), so ``CartPole-v1``
trains on ``CartPole-v1``."""


def register_domain(env_id: str, entry_point: str | Callable[..., gym.Env], **kwargs: Any) -> None:
    """Make ``env_id`` (the id your policy was trained on) evaluate through your domain.

    Args:
        env_id: The id to map (what ``advgym-evaluate --env`` is given).
        entry_point: ``"module:callable"`` (or the callable) building your domain, an env with an
            :class:`~advgym.wrappers.InitialConditionWrapper` (often the subclass itself). Worker
            processes import the module by that name, so it must be importable there.
        **kwargs: Keyword arguments the entry point always gets (the user's ``--env-config`` is added).

    Calling it again for the same id replaces the entry.
    """
    if not isinstance(env_id, str) or not env_id:
        raise TypeError(f"env_id must be a non-empty string, got {env_id!r}")
    if isinstance(entry_point, str):
        if ":" not in entry_point:
            raise ValueError(f"entry_point must be 'module:callable', got {entry_point!r}")
        target: str = entry_point
    elif callable(entry_point):
        target = f"{entry_point.__module__}:{entry_point.__qualname__}"
        if "<" in target or entry_point.__module__ == "__main__":
            raise ValueError(
                f"entry_point {entry_point!r} is not importable by name (worker processes import it); define it at "
                "module level in a module the script imports, not in the script run as __main__"
            )
    else:
        raise TypeError(f"entry_point must be 'module:callable' or a callable, got {type(entry_point).__name__}")
    WRAPPED_ENVS[env_id] = (CUSTOM_DOMAIN_ID, {"entry_point": target, **kwargs})


def import_env_module(env_id: str) -> str:
    """Import the module of a ``"module:id"`` env id (Gymnasium's convention) and return the bare id.

    Raises:
        ValueError: the module cannot be imported, or its import raised or exited (one line, naming the module).

    """
    module, sep, name = env_id.rpartition(":")
    if not sep:
        return env_id
    try:
        importlib.import_module(module)
    except ImportError as e:
        raise ValueError(
            f"cannot import module {shown(module)} named in env id {shown(env_id)} ({e}); install it or put its "
            "folder on PYTHONPATH (e.g. PYTHONPATH=. advgym-evaluate ...)"
        ) from e
    except (Exception, SystemExit) as e:  # its own code failed (a SyntaxError, a raise, sys.exit): not a traceback
        what = (
            f"exited (sys.exit({shown(e.code)}))"
            if isinstance(e, SystemExit)
            else f"raised {type(e).__name__}: {cut(str(e))}"
        )
        raise ValueError(
            f"importing module {shown(module)} named in env id {shown(env_id)} {what}; fix that module"
        ) from None
    return name


class UntrustedCodeError(ValueError):
    """A data file named code to import or call: a ``"module:id"`` env id, or an ``entry_point``.

    advgym's data files (a dataset's ``meta.json``, ``failures.csv``, an rl-zoo3 ``args.yml`` or ``config.yml``, a
    run's ``evaluation.json``) may name only registered env ids and plain values. The code an env runs is chosen by
    the user, on the command line or in Python, or by a file the user trusts explicitly
    (``resolve_inputs(..., trust_code=True)``).
    """


@dataclass(frozen=True)
class EnvSource:
    """Who named an env's id and its configuration: the user (``None``), or a data file (its path and field).

    A part a data file named may not choose code (:func:`domain_for` refuses it with :class:`UntrustedCodeError`).
    """

    env_id: str | None = None
    """The file and field that named the env id (``"run/dataset/meta.json: env_id"``); None: the user did."""
    env_config: str | None = None
    """The file and field that gave the configuration (``"failures.csv row 3: env_config"``); None: the user did."""


USER = EnvSource()
"""An env the user named (command line or Python): its id may be ``"module:id"``, its config an ``entry_point``."""


def _shown(value: object, limit: int = 200) -> str:
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _refuse_module_from_file(env_id: str, source: EnvSource) -> None:
    module, sep, _ = env_id.rpartition(":")
    if sep and source.env_id is not None:
        raise UntrustedCodeError(
            f"{source.env_id} = {_shown(env_id)} names the module {_shown(module)} to import; a data file may name "
            "only a registered env id, never code"
        )


def _refuse_entry_point_from_file(name: str, env_config: dict[str, Any] | None, source: EnvSource) -> None:
    """An ``entry_point`` a data file gives is refused unless it is the one the user's own registration names."""
    if source.env_config is None or not env_config or "entry_point" not in env_config:
        return
    registered = WRAPPED_ENVS.get(name, ("", {}))[1].get("entry_point")
    if env_config["entry_point"] != registered:
        raise UntrustedCodeError(
            f"{source.env_config}.entry_point = {_shown(env_config['entry_point'])} names code to import and call; "
            "a data file may name only a registered env id and plain values, never code"
        )


def domain_for(
    env_id: str, env_config: dict[str, Any] | None = None, *, source: EnvSource = USER
) -> tuple[str, dict[str, Any] | None]:
    """The domain id and ``gym.make`` keyword arguments that evaluate a policy trained on ``env_id``.

    ``env_id`` may be ``"module:id"``: the module is imported first (it may call
    :func:`register_domain`). An id :data:`WRAPPED_ENVS` maps gives its domain, with ``env_config`` (the
    keyword arguments the user gave ``gym.make``) added to the entry's; any other id is returned as is
    (``module:`` prefix kept, so ``gym.make`` imports it in worker processes) with ``env_config`` unchanged.

    Every env advgym makes from an id is resolved here, so this is where a data file is kept from choosing code:
    a part of the spec ``source`` says a file named may not be ``"module:id"`` nor give an ``entry_point`` (other
    than the one the user's :func:`register_domain` gave the id). It is also where every configuration is checked
    for what no env takes (:mod:`advgym.wrappers.config`); the domain checks its own keys when made.

    Raises:
        UntrustedCodeError: a data file named a module or an entry point.
        ValueError: the module cannot be imported, or the id has no failure to count; ``env_config`` holds a
            non-finite number, is nested too deeply, or sets ``max_episode_steps`` to a non-positive number.

    """
    check_plain(env_config or {}, "env_config")
    check_positive({k: v for k, v in (env_config or {}).items() if k == "max_episode_steps"}, "env_config")
    _refuse_module_from_file(env_id, source)
    name = import_env_module(env_id)
    _refuse_entry_point_from_file(name, env_config, source)
    if name in NO_FAILURE and name not in WRAPPED_ENVS:
        raise ValueError(f"{NO_FAILURE[name]}; to define one, see the guide {OWN_ENV_GUIDE} (register_domain)")
    if name not in WRAPPED_ENVS:
        return env_id, env_config  # "module:id" kept: gym.make imports the module in worker processes too
    domain, base = WRAPPED_ENVS[name]
    return domain, {**base, **(env_config or {})}


def training_domain_for(env_id: str, env_config: dict[str, Any] | None = None) -> tuple[str, dict[str, Any]]:
    """The id and ``gym.make`` keyword arguments to train an agent for ``env_id`` on, recording x and C.

    A stock id whose domain is that env itself (:data:`STOCK_ENV_DOMAINS`: highway-env's, Gymnasium MuJoCo's,
    :func:`register_domain`'s) gives its domain, so training episodes start from the stock reset and carry x
    and the failure flag; any other id (an advgym domain, ``CartPole-v1``) is trained on as it is.
    """
    domain, config = domain_for(env_id, env_config)
    if domain in STOCK_ENV_DOMAINS:
        return domain, config or {}
    return env_id, dict(env_config or {})


def make_domain(env_id: str, **config: Any) -> gym.Env:
    """Build the domain that evaluates a policy trained on ``env_id``, with ``config`` as given to ``gym.make``.

    ``env_id`` is a stock id :data:`WRAPPED_ENVS` maps (``"highway-fast-v0"``, ``"Hopper-v5"``), one
    :func:`register_domain` added, or an advgym domain id.
    """
    domain, kwargs = domain_for(env_id, config)
    return gym.make(domain, **(kwargs or {}))


def make_custom_domain(entry_point: str, **kwargs: Any) -> gym.Env:
    """Entry point of ``advgym/Custom-v0``: import ``entry_point`` (``"module:callable"``) and call it with kwargs."""
    from gymnasium.envs.registration import load_env_creator

    try:
        factory = load_env_creator(entry_point)
    except (ImportError, AttributeError, ValueError) as e:
        raise ValueError(f"cannot load the domain entry point {shown(entry_point)} ({e})") from e
    env = factory(**kwargs)
    if not isinstance(env, gym.Env):
        raise ValueError(
            f"domain entry point {shown(entry_point)} returned {type(env).__name__}, expected a gymnasium.Env"
        )
    return env
