"""Gymnasium wrappers that give environments controllable initial conditions and failure flags.

Importing this package registers the advgym domains with Gymnasium (idempotently):
``advgym/CartPole-v0``, ``advgym/Highway-v0``, ``advgym/HumanoidStand-v0``.
"""

from __future__ import annotations

import gymnasium as gym
from advgym.wrappers.base import InitialConditionWrapper
from advgym.wrappers.noise import ExplorationNoise

__all__ = [
    "WRAPPED_ENVS",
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

WRAPPED_ENVS: dict[str, tuple[str, dict[str, object]]] = {
    "CartPole-v0": ("advgym/CartPole-v0", {}),
    "CartPole-v1": ("advgym/CartPole-v0", {}),
    "Humanoid-v5": ("advgym/HumanoidStand-v0", {"full_observation": True}),
}
"""The stock Gymnasium id each advgym domain wraps -> (its advgym id, ``gym.make`` keyword arguments).

The one place a policy trained on a stock env (e.g. by rl-zoo3) is matched to the domain that
gives it initial conditions and failure flags with the same observations and actions. The
domain's own P_X and failure definition apply (CartPole-v1's 500-step limit becomes the domain's
horizon; HumanoidStand keeps Humanoid-v5's 348-dim observation but turns the forward reward off).
highway-env's ``highway-fast-v0`` is not listed: ``advgym/Highway-v0`` observes every vehicle, behind
the ego too (``see_behind=True``, one row per vehicle), so a stock highway policy would see other
observations than it was trained on.
"""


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
