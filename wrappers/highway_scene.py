"""A highway-env traffic scene as a float vector x, and back: every vehicle's state after the env's own reset.

:class:`SceneCodec` reads the scene a highway-env env built in its ``_reset`` (``_create_vehicles`` /
``_make_vehicles``) into x, and rebuilds that exact scene on a freshly made road. It is generic
over highway-env's road networks: lanes and routes are coded as indices into the network's lanes,
vehicles by their kinematic state and every IDM/MOBIL parameter (highway-env's ``randomize_behavior``
draws them per vehicle), so the round trip is exact — same observation, same episode.

Layout of x (names in :attr:`SceneCodec.names`):

* ``road:steps`` — the regulated road's step counter (intersection; 0 on other roads);
* ``ego:<field>`` — ``rank`` (the ego's place in ``road.vehicles``), ``lane`` and ``target_lane``
  (indices into :attr:`SceneCodec.lanes`), ``x``, ``y`` [m], ``heading`` [rad], ``speed``,
  ``target_speed`` [m/s], ``crashed`` and ``route<i>`` (indices into :attr:`SceneCodec.route_items`,
  -1 past the route's end; all -1: no route);
* ``car<k>:<field>`` for every slot k = 1 … ``slots`` — ``present`` (1 for the first ``m`` slots of a
  scene with m other vehicles), the ego's fields but ``rank``, ``check_collisions``,
  ``enable_lane_change``, the lane-change ``timer`` [s], the regulated road's ``is_yielding`` and
  ``yield_timer``, and the IDM/MOBIL parameters of :data:`BEHAVIOUR`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from highway_env.road.regulation import RegulatedRoad
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

BEHAVIOUR = (
    "ACC_MAX",
    "COMFORT_ACC_MAX",
    "COMFORT_ACC_MIN",
    "DISTANCE_WANTED",
    "TIME_WANTED",
    "DELTA",
    "POLITENESS",
    "LANE_CHANGE_MIN_ACC_GAIN",
    "LANE_CHANGE_MAX_BRAKING_IMPOSED",
    "LANE_CHANGE_DELAY",
)
"""IDM (longitudinal) and MOBIL (lane change) parameters of an other vehicle, set per vehicle in x."""

_KINEMATICS = ("lane", "target_lane", "x", "y", "heading", "speed", "target_speed", "crashed")
_CAR_EXTRA = ("check_collisions", "enable_lane_change", "timer", "is_yielding", "yield_timer")
_UNITS = {"x": "m", "y": "m", "heading": "rad", "speed": "m/s", "target_speed": "m/s", "timer": "s"}
_BEHAVIOUR_UNITS = {"ACC_MAX": "m/s²", "COMFORT_ACC_MAX": "m/s²", "COMFORT_ACC_MIN": "m/s²",
                    "DISTANCE_WANTED": "m", "TIME_WANTED": "s", "LANE_CHANGE_MIN_ACC_GAIN": "m/s²",
                    "LANE_CHANGE_MAX_BRAKING_IMPOSED": "m/s²", "LANE_CHANGE_DELAY": "s"}  # fmt: skip
_MARGIN = 200.0
"""Metres around the road network's bounding box that positions in x may take."""


def _index(value: float) -> int:
    """An integer component of x (a lane, a rank, a counter), as the nearest integer."""
    return int(np.rint(value))


