"""highway-env's own registered envs (``highway-fast-v0``, ``merge-v0``, …) as domains; id ``advgym/StockHighway-v0``.

A policy trained on ``gymnasium.make("highway-fast-v0", config={...})`` is evaluated on exactly that env:
the same class, config, observation, action space, reward and termination. What the domain adds is
control of the episode's start: x is the scene the env's own reset builds (its ``_create_vehicles``
or ``_make_vehicles``), every vehicle's lane, position, heading, speed, target, route and IDM/MOBIL
parameters (:mod:`advgym.wrappers.highway_scene` gives the layout).

Example:
    >>> import gymnasium as gym, advgym
    >>> env = gym.make("advgym/StockHighway-v0", env_id="highway-fast-v0", config={"vehicles_count": 10})
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape == gym.make("highway-fast-v0").observation_space.shape
    True

"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import inspect
import multiprocessing
import os
import signal
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-env's ids)
import numpy as np
from advgym.wrappers.base import InitialConditionWrapper, check_fraction
from advgym.wrappers.config import check_arguments, check_like_defaults, cut, shown
from advgym.wrappers.features import DrivingSceneFeatures
from advgym.wrappers.highway import FastKinematicObservation
from advgym.wrappers.highway_scene import SceneCodec
from advgym.wrappers.registry import STOCK_HIGHWAY_IDS
from gymnasium.envs.registration import load_env_creator
from gymnasium.utils import seeding
from highway_env import utils
from highway_env.envs.common.observation import KinematicObservation
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.intersection_env import IntersectionEnv, MultiAgentIntersectionEnv
from highway_env.envs.merge_env import MergeEnv, MergeGenericEnv
from highway_env.envs.roundabout_env import RoundaboutEnv, RoundaboutGenericEnv
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.kinematics import Vehicle


def _slots(env: Any) -> int:
    """The most other vehicles the env's reset can put on the road (the slots of x)."""
    config = env.config
    if isinstance(env, HighwayEnv):
        return int(config["vehicles_count"])
    if isinstance(env, MergeGenericEnv):
        return int(config["vehicles_count"]) + 1
    if isinstance(env, MergeEnv):
        return 4
    if isinstance(env, RoundaboutGenericEnv):
        return int(config["vehicles_count"])
    if isinstance(env, RoundaboutEnv):
        return 4
    if isinstance(env, IntersectionEnv):
        return int(config["initial_vehicle_count"])
    raise AssertionError(type(env))


def _road_builder(env: Any) -> Any:
    return env._create_road if hasattr(env, "_create_road") else env._make_road


class _SceneMixin:
    """Makes a highway-env env build the scene x it is given in ``_reset``, else its own random scene."""

    scene: np.ndarray | None = None
    codec: SceneCodec | None = None
    observation_type: Any  # the env's own attributes (annotations only: the env class sets them)
    observation_space: Any

    def _reset(self) -> None:
        if self.scene is None or self.codec is None:
            super()._reset()  # type: ignore[misc]
            return
        _road_builder(self)()
        other_class = utils.class_from_path(self.config["other_vehicles_type"])  # type: ignore[attr-defined]
        if isinstance(self, IntersectionEnv):
            # IntersectionEnv._make_vehicles sets these on the class; vehicles spawned while stepping use them.
            other_class.DISTANCE_WANTED, other_class.COMFORT_ACC_MAX, other_class.COMFORT_ACC_MIN = 7, 6, -3
        self.codec.build(self, self.scene, other_class)

    def define_spaces(self) -> None:
        super().define_spaces()  # type: ignore[misc]
        # highway-env's own Kinematics numbers, bit for bit, without its pandas code: a highway-fast step about
        # 1.4x cheaper (python benchmarks/stock_avf.py speed --case highway-fast-dqn-12k)
        if type(self.observation_type) is KinematicObservation:
            self.observation_type = FastKinematicObservation(self, **self.config["observation"])  # type: ignore[attr-defined]
            self.observation_space = self.observation_type.space()


@functools.cache
def _scene_class(base: type) -> type:
    return type(f"Scene{base.__name__}", (_SceneMixin, base), {"__module__": __name__})


