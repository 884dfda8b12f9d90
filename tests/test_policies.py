"""load_policy: the algorithm read from the zip, errors for bad files, space checks, observation normalisation."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import A2C, DDPG, DQN, PPO, SAC, TD3

import advgym  # noqa: F401  (registers the advgym/* ids)
from advgym.engine.policies import ObservationNormalizer, Policy, detect_algorithm, load_policy


def _save(model: object, directory: Path, name: str) -> Path:
    path = directory / f"{name}.zip"
    model.save(path)  # type: ignore[attr-defined]
    return path


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Untrained but real SB3 models of each supported algorithm, saved by SB3 itself."""
    directory = tmp_path_factory.mktemp("models")
    return {
        "PPO": _save(PPO("MlpPolicy", "CartPole-v1", policy_kwargs=dict(net_arch=[8]), seed=0), directory, "ppo"),
        "A2C": _save(A2C("MlpPolicy", "CartPole-v1", policy_kwargs=dict(net_arch=[8]), seed=0), directory, "a2c"),
        "DQN": _save(
            DQN("MlpPolicy", "CartPole-v1", policy_kwargs=dict(net_arch=[8]), buffer_size=100, seed=0), directory, "dqn"
        ),
        "SAC": _save(
            SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8]), buffer_size=100, seed=0), directory, "sac"
        ),
        "TD3": _save(
            TD3("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8]), buffer_size=100, seed=0), directory, "td3"
        ),
        "DDPG": _save(
            DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8]), buffer_size=100, seed=0),
            directory,
            "ddpg",
        ),
    }


@pytest.mark.parametrize(
    ("name", "algorithm", "env_id"),
    [
        ("PPO", PPO, "CartPole-v1"),
        ("A2C", A2C, "CartPole-v1"),
        ("DQN", DQN, "CartPole-v1"),
        ("SAC", SAC, "Pendulum-v1"),
        ("TD3", TD3, "Pendulum-v1"),
        ("DDPG", DDPG, "Pendulum-v1"),
    ],
)
def test_algorithm_is_read_from_the_zip(saved: dict[str, Path], name: str, algorithm: type, env_id: str) -> None:
    path = saved[name]
    assert detect_algorithm(path) == name
    policy = load_policy(path)
    assert type(policy.model) is algorithm
    env = gym.make(env_id)
    policy.check_spaces(env)
    obs, _ = env.reset(seed=0)
    action = policy(obs)
    assert env.action_space.contains(action)
    np.testing.assert_array_equal(action, policy.model.predict(obs, deterministic=True)[0])


def test_path_without_zip_suffix_and_model_objects_work(saved: dict[str, Path]) -> None:
    assert type(load_policy(str(saved["PPO"])[: -len(".zip")]).model) is PPO
    model = PPO.load(saved["PPO"])
    assert load_policy(model).model is model
    assert load_policy(model.policy).observation_space == model.observation_space


def test_bad_files_are_named_in_the_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nope\.zip does not exist"):
        load_policy(tmp_path / "nope.zip")
    text = tmp_path / "notes.zip"
    text.write_text("not a zip")
    with pytest.raises(ValueError, match=r"notes\.zip isn't a zip file"):
        load_policy(text)
    other = tmp_path / "other.zip"
    with zipfile.ZipFile(other, "w") as archive:
        archive.writestr("readme.txt", "hello")
    with pytest.raises(ValueError, match=r"other\.zip is not a Stable-Baselines3 model"):
        load_policy(other)
    broken = tmp_path / "broken.zip"
    with zipfile.ZipFile(broken, "w") as archive:
        archive.writestr("data", "{not json")
    with pytest.raises(ValueError, match=r"broken\.zip is not JSON"):
        load_policy(broken)
    with pytest.raises(ValueError, match=r"must be an SB3 model, a path to an SB3 \.zip or a callable"):
        load_policy(42)


def test_detection_does_not_unpickle(tmp_path: Path, saved: dict[str, Path]) -> None:
    # A zip whose cloudpickled fields are garbage: telling the algorithm must still work (JSON only).
    tampered = tmp_path / "tampered.zip"
    with zipfile.ZipFile(saved["DQN"]) as src, zipfile.ZipFile(tampered, "w") as dst:
        for item in src.namelist():
            content = src.read(item)
            if item == "data":
                content = content.replace(b'":serialized:": "gAW', b'":serialized:": "XXX')
            dst.writestr(item, content)
    assert detect_algorithm(tampered) == "DQN"
    policy = load_policy(tampered)  # lazy: nothing is unpickled yet
    assert policy._model is None


def test_space_mismatch_is_a_one_line_value_error(saved: dict[str, Path]) -> None:
    policy = load_policy(saved["PPO"])
    with pytest.raises(
        ValueError,
        match=r"observation space Box\(shape=\(4,\), float32\) but env advgym/HumanoidStand-v0 has Box\(shape=\(45,\)",
    ) as info:
        policy.check_spaces(gym.make("advgym/HumanoidStand-v0"))
    assert "\n" not in str(info.value)
    cartpole = gym.make("advgym/CartPole-v0")

    class ContinuousController:
        observation_space = cartpole.observation_space
        action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,))

        def __call__(self, obs: np.ndarray) -> np.ndarray:
            return np.zeros(1, dtype=np.float32)

    with pytest.raises(ValueError, match=r"action space Box\(shape=\(1,\), float32\) but env .* has Discrete\(2\)"):
        load_policy(ContinuousController()).check_spaces(cartpole)
    load_policy(lambda obs: 0).check_spaces(cartpole)  # a callable that does not say: nothing to check
    from advgym.engine.rollout import RolloutEngine

    with pytest.raises(ValueError, match="observation space"):
        RolloutEngine(saved["PPO"], "advgym/HumanoidStand-v0", workers=1)


