"""Gymnasium MuJoCo envs with an unhealthy termination, by their own ids, as domains; id ``advgym/StockLocomotion-v0``.

A policy trained on ``gymnasium.make("Hopper-v5", **kwargs)`` is evaluated on exactly that env (the
same observation, reward, termination and time limit); the domain makes the start explicit. x is the
perturbation the env's ``reset_model`` adds to its initial pose and velocity, and P_X is the env's
own ``reset_noise_scale`` distribution. The ids: the locomotion envs ``Hopper-v5``, ``Walker2d-v5``,
``Ant-v5`` and ``Humanoid-v5`` (failure: the body falls or leaves its healthy range) and the pendulums
``InvertedPendulum-v5`` (failure: the pole's angle leaves ±0.2 rad, or the state is not finite) and
``InvertedDoublePendulum-v5`` (failure: the tip's height falls to 1 or below). Every env of Gymnasium's
MuJoCo suite that terminates does so only at such a state, so its termination is the failure.

Example:
    >>> import gymnasium as gym, advgym
    >>> env = gym.make("advgym/StockLocomotion-v0", env_id="Hopper-v5")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape == gym.make("Hopper-v5").observation_space.shape, info["initial_condition"].shape
    (True, (12,))

"""

from __future__ import annotations

import inspect
from typing import Any

import gymnasium as gym
import numpy as np
from advgym.wrappers.base import InitialConditionWrapper, check_fraction
from advgym.wrappers.config import check_arguments, check_like_defaults, shown
from advgym.wrappers.registry import NO_FAILURE, OWN_ENV_GUIDE
from gymnasium import spaces
from gymnasium.envs.registration import load_env_creator

LOCOMOTION_QVEL_NOISE = {"Hopper-v5": "uniform", "Walker2d-v5": "uniform", "Ant-v5": "normal",
                         "Humanoid-v5": "uniform", "InvertedPendulum-v5": "uniform",
                         "InvertedDoublePendulum-v5": "normal"}  # fmt: skip
"""The ids this domain takes, and how each env's ``reset_model`` draws the velocity noise (its position
noise is uniform on ±``reset_noise_scale`` in all of them; ``"normal"``: ``reset_noise_scale`` × N(0, 1))."""

HARDER_START_SCALES = (1.5, 2.0)
"""Continuation data's harder starts: the reset noise at these multiples of its scale. Near P_X, so the policy
fails there as it fails on P_X's edges (an unhealthy state reached within the first steps), yet often enough to
learn from: the committed InvertedDoublePendulum PPO, which fails 21 of 10,000 stock-env episodes, fails 12 of
143 and 34 of 142 at 1.5× and 2× in its 1,000 continuation episodes (``python benchmarks/idp_avf.py data``)."""

NORMAL_TAIL = 8.0
"""Normal velocity noise is cut at ±8 standard deviations (a draw lands beyond with probability 1.2e-15)."""


