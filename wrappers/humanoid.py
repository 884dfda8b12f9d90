"""MuJoCo Humanoid Stand: stand without falling from a perturbed start (the paper's Humanoid Stand)."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from advgym.wrappers.base import (
    InitialConditionWrapper,
    box_mixture_component_of,
    box_mixture_from_uniform,
    check_fraction,
    check_int,
)
from advgym.wrappers.config import check_arguments, shown
from gymnasium import spaces

_ROOT_QPOS = ("root_z", "root_qw", "root_qx", "root_qy", "root_qz")
_ROOT_QVEL = ("root_vx", "root_vy", "root_vz", "root_wx", "root_wy", "root_wz")
RENDER_SIZE = (320, 240)
"""Width and height of a rendered frame [px]."""


class HumanoidStandScenario(InitialConditionWrapper):
    """Gymnasium ``Humanoid-v5`` with the forward reward off; id ``advgym/HumanoidStand-v0``.

    x is the perturbation added to the standing start pose, 45 components:

    * ``qpos:<name>`` (22): the torso height ``root_z``, the four torso quaternion entries
      (renormalised by MuJoCo, as Gymnasium's own reset noise is) and the 17 joint angles [rad];
    * ``qvel:<name>`` (23): the torso's linear and angular velocity and the 17 joint velocities.

    The root's horizontal position is not perturbed (the task is invariant to it).

    P_X: ``x = s * u`` with ``u`` uniform on [-1, 1]^45 and a per-episode scale ``s`` that is
    ``small_scale`` (default 0.02) with probability ``1 - hard_fraction`` and ``large_scale``
    (default 0.1) with probability ``hard_fraction`` (default 0.01): most starts are small jolts a
    trained stander absorbs, a few are shoves that can topple it.
    ``initial_condition_space`` is the box ±``large_scale``.

    Failure C: the torso height leaves (1.0, 2.0) m — the humanoid falls — within ``horizon``
    steps (default 200 = 3 s of simulation). 200 steps is long enough that balance must be held
    (a passive body falls within ≈ 40 steps; a shove of scale 0.1 topples the committed agent at a
    median of ≈ 60 steps) and short enough for ≈ 0.1 s episodes here.

    Robustness (``info["robustness"]``): the torso height's margin to the healthy range [m],
    ``min(z - 1.0, 2.0 - z)``; ≤ 0 exactly when the humanoid has fallen (or left the range upwards).
    ``latent_dim`` is 46: the first coordinate picks the scale, the other 45 the point in its box.

    The committed agent (``examples/agents/humanoid``, PPO, 6M steps) was trained with
    ``horizon=300, hard_fraction=0.1`` (recorded in its dataset's meta; its ``evaluation.json``
    names these defaults as the P_X to evaluate under). Under the defaults it falls in 311 of 20,000
    episodes (p ≈ 0.016): 186 falls come from small jolts (p ≈ 0.009 there), 125 from the 1 % of
    shoves (p ≈ 0.64) (``python benchmarks/strata.py --domain humanoid``, on the committed pools).

    ``stance_cost_weight`` (default 0, off) is a training aid: the reward also pays
    ``stance_cost_weight ×`` :func:`stance_cost` per step (torso linear and angular velocity and
    joint velocities), a reward for a body that comes to rest. It changes the reward only, never
    x, P_X or C, so an agent trained with it is evaluated under the same domain.

    The observation is Humanoid-v5's 45-dimensional position and velocity part (without cinert,
    cvel, qfrc_actuator and cfrc_ext, ``full_observation=False``), with which PPO learns to stand
    here; ``full_observation=True`` gives the stock 348 dimensions.

    Rendered (``render_mode="rgb_array"``), it shows 320×240 frames from the model's ``track``
    camera, which follows the body's centre of mass from the side (MuJoCo ``trackcom``), so a fall
    stays in the frame; Gymnasium's default free camera stays where the body started.
    """

    def __init__(
        self,
        horizon: int = 200,
        small_scale: float = 0.02,
        large_scale: float = 0.1,
        hard_fraction: float = 0.01,
        full_observation: bool = False,
        stance_cost_weight: float = 0.0,
        render_mode: str | None = None,
    ) -> None:
        check_arguments(HumanoidStandScenario.__init__, locals(), "advgym/HumanoidStand-v0")  # a bool is not a number
        check_int("horizon", horizon)
        if not isinstance(stance_cost_weight, (int, float)) or isinstance(stance_cost_weight, bool):
            raise TypeError(f"stance_cost_weight must be a number, got {type(stance_cost_weight).__name__}")
        if not 0.0 <= stance_cost_weight < np.inf:
            raise ValueError(f"stance_cost_weight must be finite and >= 0, got {shown(stance_cost_weight)}")
        if not 0.0 < small_scale <= large_scale:
            raise ValueError(f"need 0 < small_scale <= large_scale, got {shown(small_scale)}, {shown(large_scale)}")
        check_fraction("hard_fraction", hard_fraction)
        reduced = not full_observation
        env = gym.make(
            "Humanoid-v5",
            forward_reward_weight=0.0,
            reset_noise_scale=0.0,
            include_cinert_in_observation=not reduced,
            include_cvel_in_observation=not reduced,
            include_qfrc_actuator_in_observation=not reduced,
            include_cfrc_ext_in_observation=not reduced,
            max_episode_steps=horizon,
            render_mode=render_mode,
            camera_name="track",  # the model's camera that follows the centre of mass (mode="trackcom")
            width=RENDER_SIZE[0],
            height=RENDER_SIZE[1],
            disable_env_checker=True,
        )
        super().__init__(env)
        self.horizon = horizon
        self.small_scale = small_scale
        self.large_scale = large_scale
        self.hard_fraction = hard_fraction
        self.full_observation = full_observation
        self.stance_cost_weight = float(stance_cost_weight)
        model = env.unwrapped.model  # type: ignore[attr-defined]
        joints = [model.joint(j).name for j in range(1, model.njnt)]
        self.initial_condition_names = tuple(f"qpos:{n}" for n in _ROOT_QPOS + tuple(joints)) + tuple(
            f"qvel:{n}" for n in _ROOT_QVEL + tuple(joints)
        )
        self.initial_condition_units = (
            ("m", "", "", "", "") + ("rad",) * len(joints) + ("m/s",) * 3 + ("rad/s",) * (3 + len(joints))
        )
        self._nq, self._nv = model.nq, model.nv
        d = len(self.initial_condition_names)
        assert d == (self._nq - 2) + self._nv
        self.initial_condition_space = spaces.Box(-large_scale, large_scale, shape=(d,), dtype=np.float64)

    def config(self) -> dict[str, Any]:
        return {
            "horizon": self.horizon,
            "small_scale": self.small_scale,
            "large_scale": self.large_scale,
            "hard_fraction": self.hard_fraction,
            "full_observation": self.full_observation,
            "stance_cost_weight": self.stance_cost_weight,
        }

    def sample_initial_conditions(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.sample_components(n, rng)[0]

    def sample_components(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw x and its component: ``"hard"`` (a shove, scale ``large_scale``) or ``"nominal"`` (a small jolt)."""
        d = len(self.initial_condition_names)
        hard = rng.random(n) < self.hard_fraction
        scale = np.where(hard, self.large_scale, self.small_scale)
        return scale[:, None] * rng.uniform(-1.0, 1.0, size=(n, d)), np.where(hard, "hard", "nominal").astype(object)

    def component_of(self, initial_conditions: np.ndarray) -> np.ndarray:
        d = len(self.initial_condition_names)
        small, large = np.full(d, self.small_scale), np.full(d, self.large_scale)
        return box_mixture_component_of(initial_conditions, -small, small, -large, large, self.hard_fraction)

    @property
    def latent_dim(self) -> int:  # type: ignore[override]
        return len(self.initial_condition_names) + 1

    def initial_conditions_from_uniform(self, u: np.ndarray) -> np.ndarray:
        d = len(self.initial_condition_names)
        small, large = np.full(d, self.small_scale), np.full(d, self.large_scale)
        return box_mixture_from_uniform(u, -small, small, -large, large, self.hard_fraction)

    def _robustness(self, obs: Any, info: dict) -> float | None:
        mujoco_env = self.env.unwrapped
        low, high = mujoco_env._healthy_z_range  # type: ignore[attr-defined]
        z = float(mujoco_env.data.qpos[2])  # type: ignore[attr-defined]
        return min(z - float(low), float(high) - z)

    def _reset_to(self, initial_condition: np.ndarray, seed: int | None) -> tuple[Any, dict]:
        _, info = self.env.reset(seed=seed)
        mujoco_env = self.env.unwrapped
        qpos = mujoco_env.init_qpos.copy()  # type: ignore[attr-defined]
        qvel = mujoco_env.init_qvel.copy()  # type: ignore[attr-defined]
        n_pos = self._nq - 2
        qpos[2:] += initial_condition[:n_pos]
        qvel += initial_condition[n_pos:]
        mujoco_env.set_state(qpos, qvel)  # type: ignore[attr-defined]
        return mujoco_env._get_obs(), info  # type: ignore[attr-defined]

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step; with ``stance_cost_weight`` > 0 the reward also pays for moving (a training aid)."""
        obs, reward, terminated, truncated, info = super().step(action)
        if self.stance_cost_weight > 0.0:
            qvel = self.env.unwrapped.data.qvel  # type: ignore[attr-defined]
            cost = self.stance_cost_weight * stance_cost(qvel)
            info["stance_cost"] = cost
            reward = float(reward) - cost
        return obs, reward, terminated, truncated, info

    def _is_failure(self, obs: Any, terminated: bool, truncated: bool, info: dict) -> bool:
        return terminated


def stance_cost(qvel: np.ndarray) -> float:
    """How far the body is from a settled stance: ``|v_torso|² + |ω_torso|² + 0.1 |q̇_joints|²``.

    The committed agent's falls under small jolts are slow drifts of a body that never comes to
    rest; this is the cost that pays for resting. It changes the reward only, never x, P_X or C.
    """
    root, joints = qvel[:6], qvel[6:]
    return float(root @ root + 0.1 * (joints @ joints))


def make_humanoid_stand(**kwargs: Any) -> gym.Env:
    """Entry point of ``advgym/HumanoidStand-v0``."""
    return HumanoidStandScenario(**kwargs)
