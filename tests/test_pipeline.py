"""The whole pipeline against the truth: SB3 training with AVFDataCallback → FailureDataset → AVFTrainer →
AVFAdversary and AVFEstimator, on Synthetic-v0, where every failure probability is a known integral."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from advgym.wrappers.synthetic import SyntheticScenario
from stable_baselines3 import PPO

from advgym import AVFAdversary, AVFDataCallback, AVFEstimator, AVFTrainer, FailureDataset, make_training_env
from advgym.estimation import RolloutOptions

ENV_ID = "advgym/Synthetic-v0"
# Both actions fail with probability f*(x): whatever the agent learns, its failure probability is exactly
# p = E_{P_X}[f*] ≈ 0.0081 (a disc of radius 0.05), so the truth does not depend on the training run.
CONFIG = {"radius": 0.05, "width": 0.005, "action_scales": [1.0, 1.0]}
TIMESTEPS = 4096  # one-step episodes: as many episodes, ≈ 33 of them failures


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real training run directory: PPO with the callback on 8 sub-envs (noise 0 … 0.4), ≈ 4 s."""
    torch.set_num_threads(1)
    run = tmp_path_factory.mktemp("synthetic-run")
    env = make_training_env(ENV_ID, n_envs=8, seed=0, env_kwargs=CONFIG)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=512, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={"net_arch": [8]})  # fmt: skip
    model.learn(TIMESTEPS, callback=AVFDataCallback(run))
    model.save(run / "model.zip")
    return run


def test_recorded_data_fit_avf_find_and_estimate_the_known_failures(run_dir: Path) -> None:
    truth = SyntheticScenario(**CONFIG)
    p = truth.true_failure_probability()

    # The callback recorded every episode once, with the config P_X was drawn under. Each C is a
    # Bernoulli(f*(x)), x ~ P_X, so the failure fraction has standard error sqrt(p(1-p)/N); 4 of them.
    data = FailureDataset.load(run_dir / "dataset")
    assert len(data) == TIMESTEPS and data.meta["env_config"] == {**CONFIG, "center": [0.5, 0.5], "dim": 2}
    assert abs(data.failure.mean() - p) < 4 * np.sqrt(p * (1 - p) / len(data))
    assert 0.0 < data.theta[:, 0].min() and data.theta[:, 0].max() == pytest.approx(1.0)  # progress
    assert data.theta[:, 1].min() == 0.0 and data.theta[:, 1].max() == pytest.approx(0.4)  # noise

    avf = AVFTrainer("mlp", max_steps=1000, seed=0).fit(data)
    policy = PPO.load(run_dir / "model.zip", device="cpu")
    env = gym.make(ENV_ID, **CONFIG)
    rng = np.random.default_rng(1)

    # Failure search. An AVF episode runs the AVF's argmax over n fresh candidates from P_X, so it fails
    # with probability r = E[f*(argmax_AVF)], computed here from the known f* over 2000 simulated rounds,
    # and the episodes to the first failure are Geometric(r): mean 1/r, variance (1-r)/r². The mean of
    # R searches is within 4 standard errors sqrt((1-r)/(r² R)) of 1/r.
    adversary = AVFAdversary(avf, n_candidates=1000)
    candidates = rng.random((2000, 1000, 2))
    scores = avf.predict(candidates.reshape(-1, 2)).reshape(2000, 1000)
    r = float(truth.failure_probability(candidates[np.arange(2000), scores.argmax(axis=1)]).mean())
    assert 1 / r < 0.1 / p  # the AVF learned where failures are: 10× fewer episodes than VMC's 1/p ≈ 120
    searches = [adversary.search(policy, env, max_episodes=200, seed=s, workers=1, progress=False) for s in range(20)]
    assert all(s.found for s in searches)
    for s in searches:  # a reported failure is a real one: it replays (one-step episodes, C from the seed)
        obs, _ = env.reset(seed=s.seed, options={"initial_condition": s.initial_condition})
        assert env.step(int(policy.predict(obs, deterministic=True)[0]))[4]["failure"]
    episodes = np.array([s.episodes for s in searches])
    assert abs(episodes.mean() - 1 / r) < 4 * np.sqrt((1 - r) / (r * r * len(searches)))

    # Risk estimation. The AVF estimator averages Y = Ẑ C / h(x) over T proposals x ~ q ∝ h p_X, with
    # h = max(f^α, ε) and ε = floor · E_{P_X}[f^α] (its documented proposal; the constant cap it divides
    # by cancels in Z/h, and its clipping above the pilot's largest f^α is left out). So
    # Var(Y) = Z E_{P_X}[f* / h] - p² with Z = E_{P_X}[h], computed here from the known f* on 10⁶
    # independent P_X draws. Ẑ's standard error is at most 2% of Z (its sample size is chosen so), which
    # adds (0.02 p)². The estimate is within 4 standard deviations sqrt(Var(Y)/T + (0.02 p)²) of p.
    estimator, episodes_budget = AVFEstimator(avf, alpha=0.5, floor=0.1), 400
    x = rng.random((1_000_000, 2))
    g = np.sqrt(avf.predict(x))
    h = np.maximum(g, 0.1 * g.mean())
    variance = float(h.mean() * np.mean(truth.failure_probability(x) / h) - p * p)
    assert variance < 0.1 * p * (1 - p)  # ... ten times less than VMC's per episode, with this AVF
    est = estimator.estimate(
        run_dir / "model.zip", env, episodes=episodes_budget, seed=0, rollout=RolloutOptions(workers=1, progress=False)
    )
    assert est.episodes == episodes_budget and est.failures > 0.2 * episodes_budget  # q puts mass where C = 1
    assert abs(est.p - p) < 4 * np.sqrt(variance / episodes_budget + (0.02 * p) ** 2)
