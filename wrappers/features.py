"""The AVF's input as a domain declares it: a feature map from x to what the AVF learns from.

x is what a domain needs to rebuild an episode exactly, which is not always what a classifier can learn
from. Stock highway-env's x lists 20 vehicles in spawn order by their absolute positions and lane
indices (511 numbers): whether the car just ahead of the ego is slower sits in a different column in
every scene. A domain therefore declares a :class:`FeatureMap` (``InitialConditionWrapper.avf_feature_map``):
the identity where x is already small and meaningful, and :class:`DrivingSceneFeatures` for driving
scenes, which is ego-relative and order-free. :class:`LaneSceneFeatures`, a richer lane-by-lane
description, can be given to :class:`~advgym.avf.trainer.AVFTrainer` instead (``benchmarks/stock_avf.py``
compares them). The AVF file records the map's name and configuration (:meth:`FeatureMap.record`) and is
refused on an env that declares another; a map is rebuilt from that record by name, from this module's
own classes only (:func:`feature_map_from_record`): nothing a file names is imported.

Example:
    >>> import numpy as np
    >>> from advgym.wrappers.features import IdentityFeatures
    >>> IdentityFeatures(("a", "b"))(np.ones((2, 2))).shape
    (2, 2)

"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["DrivingSceneFeatures", "FeatureMap", "IdentityFeatures", "LaneSceneFeatures", "feature_map_from_record"]


class FeatureMap:
    """A deterministic map from x (N, d) to the AVF's input features (N, m), named and JSON-describable.

    Subclasses set :attr:`name` (the key in :data:`FEATURE_MAPS`), take the x names and their
    :meth:`config` as constructor arguments, and implement :meth:`__call__` and :attr:`names`.
    """

    name = ""

    def __init__(self, initial_condition_names: Sequence[str]) -> None:
        self.initial_condition_names = tuple(initial_condition_names)

    @property
    def names(self) -> tuple[str, ...]:
        """The names of the features, in order."""
        raise NotImplementedError

    def config(self) -> dict[str, Any]:
        """The constructor's arguments beside the x names, as JSON values."""
        return {}

    def record(self) -> dict[str, Any]:
        """What an AVF file stores about the map: ``{"name": ..., "config": ...}``."""
        return {"name": self.name, "config": self.config()}

    def __call__(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class IdentityFeatures(FeatureMap):
    """x itself: the default, for domains whose x is small and already meaningful (CartPole, a pose)."""

    name = "identity"

    @property
    def names(self) -> tuple[str, ...]:
        return self.initial_condition_names

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64)


LAYOUTS = ("scene", "highway")
"""How :class:`DrivingSceneFeatures` reads x: ``"scene"`` is :class:`~advgym.wrappers.highway_scene.SceneCodec`'s
layout (stock highway-env envs: absolute positions, headings, ``car<k>:present``), ``"highway"`` is
:class:`~advgym.wrappers.highway.HighwayScenario`'s (``car<k>:lane`` and ``car<k>:gap`` relative to the ego)."""
RANGE = 150.0
"""Metres: a lane with no vehicle within this distance on a side reads as a gap of this length."""
VEHICLE_LENGTH = 5.0
"""highway-env's vehicle length [m]; a gap is the distance between centres minus it."""
LANE_OFFSETS = (-1, 0, 1)
"""The lanes described: the ego's left neighbour, its own lane, its right neighbour."""


