"""Gymnasium wrappers that give environments controllable initial conditions and failure flags.

Importing this package registers the advgym domains with Gymnasium (idempotently):
``advgym/CartPole-v0``, ``advgym/Highway-v0``, ``advgym/HumanoidStand-v0``.
"""

from __future__ import annotations

import gymnasium as gym
from advgym.wrappers.base import InitialConditionWrapper
from advgym.wrappers.noise import ExplorationNoise

__all__ = [
    "CartPoleScenario",
    "ExplorationNoise",
    "HighwayScenario",
    "HumanoidStandScenario",
    "InitialConditionWrapper",
    "register_envs",
]

ENTRY_POINTS = {
    "advgym/CartPole-v0": "advgym.wrappers.cartpole:make_cartpole",
    "advgym/Highway-v0": "advgym.wrappers.highway:make_highway",
    "advgym/HumanoidStand-v0": "advgym.wrappers.humanoid:make_humanoid_stand",
    "advgym/Synthetic-v0": "advgym.wrappers.synthetic:make_synthetic",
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
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


register_envs()
