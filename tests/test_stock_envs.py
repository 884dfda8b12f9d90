"""The stock-env domains: highway-env's and Gymnasium MuJoCo's own envs, started from an explicit x.

What a user relies on: a policy trained on ``gym.make(id, ...)`` sees the same spaces; an episode from
the stock env's reset replays exactly from its x; P_X is the stock env's reset distribution.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from advgym.wrappers import domain_for, make_domain
from advgym.wrappers.registry import STOCK_HIGHWAY_IDS
from scipy import stats

import advgym  # noqa: F401  (registers the domains)
from advgym.data.rundir import resolve_inputs
from advgym.engine.envs import get_initial_condition_wrapper, make_env

HIGHWAY_CASES = [
    ("highway-fast-v0", {}),
    (
        "highway-fast-v0",
        {"lanes_count": 4, "vehicles_count": 8, "observation": {"type": "Kinematics", "vehicles_count": 7}},
    ),
    ("highway-v0", {"vehicles_count": 8}),
    ("merge-v0", {}),
    ("roundabout-v0", {}),
    ("intersection-v0", {"spawn_probability": 0.0}),
]
LOCOMOTION = ("Hopper-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5", "InvertedPendulum-v5", "InvertedDoublePendulum-v5")
KS_ALPHA = 1e-3
"""Two-sample KS tests reject at this level: a correct domain fails one such test with probability 1e-3."""


def _stock(env_id: str, config: dict) -> gym.Env:
    return gym.make(env_id, config=config, disable_env_checker=True)


@pytest.mark.parametrize(("env_id", "config"), HIGHWAY_CASES)
def test_highway_domain_has_the_stock_spaces(env_id: str, config: dict) -> None:
    domain, stock = make_domain(env_id, config=config), _stock(env_id, config)
    assert domain.observation_space == stock.observation_space
    assert domain.action_space == stock.action_space
    assert get_initial_condition_wrapper(domain).config() == {"env_id": env_id, "config": config}


@pytest.mark.parametrize(("env_id", "config"), HIGHWAY_CASES)
def test_highway_stock_episode_replays_from_its_scene(env_id: str, config: dict) -> None:
    """Read the scene off a stock reset; the domain started there steps exactly as the stock env does."""
    domain, stock = make_domain(env_id, config=config), _stock(env_id, config)
    wrapper = get_initial_condition_wrapper(domain)
    for seed in (0, 1):
        stock_obs, _ = stock.reset(seed=seed)
        x = wrapper.scene_of(stock)
        obs, _ = domain.reset(seed=seed + 17, options={"initial_condition": x})
        np.testing.assert_array_equal(obs, stock_obs)
        actions = np.random.default_rng(seed).integers(stock.action_space.n, size=12)
        for action in actions:
            a = stock.step(int(action))
            b = domain.step(int(action))
            np.testing.assert_array_equal(b[0], a[0])
            assert (b[1], b[2], b[3]) == (a[1], a[2], a[3])
            assert b[4]["failure"] == bool(a[4]["crashed"])
            if a[2] or a[3]:
                break


def test_intersection_spawns_are_the_seeds() -> None:
    """Intersection spawns vehicles at random while stepping: same x + same seed replays; another seed differs."""
    env = make_domain("intersection-v0")
    wrapper = get_initial_condition_wrapper(env)
    x = wrapper.sample_initial_conditions(1, np.random.default_rng(3))[0]

    def run(seed: int) -> list[np.ndarray]:
        obs, _ = env.reset(seed=seed, options={"initial_condition": x})
        trace = [obs]
        for _ in range(8):
            obs, _, terminated, truncated, _ = env.step(1)
            trace.append(obs)
            if terminated or truncated:
                break
        return trace

    first, again, other = run(5), run(5), run(6)
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    np.testing.assert_array_equal(other[0], first[0])  # the same scene x
    assert any(not np.array_equal(a, b) for a, b in zip(first, other, strict=False))  # other spawns


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["highway-fast-v0", "merge-v0", "roundabout-v0"])
def test_highway_p_x_is_the_stock_reset_distribution(env_id: str) -> None:
    """First observations under the domain's P_X and under the stock env's resets: KS tests at level 1e-3."""
    n = 150
    domain, stock = make_domain(env_id), _stock(env_id, {})
    ours = np.array([domain.reset(seed=1000 + i)[0] for i in range(n)])
    theirs = np.array([stock.reset(seed=i)[0] for i in range(n)])
    varied = [(r, c) for r in range(theirs.shape[1]) for c in range(theirs.shape[2]) if np.ptp(theirs[:, r, c]) > 0]
    assert varied, "the stock resets vary nothing"
    for r, c in varied[:6]:
        assert stats.ks_2samp(ours[:, r, c], theirs[:, r, c]).pvalue > KS_ALPHA, (r, c)


def test_highway_config_is_taken_as_gym_make_gets_it() -> None:
    by_keyword = get_initial_condition_wrapper(make_domain("highway-fast-v0", lanes_count=4))
    by_dict = get_initial_condition_wrapper(make_domain("highway-fast-v0", config={"lanes_count": 4}))
    assert by_keyword.highway_config == by_dict.highway_config == {"lanes_count": 4}
    with pytest.raises(ValueError, match="has no config key"):
        make_domain("highway-fast-v0", lane_count=4)
    with pytest.raises(ValueError, match="other_vehicles_type"):
        make_domain("highway-fast-v0", other_vehicles_type="highway_env.vehicle.behavior.LinearVehicle")


def test_reports_draw_fewer_scenes_where_each_draw_is_a_reset() -> None:
    # A stock highway P_X draw builds a scene (6-20 ms; about 0.2 s on intersection): the report's figures, which
    # only show P_X, draw 2,000 there instead of 20,000 and 16,384 (36,000 draws: about 6 min on highway-fast-v0).
    from advgym.report.failure_modes import COSTLY_DRAW_SAMPLES, REFERENCE_SAMPLES, report_draws

    highway = get_initial_condition_wrapper(make_domain("highway-fast-v0"))
    cartpole = get_initial_condition_wrapper(make_env("advgym/CartPole-v0"))
    assert highway.costly_draws and not cartpole.costly_draws
    assert report_draws(highway, REFERENCE_SAMPLES) == report_draws(highway, 20_000) == COSTLY_DRAW_SAMPLES == 2000
    assert report_draws(cartpole, REFERENCE_SAMPLES) == REFERENCE_SAMPLES and report_draws(cartpole, 500) == 500
    assert report_draws(None, 20_000) == 20_000  # a result read back without its env: as before


@pytest.mark.parametrize(
    ("config", "refused"),
    [
        ({"vehicles_denisty": 0.5}, r"no config key\(s\) \['vehicles_denisty'\] \(did you mean 'vehicles_density'"),
        ({"observation": {"type": "Kinematics", "vehicles_cnt": 5}}, r"\(type 'Kinematics'\) has no key\(s\) \['ve"),
        ({"action": {"type": "DiscreteMetaAction", "target_speed": [20, 30]}}, r"did you mean 'target_speeds'"),
    ],
)
def test_a_highway_config_key_highway_env_would_ignore_is_refused(config: dict, refused: str) -> None:
    # highway-env ignores keys it does not know: a misspelt one would evaluate its default without a word.
    with pytest.raises(ValueError, match=refused):
        make_domain("highway-fast-v0", config=config)


def test_every_highway_id_takes_its_own_default_observation_and_action_config() -> None:
    # intersection's default observation holds "flatten", which its observation class ignores: given back, accepted.
    for env_id in STOCK_HIGHWAY_IDS:
        defaults = type(gym.make(env_id).unwrapped).default_config()
        config = {section: defaults[section] for section in ("observation", "action")}
        assert get_initial_condition_wrapper(make_domain(env_id, config=config)).highway_config == config
    good = {"vehicles_density": 0.5, "observation": {"type": "Kinematics", "vehicles_count": 5, "normalize": True}}
    assert get_initial_condition_wrapper(make_domain("highway-fast-v0", config=good)).highway_config == good


@pytest.mark.parametrize("env_id", LOCOMOTION)
def test_locomotion_domain_is_the_stock_env(env_id: str) -> None:
    """Same spaces; a stock reset's perturbation replays: same observation, rewards and terminations."""
    domain, stock = make_domain(env_id), gym.make(env_id, disable_env_checker=True)
    assert domain.observation_space == stock.observation_space
    assert domain.action_space == stock.action_space
    inner = stock.unwrapped
    stock_obs, _ = stock.reset(seed=4)
    x = np.concatenate([inner.data.qpos - inner.init_qpos, inner.data.qvel - inner.init_qvel])
    obs, _ = domain.reset(seed=4, options={"initial_condition": x})
    np.testing.assert_allclose(obs, stock_obs, rtol=0, atol=1e-12)
    actions = np.random.default_rng(0).uniform(-0.4, 0.4, size=(30, stock.action_space.shape[0]))
    for action in actions:
        a, b = stock.step(action), domain.step(action)
        np.testing.assert_allclose(b[0], a[0], rtol=1e-9, atol=1e-9)
        assert b[2] == a[2] and b[4]["failure"] == a[2]


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Ant-v5", "InvertedPendulum-v5", "InvertedDoublePendulum-v5"])
def test_locomotion_p_x_is_the_stock_reset_noise(env_id: str) -> None:
    """Domain x against the stock env's reset perturbations, component by component (KS, level 1e-3)."""
    n = 300
    wrapper = get_initial_condition_wrapper(make_domain(env_id, reset_noise_scale=0.2))
    stock = gym.make(env_id, reset_noise_scale=0.2, disable_env_checker=True)
    inner = stock.unwrapped
    theirs = []
    for seed in range(n):
        stock.reset(seed=seed)
        theirs.append(np.concatenate([inner.data.qpos - inner.init_qpos, inner.data.qvel - inner.init_qvel]))
    ours = wrapper.sample_initial_conditions(n, np.random.default_rng(0))
    # Ant's quaternion (qpos 3-6) is renormalised by MuJoCo after the stock draw: compare the raw ones elsewhere.
    columns = [i for i in range(ours.shape[1]) if not (env_id == "Ant-v5" and 3 <= i <= 6)]
    for i in columns[:: max(1, len(columns) // 8)]:
        assert stats.ks_2samp(ours[:, i], np.array(theirs)[:, i]).pvalue > KS_ALPHA, wrapper.initial_condition_names[i]


def test_locomotion_failure_is_the_unhealthy_termination_and_push_is_off_by_default() -> None:
    env = make_domain("Hopper-v5", push_fraction=1.0, max_episode_steps=200)
    wrapper = get_initial_condition_wrapper(env)
    assert wrapper.push_scale == pytest.approx(10 * 5e-3)
    env.reset(seed=0)
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(np.ones(3))  # full torque on every joint: it falls
        if terminated or truncated:
            break
    assert terminated and info["failure"] and not env.unwrapped.is_healthy
    default = get_initial_condition_wrapper(make_domain("Hopper-v5"))
    assert set(default.sample_components(50, np.random.default_rng(0))[1]) == {"reset_noise"}
    with pytest.raises(ValueError, match="no unhealthy state"):
        make_domain("HalfCheetah-v5")
    with pytest.raises(ValueError, match="terminate_when_unhealthy=False"):
        make_domain("Hopper-v5", terminate_when_unhealthy=False)


@pytest.mark.parametrize("env_id", ["InvertedPendulum-v5", "InvertedDoublePendulum-v5"])
def test_pendulum_failure_is_the_stock_termination_read_off_the_physics(env_id: str) -> None:
    """The pendulum fails exactly when the stock env's own test says it fell, step by step, until it does.

    Gymnasium's ``step``: InvertedPendulum terminates when the pole's angle qpos[1] leaves ±0.2 rad (or the
    state is not finite); InvertedDoublePendulum when the tip's height (site_xpos[0], z) falls to 1 or below.
    """
    env = make_domain(env_id)
    inner = env.unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(1000):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1.0, 1.0, size=env.action_space.shape))
        fell = abs(inner.data.qpos[1]) > 0.2 if env_id == "InvertedPendulum-v5" else inner.data.site_xpos[0][2] <= 1
        assert info["failure"] == terminated == bool(fell)
        if terminated or truncated:
            break
    assert terminated, "random actions keep a pendulum up for 1,000 steps"