class DrivingSceneFeatures(FeatureMap):
    """Ego-relative, order-free features of a driving scene: the nearest vehicles per lane, gaps and closing speeds.

    For each of the ego's lane and its two neighbours (:data:`LANE_OFFSETS`) and each side (ahead,
    behind): the gap to the nearest vehicle [m] (centre distance minus :data:`VEHICLE_LENGTH`, clipped to
    [0, :data:`RANGE`], :data:`RANGE` when there is none), its closing speed [m/s] (positive when the
    gap shrinks) and the inverse time to collision [1/s] (closing speed over gap, 0 when opening). In
    the ego's lane ahead also the second vehicle's gap and closing speed, and the first one's IDM target
    speed relative to the ego and its desired time gap. Then the ego's speed and lane, whether the lanes
    to its left and right exist (with ``lanes_count``), and how many vehicles are within 50 m ahead,
    30 m behind and 15 m alongside. Vehicles are found by their lateral offset from the ego (lane
    ``round(Δy / lane_width)`` in the ego's heading frame) or, in the ``"highway"`` layout, by lane
    index, so the features do not depend on the order in which x lists the vehicles.

    Args:
        initial_condition_names: x's names (their layout is :data:`LAYOUTS`' ``layout``).
        layout: ``"scene"`` or ``"highway"``.
        lanes_count: Lanes of the (straight) road, for the lane-exists features; None: unknown (not given).
        lane_width: Lane width [m] (highway-env's ``StraightLane.DEFAULT_WIDTH``).
        with_x: Append x itself to the features (for an x that is already small and ego-relative, as
            ``advgym/Highway-v0``'s, whose slots also carry each car's IDM/MOBIL parameters).

    """

    name = "driving-scene"

    def __init__(
        self,
        initial_condition_names: Sequence[str],
        layout: str = "scene",
        lanes_count: int | None = None,
        lane_width: float = 4.0,
        with_x: bool = False,
    ) -> None:
        super().__init__(initial_condition_names)
        self.with_x = bool(with_x)
        if layout not in LAYOUTS:
            raise ValueError(f"unknown driving-scene layout {layout!r}; use one of {LAYOUTS}")
        self.layout, self.lanes_count, self.lane_width = layout, lanes_count, float(lane_width)
        names = self.initial_condition_names
        self.slots = sorted({int(n.split(":")[0][3:]) for n in names if n.startswith("car") and ":" in n})
        if not self.slots:
            raise ValueError(f"a driving scene's x names vehicles car1, car2, ...; got {names[:5]}...")
        index = {n: i for i, n in enumerate(names)}
        ego_fields = ("lane", "speed") + (("x", "y", "heading", "target_speed") if layout == "scene" else ())
        car_fields: tuple[str, ...] = ("speed", "target_speed", "time_wanted")
        car_fields += ("present", "x", "y", "heading") if layout == "scene" else ("lane", "gap")
        try:
            self._ego = {f: index[f"ego:{f}"] for f in ego_fields}
            self._cars = {f: np.array([index[f"car{k}:{f}"] for k in self.slots]) for f in car_fields}
        except KeyError as e:
            raise ValueError(
                f"x has no component {e.args[0]!r}, which the {layout!r} driving-scene layout reads"
            ) from None

    def config(self) -> dict[str, Any]:
        return {"layout": self.layout, "lanes_count": self.lanes_count, "lane_width": self.lane_width,
                "with_x": self.with_x}  # fmt: skip

    @property
    def names(self) -> tuple[str, ...]:
        lanes = {-1: "left", 0: "own", 1: "right"}
        out = [f"{lanes[o]}_{side}:{q}" for o in LANE_OFFSETS for side in ("ahead", "behind")
               for q in ("gap", "closing_speed", "inverse_ttc")]  # fmt: skip
        out += ["own_ahead2:gap", "own_ahead2:closing_speed", "own_ahead:target_speed_gain", "own_ahead:time_wanted"]
        out += ["ego:speed", "ego:lane"]
        if self.lanes_count is not None:
            out += ["ego:left_lane_exists", "ego:right_lane_exists"]
        out += ["count:ahead_50m", "count:behind_30m", "count:alongside_15m"]
        return tuple(out) + (self.initial_condition_names if self.with_x else ())

    def _relative(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        """(present, lane offset, longitudinal offset, car speed, ego speed): vehicles as the ego sees them."""
        cars = {f: x[:, i] for f, i in self._cars.items()}
        ego_speed = x[:, self._ego["speed"]]
        if self.layout == "highway":
            lane = np.rint(x[:, [self._ego["lane"]]])
            present = np.ones_like(cars["speed"], dtype=bool)
            return present, np.rint(cars["lane"]) - lane, cars["gap"], cars["speed"], ego_speed
        heading = x[:, [self._ego["heading"]]]
        dx, dy = cars["x"] - x[:, [self._ego["x"]]], cars["y"] - x[:, [self._ego["y"]]]
        along = np.cos(heading) * dx + np.sin(heading) * dy
        across = -np.sin(heading) * dx + np.cos(heading) * dy
        speed = cars["speed"] * np.cos(cars["heading"] - heading)  # the car's speed along the ego's heading
        return cars["present"] > 0.5, np.rint(across / self.lane_width), along, speed, ego_speed

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        present, offset, along, speed, ego_speed = self._relative(x)
        cars = {f: x[:, i] for f, i in self._cars.items()}
        n = len(x)
        rows = np.arange(n)
        columns: list[np.ndarray] = []
        for o in LANE_OFFSETS:
            for ahead in (True, False):
                mask = present & (offset == o) & ((along > 0) if ahead else (along <= 0))
                distance = np.where(mask, np.abs(along), np.inf)
                order = np.argsort(distance, axis=1)
                gap, closing, inverse_ttc, _ = self._nearest(distance, order[:, 0], speed, ego_speed, ahead)
                columns += [gap, closing, inverse_ttc]
                if o == 0 and ahead:
                    second = order[:, 1] if distance.shape[1] > 1 else order[:, 0]
                    gap2, closing2, _, found2 = self._nearest(distance, second, speed, ego_speed, ahead)
                    found2 &= distance.shape[1] > 1
                    first = order[:, 0]
                    found = np.isfinite(distance[rows, first])
                    gain = np.where(found, cars["target_speed"][rows, first] - ego_speed, 0.0)
                    time_wanted = np.where(found, cars["time_wanted"][rows, first], 0.0)
                    own_ahead = [np.where(found2, gap2, RANGE), np.where(found2, closing2, 0.0), gain, time_wanted]
        columns += own_ahead
        ego_lane = x[:, self._ego["lane"]]
        columns += [ego_speed, ego_lane]
        if self.lanes_count is not None:
            lane = self._own_lane(x, ego_lane)
            columns += [(lane > 0).astype(float), (lane < self.lanes_count - 1).astype(float)]
        alongside = present & (np.abs(offset) <= 1)
        columns += [
            (alongside & (along > 0) & (along <= 50.0)).sum(axis=1).astype(float),
            (alongside & (along <= 0) & (along >= -30.0)).sum(axis=1).astype(float),
            (alongside & (np.abs(offset) == 1) & (np.abs(along) <= 15.0)).sum(axis=1).astype(float),
        ]
        features = np.stack(columns, axis=1)
        return np.concatenate([features, x], axis=1) if self.with_x else features

    def _own_lane(self, x: np.ndarray, ego_lane: np.ndarray) -> np.ndarray:
        """The ego's lane counted from the left edge (0 = leftmost)."""
        if self.layout == "highway":
            return np.rint(ego_lane)
        return np.rint(x[:, self._ego["y"]] / self.lane_width)  # highway-env's straight road: lane i at y = 4 i

    @staticmethod
    def _nearest(
        distance: np.ndarray, pick: np.ndarray, speed: np.ndarray, ego_speed: np.ndarray, ahead: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(gap, closing speed, inverse time to collision, found) of the vehicle ``pick`` in each row."""
        rows = np.arange(len(distance))
        centre = distance[rows, pick]
        found = np.isfinite(centre)
        gap = np.where(found, np.clip(centre - VEHICLE_LENGTH, 0.0, RANGE), RANGE)
        closing = np.where(found, (ego_speed - speed[rows, pick]) if ahead else (speed[rows, pick] - ego_speed), 0.0)
        inverse_ttc = np.where(found, np.maximum(closing, 0.0) / np.maximum(gap, 1.0), 0.0)
        return gap, closing, inverse_ttc, found


DENSITY_BANDS = ((0.0, 50.0), (50.0, 100.0), (100.0, 200.0))
"""Metres ahead of the ego in which :class:`LaneSceneFeatures` counts each lane's vehicles."""


class LaneSceneFeatures(DrivingSceneFeatures):
    """Every lane within ``reach`` of the ego, as a driver scans it: the first ``depth`` vehicles ahead, the one behind.

    For each lane offset o = -``reach`` … ``reach`` (negative: left, the lower lane indices): whether the
    lane exists (with ``lanes_count``); for each of the ``depth`` nearest vehicles ahead in it, the gap
    [m] (centre distance minus :data:`VEHICLE_LENGTH`, in [0, :data:`RANGE`]; a lane with no vehicle
    within :data:`RANGE` reads as a gap of :data:`RANGE` and zeros for the rest), the closing speed
    [m/s], the inverse time to collision [1/s], the vehicle's IDM
    target speed relative to the ego's speed and its IDM acceleration exponent (``delta``); for the
    nearest vehicle behind, gap, closing speed and inverse time to collision; and how many vehicles of
    the lane lie in each band of :data:`DENSITY_BANDS` ahead. Then the ego's speed and its lane counted
    from the left edge. Vehicles are assigned to lanes as in :class:`DrivingSceneFeatures`, so the
    features do not depend on the order x lists them in.

    Args:
        initial_condition_names: x's names (as for :class:`DrivingSceneFeatures`).
        layout: ``"scene"`` or ``"highway"`` (:data:`LAYOUTS`).
        lanes_count: Lanes of the (straight) road, for the lane-exists features; None: left out.
        lane_width: Lane width [m].
        depth: Vehicles described per lane ahead.
        reach: Lanes described on each side of the ego's.

    """

    name = "driving-lanes"

    def __init__(
        self,
        initial_condition_names: Sequence[str],
        layout: str = "scene",
        lanes_count: int | None = None,
        lane_width: float = 4.0,
        depth: int = 3,
        reach: int = 2,
    ) -> None:
        super().__init__(initial_condition_names, layout=layout, lanes_count=lanes_count, lane_width=lane_width)
        if int(depth) < 1 or int(reach) < 0:
            raise ValueError(f"depth must be at least 1 and reach at least 0, got {depth!r} and {reach!r}")
        self.depth, self.reach = int(depth), int(reach)
        index = {n: i for i, n in enumerate(self.initial_condition_names)}
        try:
            self._cars["delta"] = np.array([index[f"car{k}:delta"] for k in self.slots])
        except KeyError as e:
            raise ValueError(f"x has no component {e.args[0]!r}, which the driving-lanes map reads") from None

    def config(self) -> dict[str, Any]:
        return {"layout": self.layout, "lanes_count": self.lanes_count, "lane_width": self.lane_width,
                "depth": self.depth, "reach": self.reach}  # fmt: skip

    def _offsets(self) -> range:
        return range(-self.reach, self.reach + 1)

    @property
    def names(self) -> tuple[str, ...]:
        out = []
        for o in self._offsets():
            lane = f"lane{o:+d}"
            if self.lanes_count is not None:
                out.append(f"{lane}:exists")
            for j in range(1, self.depth + 1):
                out += [f"{lane}_ahead{j}:{q}" for q in ("gap", "closing_speed", "inverse_ttc", "target_speed_gain",
                                                         "delta")]  # fmt: skip
            out += [f"{lane}_behind:{q}" for q in ("gap", "closing_speed", "inverse_ttc")]
            out += [f"{lane}:count_{lo:g}_{hi:g}m" for lo, hi in DENSITY_BANDS]
        return (*out, "ego:speed", "ego:lane")

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        present, offset, along, speed, ego_speed = self._relative(x)
        cars = {f: x[:, i] for f, i in self._cars.items()}
        rows = np.arange(len(x))
        lane = self._own_lane(x, x[:, self._ego["lane"]])
        columns: list[np.ndarray] = []
        for o in self._offsets():
            if self.lanes_count is not None:
                columns.append(((lane + o >= 0) & (lane + o <= self.lanes_count - 1)).astype(float))
            in_lane = present & (offset == o) & (np.abs(along) <= RANGE + VEHICLE_LENGTH)  # beyond: no vehicle
            ahead = np.where(in_lane & (along > 0), along, np.inf)
            order = np.argsort(ahead, axis=1)
            for j in range(self.depth):
                pick = order[:, min(j, ahead.shape[1] - 1)]
                gap, closing, inverse_ttc, found = self._nearest(ahead, pick, speed, ego_speed, True)
                found &= j < ahead.shape[1]
                columns += [np.where(found, gap, RANGE), np.where(found, closing, 0.0),
                            np.where(found, inverse_ttc, 0.0),
                            np.where(found, cars["target_speed"][rows, pick] - ego_speed, 0.0),
                            np.where(found, cars["delta"][rows, pick], 0.0)]  # fmt: skip
            behind = np.where(in_lane & (along <= 0), -along, np.inf)
            columns += list(self._nearest(behind, np.argmin(behind, axis=1), speed, ego_speed, False)[:3])
            columns += [(in_lane & (along > lo) & (along <= hi)).sum(axis=1).astype(float) for lo, hi in DENSITY_BANDS]
        columns += [ego_speed, lane]
        return np.stack(columns, axis=1)


FEATURE_MAPS: dict[str, type[FeatureMap]] = {
    "identity": IdentityFeatures,
    "driving-scene": DrivingSceneFeatures,
    "driving-lanes": LaneSceneFeatures,
}
"""Every feature map an AVF file may name, by name."""


def feature_map_from_record(record: Mapping[str, Any] | None, initial_condition_names: Sequence[str]) -> FeatureMap:
    """Rebuild the map an AVF file records (``{"name", "config"}``; None: the identity) for x with these names."""
    if record is None:
        return IdentityFeatures(initial_condition_names)
    name = record.get("name")
    if name not in FEATURE_MAPS:
        raise ValueError(f"unknown AVF feature map {name!r}; this advgym knows {sorted(FEATURE_MAPS)}")
    config = record.get("config") or {}
    if not isinstance(config, Mapping):
        raise ValueError(f"the feature map's config must be a JSON object, got {config!r}")
    return FEATURE_MAPS[str(name)](initial_condition_names, **config)
