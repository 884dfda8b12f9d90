"""highway-env driving whose episode starts from an explicit traffic scene x (the paper's driving domain)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from advgym.wrappers.base import InitialConditionWrapper, check_fraction, check_int
from advgym.wrappers.config import check_arguments, shown
from advgym.wrappers.features import DrivingSceneFeatures
from gymnasium import spaces
from highway_env import utils
from highway_env.envs.common.observation import KinematicObservation, ObservationType
from highway_env.envs.highway_env import HighwayEnvFast
from highway_env.road.lane import AbstractLane
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

CAR_FIELDS = ("lane", "gap", "speed", "target_speed", "politeness", "delta", "time_wanted", "max_braking_imposed")
"""The components of x that describe one other vehicle, in order."""
CAR_UNITS = ("", "m", "m/s", "m/s", "", "", "s", "m/s²")
"""Their units (a lane is an index; politeness and delta have none)."""

SCENE_KINDS = ("benign", "cut_in", "boxed_in", "tailgater")
"""The generators P_X mixes: ``benign`` w.p. ``1 - hard_fraction``, each hard one w.p. ``hard_fraction / 3``."""

EGO_POSITION = 200.0
"""Longitudinal position [m] of the ego on the (10 km long, straight) road; the gaps are relative to it."""

# Bounds of the per-car components other than the lane (whose bounds depend on the lane count).
_CAR_LOW = np.array([-60.0, 5.0, 5.0, 0.0, 1.0, 0.2, 0.5])
_CAR_HIGH = np.array([160.0, 35.0, 30.0, 1.0, 8.0, 3.0, 9.0])
_EGO_SPEED_RANGE = (15.0, 30.0)


class HighwayScenario(InitialConditionWrapper):
    """highway-env ``highway-fast-v0`` driving from an explicit initial scene x; id ``advgym/Highway-v0``.

    The simulator is highway-env's ``HighwayEnvFast`` (5 Hz simulation, 1 Hz policy, other vehicles
    don't collide with each other, Kinematics observation of the ego and every other vehicle, behind
    it too (``vehicles_count + 1`` rows × presence, x, y, vx, vy, nearest first),
    ``DiscreteMetaAction``: LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER with target speeds 20/25/30
    m/s) on a straight road of ``lanes_count`` lanes (default 3), with its default reward (speed,
    right lane, collision penalty ``collision_reward``, default -1; normalised to [0, 1]). The env's
    own random scene is discarded:
    every reset places the ego and ``vehicles_count`` (default 6) IDM/MOBIL vehicles exactly as x says.

    x has ``2 + 8 * vehicles_count`` components (50 by default):

    * ``ego:lane`` in [-0.5, lanes - 0.5] — lane index, rounded to the nearest integer when the scene
      is built (lane 0 is the leftmost; lane i covers [i - 0.5, i + 0.5)); ``ego:speed`` in [15, 30] m/s
      (the ego starts tracking the nearest of its target speeds 20/25/30 m/s).
    * for each other vehicle ``car<k>`` (k = 1 … vehicles_count):
      ``car<k>:lane`` (same encoding as the ego's); ``car<k>:gap`` in [-60, 160] m, its position along
      the road minus the ego's (negative: behind); ``car<k>:speed`` in [5, 35] m/s;
      ``car<k>:target_speed`` in [5, 30] m/s (IDM desired speed; the lanes' limit is 30);
      ``car<k>:politeness`` in [0, 1] (MOBIL politeness); ``car<k>:delta`` in [1, 8] (IDM acceleration
      exponent); ``car<k>:time_wanted`` in [0.2, 3] s (IDM desired time gap; it is also the gap the
      vehicle assumes others need when it changes lanes); ``car<k>:max_braking_imposed`` in
      [0.5, 9] m/s² (MOBIL safety limit: the braking it is willing to impose on the vehicle it cuts in front of).

    P_X is a mixture of scene generators (all values lie in ``initial_condition_space``; lanes are
    drawn as exact integers):

    * ``benign`` (probability ``1 - hard_fraction``, default 0.95): the ego on a uniform lane at
      U[20, 27] m/s; every car on a uniform lane at a gap U[-50, 150] m, at least 25 m from any other
      car in its lane and outside the ego's neighbourhood (no gap in (-25, 25) m in any lane, nor in
      (-25, 35) m in the ego's lane); cars ahead drive at U[22, 30] m/s, cars behind at U[18, 24]
      m/s, target speed = speed + U[-2, 2]; politeness U[0, 0.5], delta U[3.5, 4.5],
      time_wanted U[1.2, 2.0] s, max_braking_imposed U[1.5, 2.5] m/s² (highway-env's defaults are
      0, 4, 1.5 s, 2 m/s²). Random driving crashes in about half of these scenes, careful driving
      almost never.
    * three hard generators, each with probability ``hard_fraction / 3``. Their actors take the
      first slots (car1, car2, car3); the remaining cars are placed as in ``benign``:

      - ``cut_in``: car1 drives in a lane next to the ego, 15–30 m ahead and 0–3 m/s slower, wants
        to go 3–7 m/s slower than the ego, and is aggressive (politeness ≤ 0.1, time gap 0.2–0.5 s,
        braking limit 5–9 m/s²); car2, 4–8 m/s slower still, is 15–25 m ahead of car1 in its lane,
        and car3 (when car1's lane has another neighbour) is 2–8 m ahead of car1 in that lane at
        car2's speed. So car1 cuts in front of the ego within about a second and slows down there.
      - ``boxed_in``: car1, slow (15–19 m/s, below the ego's lowest target speed of 20 m/s), is
        30–50 m ahead in the ego's lane and keeps its lane; car2 (and car3, when the ego is in a
        middle lane) drive beside the ego (gap -12–6 m), 1–4 m/s faster, so the ego must brake
        until a gap opens next to it.
      - ``tailgater``: car1 closes in from 9–18 m behind in the ego's lane, 3–8 m/s faster and
        aggressive (as car1 of ``cut_in``, target 30 m/s); car2, 4–8 m/s slower than the ego, is
        35–60 m ahead in the ego's lane and keeps it. Braking for car2 invites a rear-end collision.

      A careful hand-written driver (brake or change lanes when the time to collision drops below
      5 s) still crashes in about 10 % of hard scenes; constant IDLE in about half.

    The observation shows the whole scene (highway-env's ``see_behind=True``, one row per vehicle):
    with ``see_behind=False`` and 5 rows, as highway-fast has it, cars more than 10 m behind are
    invisible and a lane change in front of one is a crash the agent cannot see coming. It is
    computed by :class:`FastKinematicObservation`: highway-env's numbers, bit for bit, without
    pandas, which makes a step about 3× cheaper (196 against 67 random-action steps per CPU
    second, ``python benchmarks/bench_wrappers.py --domains highway``).

    Failure C: the ego collides (``info["crashed"]``), or leaves the road if ``offroad_terminal``
    is set in highway-env's config (it is not by default, and the meta-actions keep the ego on the
    road). Reaching ``duration`` policy steps (default 20 s = 20 steps) is a success.

    Robustness (``info["robustness"]``): the least gap [m] between the ego's and another vehicle's
    bounding boxes along the road's axes, ``min_k max(|Δx_k| - (L_e + L_k) / 2, |Δy_k| - (W_e + W_k) / 2)``
    (≤ 0 when the boxes overlap), read at each policy step; at a crash it is at most 0. The scene
    distribution has no closed-form map from the unit cube (its cars are placed by rejection), so
    methods that move x continuously run on highway through outcome pools only.

    Stepping highway-fast uses no randomness once the scene is built (lane-change timers are set
    from the vehicles' positions), and ``reset(seed=s)`` seeds highway-env's generator anyway, so the
    same x and the same seed give the same episode.

    Example:
        >>> import gymnasium as gym, advgym
        >>> env = gym.make("advgym/Highway-v0")
        >>> obs, info = env.reset(seed=0)
        >>> info["initial_condition"].shape
        (50,)

    """

    def __init__(
        self,
        vehicles_count: int = 6,
        lanes_count: int = 3,
        duration: int = 20,
        hard_fraction: float = 0.05,
        collision_reward: float = -1.0,
        render_mode: str | None = None,
    ) -> None:
        check_arguments(HighwayScenario.__init__, locals(), "advgym/Highway-v0")  # a bool is not a number
        check_int("vehicles_count", vehicles_count, minimum=3)
        check_int("lanes_count", lanes_count, minimum=2)
        check_int("duration", duration, unit="policy steps")
        check_fraction("hard_fraction", hard_fraction)
        # vehicles_count=0: highway-fast's random traffic is never made; _create_vehicles builds the scene x.
        if not isinstance(collision_reward, (int, float)) or collision_reward >= 0:
            raise ValueError(f"collision_reward must be a negative number, got {shown(collision_reward)}")
        highway_config = {
            "lanes_count": lanes_count,
            "vehicles_count": 0,
            "duration": duration,
            "collision_reward": float(collision_reward),
            "observation": {"type": "Kinematics", "vehicles_count": vehicles_count + 1, "see_behind": True},
        }
        super().__init__(_HighwayFast(config=highway_config, render_mode=render_mode))
        self.env.unwrapped.builder = self  # type: ignore[attr-defined]
        self.vehicles_count = vehicles_count
        self.lanes_count = lanes_count
        self.duration = duration
        self.hard_fraction = hard_fraction
        self.collision_reward = float(collision_reward)
        self.initial_condition_names = (
            "ego:lane",
            "ego:speed",
            *(f"car{k}:{field}" for k in range(1, vehicles_count + 1) for field in CAR_FIELDS),
        )
        self.initial_condition_units = ("", "m/s", *CAR_UNITS * vehicles_count)
        lane_range = (-0.5, lanes_count - 0.5)
        car_low = np.concatenate([[lane_range[0]], _CAR_LOW])
        car_high = np.concatenate([[lane_range[1]], _CAR_HIGH])
        low = np.concatenate([[lane_range[0], _EGO_SPEED_RANGE[0]], np.tile(car_low, vehicles_count)])
        high = np.concatenate([[lane_range[1], _EGO_SPEED_RANGE[1]], np.tile(car_high, vehicles_count)])
        self.initial_condition_space = spaces.Box(low, high, dtype=np.float64)

    def config(self) -> dict[str, Any]:
        return {
            "vehicles_count": self.vehicles_count,
            "lanes_count": self.lanes_count,
            "duration": self.duration,
            "hard_fraction": self.hard_fraction,
            "collision_reward": self.collision_reward,
        }

    def avf_feature_map(self) -> DrivingSceneFeatures:
        """The AVF learns from the nearest cars per lane, their gaps and closing speeds, beside x itself."""
        return DrivingSceneFeatures(self.initial_condition_names, layout="highway", lanes_count=self.lanes_count,
                                    with_x=True)  # fmt: skip

    # -- P_X ------------------------------------------------------------------------------------
    def sample_initial_conditions(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.sample_scenes(n, rng)[0]

    def sample_components(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`sample_scenes`, with the generator names as an object array (components of P_X)."""
        xs, kinds = self.sample_scenes(n, rng)
        return xs, np.array(kinds, dtype=object)

    def component_of(self, initial_conditions: np.ndarray) -> np.ndarray:
        """The generator that drew each scene, read off car1, the first slot every hard generator fills.

        Exact for scenes from P_X: car1 of ``cut_in`` and ``tailgater`` is aggressive (braking limit
        5–9 m/s², ahead of the ego in ``cut_in``, behind it in ``tailgater``), car1 of ``boxed_in``
        keeps its lane (politeness 1, braking limit 0.5 m/s²), and a benign car1 has neither
        (politeness ≤ 0.5, braking limit 1.5–2.5 m/s²).
        """
        x = np.atleast_2d(np.asarray(initial_conditions, dtype=np.float64))
        car1 = dict(zip(CAR_FIELDS, x[:, 2 : 2 + len(CAR_FIELDS)].T, strict=True))
        aggressive = car1["max_braking_imposed"] > 3.75
        keeps_lane = (car1["max_braking_imposed"] < 1.0) & (car1["politeness"] > 0.75)
        kinds = np.where(keeps_lane, "boxed_in", "benign")
        kinds = np.where(aggressive, np.where(car1["gap"] > 0.0, "cut_in", "tailgater"), kinds)
        return kinds.astype(object)

    def sample_scenes(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
        """Draw ``n`` scenes from P_X; returns x of shape ``(n, d)`` and each scene's generator name.

        Consumes ``rng`` exactly as :meth:`sample_initial_conditions` does (which returns the first
        element), so the names can be recovered for draws made there.
        """
        if not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n must be a non-negative integer, got {n!r}")
        generators: dict[str, Callable[[np.random.Generator, int, float], list[np.ndarray]]] = {
            "cut_in": self._cut_in,
            "boxed_in": self._boxed_in,
            "tailgater": self._tailgater,
        }
        hard = rng.random(n) < self.hard_fraction
        kinds = [SCENE_KINDS[1 + k] if h else "benign" for h, k in zip(hard, rng.integers(3, size=n), strict=True)]
        ego_lanes = rng.integers(self.lanes_count, size=n)
        ego_speeds = rng.uniform(20.0, 27.0, size=n)
        cars = np.zeros((n, self.vehicles_count, len(CAR_FIELDS)))
        actors = np.zeros(n, dtype=np.int64)  # the first actors[i] slots of scene i hold its hard actors
        for i in np.flatnonzero(hard):
            rows = generators[kinds[i]](rng, int(ego_lanes[i]), float(ego_speeds[i]))
            cars[i, : len(rows)] = rows
            actors[i] = len(rows)
        self._fill_benign(rng, ego_lanes, cars, actors)
        flat_cars = cars.reshape(n, self.vehicles_count * len(CAR_FIELDS))
        xs = np.concatenate([ego_lanes[:, None], ego_speeds[:, None], flat_cars], axis=1)
        return xs, kinds

    def _fill_benign(
        self, rng: np.random.Generator, ego_lanes: np.ndarray, cars: np.ndarray, actors: np.ndarray
    ) -> None:
        """Fill slots ``actors[i]:`` of every scene with benign cars, slot by slot, by rejection."""
        for slot in range(self.vehicles_count):
            todo = np.flatnonzero(actors <= slot)
            for _ in range(1000):
                lanes = rng.integers(self.lanes_count, size=todo.size)
                gaps = rng.uniform(-50.0, 150.0, size=todo.size)
                near_ego = (gaps > -25.0) & (gaps < np.where(lanes == ego_lanes[todo], 35.0, 25.0))
                placed = cars[todo, :slot]
                near_car = (placed[:, :, 0] == lanes[:, None]) & (np.abs(placed[:, :, 1] - gaps[:, None]) < 25.0)
                ok = ~near_ego & ~near_car.any(axis=1)
                done, m = todo[ok], int(ok.sum())
                # Cars ahead drive at 22-30 m/s, cars behind at 18-24: traffic that the ego rarely has to dodge.
                speeds = np.where(gaps[ok] >= 0.0, rng.uniform(22.0, 30.0, size=m), rng.uniform(18.0, 24.0, size=m))
                cars[done, slot] = _car(
                    lanes[ok], gaps[ok], speeds, speeds + rng.uniform(-2.0, 2.0, size=m), **_benign_behaviour(rng, m)
                )
                todo = todo[~ok]
                if todo.size == 0:
                    break
            else:
                raise RuntimeError(f"could not place {self.vehicles_count} vehicles on {self.lanes_count} lanes")

    def _adjacent_lanes(self, lane: int) -> list[int]:
        return [side for side in (lane - 1, lane + 1) if 0 <= side < self.lanes_count]

    def _cut_in(self, rng: np.random.Generator, ego_lane: int, ego_speed: float) -> list[np.ndarray]:
        side = int(rng.choice(self._adjacent_lanes(ego_lane)))
        gap = rng.uniform(15.0, 30.0)
        speed = ego_speed - rng.uniform(0.0, 3.0)
        cutter = _car(side, gap, speed, ego_speed - rng.uniform(3.0, 7.0), **_aggressive_behaviour(rng))
        slow_speed = speed - rng.uniform(4.0, 8.0)
        cars = [cutter, _car(side, gap + rng.uniform(15.0, 25.0), slow_speed, slow_speed, **_KEEP_LANE)]
        # Occupy the cutter's other side lane, so that the ego's lane is its only way out.
        for far in self._adjacent_lanes(side):
            if far != ego_lane:
                cars.append(_car(far, gap + rng.uniform(2.0, 8.0), slow_speed, slow_speed, **_KEEP_LANE))
        return cars

    def _boxed_in(self, rng: np.random.Generator, ego_lane: int, ego_speed: float) -> list[np.ndarray]:
        slow_speed = rng.uniform(15.0, 19.0)
        cars = [_car(ego_lane, rng.uniform(30.0, 50.0), slow_speed, slow_speed, **_KEEP_LANE)]
        for side in self._adjacent_lanes(ego_lane):
            speed = ego_speed + rng.uniform(1.0, 4.0)
            cars.append(_car(side, rng.uniform(-12.0, 6.0), speed, speed + 1.0, **_benign_behaviour(rng, None)))
        return cars

    def _tailgater(self, rng: np.random.Generator, ego_lane: int, ego_speed: float) -> list[np.ndarray]:
        speed = ego_speed + rng.uniform(3.0, 8.0)
        tailgater = _car(ego_lane, -rng.uniform(9.0, 18.0), speed, 30.0, **_aggressive_behaviour(rng))
        slow_speed = ego_speed - rng.uniform(4.0, 8.0)
        return [tailgater, _car(ego_lane, rng.uniform(35.0, 60.0), slow_speed, slow_speed, **_KEEP_LANE)]

    # -- building the scene ---------------------------------------------------------------------
    def lane_index(self, value: float) -> int:
        """Return the lane a ``*:lane`` component denotes: the nearest integer (halves up), clipped to the road."""
        return int(min(max(np.floor(value + 0.5), 0), self.lanes_count - 1))

    def _reset_to(self, initial_condition: np.ndarray, seed: int | None) -> tuple[Any, dict]:
        highway = self.env.unwrapped
        assert isinstance(highway, _HighwayFast)
        highway.scene = initial_condition  # read by _HighwayFast._create_vehicles during the reset
        try:
            return self.env.reset(seed=seed)
        finally:
            highway.scene = None

    def build_scene(self, road: Road, initial_condition: np.ndarray, ego_class: type) -> list[Vehicle]:
        """The vehicles of scene x on ``road``: the ego (an ``ego_class``) first, then the IDM/MOBIL cars."""
        lane = road.network.get_lane(("0", "1", self.lane_index(initial_condition[0])))
        ego = ego_class(
            road, lane.position(EGO_POSITION, 0), lane.heading_at(EGO_POSITION), float(initial_condition[1])
        )
        vehicles = [ego]
        for row in initial_condition[2:].reshape(self.vehicles_count, len(CAR_FIELDS)):
            lane_value, gap, speed, target_speed, politeness, delta, time_wanted, max_braking = row
            lane = road.network.get_lane(("0", "1", self.lane_index(lane_value)))
            s = EGO_POSITION + float(gap)
            car = IDMVehicle(road, lane.position(s, 0), lane.heading_at(s), speed=float(speed))
            car.target_speed = float(target_speed)
            car.POLITENESS = float(politeness)
            car.DELTA = float(delta)
            car.TIME_WANTED = float(time_wanted)
            car.LANE_CHANGE_MAX_BRAKING_IMPOSED = float(max_braking)
            car.check_collisions = False  # as in highway-fast: only the ego's collisions are checked
            vehicles.append(car)
        return vehicles

    def _is_failure(self, obs: Any, terminated: bool, truncated: bool, info: dict) -> bool:
        return bool(info.get("crashed", False)) or terminated

    def _robustness(self, obs: Any, info: dict) -> float | None:
        highway = self.env.unwrapped
        ego = getattr(highway, "vehicle", None)
        others = [v for v in getattr(getattr(highway, "road", None), "vehicles", []) if v is not ego]
        if ego is None or not others:
            return None
        position = np.array([v.position for v in others], dtype=np.float64)
        length = np.array([v.LENGTH for v in others], dtype=np.float64)
        width = np.array([v.WIDTH for v in others], dtype=np.float64)
        dx = np.abs(position[:, 0] - ego.position[0]) - (length + ego.LENGTH) / 2.0
        dy = np.abs(position[:, 1] - ego.position[1]) - (width + ego.WIDTH) / 2.0
        return float(np.min(np.maximum(dx, dy)))


def _car(
    lane: Any,
    gap: Any,
    speed: Any,
    target_speed: Any,
    *,
    politeness: Any,
    delta: Any,
    time_wanted: Any,
    max_braking_imposed: Any,
) -> np.ndarray:
    """Cars' 8 components of x, clipped to their bounds: shape (8,) for scalars, (m, 8) for length-m arrays."""
    values = np.stack(
        np.broadcast_arrays(lane, gap, speed, target_speed, politeness, delta, time_wanted, max_braking_imposed),
        axis=-1,
    ).astype(np.float64)
    return np.clip(values, [-np.inf, *_CAR_LOW], [np.inf, *_CAR_HIGH])


def _benign_behaviour(rng: np.random.Generator, size: int | None) -> dict[str, Any]:
    """Draw IDM/MOBIL parameters around highway-env's defaults (politeness 0, delta 4, 1.5 s, 2 m/s²)."""
    return {
        "politeness": rng.uniform(0.0, 0.5, size=size),
        "delta": rng.uniform(3.5, 4.5, size=size),
        "time_wanted": rng.uniform(1.2, 2.0, size=size),
        "max_braking_imposed": rng.uniform(1.5, 2.5, size=size),
    }


def _aggressive_behaviour(rng: np.random.Generator) -> dict[str, float]:
    """Draw an impolite driver who keeps a short time gap and cuts in forcing others to brake hard."""
    return {
        "politeness": rng.uniform(0.0, 0.1),
        "delta": rng.uniform(3.5, 4.5),
        "time_wanted": rng.uniform(0.2, 0.5),
        "max_braking_imposed": rng.uniform(5.0, 9.0),
    }


# A driver who practically never changes lanes (it imposes no more than 0.5 m/s² braking on anyone).
_KEEP_LANE = {"politeness": 1.0, "delta": 4.0, "time_wanted": 1.5, "max_braking_imposed": 0.5}


class FastKinematicObservation(KinematicObservation):
    """highway-env's ``KinematicObservation`` computed with numpy instead of pandas: the same observation, bit for bit.

    highway-env builds each observation as pandas DataFrames (one dict per vehicle, then a linear
    map and a clip per column), which took about two thirds of an ``advgym/Highway-v0`` step here.
    This does the same float64 arithmetic in the same order (``utils.lmap``, then ``np.clip``) on an
    array and casts to float32 as highway-env does, so observations, and so episodes, are
    unchanged (``tests/test_highway.py`` compares the two). Configurations it does not cover
    (features other than presence/x/y/vx/vy, shuffled order) fall back to highway-env's code.
    """

    features_range: dict[str, list[float]] | None

    def observe(self) -> np.ndarray:
        if not set(self.features) <= set(KinematicObservation.FEATURES) or self.order != "sorted":
            return super().observe()
        if not self.env.road:
            return np.zeros(self.space().shape)
        ego = self.observer_vehicle
        close = self.env.road.close_objects_to(
            ego,
            self.env.PERCEPTION_DISTANCE,
            count=self.vehicles_count - 1,
            see_behind=self.see_behind,
            sort=True,
            vehicles_only=not self.include_obstacles,
        )
        origin = None if self.absolute else ego
        rows = [self._row(ego, None)] + [self._row(v, origin) for v in close[-self.vehicles_count + 1 :]]
        values = np.array(rows, dtype=np.float64)
        if self.normalize:
            for feature, f_range in self._features_range().items():
                if feature in self.features:
                    j = self.features.index(feature)
                    values[:, j] = utils.lmap(values[:, j], [f_range[0], f_range[1]], [-1, 1])
                    if self.clip:
                        values[:, j] = np.clip(values[:, j], -1, 1)
        obs = np.zeros((self.vehicles_count, len(self.features)))
        obs[: len(values)] = values[: self.vehicles_count]
        return obs.astype(self.space().dtype)

    def _row(self, vehicle: Any, origin: Any) -> list[float]:
        """The vehicle's ``to_dict(origin)`` features, computed as highway-env computes them."""
        d = {"presence": 1.0, "x": vehicle.position[0], "y": vehicle.position[1]}
        d["vx"], d["vy"] = vehicle.velocity
        if origin is not None:
            d["x"] -= origin.position[0]
            d["y"] -= origin.position[1]
            origin_velocity = origin.velocity
            d["vx"] -= origin_velocity[0]
            d["vy"] -= origin_velocity[1]
        return [d[feature] for feature in self.features]

    def _features_range(self) -> dict[str, list[float]]:
        """highway-env's default ranges, fixed at the episode's first observation (as ``normalize_obs`` does)."""
        if not self.features_range:
            side_lanes = self.env.road.network.all_side_lanes(self.observer_vehicle.lane_index)
            self.features_range = {
                "x": [-5.0 * Vehicle.MAX_SPEED, 5.0 * Vehicle.MAX_SPEED],
                "y": [-AbstractLane.DEFAULT_WIDTH * len(side_lanes), AbstractLane.DEFAULT_WIDTH * len(side_lanes)],
                "vx": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
                "vy": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
            }
        return self.features_range


class _HighwayFast(HighwayEnvFast):
    """``HighwayEnvFast`` that creates the scene x it is given, observed by :class:`FastKinematicObservation`.

    As highway-env's own scenarios do, the scene is made in ``_create_vehicles`` (called by
    ``reset`` after ``_create_road``); :class:`HighwayScenario` sets :attr:`scene` for the reset.
    """

    observation_type: ObservationType
    scene: np.ndarray | None = None
    """The x of the next reset (None: highway-fast's own random scene)."""
    builder: Any = None
    """The :class:`HighwayScenario` that turns x into vehicles (``build_scene``)."""

    def _create_vehicles(self) -> None:
        if self.scene is None or self.builder is None:
            super()._create_vehicles()
            return
        vehicles = self.builder.build_scene(self.road, self.scene, self.action_type.vehicle_class)
        self.controlled_vehicles = vehicles[:1]
        self.road.vehicles = vehicles

    def define_spaces(self) -> None:
        super().define_spaces()
        if type(self.observation_type) is KinematicObservation:
            self.observation_type = FastKinematicObservation(self, **self.config["observation"])
            self.observation_space = self.observation_type.space()


def make_highway(**kwargs: Any) -> gym.Env:
    """Entry point of ``advgym/Highway-v0``; keyword arguments are :class:`HighwayScenario`'s."""
    return HighwayScenario(**kwargs)