def _write_obs_norm(path: Path, mean: np.ndarray, var: np.ndarray, clip_obs: float, epsilon: float) -> None:
    np.savez(path, mean=mean, var=var, clip_obs=np.float64(clip_obs), epsilon=np.float64(epsilon))


@pytest.mark.parametrize("filename", ["td3.obs_norm.npz", "obs_norm.npz"])
def test_obs_norm_beside_the_zip_is_applied(tmp_path: Path, saved: dict[str, Path], filename: str) -> None:
    path = tmp_path / "td3.zip"
    path.write_bytes(saved["TD3"].read_bytes())
    mean, var = np.array([0.5, -0.2, 1.0]), np.array([4.0, 0.25, 9.0])
    _write_obs_norm(tmp_path / filename, mean, var, clip_obs=2.0, epsilon=1e-8)
    policy = load_policy(path)
    assert policy.obs_norm is not None
    obs = np.array([0.9, 0.1, 7.5], dtype=np.float32)  # the last component clips at +2
    expected_input = np.clip((obs - mean) / np.sqrt(var + 1e-8), -2.0, 2.0).astype(np.float32)
    assert expected_input[2] == 2.0
    model = policy.model
    np.testing.assert_array_equal(policy(obs), model.predict(expected_input, deterministic=True)[0])
    assert not np.array_equal(policy(obs), model.predict(obs, deterministic=True)[0])
    # The normalisation travels with the policy to worker processes.
    restored = pickle.loads(pickle.dumps(policy))
    np.testing.assert_array_equal(restored(obs), policy(obs))


def test_obs_norm_file_errors(tmp_path: Path, saved: dict[str, Path]) -> None:
    with pytest.raises(FileNotFoundError, match=r"missing\.npz"):
        load_policy(saved["TD3"], obs_norm=tmp_path / "missing.npz")
    incomplete = tmp_path / "incomplete.npz"
    np.savez(incomplete, mean=np.zeros(3))
    with pytest.raises(ValueError, match=r"lacks key\(s\) \['clip_obs', 'epsilon', 'var'\]"):
        ObservationNormalizer.load(incomplete)
    wrong = tmp_path / "wrong.npz"
    _write_obs_norm(wrong, np.zeros(5), np.ones(5), 10.0, 1e-8)
    with pytest.raises(ValueError, match=r"normalisation .* shape"):
        load_policy(saved["TD3"], obs_norm=wrong).check_spaces(gym.make("Pendulum-v1"))


def test_policy_pickles_as_its_path_and_loads_once(saved: dict[str, Path]) -> None:
    policy = load_policy(saved["SAC"])
    model = policy.model
    blob = pickle.dumps(policy)
    assert len(blob) < 2_000  # the path, not the weights
    restored = pickle.loads(blob)
    assert restored.model is restored.model  # loaded once, then kept
    obs = np.array([1.0, 0.0, 0.3], dtype=np.float32)
    np.testing.assert_array_equal(restored(obs), model.predict(obs, deterministic=True)[0])
    # An in-memory model travels as SB3's own save format.
    in_memory = pickle.loads(pickle.dumps(load_policy(model)))
    np.testing.assert_array_equal(in_memory(obs), model.predict(obs, deterministic=True)[0])


def test_stochastic_actions_follow_the_episode_seed(saved: dict[str, Path]) -> None:
    obs = np.array([1.0, 0.0, 0.3], dtype=np.float32)
    policy = load_policy(saved["SAC"], deterministic=False)

    def actions(seed: int) -> list[float]:
        policy.reset(seed)
        return [float(policy(obs)[0]) for _ in range(5)]

    assert actions(1) == actions(1)
    assert actions(1) != actions(2)
    with pytest.raises(RuntimeError, match="reset"):
        load_policy(saved["SAC"], deterministic=False)(obs)


def test_load_policy_applies_deterministic_to_a_policy(saved: dict[str, Path]) -> None:
    policy = load_policy(saved["PPO"])
    assert isinstance(policy, Policy) and policy.deterministic
    assert load_policy(policy) is policy
    assert load_policy(policy, deterministic=False).deterministic is False
    assert policy.deterministic


def test_obs_norm_matches_sb3_vec_normalize(tmp_path: Path) -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from advgym.data.callbacks import save_obs_normalization

    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), clip_obs=1.5)
    venv.seed(0)
    venv.reset()
    for _ in range(50):  # gather running statistics
        venv.step(np.array([venv.action_space.sample()]))
    written = save_obs_normalization(venv, tmp_path / "model.zip")
    assert written == tmp_path / "model.obs_norm.npz"
    normalizer = ObservationNormalizer.load(written)
    raw = np.array([[0.9, -0.4, 7.0], [-1.0, 1.0, -8.0]], dtype=np.float32)
    np.testing.assert_allclose(normalizer(raw), venv.normalize_obs(raw), rtol=1e-6)
