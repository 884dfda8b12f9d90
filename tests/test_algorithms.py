"""Any SB3 / sb3-contrib algorithm: told from the zip, run by the one policy builder as SB3 itself would run it.

Parametrised over the algorithms as SB3's own tests are (tiny networks, a few hundred steps of real
training). Each model is trained in rl-zoo3's folder layout (:mod:`zoo_runs`), then one episode run by
advgym (``build_policy_for`` + ``replay_episode``, what ``advgym-replay`` does) must be the episode a
plain SB3 loop gives from the same x and seed: same length, same return. For RecurrentPPO the loop carries
the LSTM state and ``episode_start`` as sb3-contrib's ``evaluate_policy`` does.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from zoo_runs import ALGOS, algorithm_class, train_zoo_run

from advgym.data.zoo import build_policy_for
from advgym.engine.envs import get_initial_condition_wrapper
from advgym.engine.policies import detect_algorithm
from advgym.engine.replay import replay_episode

pytest.importorskip("sb3_contrib")

CARTPOLE = ("advgym/CartPole-v0", {"horizon": 100})
HUMANOID = ("advgym/HumanoidStand-v0", {"horizon": 60})
"""The Box-action domain (45-dim observation, 17 torques); a short horizon keeps episodes cheap."""
ENV_OF = {"dqn": CARTPOLE, "qrdqn": CARTPOLE, "ppo": CARTPOLE, "a2c": CARTPOLE, "trpo": CARTPOLE, "ars": CARTPOLE,
          "ppo_lstm": CARTPOLE, "sac": HUMANOID, "td3": HUMANOID, "ddpg": HUMANOID, "tqc": HUMANOID}  # fmt: skip


def sb3_episode(model: object, env: gym.Env, x: np.ndarray, seed: int, recurrent: bool) -> tuple[int, float]:
    """(length, return) of one deterministic episode, run with SB3's own ``predict``."""
    obs, _ = env.reset(seed=seed, options={"initial_condition": x})
    state, start, length, total = None, True, 0, 0.0
    while True:
        if recurrent:
            action, state = model.predict(obs, state=state, episode_start=np.array([start]), deterministic=True)
            start = False
        else:
            action = model.predict(obs, deterministic=True)[0]
        obs, reward, terminated, truncated, _ = env.step(action)
        length, total = length + 1, total + float(reward)
        if terminated or truncated:
            return length, total


@pytest.mark.parametrize("algo", sorted(ENV_OF))
def test_every_algorithm_is_detected_and_runs_as_sb3_runs_it(algo: str, tmp_path: Path) -> None:
    env_id, config = ENV_OF[algo]
    model_path = train_zoo_run(tmp_path, algo, env_id, n_timesteps=200, env_kwargs=config)
    assert detect_algorithm(model_path) == ALGOS[algo][1]
    model = algorithm_class(algo).load(model_path, device="cpu")
    env = gym.make(env_id, **config)
    xs = get_initial_condition_wrapper(env).sample_initial_conditions(2, np.random.default_rng(0))
    policy = build_policy_for(model_path, env_id, config)
    assert policy.recurrent is (algo == "ppo_lstm")
    for i, x in enumerate(xs):  # two episodes: a recurrent state must not leak from one into the next
        outcome = replay_episode(policy, env_id, x, seed=100 + i, env_config=config)
        assert (outcome.length, outcome.episode_return) == pytest.approx(
            sb3_episode(model, env, x, 100 + i, algo == "ppo_lstm"), abs=1e-9
        )