class SceneCodec:
    """Turns the vehicles of a highway-env env into x and x back into vehicles, for one road network.

    Args:
        env: A highway-env env (unwrapped) whose road has been made (after one ``reset``).
        slots: How many other vehicles x has room for (the most the env's reset can make).

    """

    def __init__(self, env: Any, slots: int) -> None:
        network = env.road.network
        self._network = network
        self.lanes: list[tuple[str, str, int]] = list(network.lanes_dict())
        """Every lane of the road network, in the network's order: ``*:lane`` indexes this list."""
        edges = list(dict.fromkeys((f, t, None) for f, t, _ in self.lanes))
        self.route_items: list[tuple[str, str, int | None]] = [*self.lanes, *edges]
        """What a ``*:route<i>`` component indexes: a lane, or a road ``(from, to, None)`` of any lane."""
        nodes = list(network.graph)
        longest = max((len(network.shortest_path(a, b)) for a in nodes for b in nodes if a != b), default=1)
        self.route_length = max(longest, 1)
        self.slots = slots
        ego = ("rank", *_KINEMATICS, *(f"route{i}" for i in range(self.route_length)))
        car = ("present", *_KINEMATICS, *_CAR_EXTRA, *(b.lower() for b in BEHAVIOUR),
               *(f"route{i}" for i in range(self.route_length)))  # fmt: skip
        self.ego_fields, self.car_fields = ego, car
        self.names: tuple[str, ...] = (
            "road:steps",
            *(f"ego:{f}" for f in ego),
            *(f"car{k}:{f}" for k in range(1, slots + 1) for f in car),
        )
        units = {**_UNITS, **{b.lower(): u for b, u in _BEHAVIOUR_UNITS.items()}}
        self.units: tuple[str, ...] = tuple(units.get(name.split(":")[1], "") for name in self.names)
        ends = np.array([lane.position(s, 0.0) for lane in network.lanes_list() for s in (0.0, lane.length)])
        self._xy_low, self._xy_high = ends.min(axis=0) - _MARGIN, ends.max(axis=0) + _MARGIN
        self.space = self._space()

    def _bounds(self, field: str) -> tuple[float, float]:
        n_lanes, n_items = len(self.lanes), len(self.route_items)
        if field in ("lane", "target_lane"):
            return 0.0, n_lanes - 1.0
        if field.startswith("route"):
            return -1.0, n_items - 1.0
        if field == "x":
            return float(self._xy_low[0]), float(self._xy_high[0])
        if field == "y":
            return float(self._xy_low[1]), float(self._xy_high[1])
        if field in ("speed", "target_speed"):
            return Vehicle.MIN_SPEED, Vehicle.MAX_SPEED
        if field in ("present", "crashed", "check_collisions", "enable_lane_change", "is_yielding"):
            return 0.0, 1.0
        if field == "rank":
            return 0.0, float(self.slots)
        if field == "heading":
            return -8 * np.pi, 8 * np.pi
        if field in ("timer", "yield_timer", "steps"):
            return 0.0, 1e6
        return -100.0, 100.0  # IDM/MOBIL parameters

    def _space(self) -> spaces.Box:
        bounds = np.array([self._bounds(name.split(":")[1]) for name in self.names])
        return spaces.Box(bounds[:, 0], bounds[:, 1], dtype=np.float64)

    # -- reading a scene ------------------------------------------------------------------------
    def encode(self, env: Any) -> np.ndarray:
        """The x of the scene on ``env.road`` (ego: ``env.controlled_vehicles[0]``)."""
        road, ego = env.road, env.controlled_vehicles[0]
        others = [v for v in road.vehicles if v is not ego]
        if len(others) > self.slots:
            raise RuntimeError(f"the scene has {len(others)} other vehicles, x has room for {self.slots}")
        x = [float(getattr(road, "steps", 0)), float(road.vehicles.index(ego)), *self._kinematics(ego, env)]
        for v in others:
            x += [1.0, *self._kinematics(v, env)[: len(_KINEMATICS)]]
            x += [float(v.check_collisions), float(getattr(v, "enable_lane_change", False))]
            x += [float(getattr(v, "timer", 0.0)), float(getattr(v, "is_yielding", False))]
            x += [float(getattr(v, "yield_timer", 0.0)), *(float(getattr(v, b)) for b in BEHAVIOUR)]
            x += self._route(v)
        x += [0.0] * (len(self.car_fields) * (self.slots - len(others)))
        return np.array(x, dtype=np.float64)

    def _kinematics(self, v: Vehicle, env: Any) -> list[float]:
        target_lane = getattr(v, "target_lane_index", v.lane_index)
        values = [
            float(self.lanes.index(v.lane_index)),
            float(self.lanes.index(target_lane)),
            float(v.position[0]),
            float(v.position[1]),
            float(v.heading),
            float(v.speed),
            float(getattr(v, "target_speed", v.speed)),
            float(v.crashed),
        ]
        return values + self._route(v)

    def _route(self, v: Vehicle) -> list[float]:
        route = list(getattr(v, "route", None) or [])
        if len(route) > self.route_length:
            raise RuntimeError(f"a route of {len(route)} roads is longer than x's {self.route_length}")
        codes = [float(self.route_items.index(tuple(item))) for item in route]
        return codes + [-1.0] * (self.route_length - len(codes))

    # -- a hard component ------------------------------------------------------------------------
    def _car1(self, name: str) -> int:
        return self.names.index(f"car1:{name}")

    def with_tailgater(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Scene x with car1 replaced by a tailgater behind the ego, in its lane (see StockHighwayScenario)."""
        if self.slots < 1:
            raise ValueError("a tailgater needs room for one other vehicle in x")
        x = x.copy()
        ego = {f: x[self.names.index(f"ego:{f}")] for f in ("lane", "x", "y", "speed")}
        lane_index = self.lanes[_index(ego["lane"])]
        lane = self._network.get_lane(lane_index)
        s = lane.local_coordinates(np.array([ego["x"], ego["y"]]))[0] - rng.uniform(9.0, 18.0)
        speed = float(np.clip(ego["speed"] + rng.uniform(3.0, 8.0), Vehicle.MIN_SPEED, Vehicle.MAX_SPEED))
        xy = lane.position(s, 0.0)
        values = {"present": 1.0, "lane": ego["lane"], "target_lane": ego["lane"], "x": xy[0], "y": xy[1],
                  "heading": lane.heading_at(s), "speed": speed, "target_speed": speed, "crashed": 0.0,
                  "enable_lane_change": 1.0, "timer": 0.0, "is_yielding": 0.0, "yield_timer": 0.0,
                  "politeness": 0.0, "time_wanted": rng.uniform(0.2, 0.5),
                  "lane_change_max_braking_imposed": rng.uniform(5.0, 9.0)}  # fmt: skip
        if x[self._car1("present")] < 0.5:  # an empty scene: the other fields as IDM's defaults
            for b in BEHAVIOUR:
                x[self._car1(b.lower())] = float(getattr(IDMVehicle, b))
            x[self._car1("check_collisions")] = 1.0
        for name, value in values.items():
            x[self._car1(name)] = float(value)
        for i in range(self.route_length):
            x[self._car1(f"route{i}")] = -1.0
        return x

    def tailgating(self, x: np.ndarray) -> np.ndarray:
        """Whether car1 of each scene is a tailgater: present with an IDM time gap below 1 s."""
        return (x[:, self._car1("present")] > 0.5) & (x[:, self._car1("time_wanted")] < 1.0)

    # -- building a scene -----------------------------------------------------------------------
    def build(self, env: Any, x: np.ndarray, other_class: type[IDMVehicle]) -> None:
        """Put the vehicles of scene x on ``env.road`` (made by the env's own road builder) and set the ego."""
        road = env.road
        if isinstance(road, RegulatedRoad):
            road.steps = _index(x[0])
        n_ego = len(self.ego_fields)
        ego_row, cars = x[1 : 1 + n_ego], x[1 + n_ego :].reshape(self.slots, len(self.car_fields))
        ego = env.action_type.vehicle_class(road, ego_row[3:5].copy(), float(ego_row[5]), float(ego_row[6]))
        self._set_kinematics(ego, ego_row[1:])
        if hasattr(ego, "speed_index"):
            ego.speed_index = ego.speed_to_index(ego.target_speed)
        vehicles = []
        k = len(_KINEMATICS)
        for row in cars:
            if row[0] < 0.5:
                break
            values = row[1:]
            car = other_class(road, values[2:4].copy(), float(values[4]), float(values[5]))
            self._set_kinematics(car, np.concatenate([values[:k], values[k + len(_CAR_EXTRA) + len(BEHAVIOUR) :]]))
            check, lane_change, timer, yielding, yield_timer = values[k : k + len(_CAR_EXTRA)]
            car.check_collisions = bool(check > 0.5)
            car.enable_lane_change = bool(lane_change > 0.5)
            car.timer = float(timer)
            if yielding > 0.5:  # as RegulatedRoad.enforce_road_rules leaves a yielding vehicle
                car.is_yielding, car.yield_timer, car.color = True, _index(yield_timer), road.YIELDING_COLOR
            for name, value in zip(BEHAVIOUR, values[k + len(_CAR_EXTRA) :], strict=False):
                setattr(car, name, float(value))
            vehicles.append(car)
        vehicles.insert(_index(ego_row[0]), ego)
        road.vehicles = vehicles
        env.controlled_vehicles = [ego]

    def _set_kinematics(self, v: Vehicle, values: np.ndarray) -> None:
        lane, target_lane = self.lanes[_index(values[0])], self.lanes[_index(values[1])]
        v.lane_index, v.lane = lane, v.road.network.get_lane(lane)
        v.crashed = bool(values[7] > 0.5)
        if isinstance(v, ControlledVehicle):
            v.target_lane_index = target_lane
            v.target_speed = float(values[6])
            codes = [_index(c) for c in values[8:] if c > -0.5]
            v.route = [self.route_items[c] for c in codes] or None
