"""HighwayScenario: the scene is built exactly from x, P_X is the documented mixture, failures are collisions."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from advgym.wrappers.highway import CAR_FIELDS, EGO_POSITION, SCENE_KINDS, FastKinematicObservation, HighwayScenario
from highway_env.envs.common.observation import KinematicObservation
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle

IDLE = 1


@pytest.fixture(scope="module")
def env() -> HighwayScenario:
    return HighwayScenario()


def scene(env: HighwayScenario, ego: tuple[float, float], cars: list[dict[str, float]]) -> np.ndarray:
    """An x with the ego at ``(lane, speed)``; unspecified cars park far behind in lane 0, defaults elsewhere."""
    defaults = {
        "lane": 0.0,
        "gap": -60.0,
        "speed": 20.0,
        "target_speed": 20.0,
        "politeness": 0.0,
        "delta": 4.0,
        "time_wanted": 1.5,
        "max_braking_imposed": 2.0,
    }
    rows = [{**defaults, "gap": -60.0 + 1.0 * k} for k in range(env.vehicles_count)]
    for row, car in zip(rows, cars, strict=False):
        row.update(car)
    return np.array([*ego, *(row[f] for row in rows for f in CAR_FIELDS)], dtype=np.float64)


def run(env: gym.Env, x: np.ndarray, seed: int, action: int = IDLE, steps: int = 100) -> list[tuple]:
    obs, _ = env.reset(seed=seed, options={"initial_condition": x})
    trajectory = [(obs, 0.0, False, False, {})]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(action)
        trajectory.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return trajectory


def test_names_and_space_follow_the_vehicle_count() -> None:
    env = HighwayScenario(vehicles_count=4, lanes_count=4)
    names = env.initial_condition_names
    assert names[:2] == ("ego:lane", "ego:speed")
    assert names[2:10] == tuple(f"car1:{f}" for f in CAR_FIELDS)
    assert names[-1] == "car4:max_braking_imposed"
    assert env.initial_condition_space.shape == (2 + 8 * 4,)
    assert env.initial_condition_space.low[0] == -0.5 and env.initial_condition_space.high[0] == 3.5


def test_scene_is_built_exactly_from_x(env: HighwayScenario) -> None:
    cars = [
        {"lane": 1.0, "gap": 30.0, "speed": 22.0, "target_speed": 24.0, "politeness": 0.3, "delta": 3.0},
        {"lane": 2.4, "gap": -20.0, "speed": 27.0, "time_wanted": 0.7, "max_braking_imposed": 6.5},
    ]
    x = scene(env, (0.4, 23.0), cars)
    obs, info = env.reset(seed=0, options={"initial_condition": x})
    highway = env.unwrapped
    vehicles = highway.road.vehicles
    assert len(vehicles) == 1 + env.vehicles_count
    ego = vehicles[0]
    assert highway.controlled_vehicles == [ego] and isinstance(ego, MDPVehicle)
    assert ego.lane_index == ("0", "1", 0) and ego.speed == 23.0  # 0.4 rounds to lane 0
    assert ego.position[0] == EGO_POSITION and ego.heading == 0.0
    assert info["speed"] == 23.0 and info["crashed"] is False
    rows = x[2:].reshape(env.vehicles_count, len(CAR_FIELDS))
    for car, row in zip(vehicles[1:], rows, strict=True):
        assert type(car) is IDMVehicle and car.check_collisions is False
        assert car.lane_index == ("0", "1", env.lane_index(row[0]))
        assert car.position[0] - ego.position[0] == pytest.approx(row[1])
        assert (car.speed, car.target_speed) == (row[2], row[3])
        assert (car.POLITENESS, car.DELTA, car.TIME_WANTED, car.LANE_CHANGE_MAX_BRAKING_IMPOSED) == tuple(row[4:])
    assert vehicles[2].lane_index[2] == 2  # 2.4 rounds to lane 2
    # The observation is the Kinematics view of this scene, nearest first: the ego, car2 (20 m behind,
    # two lanes right), then car1 (30 m ahead, one lane right).
    np.testing.assert_allclose(obs, highway.observation_type.observe())
    assert obs[0][0] == 1.0 and obs[1][0] == 1.0 and obs[2][0] == 1.0
    assert obs[1][1] == pytest.approx(-20.0 / 200.0)  # x is normalised by 5 * MAX_SPEED = 200 m
    assert obs[1][2] == pytest.approx(8.0 / 12.0)  # two lane widths (4 m each) over the y range (3 lanes * 4 m)
    assert obs[2][1] == pytest.approx(30.0 / 200.0)
    assert obs[2][2] == pytest.approx(4.0 / 12.0)


@pytest.mark.parametrize(("value", "lane"), [(-0.5, 0), (0.0, 0), (0.49, 0), (0.5, 1), (1.49, 1), (1.5, 2), (2.5, 2)])
def test_lane_components_round_to_the_nearest_lane(env: HighwayScenario, value: float, lane: int) -> None:
    assert env.lane_index(value) == lane


def test_episode_depends_on_x_and_not_on_the_seed(env: HighwayScenario) -> None:
    # Stepping highway-fast uses no randomness once the scene is set, so the env's own random
    # placement (which the seed drives) must leave no trace.
    x = env.sample_initial_conditions(1, np.random.default_rng(8))[0]
    first, second = run(env, x, seed=0, steps=6), run(env, x, seed=12345, steps=6)
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:4] == b[1:4]


def test_collision_is_a_failure_that_terminates(env: HighwayScenario) -> None:
    x = scene(env, (1.0, 25.0), [{"lane": 1.0, "gap": 12.0, "speed": 5.0, "target_speed": 5.0}])
    trajectory = run(env, x, seed=0)
    _, _, terminated, truncated, info = trajectory[-1]
    assert len(trajectory) - 1 < 3
    assert info["crashed"] and info["failure"] and terminated and not truncated
    assert all(not step[4]["failure"] for step in trajectory[1:-1])


def test_reaching_the_time_limit_is_not_a_failure() -> None:
    env = HighwayScenario(duration=5)
    x = scene(env, (2.0, 25.0), [])  # every other car parked 60 m behind in lane 0, driving slower
    trajectory = run(env, x, seed=0)
    assert len(trajectory) - 1 == 5
    _, _, terminated, truncated, info = trajectory[-1]
    assert truncated and not terminated and not info["failure"] and not info["crashed"]


def test_gym_make_passes_the_config() -> None:
    env = gym.make("advgym/Highway-v0", vehicles_count=4, duration=3, hard_fraction=0.5)
    config = env.get_wrapper_attr("config")()
    assert config == {
        "vehicles_count": 4,
        "lanes_count": 3,
        "duration": 3,
        "hard_fraction": 0.5,
        "collision_reward": -1.0,
    }
    assert json.loads(json.dumps(config)) == config
    env.reset(seed=0)
    steps = 0
    while True:
        _, _, terminated, truncated, _ = env.step(IDLE)
        steps += 1
        if terminated or truncated:
            break
    assert steps <= 3


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"vehicles_count": 2}, "vehicles_count"),
        ({"lanes_count": 1}, "lanes_count"),
        ({"duration": 0}, "duration"),
        ({"hard_fraction": 1.5}, "hard_fraction"),
        ({"collision_reward": 1.0}, "collision_reward"),
    ],
)
def test_bad_config_is_a_value_error(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        HighwayScenario(**kwargs)


def test_observation_shows_every_vehicle_behind_the_ego_too(env: HighwayScenario) -> None:
    x = scene(env, (1, 25.0), [{"lane": 1, "gap": -50.0, "speed": 22.0}])
    obs, _ = env.reset(seed=0, options={"initial_condition": x})
    assert obs.shape == (env.vehicles_count + 1, 5)
    assert obs[:, 0].all()  # every car is present in the view, the one 50 m behind included
    rel_x = obs[1:, 1] * env.unwrapped.observation_type.features_range["x"][1]
    assert np.isclose(rel_x, -50.0, atol=0.5).any()


def test_collision_reward_reaches_highway_env() -> None:
    env = HighwayScenario(collision_reward=-5.0)
    assert env.unwrapped.config["collision_reward"] == -5.0 and env.config()["collision_reward"] == -5.0


def test_p_x_mixes_benign_and_hard_scenes_in_the_configured_share() -> None:
    env = HighwayScenario(hard_fraction=0.2)
    rng = np.random.default_rng(0)
    xs, kinds = env.sample_scenes(2000, rng)
    np.testing.assert_array_equal(xs, env.sample_initial_conditions(2000, np.random.default_rng(0)))
    assert set(kinds) == set(SCENE_KINDS)
    # Hard count ~ Binomial(2000, 0.2): mean 400, sd ≈ 17.9; each hard kind ~ Binomial(2000, 0.2/3):
    # mean ≈ 133, sd ≈ 11.2. Bounds at ±4 sd.
    hard = sum(k != "benign" for k in kinds)
    assert abs(hard - 400) < 4 * 17.9
    for kind in SCENE_KINDS[1:]:
        assert abs(kinds.count(kind) - 2000 * 0.2 / 3) < 4 * 11.2
    assert all(env.initial_condition_space.contains(x) for x in xs)
    lanes = xs[:, [0, *range(2, xs.shape[1], 8)]]
    np.testing.assert_array_equal(lanes, np.round(lanes))  # P_X draws exact lane indices
    assert HighwayScenario(hard_fraction=0.0).sample_scenes(50, rng)[1] == ["benign"] * 50
    assert env.sample_initial_conditions(0, rng).shape == (0, 50)
    assert "benign" not in HighwayScenario(hard_fraction=1.0).sample_scenes(50, rng)[1]


def test_benign_scenes_keep_their_distances(env: HighwayScenario) -> None:
    xs = HighwayScenario(hard_fraction=0.0).sample_initial_conditions(300, np.random.default_rng(1))
    for x in xs:
        cars = x[2:].reshape(-1, len(CAR_FIELDS))
        gaps, in_ego_lane = cars[:, 1], cars[:, 0] == x[0]
        assert np.all((gaps <= -25.0) | (gaps >= np.where(in_ego_lane, 35.0, 25.0)))
        assert np.all(np.where(gaps > 0, cars[:, 2] >= 22.0, cars[:, 2] <= 24.0))
        for lane in range(env.lanes_count):
            assert np.all(np.diff(np.sort(gaps[cars[:, 0] == lane])) >= 25.0)


def test_hard_scenes_put_their_actors_in_the_first_slots(env: HighwayScenario) -> None:
    xs, kinds = HighwayScenario(hard_fraction=1.0).sample_scenes(300, np.random.default_rng(2))
    for x, kind in zip(xs, kinds, strict=True):
        ego_lane, ego_speed = x[0], x[1]
        car1, car2 = x[2:10], x[10:18]
        if kind == "cut_in":  # slower impolite car just ahead in the next lane, a slower one ahead of it
            assert abs(car1[0] - ego_lane) == 1 and 15.0 <= car1[1] <= 30.0 and car1[2] <= ego_speed
            assert car1[4] <= 0.1 and car1[7] >= 5.0 and car2[0] == car1[0] and car2[2] < car1[2]
        elif kind == "boxed_in":  # slow car ahead in the ego's lane, company alongside
            assert car1[0] == ego_lane and 30.0 <= car1[1] <= 50.0 and car1[2] < 20.0
            assert abs(car2[0] - ego_lane) == 1 and -12.0 <= car2[1] <= 6.0
        else:  # a fast tailgater behind, a slower car ahead
            assert car1[0] == ego_lane and -18.0 <= car1[1] <= -9.0 and car1[2] > ego_speed + 2.9
            assert car2[0] == ego_lane and car2[1] >= 35.0 and car2[2] < ego_speed


@pytest.mark.slow
def test_hard_scenes_are_harder_for_a_constant_driver() -> None:
    # 16 benign and 16 hard scenes from fixed seeds, driven at constant IDLE. Measured, IDLE fails
    # in 3 % of benign scenes (4/150) and 52 % of hard ones (75/144); with 16 each, P(hard <= benign)
    # is 0.02 % under those (binomial) rates, so this fixed-seed check is no coin flip.
    benign_env, hard_env = HighwayScenario(hard_fraction=0.0), HighwayScenario(hard_fraction=1.0)
    failures = {}
    for name, scenario in (("benign", benign_env), ("hard", hard_env)):
        xs = scenario.sample_initial_conditions(16, np.random.default_rng(3))
        failures[name] = sum(run(scenario, x, seed=i, steps=20)[-1][4]["failure"] for i, x in enumerate(xs))
    assert failures["hard"] > failures["benign"]


@pytest.mark.parametrize("lanes_count", [2, 3, 4])
def test_fast_observation_equals_highway_envs_bit_for_bit(lanes_count: int) -> None:
    # FastKinematicObservation replaces highway-env's pandas code; episodes (and committed pools and
    # datasets) depend on it giving exactly the same float32 observation, on every step.
    env = gym.make("advgym/Highway-v0", lanes_count=lanes_count, hard_fraction=0.6)
    highway = env.unwrapped
    assert type(highway.observation_type) is FastKinematicObservation
    rng = np.random.default_rng(lanes_count)
    xs = env.get_wrapper_attr("sample_initial_conditions")(12, rng)
    compared = 0
    for i, x in enumerate(xs):
        obs, _ = env.reset(seed=i, options={"initial_condition": x})
        done = False
        while not done:
            reference = KinematicObservation.observe(highway.observation_type)
            assert obs.dtype == reference.dtype == np.float32
            assert obs.tobytes() == reference.tobytes()
            compared += 1
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            done = terminated or truncated
    assert compared > 12 * 5


def test_fast_observation_falls_back_for_other_features() -> None:
    env = HighwayScenario()
    highway = env.unwrapped
    env.reset(seed=0)
    observation = FastKinematicObservation(highway, features=["presence", "x", "heading"], vehicles_count=7)
    reference = KinematicObservation(highway, features=["presence", "x", "heading"], vehicles_count=7)
    assert np.array_equal(observation.observe(), reference.observe())
