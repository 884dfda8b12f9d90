"""The direct forward pass gives model.predict's deterministic actions, bit for bit, for every algorithm family."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from sb3_contrib import QRDQN, TQC, RecurrentPPO
from stable_baselines3 import A2C, DQN, PPO, SAC, TD3
from stable_baselines3.common.envs import FakeImageEnv

from advgym.engine.forward import DirectForward
from advgym.engine.policies import load_policy

REPO = Path(__file__).resolve().parents[1]
TINY = dict(net_arch=[8])
CNN = dict(net_arch=[8], features_extractor_kwargs=dict(features_dim=8))


def _image_env(discrete: bool) -> gym.Env:
    return FakeImageEnv(screen_height=36, screen_width=36, n_channels=1, discrete=discrete)


def _models() -> dict[str, Any]:
    """Tiny real SB3 models, one per algorithm and policy family the engine accepts (untrained: the nets are real)."""
    return {
        "PPO-mlp-discrete": PPO("MlpPolicy", "CartPole-v1", policy_kwargs=dict(TINY), seed=0),
        "PPO-mlp-box": PPO("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(TINY), seed=0),
        "PPO-cnn-discrete": PPO("CnnPolicy", _image_env(True), policy_kwargs=dict(CNN), n_steps=64, seed=0),
        "A2C-mlp-discrete": A2C("MlpPolicy", "CartPole-v1", policy_kwargs=dict(TINY), seed=0),
        "A2C-cnn-box": A2C("CnnPolicy", _image_env(False), policy_kwargs=dict(CNN), seed=0),
        "DQN-mlp": DQN("MlpPolicy", "CartPole-v1", policy_kwargs=dict(TINY), buffer_size=100, seed=0),
        "DQN-cnn": DQN("CnnPolicy", _image_env(True), policy_kwargs=dict(CNN), buffer_size=100, seed=0),
        "QRDQN-mlp": QRDQN("MlpPolicy", "CartPole-v1", policy_kwargs=dict(TINY), buffer_size=100, seed=0),
        "SAC-mlp": SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(TINY), buffer_size=100, seed=0),
        "SAC-sde": SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(TINY), buffer_size=100, use_sde=True, seed=0),
        "TD3-mlp": TD3("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(TINY), buffer_size=100, seed=0),
        "TQC-mlp": TQC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(TINY), buffer_size=100, seed=0),
    }


MODELS = _models()


def _observations(model: Any, n: int, seed: int) -> list[np.ndarray]:
    space = model.observation_space
    space.seed(seed)
    if len(space.shape) == 3:  # images: the uint8 frames the env gives
        return [space.sample() for _ in range(n)]
    rng = np.random.default_rng(seed)
    return [rng.normal(size=space.shape) for _ in range(n)]  # float64, as envs give them


@pytest.mark.parametrize("name", list(MODELS))
def test_direct_actions_are_predicts_bit_for_bit(name: str) -> None:
    model = MODELS[name]
    policy = load_policy(model)
    for obs in _observations(model, 40, seed=1):
        expected = model.predict(obs, deterministic=True)[0]
        action = policy(obs)
        assert np.asarray(action).dtype == expected.dtype
        assert np.array_equal(action, expected), (name, action, expected)


def test_a_model_in_training_mode_acts_as_predict_acts_in_eval_mode() -> None:
    model = PPO("MlpPolicy", "CartPole-v1", policy_kwargs=dict(TINY), seed=0)
    policy = load_policy(model)
    model.policy.set_training_mode(True)  # what model.learn leaves behind
    obs = np.array([0.0, 0.1, 0.02, -0.1])
    assert int(policy(obs)) == int(model.predict(obs, deterministic=True)[0])
    assert not model.policy.training


@pytest.mark.parametrize("name", ["PPO-mlp-discrete", "A2C-mlp-discrete", "DQN-mlp"])
def test_the_batched_forward_is_certified_or_computed_again(name: str) -> None:
    # Scaled weights spread the logits apart, so random rows are certified; at obs = 0 the biases make the
    # two logits equal up to rounding, which no bound can certify: those rows are computed again.
    model = MODELS[name].__class__.load(_saved(MODELS[name]))
    if hasattr(model.policy, "action_net"):
        net, hidden = model.policy.action_net, model.policy.mlp_extractor.policy_net
    else:
        net, hidden = model.policy.q_net.q_net[-1], model.policy.q_net.q_net[:-1]
    with torch.no_grad():
        net.weight.mul_(50.0)
        h0 = hidden(torch.zeros(1, 4))[0]
        net.bias[1] = net.bias[0] + (net.weight[0] - net.weight[1]) @ h0
    forward = DirectForward(model)
    assert forward.batched
    obs = np.stack(_observations(model, 64, seed=2))
    obs[::8] = 0.0
    expected = [model.predict(o, deterministic=True)[0] for o in obs]
    actions = forward.act_batch(obs)
    assert [int(a) for a in actions] == [int(a) for a in expected]
    assert forward.rows_recomputed >= 8 and forward.rows_recomputed < len(obs) // 2


def _saved(model: Any) -> Any:
    import io

    buffer = io.BytesIO()
    model.save(buffer)
    buffer.seek(0)
    return buffer


def test_plain_mlps_are_batched() -> None:
    # Discrete MLPs in one certified forward pass; Box-action MLPs (the Gaussian's mean) row by row on the lean path.
    batched = {name for name, model in MODELS.items() if DirectForward(model).batched}
    assert batched == {"PPO-mlp-discrete", "A2C-mlp-discrete", "DQN-mlp", "PPO-mlp-box"}


def test_the_committed_pendulum_agent_batched_acts_as_predict_bit_for_bit() -> None:
    # The committed InvertedDoublePendulum PPO (Box actions, 64-64 tanh MLP): every row of a batch, float64 and
    # float32 observations alike, is predict's action on that row alone, to the last bit (a batched matrix
    # product differs in most rows of its own episodes here: benchmarks/bench_throughput.py --bits).
    path = REPO / "examples/agents/idp_ppo_s0/model.zip"
    policy, reference = load_policy(path), load_policy(path, direct=False)
    assert policy.batched
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(300, *policy.observation_space.shape)) * 2.0
    expected = np.stack([reference(o) for o in obs])
    assert np.abs(expected).max() == 1.0  # some rows are clipped to the action bounds
    for batch in (obs, obs.astype(np.float32)):
        got = policy.act_batch(list(batch))
        assert all(a.dtype == np.float32 and a.shape == (1,) for a in got)
        want = np.stack([reference(o) for o in batch])
        assert np.array_equal(np.stack(got), want)
        assert np.array_equal(np.stack([policy(o) for o in batch]), want)


def test_the_committed_cartpole_agent_batched_acts_as_predict() -> None:
    path = REPO / "examples/agents/cartpole/model.zip"
    policy = load_policy(path)
    reference = load_policy(path, direct=False)
    rng = np.random.default_rng(0)
    obs = list(rng.normal(size=(2000, 4)) * [0.5, 0.5, 0.05, 0.5])
    assert policy.batched
    assert [int(a) for a in policy.act_batch(obs)] == [int(reference(o)) for o in obs]


def test_the_committed_humanoid_with_its_normalisation_acts_as_predict() -> None:
    path = REPO / "examples/agents/humanoid/model.zip"
    policy, reference = load_policy(path), load_policy(path, direct=False)
    assert policy.obs_norm is not None and policy.batched  # Box actions: row by row on the lean path
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(20, *policy.observation_space.shape))
    for row in obs:
        assert np.array_equal(policy(row), reference(row))
    assert np.array_equal(np.stack(policy.act_batch(list(obs))), np.stack([reference(row) for row in obs]))


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_recurrent_ppo_carries_its_state_as_predict_does(env_id: str) -> None:
    model = RecurrentPPO("MlpLstmPolicy", env_id, policy_kwargs=dict(net_arch=[8], lstm_hidden_size=8), seed=0)
    policy = load_policy(model)
    env = gym.make(env_id)
    for episode in range(2):
        obs, _ = env.reset(seed=episode)
        policy.reset(episode)
        state, start = None, True
        for _ in range(30):
            expected, state = model.predict(obs, state=state, episode_start=np.array([start]), deterministic=True)
            start = False
            action = policy(obs)
            assert np.array_equal(action, expected)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
