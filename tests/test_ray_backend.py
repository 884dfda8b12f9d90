"""The Ray backend: the same outcomes and estimates as the local one, and no episode lost or doubled when workers die.

Run with ``pytest -m ray`` (skipped by default). One local Ray instance with 2 CPUs is started for
the module. Each test builds its own engine, i.e. its own actors (a few seconds each to start).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import advgym  # noqa: F401  (registers the advgym/* ids)
from advgym.engine.envs import get_initial_condition_wrapper, make_env
from advgym.engine.episode import episode_seeds
from advgym.engine.policies import load_policy
from advgym.engine.rollout import RolloutEngine, run_episodes
from advgym.estimation import AVFEstimator, RolloutOptions, VMCEstimator

pytestmark = pytest.mark.ray

ENV_ID = "advgym/CartPole-v0"


def pd_policy(obs: np.ndarray) -> int:
    """A hand-written balancer: push toward the side the pole is falling to (fails from some x)."""
    return int(obs[2] + 0.5 * obs[3] > 0)


def rate_policy(obs: np.ndarray) -> int:
    """Push toward the side the pole is turning to: fails from about half of P_X."""
    return int(obs[3] > 0)


class ExitOncePolicy:
    """pd_policy that kills its own worker process (as a segfault would) at the start of episode ``seed``,
    the first time only: a marker file records that it happened."""

    def __init__(self, marker: Path, seed: int) -> None:
        self.marker, self.seed = marker, seed

    def on_episode_start(self, seed: int) -> None:
        if seed == self.seed and not self.marker.exists():
            self.marker.touch()
            os._exit(3)

    def __call__(self, obs: np.ndarray) -> int:
        return pd_policy(obs)


class ScriptedFaultPolicy:
    """pd_policy that kills its process in every episode with seed 1 and raises ValueError in seed 2."""

    def on_episode_start(self, seed: int) -> None:
        if seed == 1:
            os._exit(3)
        if seed == 2:
            raise ValueError("the policy cannot act in episode 2")

    def __call__(self, obs: np.ndarray) -> int:
        return pd_policy(obs)


class EdgeAVF:
    """A fixed AVF: failure is likelier the further the pole starts from upright (any positive f will do)."""

    initial_condition_names = None

    def predict(self, x: np.ndarray, theta: object = None) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        return 0.02 + 0.9 * np.tanh(np.abs(x).sum(axis=1))


@pytest.fixture(scope="module")
def ray_instance():
    ray = pytest.importorskip("ray")
    from advgym.engine.ray_backend import init_ray

    # The actors unpickle this module's policies; ship them by value (the tests dir is not on their path).
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    # Ray starts its workers 15 nice levels below the driver; on a loaded test machine that starves them
    # (minutes to import torch). Run them at the test's own priority instead.
    niceness = os.environ.setdefault("RAY_worker_niceness", "0")
    assert init_ray(workers=2) >= 2
    yield ray
    ray.shutdown()
    if niceness == "0":
        os.environ.pop("RAY_worker_niceness", None)


def sample(n: int, seed: int) -> np.ndarray:
    wrapper = get_initial_condition_wrapper(make_env(ENV_ID))
    return wrapper.sample_initial_conditions(n, np.random.default_rng(seed))


@pytest.fixture(scope="module")
def ppo_zip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", gym.make(ENV_ID), n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu",
                policy_kwargs={"net_arch": [16]})  # fmt: skip
    model.learn(256)
    path = tmp_path_factory.mktemp("ppo") / "ppo.zip"
    model.save(path)
    return path


def test_ppo_outcomes_identical_to_local(ray_instance, ppo_zip: Path, tmp_path: Path) -> None:
    xs, seeds = sample(24, 0), episode_seeds(0, 24)
    local = run_episodes(ppo_zip, ENV_ID, xs, seeds, workers=1, progress=False)
    # The zip is read here and shipped as bytes: the actors must not need the file, so remove it.
    moved = tmp_path / "elsewhere.zip"
    policy = load_policy(ppo_zip)
    with RolloutEngine(policy, ENV_ID, workers=2, progress=False, backend="ray", chunk_size=3) as engine:
        ppo_zip.rename(moved)
        try:
            remote = list(engine.run(xs, seeds))
        finally:
            moved.rename(ppo_zip)
    assert remote == local  # index, x, seed, C, return and length of every episode
    assert len({o.length for o in local}) > 1  # a policy that does different things from different x


def test_estimates_identical_to_local(ray_instance) -> None:
    local = RolloutEngine(rate_policy, ENV_ID, workers=1, progress=False)
    # workers=None: one actor per CPU of the cluster, not of this machine.
    with RolloutEngine(rate_policy, ENV_ID, progress=False, backend="ray") as remote:
        assert remote.workers == int(ray_instance.cluster_resources()["CPU"])
        for estimator in (VMCEstimator(), AVFEstimator(EdgeAVF(), pilot_samples=2000)):
            expected = estimator.estimate(
                rate_policy, ENV_ID, episodes=60, seed=5, rollout=RolloutOptions(engine=local)
            )
            got = estimator.estimate(rate_policy, ENV_ID, episodes=60, seed=5, rollout=RolloutOptions(engine=remote))
            assert json.dumps(got.to_dict()) == json.dumps(expected.to_dict())  # NaN-safe field-by-field equality
            assert 0 < expected.failures < 60  # a non-trivial estimate (and importance weights) to agree on


def test_dead_workers_lose_and_double_no_episode(ray_instance, tmp_path: Path) -> None:
    xs, seeds = sample(24, 1), episode_seeds(1, 24)
    expected = run_episodes(pd_policy, ENV_ID, xs, seeds, workers=1, progress=False)
    # Episode 9 sits in the middle of chunk 8..11: episodes 8 and the dead attempt's work are thrown away.
    policy = ExitOncePolicy(tmp_path / "exited", int(seeds[9]))
    with RolloutEngine(policy, ENV_ID, workers=2, progress=False, backend="ray", chunk_size=4) as engine:
        first = list(engine.run(xs, seeds))
        assert (tmp_path / "exited").exists() and engine.backend.restarts == 1
        assert [o.index for o in first] == list(range(24)) and first == expected

        # Now kill an actor from outside, mid-run; with one-episode chunks both actors have work to the end.
        engine.chunk_size = 1
        stream = engine.run(xs, seeds)
        second = [next(stream)]
        ray_instance.kill(engine.backend.actors()[1])
        second += list(stream)
        assert engine.backend.restarts == 2
    assert [o.index for o in second] == list(range(24)) and second == expected


def test_crashing_chunk_gives_up_and_user_errors_pass_through(ray_instance) -> None:
    x = sample(1, 2)
    with RolloutEngine(ScriptedFaultPolicy(), ENV_ID, workers=1, progress=False, backend="ray") as engine:
        assert engine.backend.max_attempts == 3
        assert [o.seed for o in engine.run(x, [0])] == [0]
        with pytest.raises(RuntimeError, match=r"Ray workers died 3 times .* episodes 0\.\.0"):
            list(engine.run(x, [1]))
        with pytest.raises(ValueError, match="cannot act in episode 2"):
            list(engine.run(x, [2]))
        assert [o.seed for o in engine.run(x, [3])] == [3]  # the backend is still usable


def test_missing_ray_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    # RolloutEngine(..., backend="ray") without Ray: tests/test_rollout.py (the fast suite; it needs no Ray).
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    from advgym.engine.ray_backend import init_ray

    with pytest.raises(ImportError, match=r"pip install 'advgym\[ray\]'"):
        init_ray()
