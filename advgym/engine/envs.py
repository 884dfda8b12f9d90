"""Resolve the ``env`` argument of the evaluation API (an id, a factory or an instance) into an env.

Every evaluation entry point takes ``env`` as an env id (``"advgym/CartPole-v0"``), a zero-argument
factory returning an env, or an env instance. :func:`make_env` turns any of those into an env that
carries an :class:`~advgym.wrappers.InitialConditionWrapper`; :func:`env_spec` turns it into an
:class:`EnvSpec`, a small picklable recipe a worker process uses to build its own copy.

``gym.make`` puts Gymnasium's checker wrappers around our wrapper, and in Gymnasium 1.x a wrapper does
not forward attribute access, so reach the initial-condition API through
:func:`get_initial_condition_wrapper`:

Example:
    >>> import advgym
    >>> from advgym.engine.envs import get_initial_condition_wrapper, make_env
    >>> env = make_env("advgym/CartPole-v0")
    >>> get_initial_condition_wrapper(env).initial_condition_names[0]
    'cart_position'

"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Union

import gymnasium as gym

import advgym.wrappers  # noqa: F401  (registers the advgym/* ids)
from advgym.wrappers import USER, EnvSource, domain_for
from advgym.wrappers.base import InitialConditionWrapper
from advgym.wrappers.registry import OWN_ENV_GUIDE

EnvLike = Union[str, Callable[[], gym.Env], gym.Env]  # noqa: UP007  (a runtime alias; py3.10 needs Union here)
"""What the evaluation API accepts as ``env``: an env id, a zero-argument factory or an env."""


def _registered_advgym_ids() -> list[str]:
    return sorted(env_id for env_id in gym.registry if env_id.startswith("advgym/"))


def get_initial_condition_wrapper(env: gym.Env) -> InitialConditionWrapper:
    """Return the :class:`InitialConditionWrapper` inside ``env`` (through any outer wrappers).

    Raises:
        ValueError: if no wrapper in the chain is an ``InitialConditionWrapper``.

    """
    current: Any = env
    while True:
        if isinstance(current, InitialConditionWrapper):
            return current
        if not isinstance(current, gym.Wrapper):
            break
        current = current.env
    name = env.spec.id if env.spec is not None else env
    raise ValueError(
        f"env {name} has no InitialConditionWrapper (no domain wraps it: no x, no failure flag); pass the id "
        f"of an advgym domain or a stock id one wraps (advgym.wrappers.WRAPPED_ENVS), or make it a domain as the "
        f"guide {OWN_ENV_GUIDE} shows (an InitialConditionWrapper subclass, mapped with register_domain)"
    )


def _make_from_id(env_id: str, kwargs: dict[str, Any], source: EnvSource = USER) -> gym.Env:
    # A stock id (highway-fast-v0, Hopper-v5, ...) makes its domain; what a data file named may not choose code.
    domain, config = domain_for(env_id, kwargs, source=source)
    if domain.rpartition(":")[2] not in gym.registry:
        raise ValueError(f"unknown env id {env_id!r}; registered advgym ids: {', '.join(_registered_advgym_ids())}")
    return gym.make(domain, **(config or {}))


def make_env(env: EnvLike) -> gym.Env:
    """Build (or pass through) the env described by ``env`` and check it has initial conditions.

    Args:
        env: An env id registered with Gymnasium (the ``advgym/*`` ids exist once ``advgym`` is
            imported; a stock id :data:`~advgym.wrappers.WRAPPED_ENVS` maps, such as ``"highway-fast-v0"``,
            makes its domain), a zero-argument callable returning an env, or an env instance (returned as is).

    Returns:
        The env; :func:`get_initial_condition_wrapper` reaches its initial-condition API.

    Raises:
        ValueError: for an unknown id, a factory that returns no env, or an env without an
            ``InitialConditionWrapper``.

    """
    if isinstance(env, str):
        made = _make_from_id(env, {})
    elif isinstance(env, gym.Env):
        made = env
    elif callable(env):
        made = env()
        if not isinstance(made, gym.Env):
            raise ValueError(f"env factory {env!r} returned {type(made).__name__}, expected a gymnasium.Env")
    else:
        raise ValueError(f"env must be an env id, a zero-argument factory or a gymnasium.Env, got {env!r}")
    get_initial_condition_wrapper(made)
    return made


@dataclass(frozen=True)
class EnvSpec:
    """A picklable recipe for an env: a Gymnasium spec/id with kwargs, or a picklable factory/instance.

    Exactly one of ``env_id`` and ``factory`` is set. ``factory`` may also hold a picklable env
    instance, which :meth:`make` returns as is (a copy, once unpickled in a worker).
    """

    env_id: str | gym.envs.registration.EnvSpec | None = None
    """A registered id, or a full Gymnasium spec (id, kwargs and additional wrappers)."""
    kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments for ``gym.make`` (only with an id string)."""
    factory: Callable[[], gym.Env] | gym.Env | None = None
    """A zero-argument factory, or an env instance."""
    source: EnvSource = USER
    """Who named ``env_id`` and ``kwargs``: the user, or a data file, which may not choose code
    (:class:`~advgym.wrappers.registry.UntrustedCodeError`)."""

    def make(self) -> gym.Env:
        """Build the env this spec describes."""
        if self.env_id is not None:
            if isinstance(self.env_id, str):
                return make_env(_make_from_id(self.env_id, self.kwargs, self.source))
            return make_env(gym.make(self.env_id))
        assert self.factory is not None
        return make_env(self.factory)

    @property
    def name(self) -> str:
        """A short human-readable name (the env id where there is one)."""
        if isinstance(self.env_id, str):
            return self.env_id
        if self.env_id is not None:
            return self.env_id.id
        return getattr(self.factory, "__name__", type(self.factory).__name__)


def _is_picklable(obj: object) -> bool:
    try:
        pickle.dumps(obj)
    except Exception:
        return False
    return True


def _remade_by_id(spec: gym.envs.registration.EnvSpec) -> bool:
    """Whether ``gym.make(spec.id, **spec.kwargs)`` makes an env of exactly this Gymnasium ``spec``.

    A domain's entry point returns its :class:`InitialConditionWrapper` itself, so the spec lists that
    wrapper without constructor arguments and ``gym.make(spec)`` cannot rebuild it (and would add a second
    time limit); made by id and kwargs, the entry point applies it again. Made once here, in the caller's
    process, so an env that does not rebuild is known before any episode runs.
    """
    try:
        pickle.dumps(dict(spec.kwargs))
        fresh = gym.make(spec.id, **spec.kwargs)
    except Exception:  # kwargs that do not pickle, or an id that no longer makes
        return False
    same = fresh.spec == spec
    fresh.close()
    return same


def env_spec(env: EnvLike) -> EnvSpec:
    """Return an :class:`EnvSpec` from which a worker process can rebuild ``env``.

    An id is kept as an id. A factory is kept if it pickles (a module-level function or a
    ``functools.partial`` of one). An instance made by ``gym.make`` is rebuilt from its id and kwargs when
    it is an advgym domain they make again (:func:`_remade_by_id`: every domain made by id, those an
    rl-zoo3 folder or a stock id names included), else from its Gymnasium spec when every wrapper in it
    records its constructor arguments; otherwise the instance itself is used if it pickles.

    Raises:
        ValueError: if ``env`` can be neither rebuilt nor pickled; pass an env id or a module-level
            factory instead (or run with ``workers=1``).

    """
    if isinstance(env, str):
        _make_from_id(env, {}).close()  # fail early, in the caller's process, on a bad id
        return EnvSpec(env_id=env)
    if isinstance(env, gym.Env):
        spec = env.spec
        # advgym's ids are registered in every worker (it imports advgym); another module's might not be.
        if spec is not None and spec.id.startswith("advgym/") and spec.additional_wrappers and _remade_by_id(spec):
            return EnvSpec(env_id=spec.id, kwargs=dict(spec.kwargs))
        if spec is not None and all(w.kwargs is not None for w in spec.additional_wrappers):
            return EnvSpec(env_id=spec)
        if _is_picklable(env):
            return EnvSpec(factory=env)
        raise ValueError(
            f"env {env} cannot be sent to worker processes (no rebuildable Gymnasium spec and not picklable); "
            "pass an env id or a module-level zero-argument factory, or use workers=1"
        )
    if callable(env):
        if _is_picklable(env):
            return EnvSpec(factory=env)
        raise ValueError(
            f"env factory {env!r} cannot be sent to worker processes (not picklable, e.g. a lambda or a local "
            "function); pass an env id or a module-level function (functools.partial works), or use workers=1"
        )
    raise ValueError(f"env must be an env id, a zero-argument factory or a gymnasium.Env, got {env!r}")


def env_name(env: gym.Env) -> str:
    """Name ``env`` for messages: its id if ``gym.make`` made it, else its wrapper's class name."""
    if env.spec is not None:
        return env.spec.id
    return type(get_initial_condition_wrapper(env)).__name__