class StockHighwayScenario(InitialConditionWrapper):
    """A registered highway-env env with its own config, whose episodes start from an explicit scene x.

    Args:
        env_id: The highway-env id the policy was trained on (:data:`STOCK_HIGHWAY_IDS`).
        config: highway-env's config dict, as given to ``gym.make(env_id, config=...)``; its entries
            may also be passed as keyword arguments (``lanes_count=4``).
        render_mode: As for ``gym.make``.

    x is the scene (:class:`~advgym.wrappers.highway_scene.SceneCodec`): ``road:steps``, the ego's
    state, then one slot per other vehicle (``car<k>:present`` 0 for the slots a scene leaves empty).
    Its size depends on the env and config (``1 + 9 + r + slots × (24 + r)`` with r the longest
    route; 511 components for stock ``highway-fast-v0``).

    P_X is the env's own reset distribution: a draw runs the env's reset (a second instance of the
    same class and config, seeded from the generator P_X is given) and reads its scene. So an
    evaluation under P_X measures the env the policy was trained on. ``tailgater_fraction`` (default
    0, off) mixes in a hard component: a stock scene whose car1 becomes a tailgater, 9–18 m behind
    the ego in its lane, 3–8 m/s faster, keeping a 0.2–0.5 s time gap, impolite (politeness 0) and
    willing to impose 5–9 m/s² of braking when it changes lanes.

    Failure C: the ego collides (``info["crashed"]``), or leaves the road where the config's
    ``offroad_terminal`` makes that end the episode. The env's other terminations (merge: the ramp is
    passed; intersection: the ego arrived) and its time limit are successes.

    Same x and same seed give the same episode. ``reset(seed=s)`` seeds the env's generator with s
    and builds scene x without drawing from it; the stock env draws from that generator while
    stepping only where its own code does (intersection spawns a vehicle at each step with
    ``spawn_probability``, at a random position and route), so those draws are the seed's.
    """

    costly_draws = True  # each P_X draw builds a stock scene: 6-20 ms, about 0.2 s for intersection

    def __init__(
        self,
        env_id: str = "highway-fast-v0",
        config: dict[str, Any] | None = None,
        render_mode: str | None = None,
        tailgater_fraction: float = 0.0,
        **config_entries: Any,
    ) -> None:
        check_arguments(StockHighwayScenario.__init__, locals(), "advgym/StockHighway-v0")  # a bool is not a number
        check_fraction("tailgater_fraction", tailgater_fraction)
        if env_id not in STOCK_HIGHWAY_IDS:
            raise ValueError(
                f"env_id {shown(env_id)} is not a highway-env id this domain takes; use one of {STOCK_HIGHWAY_IDS}"
            )
        if config is not None and not isinstance(config, dict):
            raise TypeError(f"config must be a dict (highway-env's config), got {type(config).__name__}")
        spec = gym.spec(env_id)
        base: Any = spec.entry_point if callable(spec.entry_point) else load_env_creator(str(spec.entry_point))
        known = base.default_config()
        # highway-env ignores a key its config does not have: a misspelt one would evaluate the default silently.
        unknown = sorted(set(config or {}) - set(known)) + sorted(set(config_entries) - set(known))
        _refuse_ignored(unknown, known, f"{env_id} has no config key(s)",
                        f"its config keys are {sorted(known)} (pass highway-env's config as config={{...}} or as "
                        "these keywords)")  # fmt: skip
        both = sorted(set(config or {}) & set(config_entries))
        if both:
            key = both[0]
            raise ValueError(
                f"{env_id}: both config.{key} ({shown((config or {})[key])}) and {key} ({shown(config_entries[key])}) "
                "are given; give one"
            )
        merged = {**(config or {}), **config_entries}
        _check_config(env_id, merged, known)
        self.env_id, self.highway_config, self._render_mode = env_id, merged, render_mode
        self.tailgater_fraction = float(tailgater_fraction)
        scene_spec = dataclasses.replace(spec, entry_point=_scene_class(base), disable_env_checker=True)  # type: ignore[arg-type]
        super().__init__(gym.make(scene_spec, config=dict(merged), render_mode=render_mode))
        self._sampler = gym.make(scene_spec, config=dict(merged))
        self._sampler.reset(seed=0)
        sampler: Any = self._sampler.unwrapped
        _check_supported(env_id, sampler)
        for section, built in (("observation", sampler.observation_type), ("action", sampler.action_type)):
            _check_section_keys(env_id, section, merged.get(section), built, known.get(section))
        self.codec = SceneCodec(sampler, _slots(sampler))
        self.env.unwrapped.codec = self.codec  # type: ignore[attr-defined]
        self.initial_condition_names = self.codec.names
        self.initial_condition_units = self.codec.units
        self.initial_condition_space = self.codec.space

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        """Pickle as the constructor's arguments: a worker process rebuilds the same domain."""
        return _rebuild, (self.env_id, dict(self.highway_config), self._render_mode, self.tailgater_fraction)

    def config(self) -> dict[str, Any]:
        config: dict[str, Any] = {"env_id": self.env_id, "config": dict(self.highway_config)}
        if self.tailgater_fraction > 0:
            config["tailgater_fraction"] = self.tailgater_fraction
        return config

    def avf_feature_map(self) -> DrivingSceneFeatures:
        """The AVF learns from the nearest vehicles per lane in the ego's frame, not from x's spawn-order slots.

        The lane-exists features need the lane count: known on highway-env's straight highways (lane i at
        y = 4 i), left out on the other roads.
        """
        inner = self._sampler.unwrapped
        lanes = int(inner.config["lanes_count"]) if isinstance(inner, HighwayEnv) else None
        return DrivingSceneFeatures(self.initial_condition_names, layout="scene", lanes_count=lanes)

    def sample_initial_conditions(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.sample_components(n, rng)[0]

    def sample_components(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw x and its component: ``"stock"`` (the env's own reset) or ``"tailgater"`` (``tailgater_fraction``)."""
        xs = self.stock_scenes(n, rng)
        kinds = np.full(n, "stock", dtype=object)
        if self.tailgater_fraction > 0:  # no draw otherwise: P_X is then exactly the stock stream
            for i in np.flatnonzero(rng.random(n) < self.tailgater_fraction):
                xs[i] = self.codec.with_tailgater(xs[i], rng)
                kinds[i] = "tailgater"
        return xs, kinds

    def component_shares(self) -> dict[str, float]:
        """Each component's share of P_X, exactly (reports use it instead of counting draws)."""
        return {"stock": 1.0 - self.tailgater_fraction, "tailgater": self.tailgater_fraction}

    def component_of(self, initial_conditions: np.ndarray) -> np.ndarray:
        """``"tailgater"`` where car1 is the tailgater (its IDM time gap is below 1 s, which no stock car has)."""
        x = np.atleast_2d(np.asarray(initial_conditions, dtype=np.float64))
        tailgating = self.codec.tailgating(x) if self.tailgater_fraction > 0 else np.zeros(len(x), dtype=bool)
        return np.where(tailgating, "tailgater", "stock").astype(object)

    def stock_scenes(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw n scenes as the env's own reset does: a second instance's ``reset(seed=s)``, s drawn from ``rng``.

        The draw runs what that reset runs up to the scene (seed the generator, ``_reset``), not the
        observation, so it is the same scene (``tests/test_stock_envs.py`` checks it). A call of at least
        2 × :data:`DRAWS_PER_PROCESS` draws forks up to one process per core this process may use; every
        scene depends only on its own seed, so they draw the same x in the same order.
        """
        if not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n must be a non-negative integer, got {n!r}")
        seeds = rng.integers(0, 2**63 - 1, size=n)
        processes = _draw_processes(n)
        if processes < 2:
            return self._scenes_of(seeds)
        # Each scene is a function of its own seed, so forked copies of this sampler draw the same x.
        global _forked
        _forked = self
        context = multiprocessing.get_context("fork")
        pool = ProcessPoolExecutor(processes, mp_context=context, initializer=signal.signal, initargs=_NO_SIGINT)
        try:
            return np.concatenate(list(pool.map(_forked_scenes, np.array_split(seeds, 4 * processes))))
        except BaseException:  # Ctrl-C or a failed draw: no process keeps drawing
            for process in (getattr(pool, "_processes", None) or {}).values():
                process.kill()
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            _forked = None

    def _scenes_of(self, seeds: np.ndarray) -> np.ndarray:
        """The scene each seed's stock ``reset(seed=s)`` builds, one row per seed."""
        xs = np.zeros((len(seeds), len(self.initial_condition_names)))
        sampler: Any = self._sampler.unwrapped
        for i, seed in enumerate(seeds):
            # What reset(seed=seed) does up to the scene, without the observation: about 3x cheaper.
            sampler.np_random = seeding.np_random(int(seed))[0]
            sampler.time = sampler.steps = 0
            sampler._reset()
            xs[i] = self.codec.encode(sampler)
        return xs

    def scene_of(self, env: gym.Env) -> np.ndarray:
        """The x of the scene a stock env of the same id and config is in now (e.g. right after its reset)."""
        return self.codec.encode(env.unwrapped)

    def _reset_to(self, initial_condition: np.ndarray, seed: int | None) -> tuple[Any, dict]:
        inner = self.env.unwrapped
        inner.scene = initial_condition  # type: ignore[attr-defined]
        try:
            return self.env.reset(seed=seed)
        finally:
            inner.scene = None  # type: ignore[attr-defined]

    def _is_failure(self, obs: Any, terminated: bool, truncated: bool, info: dict) -> bool:
        inner: Any = self.env.unwrapped
        offroad = bool(inner.config.get("offroad_terminal", False)) and not inner.vehicle.on_road
        return bool(info.get("crashed", False)) or (terminated and offroad)

    def close(self) -> None:
        self._sampler.close()
        super().close()


DRAWS_PER_PROCESS = 1000
"""Draws of one call that make it worth forking one more process to draw them (a draw takes 15-30 ms)."""

_forked: StockHighwayScenario | None = None
_NO_SIGINT = (signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which stops the scene processes


def _draw_processes(n: int) -> int:
    """Processes to draw n scenes in: one per core this process may use, each with at least DRAWS_PER_PROCESS.

    1 (this process) inside a child process (an engine worker's draws stay its own) and where fork is missing.
    """
    if multiprocessing.parent_process() is not None or "fork" not in multiprocessing.get_all_start_methods():
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(cores, n // DRAWS_PER_PROCESS))


def _forked_scenes(seeds: np.ndarray) -> np.ndarray:
    assert _forked is not None, "a scene process runs from a fork of stock_scenes"
    return _forked._scenes_of(seeds)


SUPPORTED_OTHER_VEHICLES = f"{IDMVehicle.__module__}.{IDMVehicle.__name__}"  # highway_env.vehicle.behavior.IDMVehicle
"""The one ``other_vehicles_type`` the scene x holds exactly (highway-env's default)."""


def _check_config(env_id: str, config: dict[str, Any], defaults: dict[str, Any]) -> None:
    """Refuse, before highway-env reads it, a config whose values are mistyped or make the episodes meaningless.

    ``other_vehicles_type`` is checked here because highway-env imports the class it names.
    """
    other = config.get("other_vehicles_type", SUPPORTED_OTHER_VEHICLES)
    if other != SUPPORTED_OTHER_VEHICLES:
        raise ValueError(
            f"{env_id}: other_vehicles_type {shown(other)} is not supported; the default {SUPPORTED_OTHER_VEHICLES} is"
        )
    check_like_defaults(config, defaults, f"{env_id} config")
    simulation = config.get("simulation_frequency", defaults.get("simulation_frequency"))
    policy = config.get("policy_frequency", defaults.get("policy_frequency"))
    if simulation is not None and policy is not None and policy > simulation:
        raise ValueError(
            f"{env_id} config policy_frequency ({shown(policy)}) exceeds simulation_frequency ({shown(simulation)}): "
            "each action would run no simulation step"
        )


def _check_section_keys(env_id: str, section: str, entries: Any, built: Any, default: Any) -> None:
    """Refuse keys of ``config[section]`` that the observation or action class built from it does not take.

    highway-env passes the section to that class as keyword arguments, and the classes take ``**kwargs``: a key
    none of them names is ignored, so a misspelt one would leave the default in force silently. A key of the env's
    own default section is accepted (intersection's default observation has ``flatten``, which its class ignores).
    """
    if not isinstance(entries, dict):
        return
    variadic = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    taken = {"type"} | {name for cls in type(built).__mro__ if "__init__" in vars(cls)
                        for name, p in inspect.signature(vars(cls)["__init__"]).parameters.items()
                        if p.kind not in variadic and name not in ("self", "env")}  # fmt: skip
    taken |= set(default) if isinstance(default, dict) else set()
    _refuse_ignored(sorted(set(entries) - taken), taken, f"{env_id} config.{section} (type "
                    f"{shown(entries.get('type'))}) has no key(s)", f"it takes {sorted(taken)}")  # fmt: skip


def _refuse_ignored(unknown: list[str], known: Any, what: str, takes: str) -> None:
    """Refuse, in one line naming the nearest known key, config keys highway-env would ignore (none: nothing)."""
    if unknown:
        close = difflib.get_close_matches(str(unknown[0]), sorted(known), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"{what} {cut(str(unknown))}{hint}; highway-env would ignore them; {takes}")


def _check_supported(env_id: str, env: Any) -> None:
    """Refuse, in one line, configs whose scene x cannot hold exactly."""
    if isinstance(env, MultiAgentIntersectionEnv) or len(env.controlled_vehicles) != 1:
        raise ValueError(f"{env_id}: one controlled vehicle is supported (config controlled_vehicles=1)")
    ego = env.controlled_vehicles[0]
    if type(ego) not in (MDPVehicle, Vehicle):
        raise ValueError(f"{env_id}: an ego {type(ego).__name__} is not supported (meta-actions or non-dynamical "
                         "ContinuousAction are)")  # fmt: skip


def _rebuild(env_id: str, config: dict[str, Any], render_mode: str | None, tailgater_fraction: float) -> Any:
    return StockHighwayScenario(env_id, config, render_mode, tailgater_fraction=tailgater_fraction)


def make_stock_highway(**kwargs: Any) -> gym.Env:
    """Entry point of ``advgym/StockHighway-v0``; keyword arguments are :class:`StockHighwayScenario`'s."""
    return StockHighwayScenario(**kwargs)
