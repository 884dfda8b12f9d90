"""Gymnasium wrappers that give environments controllable initial conditions and failure flags.

Importing this package registers the advgym domains with Gymnasium (idempotently):
``advgym/CartPole-v0``, ``advgym/Highway-v0``, ``advgym/HumanoidStand-v0``, and the domains that are
stock envs themselves, ``advgym/StockHighway-v0`` (highway-env's ids) and
``advgym/StockLocomotion-v0`` (Gymnasium MuJoCo's). :data:`WRAPPED_ENVS` maps the id a policy was
trained on to its domain; :func:`register_domain` adds your own env, :func:`make_domain` builds any.
"""

from __future__ import annotations

import gymnasium as gym
from advgym.wrappers.base import InitialConditionWrapper
from advgym.wrappers.noise import ExplorationNoise
from advgym.wrappers.registry import (
    USER,
    WRAPPED_ENVS,
    EnvSource,
    UntrustedCodeError,
    domain_for,
    make_domain,
    register_domain,
)

__all__ = [
    "USER",
    "WRAPPED_ENVS",
    "CartPoleScenario",
    "EnvSource",
    "ExplorationNoise",
    "HighwayScenario",
    "HumanoidStandScenario",
    "InitialConditionWrapper",
    "StockHighwayScenario",
    "StockLocomotionScenario",
    "UntrustedCodeError",
    "domain_for",
    "make_domain",
    "register_domain",
    "register_envs",
]

ENTRY_POINTS = {
    "advgym/CartPole-v0": "advgym.wrappers.cartpole:make_cartpole",
    "advgym/Highway-v0": "advgym.wrappers.highway:make_highway",
    "advgym/HumanoidStand-v0": "advgym.wrappers.humanoid:make_humanoid_stand",
    "advgym/Synthetic-v0": "advgym.wrappers.synthetic:make_synthetic",
    "advgym/StockHighway-v0": "advgym.wrappers.stock_highway:make_stock_highway",
    "advgym/StockLocomotion-v0": "advgym.wrappers.locomotion:make_stock_locomotion",
    "advgym/Custom-v0": "advgym.wrappers.registry:make_custom_domain",
}


def register_envs() -> None:
    """Register the advgym domains with Gymnasium; calling it again does nothing."""
    for env_id, entry_point in ENTRY_POINTS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point)


def __getattr__(name: str) -> object:
    # Domains import their simulators (highway-env, MuJoCo) lazily, on first use.
    if name == "CartPoleScenario":
        from advgym.wrappers.cartpole import CartPoleScenario

        return CartPoleScenario
    if name == "HighwayScenario":
        from advgym.wrappers.highway import HighwayScenario

        return HighwayScenario
    if name == "HumanoidStandScenario":
        from advgym.wrappers.humanoid import HumanoidStandScenario

        return HumanoidStandScenario
    if name == "StockHighwayScenario":
        from advgym.wrappers.stock_highway import StockHighwayScenario

        return StockHighwayScenario
    if name == "StockLocomotionScenario":
        from advgym.wrappers.locomotion import StockLocomotionScenario

        return StockLocomotionScenario
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


register_envs()
