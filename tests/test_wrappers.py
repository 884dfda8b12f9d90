"""The InitialConditionWrapper contract, checked on every registered advgym domain."""

from __future__ import annotations

import functools
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import advgym  # noqa: F401  (registers the advgym/* ids)

ENV_IDS = ["advgym/CartPole-v0", "advgym/Highway-v0", "advgym/HumanoidStand-v0"]
REPO = Path(__file__).resolve().parents[1]


def attr(env: gym.Env, name: str):
    return env.get_wrapper_attr(name)


def rollout(env: gym.Env, x: np.ndarray | None, seed: int, actions: list) -> list[tuple]:
    """Run ``actions`` from ``reset(seed, x)``; returns (obs, reward, terminated, truncated, failure) per step."""
    options = None if x is None else {"initial_condition": x}
    obs, info = env.reset(seed=seed, options=options)
    steps = [(np.asarray(obs).copy(), 0.0, False, False, info["failure"])]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        steps.append((np.asarray(obs).copy(), float(reward), terminated, truncated, info["failure"]))
        if terminated or truncated:
            break
    return steps


def fixed_actions(env: gym.Env, n: int, seed: int = 0) -> list:
    env.action_space.seed(seed)
    return [env.action_space.sample() for _ in range(n)]


def n_steps(env_id: str) -> int:
    return 5 if env_id == "advgym/Highway-v0" else 30


def failing_case(env: gym.Env, env_id: str) -> tuple[np.ndarray, object]:
    """An x and a constant action that fail within a few dozen steps, by the physics of the domain."""
    if env_id == "advgym/CartPole-v0":  # pole falling right, cart pushed left
        return np.array([0.0, 0.0, 0.06, 0.6]), 0
    if env_id == "advgym/Highway-v0":  # IDLE into a car stopped 12 m ahead
        x = attr(env, "sample_initial_conditions")(1, np.random.default_rng(0))[0]
        names = list(attr(env, "initial_condition_names"))
        x[names.index("ego:speed")] = 25.0
        x[names.index("car1:lane")] = x[names.index("ego:lane")]
        x[names.index("car1:gap")] = 12.0
        x[names.index("car1:speed")] = x[names.index("car1:target_speed")] = 5.0
        return x, 1
    # Humanoid: the largest perturbation of every component, limp (zero torques)
    space = attr(env, "initial_condition_space")
    return space.high.copy(), np.zeros(env.action_space.shape, dtype=env.action_space.dtype)


@pytest.fixture(params=ENV_IDS)
def env_id(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def env(env_id: str):
    env = gym.make(env_id)
    yield env
    env.close()


def test_gymnasium_env_checker(env: gym.Env) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker warns about unbounded observation spaces etc.
        gym_check_env(env, skip_render_check=True)


def test_sb3_env_checker(env: gym.Env) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sb3_check_env(env, warn=False)


def test_samples_lie_in_space_and_are_reproducible(env: gym.Env) -> None:
    space = attr(env, "initial_condition_space")
    names = attr(env, "initial_condition_names")
    sample = attr(env, "sample_initial_conditions")
    xs = sample(200, np.random.default_rng(0))
    assert xs.shape == (200, len(names)) == (200, space.shape[0])
    assert len(set(names)) == len(names)
    assert all(space.contains(x) for x in xs)
    np.testing.assert_array_equal(xs, sample(200, np.random.default_rng(0)))
    assert not np.array_equal(xs, sample(200, np.random.default_rng(1)))


def test_components_come_with_the_same_draw(env: gym.Env) -> None:
    # sample_components must consume the rng exactly as sample_initial_conditions does: outcome
    # pools re-draw their x through it (benchmarks/strata.py, outcome_pool.block_components).
    xs, kinds = attr(env, "sample_components")(2000, np.random.default_rng(3))
    np.testing.assert_array_equal(xs, attr(env, "sample_initial_conditions")(2000, np.random.default_rng(3)))
    assert kinds.shape == (2000,) and kinds.dtype == object
    hard_fraction = attr(env, "hard_fraction")
    hard = kinds != ("benign" if "benign" in set(kinds) else "nominal")
    # 2000 draws: the hard share is binomial, sd ≈ √(2000 · 0.05) / 2000 ≈ 0.005; allow 5 sd.
    assert abs(hard.mean() - hard_fraction) < 5 * np.sqrt(hard_fraction * (1 - hard_fraction) / 2000)
    if "nominal" in set(kinds):  # box mixtures: every nominal x is inside the small box, every hard one (here) outside
        assert np.abs(xs[~hard]).max() < np.abs(xs[hard]).max(axis=1).min()


def test_component_of_names_the_component_that_drew_each_x(env: gym.Env) -> None:
    # The report's per-component breakdown labels every x it met with component_of; on draws from P_X it
    # must give sample_components' labels. Exact for highway (car1 tells the generator). For the box
    # mixtures an x in the nominal box is called nominal, wrong w.p. P(hard | x) (2.5e-5 for CartPole's
    # defaults, < 1e-30 for the humanoid's), so 2000 draws expect < 0.05 mislabels.
    xs, kinds = attr(env, "sample_components")(2000, np.random.default_rng(4))
    labels = attr(env, "component_of")(xs)
    assert labels.dtype == object and labels.tolist() == kinds.tolist()
    units = attr(env, "initial_condition_units")
    assert len(units) == len(attr(env, "initial_condition_names"))


def test_same_x_and_seed_give_the_same_episode(env: gym.Env, env_id: str) -> None:
    x = attr(env, "sample_initial_conditions")(1, np.random.default_rng(3))[0]
    actions = fixed_actions(env, n_steps(env_id))
    first, second = rollout(env, x, 7, actions), rollout(env, x, 7, actions)
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]


