"""The AVF's input as the domain declares it: order-free driving features, recorded in the AVF file, checked."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from advgym.wrappers.features import (
    DrivingSceneFeatures,
    IdentityFeatures,
    LaneSceneFeatures,
    feature_map_from_record,
)

import advgym  # noqa: F401  (registers the ids)
from advgym.avf.model import AVF
from advgym.avf.trainer import AVFTrainer
from advgym.data.dataset import FailureDataset
from advgym.engine.envs import get_initial_condition_wrapper


@pytest.fixture(scope="module")
def stock() -> tuple[DrivingSceneFeatures, np.ndarray, tuple[str, ...]]:
    wrapper = get_initial_condition_wrapper(gym.make("advgym/StockHighway-v0", env_id="highway-fast-v0"))
    features = wrapper.avf_feature_map()
    assert isinstance(features, DrivingSceneFeatures)
    return features, wrapper.sample_initial_conditions(12, np.random.default_rng(0)), wrapper.initial_condition_names


def _permute_cars(x: np.ndarray, names: tuple[str, ...], order: np.ndarray) -> np.ndarray:
    """x with its vehicle slots car1 ... carK listed in another order."""
    out = x.copy()
    for k_new, k_old in enumerate(order, start=1):
        for i, name in enumerate(names):
            if name.startswith(f"car{k_new}:"):
                out[:, i] = x[:, names.index(f"car{k_old}:" + name.split(":", 1)[1])]
    return out


def test_stock_scene_features_do_not_depend_on_the_order_of_the_vehicles(stock) -> None:  # type: ignore[no-untyped-def]
    features, x, names = stock
    slots = len(features.slots)
    shuffled = _permute_cars(x, names, np.random.default_rng(1).permutation(np.arange(1, slots + 1)))
    assert not np.array_equal(shuffled, x)
    np.testing.assert_array_equal(features(shuffled), features(x))
    f = features(x)
    assert f.shape == (12, len(features.names)) and np.isfinite(f).all()
    gap = f[:, features.names.index("own_ahead:gap")]
    assert (gap >= 0).all() and (gap <= 150).all()


def test_the_nearest_car_ahead_is_found_by_position_not_slot() -> None:
    # advgym/Highway-v0: ego in lane 1 at 25 m/s; car1 60 m ahead in lane 1 at 20 m/s, car2 20 m ahead there at
    # 22 m/s, car3 in lane 0 behind. The own lane's nearest car ahead is car2: gap 20 - 5 m, closing 3 m/s.
    wrapper = get_initial_condition_wrapper(gym.make("advgym/Highway-v0", vehicles_count=3))
    features = wrapper.avf_feature_map()
    car = {"politeness": 0.2, "delta": 4.0, "time_wanted": 1.5, "max_braking_imposed": 2.0}
    cars = [(1, 60.0, 20.0), (1, 20.0, 22.0), (0, -30.0, 24.0)]
    x = [1.0, 25.0]
    for lane, gap, speed in cars:
        x += [lane, gap, speed, speed, car["politeness"], car["delta"], car["time_wanted"], car["max_braking_imposed"]]
    f = dict(zip(features.names, features(np.array([x]))[0], strict=True))
    assert f["own_ahead:gap"] == pytest.approx(15.0) and f["own_ahead:closing_speed"] == pytest.approx(3.0)
    assert f["own_ahead2:gap"] == pytest.approx(55.0) and f["left_behind:gap"] == pytest.approx(25.0)
    assert f["right_ahead:gap"] == 150.0 and f["ego:left_lane_exists"] == 1.0 and f["ego:right_lane_exists"] == 1.0


def test_the_avf_file_records_its_feature_map_and_a_mismatch_is_refused(stock, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    features, x, names = stock
    rng = np.random.default_rng(0)
    xs = np.repeat(x, 20, axis=0)
    gap = features(xs)[:, features.names.index("own_ahead:gap")]
    data = FailureDataset(x=xs, theta=np.tile([1.0, 0.0], (len(xs), 1)), failure=rng.random(len(xs)) < (gap < 40),
                          meta={"env_id": "advgym/StockHighway-v0", "initial_condition_names": list(names),
                                "theta_names": ["progress", "noise"]})  # fmt: skip
    avf = AVFTrainer("mlp", max_steps=200, seed=0, feature_map=features).fit(data)
    assert avf.feature_map.record() == features.record()
    assert avf.training_config["feature_map"] == features.record()
    avf.save(tmp_path / "avf")
    loaded = AVF.load(tmp_path / "avf")
    np.testing.assert_allclose(loaded.predict(x), avf.predict(x))
    loaded.check_compatible(names, "advgym/StockHighway-v0", features)
    with pytest.raises(ValueError, match="feature map"):
        loaded.check_compatible(names, "advgym/StockHighway-v0", IdentityFeatures(names))
    plain = AVFTrainer("mlp", max_steps=50, seed=0).fit(data)  # fitted on x itself
    with pytest.raises(ValueError, match=r"fitted on the feature map .*identity.* but the env declares"):
        plain.check_compatible(names, "advgym/StockHighway-v0", features)


def test_an_unknown_feature_map_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match=r"unknown AVF feature map 'os\.system'"):
        feature_map_from_record({"name": "os.system", "config": {}}, ("a",))
    assert isinstance(feature_map_from_record(None, ("a",)), IdentityFeatures)


def _hand_made_highway_scene(features: DrivingSceneFeatures) -> dict[str, float]:
    # advgym/Highway-v0: ego in lane 1 at 25 m/s; car1 60 m ahead in lane 1 at 20 m/s, car2 20 m ahead there at
    # 22 m/s, car3 in lane 0 30 m behind at 24 m/s.
    car = {"politeness": 0.2, "delta": 4.0, "time_wanted": 1.5, "max_braking_imposed": 2.0}
    x = [1.0, 25.0]
    for lane, gap, speed in [(1, 60.0, 20.0), (1, 20.0, 22.0), (0, -30.0, 24.0)]:
        x += [lane, gap, speed, speed, car["politeness"], car["delta"], car["time_wanted"], car["max_braking_imposed"]]
    return dict(zip(features.names, features(np.array([x]))[0], strict=True))


def test_the_lane_map_lists_each_lanes_vehicles_nearest_first() -> None:
    wrapper = get_initial_condition_wrapper(gym.make("advgym/Highway-v0", vehicles_count=3))
    f = _hand_made_highway_scene(LaneSceneFeatures(wrapper.initial_condition_names, layout="highway", lanes_count=3))
    assert f["lane+0_ahead1:gap"] == pytest.approx(15.0) and f["lane+0_ahead1:closing_speed"] == pytest.approx(3.0)
    assert f["lane+0_ahead1:inverse_ttc"] == pytest.approx(0.2) and f["lane+0_ahead2:gap"] == pytest.approx(55.0)
    assert f["lane+0_ahead2:closing_speed"] == pytest.approx(5.0) and f["lane+0_ahead3:gap"] == 150.0
    assert f["lane+0_ahead1:target_speed_gain"] == pytest.approx(-3.0) and f["lane+0_ahead1:delta"] == 4.0
    assert f["lane-1_behind:gap"] == pytest.approx(25.0) and f["lane-1_behind:closing_speed"] == pytest.approx(-1.0)
    assert f["lane+0:count_0_50m"] == 1.0 and f["lane+0:count_50_100m"] == 1.0 and f["lane-1:count_0_50m"] == 0.0
    assert [f[f"lane{o:+d}:exists"] for o in (-2, -1, 0, 1, 2)] == [0.0, 1.0, 1.0, 1.0, 0.0]
    assert f["ego:lane"] == 1.0 and f["ego:speed"] == 25.0


def test_the_lane_map_reads_stock_scenes_in_any_vehicle_order_and_ignores_what_is_out_of_range(stock) -> None:  # type: ignore[no-untyped-def]
    _, x, names = stock
    features = LaneSceneFeatures(names, layout="scene", lanes_count=3)
    shuffled = _permute_cars(x, names, np.random.default_rng(2).permutation(np.arange(1, 21)))
    np.testing.assert_array_equal(features(shuffled), features(x))
    f = features(x)
    assert f.shape == (12, len(features.names)) and np.isfinite(f).all()
    gaps = f[:, [i for i, n in enumerate(features.names) if n.endswith(":gap")]]
    assert (gaps >= 0).all() and (gaps <= 150).all()
    # stock highway-fast puts every other vehicle ahead of the ego, so nothing is behind it
    assert (f[:, [i for i, n in enumerate(features.names) if "_behind:gap" in n]] == 150.0).all()
    # a vehicle beyond the range is no vehicle: its lane reads a free gap and zero closing speed
    lone = x[:1].copy()
    index = {n: i for i, n in enumerate(names)}
    for k in range(2, 21):
        lone[0, index[f"car{k}:present"]] = 0.0
    lone[0, index["car1:x"]] = lone[0, index["ego:x"]] + 400.0
    lone[0, index["car1:y"]] = lone[0, index["ego:y"]]
    g = dict(zip(features.names, features(lone)[0], strict=True))
    assert g["lane+0_ahead1:gap"] == 150.0 and g["lane+0_ahead1:closing_speed"] == 0.0
    assert feature_map_from_record(features.record(), names).record() == features.record()