class StockLocomotionScenario(InitialConditionWrapper):
    """A Gymnasium MuJoCo env with an unhealthy termination, as ``gym.make(env_id, **kwargs)`` makes it, from an x.

    Args:
        env_id: ``Hopper-v5``, ``Walker2d-v5``, ``Ant-v5``, ``Humanoid-v5``, ``InvertedPendulum-v5`` or
            ``InvertedDoublePendulum-v5``.
        push_fraction: Share of P_X that is a larger push (default 0: P_X is the env's own).
        push_scale: The push's noise scale (default: 10 × the env's ``reset_noise_scale``).
        render_mode: As for ``gym.make``.
        **kwargs: The env's own keyword arguments, as given to ``gym.make`` (``reset_noise_scale``,
            ``healthy_z_range``, ``max_episode_steps``, …).

    x = (``qpos:<i>`` for every position coordinate, ``qvel:<i>`` for every velocity coordinate): the
    noise added to the env's ``init_qpos``/``init_qvel``. P_X: with probability ``1 - push_fraction``
    the env's own reset noise (positions uniform on ±``reset_noise_scale``; velocities the same, or
    ``reset_noise_scale`` × N(0, 1) for Ant and InvertedDoublePendulum), else the same law at ``push_scale``.

    Failure C: the env's unhealthy termination (the body falls, or leaves its healthy range); its time
    limit is a success. ``terminate_when_unhealthy=False`` leaves no failure and is refused.

    Robustness (``info["robustness"]``), for the pendulums, whose failure is one inequality: the tip's
    height above 1 [m] (InvertedDoublePendulum), the pole angle's margin to ±0.2 rad (InvertedPendulum).
    The locomotion envs fail on any of several conditions and report none.
    """

    def __init__(
        self,
        env_id: str = "Hopper-v5",
        push_fraction: float = 0.0,
        push_scale: float | None = None,
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        check_arguments(StockLocomotionScenario.__init__, locals(), "advgym/StockLocomotion-v0")
        if env_id in NO_FAILURE:
            raise ValueError(f"{NO_FAILURE[env_id]}; to define one, see the guide {OWN_ENV_GUIDE} (register_domain)")
        if env_id not in LOCOMOTION_QVEL_NOISE:
            raise ValueError(
                f"env_id {shown(env_id)} is not a MuJoCo id this domain takes; use one of {list(LOCOMOTION_QVEL_NOISE)}"
            )
        if not kwargs.get("terminate_when_unhealthy", True):
            raise ValueError(f"{env_id} with terminate_when_unhealthy=False has no failure (its unhealthy termination)")
        check_fraction("push_fraction", push_fraction)
        check_like_defaults(kwargs, _env_defaults(env_id), env_id)
        env = gym.make(env_id, render_mode=render_mode, disable_env_checker=True, **kwargs)
        super().__init__(env)
        mujoco_env: Any = env.unwrapped
        self.env_id, self.env_kwargs = env_id, dict(kwargs)
        self.scale = float(mujoco_env._reset_noise_scale)
        self.push_fraction = float(push_fraction)
        self.push_scale = float(push_scale) if push_scale is not None else 10.0 * self.scale
        if not 0.0 < self.scale <= self.push_scale:
            raise ValueError(f"need 0 < reset_noise_scale <= push_scale, got {self.scale!r}, {self.push_scale!r}")
        self._nq, self._nv = int(mujoco_env.model.nq), int(mujoco_env.model.nv)
        self._normal_qvel = LOCOMOTION_QVEL_NOISE[env_id] == "normal"
        self.initial_condition_names = tuple(f"qpos:{i}" for i in range(self._nq)) + tuple(
            f"qvel:{i}" for i in range(self._nv)
        )
        widest = self.push_scale if self.push_fraction > 0 else self.scale
        bound = np.concatenate(
            [np.full(self._nq, widest), np.full(self._nv, widest * (NORMAL_TAIL if self._normal_qvel else 1.0))]
        )
        self.initial_condition_space = spaces.Box(-bound, bound, dtype=np.float64)

    def config(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "push_fraction": self.push_fraction, "push_scale": self.push_scale,
                **self.env_kwargs}  # fmt: skip

    def sample_initial_conditions(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.sample_components(n, rng)[0]

    def harder_starts(self) -> tuple[dict[str, Any], ...]:
        """The env's own reset law at :data:`HARDER_START_SCALES` × P_X's widest scale (as the push component alone)."""
        widest = self.push_scale if self.push_fraction > 0 else self.scale
        return tuple({"push_fraction": 1.0, "push_scale": k * widest} for k in HARDER_START_SCALES)

    def sample_components(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw x and its component: ``"reset_noise"`` (the env's own) or ``"push"`` (``push_scale``)."""
        push = rng.random(n) < self.push_fraction
        scale = np.where(push, self.push_scale, self.scale)[:, None]
        qpos = scale * rng.uniform(-1.0, 1.0, size=(n, self._nq))
        if self._normal_qvel:
            qvel = scale * np.clip(rng.standard_normal((n, self._nv)), -NORMAL_TAIL, NORMAL_TAIL)
        else:
            qvel = scale * rng.uniform(-1.0, 1.0, size=(n, self._nv))
        return np.concatenate([qpos, qvel], axis=1), np.where(push, "push", "reset_noise").astype(object)

    def component_shares(self) -> dict[str, float]:
        """Each component's share of P_X, exactly (reports use it instead of counting draws)."""
        return {"reset_noise": 1.0 - self.push_fraction, "push": self.push_fraction}

    def component_of(self, initial_conditions: np.ndarray) -> np.ndarray:
        """The component of higher posterior probability at each x (Bayes' rule with the two densities)."""
        x = np.atleast_2d(np.asarray(initial_conditions, dtype=np.float64))
        if self.push_fraction in (0.0, 1.0):
            return np.full(len(x), "push" if self.push_fraction == 1.0 else "reset_noise", dtype=object)
        log_nominal = self._log_density(x, self.scale) + np.log1p(-self.push_fraction)
        log_push = self._log_density(x, self.push_scale) + np.log(self.push_fraction)
        return np.where(log_push > log_nominal, "push", "reset_noise").astype(object)

    def _log_density(self, x: np.ndarray, scale: float) -> np.ndarray:
        qpos, qvel = x[:, : self._nq], x[:, self._nq :]
        inside = np.all(np.abs(qpos) <= scale, axis=1)
        log_p = np.where(inside, -self._nq * np.log(2 * scale), -np.inf)
        if self._normal_qvel:
            return log_p - 0.5 * np.sum((qvel / scale) ** 2, axis=1) - self._nv * np.log(scale * np.sqrt(2 * np.pi))
        inside_v = np.all(np.abs(qvel) <= scale, axis=1)
        return log_p + np.where(inside_v, -self._nv * np.log(2 * scale), -np.inf)

    def _reset_to(self, initial_condition: np.ndarray, seed: int | None) -> tuple[Any, dict]:
        self.env.reset(seed=seed)
        mujoco_env: Any = self.env.unwrapped
        qpos = mujoco_env.init_qpos + initial_condition[: self._nq]
        qvel = mujoco_env.init_qvel + initial_condition[self._nq :]
        mujoco_env.set_state(qpos, qvel)
        return mujoco_env._get_obs(), mujoco_env._get_reset_info()

    def _is_failure(self, obs: Any, terminated: bool, truncated: bool, info: dict) -> bool:
        return terminated

    def _robustness(self, obs: Any, info: dict) -> float | None:
        data: Any = self.env.unwrapped.data  # type: ignore[attr-defined]
        if self.env_id == "InvertedDoublePendulum-v5":  # terminated = bool(y <= 1), y the tip site's height
            return float(data.site_xpos[0][2]) - 1.0
        if self.env_id == "InvertedPendulum-v5":  # terminated = not (finite and |angle| <= 0.2)
            angle = float(data.qpos[1])
            return 0.2 - abs(angle) if np.isfinite(angle) else 0.0
        return None


def _env_defaults(env_id: str) -> dict[str, Any]:
    """The default of each keyword argument ``gym.make(env_id, ...)`` takes: the env class's, and the time limit's."""
    spec = gym.spec(env_id)
    creator: Any = spec.entry_point if callable(spec.entry_point) else load_env_creator(str(spec.entry_point))
    defaults = {name: p.default for name, p in inspect.signature(creator).parameters.items()
                if p.default is not inspect.Parameter.empty}  # fmt: skip
    return {**defaults, "max_episode_steps": spec.max_episode_steps}


def make_stock_locomotion(**kwargs: Any) -> gym.Env:
    """Entry point of ``advgym/StockLocomotion-v0``; keyword arguments are :class:`StockLocomotionScenario`'s."""
    return StockLocomotionScenario(**kwargs)