def test_different_x_changes_the_episode(env: gym.Env, env_id: str) -> None:
    xs = attr(env, "sample_initial_conditions")(2, np.random.default_rng(4))
    actions = fixed_actions(env, n_steps(env_id))
    first, second = rollout(env, xs[0], 7, actions), rollout(env, xs[1], 7, actions)
    assert not all(np.array_equal(a[0], b[0]) for a, b in zip(first, second, strict=False))


def test_reset_without_x_draws_from_p_x_reproducibly(env: gym.Env) -> None:
    space = attr(env, "initial_condition_space")
    _, info_a = env.reset(seed=11)
    _, info_b = env.reset(seed=11)
    _, info_c = env.reset(seed=12)
    np.testing.assert_array_equal(info_a["initial_condition"], info_b["initial_condition"])
    assert not np.array_equal(info_a["initial_condition"], info_c["initial_condition"])
    assert space.contains(info_a["initial_condition"]) and space.contains(info_c["initial_condition"])
    # Later resets without a seed continue the seeded stream: reproducible too.
    env.reset(seed=11)
    _, follow_a = env.reset()
    env.reset(seed=11)
    _, follow_b = env.reset()
    np.testing.assert_array_equal(follow_a["initial_condition"], follow_b["initial_condition"])
    assert not np.array_equal(follow_a["initial_condition"], info_a["initial_condition"])


def test_info_carries_x_on_every_step(env: gym.Env, env_id: str) -> None:
    x = attr(env, "sample_initial_conditions")(1, np.random.default_rng(5))[0]
    _, info = env.reset(seed=0, options={"initial_condition": x})
    np.testing.assert_array_equal(info["initial_condition"], x)
    assert info["failure"] is False
    for action in fixed_actions(env, n_steps(env_id)):
        _, _, terminated, truncated, info = env.step(action)
        np.testing.assert_array_equal(info["initial_condition"], x)
        assert isinstance(info["failure"], bool)
        if terminated or truncated:
            break


def test_set_next_initial_condition_applies_to_the_next_reset_only(env: gym.Env) -> None:
    x = attr(env, "sample_initial_conditions")(1, np.random.default_rng(6))[0]
    attr(env, "set_next_initial_condition")(x)
    _, info = env.reset()
    np.testing.assert_array_equal(info["initial_condition"], x)
    _, info = env.reset()
    assert not np.array_equal(info["initial_condition"], x)


def test_failure_terminates_and_truncation_is_not_failure(env: gym.Env, env_id: str) -> None:
    x, action = failing_case(env, env_id)
    steps = rollout(env, x, 0, [action] * 400)
    assert steps[-1][4] is True and steps[-1][2] is True and steps[-1][3] is False
    assert not any(step[4] for step in steps[:-1]), "failure is reported from the step it happens on"
    # The invariants hold on every step of random play from P_X too.
    horizon = {"advgym/CartPole-v0": 200, "advgym/Highway-v0": 20, "advgym/HumanoidStand-v0": 200}[env_id]
    actions = fixed_actions(env, horizon)
    for seed in range(2):
        for _, _, terminated, truncated, failure in rollout(env, None, seed, actions)[1:]:
            if failure:
                assert terminated and not truncated
            if truncated:
                assert not failure


@pytest.mark.parametrize("bad", ["short", "long", "nan", "outside"])
def test_bad_initial_condition_is_a_value_error_naming_the_component(env: gym.Env, bad: str) -> None:
    names = attr(env, "initial_condition_names")
    space = attr(env, "initial_condition_space")
    x = attr(env, "sample_initial_conditions")(1, np.random.default_rng(0))[0]
    index = len(names) // 2
    match = None
    if bad == "short":
        x = x[:-1]
        match = "shape"
    elif bad == "long":
        x = np.append(x, 0.0)
        match = "shape"
    elif bad == "nan":
        x[index] = np.nan
        match = re.escape(names[index])
    else:
        x[index] = space.high[index] + 1.0
        match = re.escape(names[index])
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options={"initial_condition": x})
    with pytest.raises(ValueError, match=match):
        attr(env, "set_next_initial_condition")(x)


def test_unknown_reset_option_is_rejected(env: gym.Env) -> None:
    with pytest.raises(ValueError, match=r"unknown reset option.*'initial_conditions'"):
        env.reset(seed=0, options={"initial_conditions": [0.0]})


