"""Episodes run side by side in a worker give exactly the episodes run one at a time through model.predict."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import advgym  # noqa: F401  (registers the advgym/* ids)
from advgym.engine.envs import get_initial_condition_wrapper, make_env
from advgym.engine.episode import episode_seeds
from advgym.engine.policies import load_policy
from advgym.engine.replay import replay_episode
from advgym.engine.rollout import RolloutEngine

REPO = Path(__file__).resolve().parents[1]
CARTPOLE = REPO / "examples/agents/cartpole/model.zip"
HIGHWAY = REPO / "examples/agents/highway/model.zip"
PENDULUM = REPO / "examples/agents/idp_ppo_s0/model.zip"


def _draws(env_id: str, n: int, seed: int, **config: float) -> tuple[np.ndarray, np.ndarray]:
    wrapper = get_initial_condition_wrapper(make_env(env_id))
    for name, value in config.items():
        setattr(wrapper, name, value)
    return wrapper.sample_initial_conditions(n, np.random.default_rng(seed)), episode_seeds(seed, n)


def _with_pool_failures(domain: str, xs: np.ndarray, seeds: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``xs``, ``seeds`` with ``k`` failures of the committed pool of ``domain`` mixed in (every 4th episode)."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    from harness.outcome_pool import OutcomePool

    pool = OutcomePool.load(REPO / "benchmarks/pools" / domain / "s0-final")
    rows = np.flatnonzero(pool.failure)[:k]
    xs, seeds = xs.copy(), seeds.copy()
    xs[: 4 * k : 4], seeds[: 4 * k : 4] = pool.x[rows], pool.seed[rows]
    return xs, seeds


def _run(policy: object, env_id: str, xs: np.ndarray, seeds: np.ndarray, **kwargs: object) -> list:
    with RolloutEngine(policy, env_id, progress=False, **kwargs) as engine:
        return list(engine.run(xs, seeds))


@pytest.mark.parametrize(
    ("path", "domain", "env_id", "n"),
    [(CARTPOLE, "cartpole", "advgym/CartPole-v0", 48), (HIGHWAY, "highway", "advgym/Highway-v0", 12)],
)
def test_batched_episodes_are_the_predict_episodes(path: Path, domain: str, env_id: str, n: int) -> None:
    # The hard component of P_X, and failures of the committed pool, so that short episodes end mid-batch.
    xs, seeds = _with_pool_failures(domain, *_draws(env_id, n, seed=3, hard_fraction=1.0), k=3)
    batched = _run(path, env_id, xs, seeds, workers=1, batch_size=8)
    assert load_policy(path).batched
    reference = _run(load_policy(path, direct=False), env_id, xs, seeds, workers=1, batch_size=1)
    assert batched == reference  # x, seed, C, return (float equality), length, robustness
    assert any(o.failure for o in batched)
    for outcome in [o for o in batched if o.failure][:2]:  # a failure found in a batch replays alone
        replayed = replay_episode(str(path), env_id, outcome.initial_condition, outcome.seed)
        assert (replayed.failure, replayed.length, replayed.episode_return) == (
            True,
            outcome.length,
            outcome.episode_return,
        )


def test_the_outcomes_depend_on_neither_batch_size_nor_workers() -> None:
    xs, seeds = _draws("advgym/CartPole-v0", 40, seed=5, hard_fraction=1.0)
    one = _run(CARTPOLE, "advgym/CartPole-v0", xs, seeds, workers=1, batch_size=1)
    assert _run(CARTPOLE, "advgym/CartPole-v0", xs, seeds, workers=1, batch_size=5) == one
    assert _run(CARTPOLE, "advgym/CartPole-v0", xs, seeds, workers=2, batch_size=16) == one
    # A later request's episodes are the same episodes, whatever ran beside them (a resumed run).
    assert _run(CARTPOLE, "advgym/CartPole-v0", xs[17:], seeds[17:], workers=1, batch_size=16) == [
        type(o)(**{**o.__dict__, "index": o.index - 17}) for o in one[17:]
    ]


def test_batched_pendulum_episodes_are_the_predict_episodes() -> None:
    # The committed InvertedDoublePendulum PPO (Box actions, row by row on the lean path), from the x of three
    # of its Monte Carlo failures on the stock env (read back from their seeds) and five P_X draws: the batched
    # episodes, failures ending mid-batch, are predict's one at a time.
    import gymnasium as gym

    env_id = "InvertedDoublePendulum-v5"  # the stock id: advgym/StockLocomotion-v0 wraps it
    log = REPO / "benchmarks/results/stock_envs_idp-ppo_mc.jsonl"
    failing = [e["seed"] for e in map(json.loads, log.read_text().splitlines()) if e["failure"]][:3]
    stock: Any = gym.make("InvertedDoublePendulum-v5").unwrapped
    rebuilt = []
    for seed in failing:
        stock.reset(seed=seed)
        rebuilt.append(np.concatenate([stock.data.qpos - stock.init_qpos, stock.data.qvel - stock.init_qvel]))
    draws = get_initial_condition_wrapper(make_env(env_id)).sample_initial_conditions(5, np.random.default_rng(4))
    xs, seeds = np.concatenate([np.array(rebuilt), draws]), episode_seeds(4, 8)
    assert load_policy(PENDULUM).batched
    batched = _run(PENDULUM, env_id, xs, seeds, workers=1, batch_size=8)
    reference = _run(load_policy(PENDULUM, direct=False), env_id, xs, seeds, workers=1, batch_size=1)
    assert batched == reference
    assert [o.failure for o in batched[:3]] == [True] * 3 and not any(o.failure for o in batched[3:])
