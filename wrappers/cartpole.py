"""CartPole with controllable initial state: the fast domain for tests, the quick start and benchmarks."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from advgym.wrappers.base import (
    InitialConditionWrapper,
    box_mixture_component_of,
    box_mixture_components,
    box_mixture_from_uniform,
    check_fraction,
    check_int,
)
from advgym.wrappers.config import check_arguments
from gymnasium import spaces
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.wrappers import TimeLimit

NAMES = ("cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity")
UNITS = ("m", "m/s", "rad", "rad/s")


class CartPoleScenario(InitialConditionWrapper):
    """Gymnasium CartPole whose episode starts at an explicit state x; id ``advgym/CartPole-v0``.

    x = (cart_position [m], cart_velocity [m/s], pole_angle [rad], pole_angular_velocity [rad/s]).

    P_X is a mixture: with probability ``1 - hard_fraction`` (default 0.95) x is uniform on
    Gymnasium's own start box ±0.05 in every component; otherwise it is uniform on the wide box
    ``initial_condition_space`` = ±0.6 m, ±0.6 m/s, ±0.06 rad, ±0.6 rad/s, whose corners (pole
    falling fast one way while the cart runs the other) are hard or impossible to recover.

    Failure C: the pole falls past 12° or the cart leaves ±2.4 m before the time limit (``horizon``
    steps, default 200); reaching the limit is a success.

    Robustness (``info["robustness"]``): the normalised margin of the state to both limits,
    ``min(1 - |cart_position| / 2.4, 1 - |pole_angle| / 12°)``: 1 at the centre upright, ≤ 0 exactly
    when the state is past a limit (a failure). ``latent_dim`` is 5: the first coordinate picks the
    component of P_X, the other four the point in its box.

    Example:
        >>> import gymnasium as gym, advgym
        >>> env = gym.make("advgym/CartPole-v0")
        >>> obs, info = env.reset(seed=0, options={"initial_condition": [0.0, 0.0, 0.05, 0.0]})
        >>> info["initial_condition"].tolist(), info["failure"]
        ([0.0, 0.0, 0.05, 0.0], False)
        >>> env.reset(seed=0, options={"initial_condition": [0.0, 0.0, 0.1, 0.0]})
        Traceback (most recent call last):
            ...
        ValueError: initial_condition component 'pole_angle' (index 2) = 0.1 lies outside [-0.06, 0.06]
    """

    def __init__(self, horizon: int = 200, hard_fraction: float = 0.05, render_mode: str | None = None) -> None:
        check_arguments(CartPoleScenario.__init__, locals(), "advgym/CartPole-v0")  # a bool is not a number
        check_int("horizon", horizon)
        check_fraction("hard_fraction", hard_fraction)
        super().__init__(TimeLimit(CartPoleEnv(render_mode=render_mode), max_episode_steps=horizon))
        self.horizon = horizon
        self.hard_fraction = hard_fraction
        self._wide = np.array([0.6, 0.6, 0.06, 0.6])
        self._nominal = np.full(4, 0.05)
        self.initial_condition_space = spaces.Box(-self._wide, self._wide, dtype=np.float64)
        self.initial_condition_names = NAMES
        self.initial_condition_units = UNITS

    def config(self) -> dict[str, Any]:
        return {"horizon": self.horizon, "hard_fraction": self.hard_fraction}

    def sample_initial_conditions(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.sample_components(n, rng)[0]

    def sample_components(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        return box_mixture_components(
            rng, n, -self._nominal, self._nominal, -self._wide, self._wide, self.hard_fraction
        )

    def component_of(self, initial_conditions: np.ndarray) -> np.ndarray:
        return box_mixture_component_of(
            initial_conditions, -self._nominal, self._nominal, -self._wide, self._wide, self.hard_fraction
        )

    latent_dim = 5

    def initial_conditions_from_uniform(self, u: np.ndarray) -> np.ndarray:
        return box_mixture_from_uniform(u, -self._nominal, self._nominal, -self._wide, self._wide, self.hard_fraction)

    def _robustness(self, obs: Any, info: dict) -> float | None:
        cartpole = self.env.unwrapped
        assert isinstance(cartpole, CartPoleEnv)
        return cartpole_margin(np.asarray(cartpole.state, dtype=np.float64), cartpole)

    def _reset_to(self, initial_condition: np.ndarray, seed: int | None) -> tuple[Any, dict]:
        _, info = self.env.reset(seed=seed)
        cartpole = self.env.unwrapped
        assert isinstance(cartpole, CartPoleEnv)
        cartpole.state = initial_condition.copy()
        cartpole.steps_beyond_terminated = None
        return np.array(cartpole.state, dtype=np.float32), info

    def _is_failure(self, obs: Any, terminated: bool, truncated: bool, info: dict) -> bool:
        return terminated


def cartpole_margin(state: np.ndarray, cartpole: CartPoleEnv) -> float:
    """``min(1 - |x| / x_threshold, 1 - |θ| / θ_threshold)`` of a CartPole state (≤ 0 past a limit)."""
    return float(
        min(
            1.0 - abs(float(state[0])) / cartpole.x_threshold,
            1.0 - abs(float(state[2])) / cartpole.theta_threshold_radians,
        )
    )


def make_cartpole(horizon: int = 200, hard_fraction: float = 0.05, render_mode: str | None = None) -> gym.Env:
    """Entry point of ``advgym/CartPole-v0``."""
    return CartPoleScenario(horizon=horizon, hard_fraction=hard_fraction, render_mode=render_mode)