# -- VecEnv auto-reset ------------------------------------------------------------------------
def make_env(env_id: str) -> gym.Env:
    # "advgym:<id>" imports advgym first, so spawned SubprocVecEnv workers know the id.
    # Highway episodes are cut to 5 steps: the P_X episode before the auto-reset then ends soon.
    kwargs = {"duration": 5} if env_id == "advgym/Highway-v0" else {}
    return gym.make(f"advgym:{env_id}", **kwargs)


def _step_until_done(vec, index: int, actions, max_steps: int) -> tuple[np.ndarray, list[dict]]:
    for _ in range(max_steps):
        obs, _, dones, infos = vec.step(actions)
        if dones[index]:
            return obs, infos
    raise AssertionError(f"sub-env {index} did not finish an episode within {max_steps} steps")


@pytest.mark.parametrize("vec_cls", [DummyVecEnv, SubprocVecEnv], ids=["dummy", "subproc"])
def test_set_next_initial_condition_survives_vecenv_auto_reset(env_id: str, vec_cls: type) -> None:
    if vec_cls is SubprocVecEnv and env_id != "advgym/CartPole-v0":
        pytest.skip("worker start-up costs seconds per domain; one domain covers the process boundary")
    probe = make_env(env_id)
    # An x that fails fast under a constant action, so that sub-env 1 finishes episodes quickly.
    x_next, action = failing_case(probe, env_id)
    expected_obs, _ = probe.reset(seed=0, options={"initial_condition": x_next})
    probe.close()

    vec = vec_cls([functools.partial(make_env, env_id)] * 2)
    try:
        vec.seed(0)
        vec.reset()
        vec.env_method("set_next_initial_condition", x_next, indices=[1])
        actions = np.array([action, action])
        obs, infos = _step_until_done(vec, 1, actions, 400)
        # The finished episode reports its own x (a draw from P_X); the auto-reset started x_next.
        assert not np.array_equal(infos[1]["initial_condition"], x_next)
        np.testing.assert_array_equal(vec.reset_infos[1]["initial_condition"], x_next)
        np.testing.assert_allclose(obs[1], expected_obs, rtol=1e-6, atol=1e-6)
        _, infos = _step_until_done(vec, 1, actions, 400)
        np.testing.assert_array_equal(infos[1]["initial_condition"], x_next)
        # Sub-env 0 never saw it.
        current = vec.env_method("get_wrapper_attr", "initial_condition", indices=[0])[0]
        assert not np.array_equal(current, x_next)
    finally:
        vec.close()


# -- CartPole: a good controller reaches the limit from upright, and fails from a falling state ------
def balance(obs: np.ndarray) -> int:
    """A hand-made PD controller on the pole angle and the cart position."""
    x, x_dot, theta, theta_dot = obs
    return int(theta + 0.5 * theta_dot + 0.01 * x + 0.05 * x_dot > 0)


@pytest.mark.parametrize(
    ("x", "fails"),
    [([0.0, 0.0, 0.0, 0.0], False), ([0.0, 0.0, 0.02, 0.0], False), ([0.6, 0.6, 0.06, 0.6], True)],
)
def test_cartpole_failure_and_time_limit(x: list[float], fails: bool) -> None:
    env = gym.make("advgym/CartPole-v0")
    obs, _ = env.reset(seed=0, options={"initial_condition": x})
    length, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        obs, _, terminated, truncated, info = env.step(balance(obs))
        length += 1
    assert info["failure"] is fails
    assert terminated is fails and truncated is not fails
    if not fails:
        assert length == 200
    np.testing.assert_array_equal(info["initial_condition"], x)


# -- packaging ----------------------------------------------------------------------------------
@pytest.mark.slow
def test_non_editable_install_has_advgym_wrappers_and_no_top_level_wrappers(tmp_path: Path) -> None:
    # Build from a copy: an in-tree build would leave build/ and *.egg-info in the working tree.
    source = tmp_path / "src"
    junk = (".git", "runs", "build", "dist", "*.egg-info", "__pycache__", ".mypy_cache", ".ruff_cache")
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(*junk))
    venv = tmp_path / "venv"
    # --without-pip: the venv's bundled setuptools (no bdist_wheel) would shadow the system's build tools.
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)], check=True)
    python = str(venv / "bin" / "python")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    pip = [python, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--no-cache-dir", "."]
    subprocess.run(pip, cwd=source, env=env, check=True)
    # The system site holds an editable advgym; the venv's own copy must win, and must be complete.
    probe = (
        "import advgym, advgym.wrappers, importlib.util, sys; "
        "import gymnasium as gym; gym.make('advgym/CartPole-v0').reset(seed=0); "
        "assert importlib.util.find_spec('wrappers') is None, importlib.util.find_spec('wrappers'); "
        "print(advgym.__file__); print(advgym.wrappers.__file__)"
    )
    out = subprocess.run([python, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    advgym_file, wrappers_file = out.stdout.split()
    assert advgym_file.startswith(str(venv)) and wrappers_file.startswith(str(venv)), out.stdout
    assert wrappers_file.endswith("site-packages/advgym/wrappers/__init__.py")
    installed = list((venv / "lib").glob("python*/site-packages/wrappers"))
    assert installed == [], f"a top-level wrappers package was installed: {installed}"