def test_an_id_no_domain_wraps_is_refused_before_any_episode_naming_the_guide(
    tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:  # fmt: skip
    from stable_baselines3 import PPO

    from advgym.cli import main

    with pytest.raises(ValueError, match=r"Pendulum-v1 has no InitialConditionWrapper.*docs/guide/your-own-env\.md"):
        make_env("Pendulum-v1")
    policy = tmp_path / "model.zip"
    PPO("MlpPolicy", "Pendulum-v1", n_steps=16, batch_size=16, policy_kwargs={"net_arch": [8]}).save(policy)
    out = tmp_path / "out"
    code = main(["--policy", str(policy), "--env", "Pendulum-v1", "--no-progress", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "docs/guide/your-own-env.md" in err[0], err
    assert not (out / "episodes.jsonl").exists() and not (out / "continuation").exists()


def test_evaluate_resolves_a_stock_id_and_records_its_config(tmp_path) -> None:
    policy = tmp_path / "model.zip"
    policy.write_bytes(b"not read here")
    inputs = resolve_inputs(policy, env="highway-fast-v0", env_config={"config": {"vehicles_count": 10}})
    assert (inputs.env_id, inputs.env_config) == (
        "advgym/StockHighway-v0",
        {"env_id": "highway-fast-v0", "config": {"vehicles_count": 10}},
    )
    inputs = resolve_inputs(policy, env="Hopper-v5")
    assert (inputs.env_id, inputs.env_config) == ("advgym/StockLocomotion-v0", {"env_id": "Hopper-v5"})
    assert domain_for("advgym/CartPole-v0") == ("advgym/CartPole-v0", None)
    env = make_env("Walker2d-v5")  # the Python API takes the stock id too
    assert env.spec is not None and env.spec.id == "advgym/StockLocomotion-v0"


def test_highway_p_x_draw_is_the_stock_reset_of_its_seed() -> None:
    """A P_X draw is the scene the stock env's reset(seed=s) builds, s drawn from the generator."""
    wrapper = get_initial_condition_wrapper(make_domain("highway-fast-v0", vehicles_count=6))
    stock = _stock("highway-fast-v0", {"vehicles_count": 6})
    xs = wrapper.sample_initial_conditions(3, np.random.default_rng(9))
    for x, seed in zip(xs, np.random.default_rng(9).integers(0, 2**63 - 1, size=3), strict=True):
        stock.reset(seed=int(seed))
        np.testing.assert_array_equal(x, wrapper.scene_of(stock))


def test_highway_tailgater_component_is_off_by_default_and_tails_the_ego() -> None:
    default = get_initial_condition_wrapper(make_domain("highway-fast-v0", vehicles_count=6))
    assert set(default.sample_components(5, np.random.default_rng(0))[1]) == {"stock"}
    env = make_domain("highway-fast-v0", vehicles_count=6, tailgater_fraction=1.0)
    wrapper = get_initial_condition_wrapper(env)
    xs, kinds = wrapper.sample_components(4, np.random.default_rng(1))
    assert set(kinds) == {"tailgater"} and set(wrapper.component_of(xs)) == {"tailgater"}
    assert set(wrapper.component_of(default.sample_initial_conditions(20, np.random.default_rng(2)))) == {"stock"}
    assert wrapper.component_shares() == {"stock": 0.0, "tailgater": 1.0}
    env.reset(seed=0, options={"initial_condition": xs[0]})
    road = env.unwrapped.road
    ego, car1 = env.unwrapped.vehicle, road.vehicles[1]
    gap = ego.lane.local_coordinates(ego.position)[0] - ego.lane.local_coordinates(car1.position)[0]
    assert car1.lane_index == ego.lane_index and 9.0 <= gap <= 18.0 and car1.speed > ego.speed
    assert car1.TIME_WANTED < 0.5 + 1e-12 and car1.POLITENESS == 0.0


@pytest.mark.parametrize(("env_id", "config"), [("highway-fast-v0", {"vehicles_count": 5}), ("Hopper-v5", {})])
def test_stock_domains_pass_gymnasiums_env_checker(env_id: str, config: dict) -> None:
    from gymnasium.utils.env_checker import check_env

    env = make_domain(env_id, **config)
    check_env(get_initial_condition_wrapper(env), skip_render_check=True)
    x = get_initial_condition_wrapper(env).sample_initial_conditions(1, np.random.default_rng(0))[0]
    first = env.reset(seed=3, options={"initial_condition": x})[0]
    np.testing.assert_array_equal(env.reset(seed=3, options={"initial_condition": x})[0], first)


@pytest.mark.parametrize("env_id", ["highway-fast-v0", "Hopper-v5"])
def test_a_made_stock_domain_can_be_sent_to_worker_processes(env_id: str) -> None:
    """The evaluation hands worker processes the env it made: it must rebuild there as the same domain."""
    from advgym.engine.envs import env_spec

    env = make_domain(env_id)
    rebuilt = env_spec(env).make()
    wrapper, again = get_initial_condition_wrapper(env), get_initial_condition_wrapper(rebuilt)
    assert again.config() == wrapper.config()
    x = wrapper.sample_initial_conditions(1, np.random.default_rng(0))[0]
    np.testing.assert_array_equal(
        rebuilt.reset(seed=1, options={"initial_condition": x})[0],
        env.reset(seed=1, options={"initial_condition": x})[0],
    )


@pytest.mark.parametrize(
    ("env_id", "config"),
    [
        ("highway-fast-v0", {}),
        ("highway-fast-v0", {"vehicles_count": 12, "lanes_count": 3}),
        ("highway-v0", {"lanes_count": 2, "vehicles_count": 5}),
        ("merge-v0", {}),
    ],
)
def test_highway_p_x_draws_in_processes_are_the_draws_in_this_one(monkeypatch, env_id: str, config: dict) -> None:
    """Draws forked into processes give the same x, row for row, as this process's, each its seed's stock reset."""
    from advgym.wrappers import stock_highway

    wrapper = get_initial_condition_wrapper(make_domain(env_id, **config))
    stock = _stock(env_id, config)
    for seed in (0, 5):
        here = wrapper.sample_initial_conditions(7, np.random.default_rng(seed))
        with monkeypatch.context() as patch:
            patch.setattr(stock_highway, "_draw_processes", lambda n: 3)
            forked = wrapper.sample_initial_conditions(7, np.random.default_rng(seed))
        np.testing.assert_array_equal(forked, here)
        for x, s in zip(forked, np.random.default_rng(seed).integers(0, 2**63 - 1, size=7), strict=True):
            stock.reset(seed=int(s))
            np.testing.assert_array_equal(x, wrapper.scene_of(stock))


def test_highway_p_x_draw_processes(monkeypatch) -> None:
    """One process per core, at least DRAWS_PER_PROCESS draws each; none forked from a child process."""
    import multiprocessing

    from advgym.wrappers import stock_highway

    monkeypatch.setattr(stock_highway.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    per = stock_highway.DRAWS_PER_PROCESS
    assert [stock_highway._draw_processes(n) for n in (1, 2 * per - 1, 2 * per, 3 * per, 100 * per)] == [1, 1, 2, 3, 4]
    monkeypatch.setattr(multiprocessing, "parent_process", lambda: object())
    assert stock_highway._draw_processes(100 * per) == 1
