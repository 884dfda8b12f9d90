"""AVFDataCallback and make_training_env on real (tiny) SB3 training runs.

Every run starts each episode of each sub-env from an x the test chose (through
``set_next_initial_condition``, which survives SB3's auto-reset) and notes what the callback should
record when the episode ends, so the dataset is checked row by row against what really happened and
against what SB3's own ``Monitor`` counted.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from stable_baselines3 import A2C, DQN, PPO, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import VecEnv

import advgym  # noqa: F401  (registers the advgym/* ids)
from advgym import AVFDataCallback, FailureDataset, make_training_env

torch.set_num_threads(1)

CARTPOLE, CARTPOLE_KWARGS = "advgym/CartPole-v0", {"horizon": 30}
HUMANOID, HUMANOID_KWARGS = "advgym/HumanoidStand-v0", {"horizon": 10}
TINY = {"net_arch": [8]}
OFF_POLICY = {"learning_starts": 50, "buffer_size": 1000, "batch_size": 32, "train_freq": 4, "gradient_steps": 1}
TD3_SIGMA = 0.3


@dataclass(frozen=True)
class RunSpec:
    algorithm: type[BaseAlgorithm]
    env_id: str
    env_kwargs: dict[str, Any]
    n_envs: int
    total_timesteps: int
    model_kwargs: dict[str, Any] = field(default_factory=dict)
    action_noise_sigma: float | None = None
    checkpoint_freq: int | None = None
    tensorboard: bool = False


RUNS = {
    "PPO-1": RunSpec(PPO, CARTPOLE, CARTPOLE_KWARGS, 1, 256, {"n_steps": 64, "batch_size": 64, "n_epochs": 1}),
    "PPO-3": RunSpec(
        PPO,
        CARTPOLE,
        CARTPOLE_KWARGS,
        3,
        384,
        {"n_steps": 32, "batch_size": 96, "n_epochs": 1},
        checkpoint_freq=96,
        tensorboard=True,
    ),
    "A2C-2": RunSpec(A2C, CARTPOLE, CARTPOLE_KWARGS, 2, 300),
    # ε falls from 1 to 0.05 over the first half of training, so the recorded noise must follow it.
    "DQN-2": RunSpec(
        DQN,
        CARTPOLE,
        CARTPOLE_KWARGS,
        2,
        400,
        {**OFF_POLICY, "exploration_fraction": 0.5, "target_update_interval": 100},
    ),
    "SAC-1": RunSpec(SAC, HUMANOID, HUMANOID_KWARGS, 1, 120, OFF_POLICY),
    "TD3-1": RunSpec(TD3, HUMANOID, HUMANOID_KWARGS, 1, 100, OFF_POLICY, action_noise_sigma=TD3_SIGMA),
    "TD3-2": RunSpec(TD3, HUMANOID, HUMANOID_KWARGS, 2, 160, OFF_POLICY, action_noise_sigma=TD3_SIGMA),
}


class ForceInitialConditions(BaseCallback):
    """Start episode k of sub-env i from ``xs[i][k]``; note (env index, timestep, ε) of every episode end.

    ``xs[i][0]`` must be set before ``learn`` (its first reset consumes it); the x of episode k + 1 is
    queued as soon as episode k has started, because SB3's auto-reset passes no options.
    """

    def __init__(self, xs: np.ndarray) -> None:
        super().__init__()
        self.xs = xs
        self.started = np.zeros(len(xs), dtype=int)
        self.ends: list[tuple[int, int, float | None]] = []

    def _queue(self, i: int) -> None:
        self.training_env.env_method("set_next_initial_condition", self.xs[i][self.started[i] + 1], indices=[i])

    def _on_training_start(self) -> None:
        for i in range(len(self.xs)):
            self._queue(i)

    def _on_step(self) -> bool:
        for i in np.flatnonzero(self.locals["dones"]):
            self.ends.append((int(i), self.num_timesteps, getattr(self.model, "exploration_rate", None)))
            self.started[i] += 1
            self._queue(int(i))
        return True


@dataclass
class Run:
    spec: RunSpec
    model: BaseAlgorithm
    env: VecEnv
    callback: AVFDataCallback
    forcer: ForceInitialConditions
    dataset: FailureDataset
    directory: Path

    @property
    def levels(self) -> np.ndarray:
        return np.linspace(0.0, 0.4, self.spec.n_envs)


def _train(spec: RunSpec, directory: Path) -> Run:
    env = make_training_env(spec.env_id, n_envs=spec.n_envs, seed=0, env_kwargs=spec.env_kwargs)
    # Each episode lasts >= 1 step, so total_timesteps / n_envs (+ one rollout of overshoot) bounds their number.
    rng = np.random.default_rng(1234)
    per_env = spec.total_timesteps // spec.n_envs + 70
    xs = np.stack(
        [env.env_method("sample_initial_conditions", per_env, rng, indices=[0])[0] for _ in range(spec.n_envs)]
    )
    for i in range(spec.n_envs):
        env.env_method("set_next_initial_condition", xs[i][0], indices=[i])
    kwargs = dict(spec.model_kwargs)
    if spec.action_noise_sigma is not None:
        dim = env.action_space.shape[0]  # type: ignore[index]
        kwargs["action_noise"] = NormalActionNoise(np.zeros(dim), spec.action_noise_sigma * np.ones(dim))
    if spec.tensorboard:
        kwargs["tensorboard_log"] = str(directory / "tb")
    # A fresh dict: SB3 stores policy_kwargs without copying and SAC adds use_sde to it.
    model = spec.algorithm("MlpPolicy", env, policy_kwargs=dict(TINY), seed=0, **kwargs)
    callback = AVFDataCallback(directory / "run", flush_every=7, checkpoint_freq=spec.checkpoint_freq)
    forcer = ForceInitialConditions(xs)
    model.learn(spec.total_timesteps, callback=CallbackList([callback, forcer]))
    return Run(spec, model, env, callback, forcer, FailureDataset.load(directory / "run" / "dataset"), directory)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], Run]:
    """Train each configuration once per module, on first use."""
    cache: dict[str, Run] = {}

    def get(name: str) -> Run:
        if name not in cache:
            cache[name] = _train(RUNS[name], tmp_path_factory.mktemp(name))
        return cache[name]

    return get


def _per_env(values: np.ndarray, env_index: np.ndarray, i: int) -> np.ndarray:
    return values[env_index == i]


@pytest.mark.parametrize("name", RUNS)
def test_every_episode_is_recorded_once_from_its_initial_condition(runs: Callable[[str], Run], name: str) -> None:
    run = runs(name)
    ds = run.dataset
    monitor_returns = run.env.env_method("get_episode_rewards")
    monitor_lengths = run.env.env_method("get_episode_lengths")
    assert len(ds) == sum(len(r) for r in monitor_returns) == len(run.forcer.ends) > 0
    # Recording order is the order episodes ended in.
    assert ds.env_index.tolist() == [i for i, _, _ in run.forcer.ends]
    assert ds.timestep.tolist() == [t for _, t, _ in run.forcer.ends]
    for i in range(run.spec.n_envs):
        n = len(monitor_returns[i])
        assert n > 0
        np.testing.assert_array_equal(_per_env(ds.x, ds.env_index, i), run.forcer.xs[i][:n])
        np.testing.assert_allclose(_per_env(ds.episode_return, ds.env_index, i), monitor_returns[i], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(_per_env(ds.length, ds.env_index, i), monitor_lengths[i])


@pytest.mark.parametrize("name", RUNS)
def test_failure_flag_and_meta(runs: Callable[[str], Run], name: str) -> None:
    run = runs(name)
    ds = run.dataset
    horizon = run.spec.env_kwargs["horizon"]
    # Both domains: a failure terminates the episode; surviving to the horizon is the only other ending.
    assert np.all(ds.length[~ds.failure] == horizon)
    assert np.all(ds.length[ds.failure] <= horizon)
    names = run.env.env_method("get_wrapper_attr", "initial_condition_names", indices=[0])[0]
    assert ds.meta["env_id"] == run.spec.env_id
    assert ds.initial_condition_names == tuple(names)
    assert ds.meta["env_config"]["horizon"] == horizon
    assert ds.theta_names == ("progress", "noise")
    assert ds.meta["total_timesteps"] == run.spec.total_timesteps
    assert ds.meta["algorithm"] == run.spec.algorithm.__name__
    assert ds.meta["n_envs"] == run.spec.n_envs


def test_cartpole_runs_record_both_outcomes(runs: Callable[[str], Run]) -> None:
    # So the length/failure check above is exercised on both sides (DQN at ε ≈ 1 alone falls every time).
    failure = np.concatenate([runs(n).dataset.failure for n, spec in RUNS.items() if spec.env_id == CARTPOLE])
    assert 0 < failure.sum() < len(failure)


@pytest.mark.parametrize("name", RUNS)
def test_progress_is_the_training_fraction_at_the_episode_end(runs: Callable[[str], Run], name: str) -> None:
    run = runs(name)
    progress = run.dataset.theta[:, 0]
    np.testing.assert_allclose(progress, np.minimum(run.dataset.timestep / run.spec.total_timesteps, 1.0))
    assert np.all(np.diff(progress) >= 0)
    assert progress.min() >= 0 and progress.max() <= 1
    assert progress.min() < 0.5 < progress.max()


@pytest.mark.parametrize("name", RUNS)
def test_noise_is_the_sub_env_level_combined_with_the_algorithm_noise(runs: Callable[[str], Run], name: str) -> None:
    run = runs(name)
    ds = run.dataset
    level = run.levels[ds.env_index]
    noise = ds.theta[:, 1]
    if run.spec.algorithm is DQN:
        eps = np.array([e for _, _, e in run.forcer.ends], dtype=np.float64)
        assert eps.max() > 0.5 and eps.min() < 0.2  # the schedule moved while episodes were recorded
        expected = 1.0 - (1.0 - level) * (1.0 - eps)
    elif run.spec.action_noise_sigma is not None:
        expected = np.hypot(level, run.spec.action_noise_sigma)
    else:  # PPO, A2C, SAC explore by sampling their policy, which is not recorded
        expected = level
    np.testing.assert_allclose(noise, expected, rtol=0, atol=1e-12)
    for i in range(run.spec.n_envs):  # every sub-env contributed, with its own level
        assert np.any(ds.env_index == i)


def test_default_noise_levels_spread_from_zero_to_point_four() -> None:
    env = make_training_env(CARTPOLE, n_envs=5, seed=0)
    np.testing.assert_allclose(env.get_attr("level"), [0.0, 0.1, 0.2, 0.3, 0.4])
    env = make_training_env(CARTPOLE, n_envs=2, noise_levels=[0.05, 0.25], seed=0)
    assert env.get_attr("level") == [0.05, 0.25]
    with pytest.raises(ValueError, match="noise_levels has 1 entries for n_envs=2"):
        make_training_env(CARTPOLE, n_envs=2, noise_levels=[0.1])
    with pytest.raises(ValueError, match="n_envs must be a positive integer"):
        make_training_env(CARTPOLE, n_envs=0)


def test_tensorboard_holds_the_failure_scalars(runs: Callable[[str], Run]) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = runs("PPO-3")
    (event_file,) = (run.directory / "tb").rglob("events.out.tfevents.*")
    events = EventAccumulator(str(event_file))
    events.Reload()
    assert {"advgym/failure_rate", "advgym/episodes", "advgym/failures"} <= set(events.Tags()["scalars"])
    # PPO writes the logger after each rollout, at step = num_timesteps: each value counts the
    # episodes recorded by then.
    # (CartPole's horizon of 30 is shorter than a rollout, so every rollout ends episodes.)
    ds = run.dataset
    rollouts = run.spec.total_timesteps // (run.spec.model_kwargs["n_steps"] * run.spec.n_envs)
    scalars = [events.Scalars(name) for name in ("advgym/episodes", "advgym/failures", "advgym/failure_rate")]
    assert [len(s) for s in scalars] == [rollouts] * 3
    for episodes, failures, rate in zip(*scalars, strict=True):
        so_far = ds.failure[ds.timestep <= episodes.step]
        assert episodes.value == len(so_far) > 0
        assert failures.value == so_far.sum()
        assert rate.value == pytest.approx(so_far[-100:].mean())  # the default window of 100 episodes
    assert episodes.value == len(ds)


def test_checkpoints_are_tagged_with_monotone_progress(runs: Callable[[str], Run]) -> None:
    import json

    run = runs("PPO-3")
    directory = run.directory / "run" / "checkpoints"
    index = json.loads((directory / "index.json").read_text())
    zips = sorted(p.name for p in directory.glob("ckpt-*.zip"))
    assert [entry["path"] for entry in index] == zips
    assert len(index) == run.spec.total_timesteps // run.spec.checkpoint_freq  # type: ignore[operator]
    progress = [entry["progress"] for entry in index]
    assert progress == sorted(progress) and len(set(progress)) == len(progress)
    assert all(0 < p <= 1 for p in progress)
    for entry in index:
        assert entry["progress"] == pytest.approx(entry["timesteps"] / run.spec.total_timesteps)
    model = PPO.load(directory / index[0]["path"], device="cpu")
    assert model.num_timesteps == index[0]["timesteps"]


def test_rescale_progress_prepares_a_run_for_training_longer(runs: Callable[[str], Run], tmp_path: Path) -> None:
    import json
    import shutil

    from advgym.data.callbacks import rescale_progress

    run = runs("PPO-3")
    directory = tmp_path / "run"
    shutil.copytree(run.directory / "run", directory)
    longer = 4 * run.spec.total_timesteps
    assert rescale_progress(directory, longer) == len(run.dataset)
    rescaled = FailureDataset.load(directory / "dataset")
    np.testing.assert_allclose(rescaled.theta[:, 0], run.dataset.theta[:, 0] * run.spec.total_timesteps / longer)
    np.testing.assert_array_equal(rescaled.theta[:, 1], run.dataset.theta[:, 1])
    np.testing.assert_array_equal(rescaled.x, run.dataset.x)
    np.testing.assert_array_equal(rescaled.failure, run.dataset.failure)
    assert rescaled.meta["total_timesteps"] == longer
    index = json.loads((directory / "checkpoints" / "index.json").read_text())
    assert [e["progress"] for e in index] == pytest.approx([e["timesteps"] / longer for e in index])
    with pytest.raises(ValueError, match="total_timesteps must be a positive integer"):
        rescale_progress(directory, 0)


def test_env_without_initial_condition_wrapper_is_refused(tmp_path: Path) -> None:
    env = make_training_env("CartPole-v1", n_envs=1, seed=0)
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=16, policy_kwargs=dict(TINY), seed=0)
    with pytest.raises(ValueError, match=r"needs info\[.initial_condition.\].*InitialConditionWrapper"):
        model.learn(16, callback=AVFDataCallback(tmp_path / "run"))


def test_a_stock_id_trains_on_its_domain_and_evaluation_takes_the_recorded_data(tmp_path: Path) -> None:
    """make_training_env("highway-fast-v0") records stock-env episodes: x is the stock scene, C the crash."""
    from advgym.wrappers import make_domain

    from advgym.data.rundir import resolve_inputs
    from advgym.engine.envs import get_initial_condition_wrapper

    config = {"config": {"vehicles_count": 4, "duration": 4}}
    env = make_training_env("highway-fast-v0", n_envs=2, seed=0, env_kwargs=config)
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=32, n_epochs=1, policy_kwargs=dict(TINY), seed=0)
    model.learn(32, callback=AVFDataCallback(tmp_path / "run"))
    model.save(tmp_path / "run" / "model.zip")
    dataset = FailureDataset.load(tmp_path / "run" / "dataset")
    domain = get_initial_condition_wrapper(make_domain("highway-fast-v0", **config))
    assert dataset.meta["env_id"] == "advgym/StockHighway-v0"
    assert dataset.meta["env_config"] == domain.config() and dataset.meta["env_config"]["env_id"] == "highway-fast-v0"
    assert dataset.initial_condition_names == domain.initial_condition_names and len(dataset) > 0
    # Each recorded x is a stock scene: the domain started there shows the ego where x puts it.
    ego_x = dataset.initial_condition_names.index("ego:x")
    for x in dataset.x[:3]:
        domain.reset(seed=0, options={"initial_condition": x})
        assert domain.unwrapped.vehicle.position[0] == pytest.approx(x[ego_x])
    inputs = resolve_inputs(tmp_path / "run" / "model.zip", env="highway-fast-v0", env_config=config)
    assert inputs.data_dir == tmp_path / "run" / "dataset" and inputs.env_id == dataset.meta["env_id"]
    # CartPole-v1's domain is not CartPole-v1 (its own P_X and horizon): it trains as is.
    assert make_training_env("CartPole-v1").get_attr("spec")[0].id == "CartPole-v1"


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="flush_every must be >= 1, got 0"):
        AVFDataCallback(tmp_path, flush_every=0)
    with pytest.raises(ValueError, match="checkpoint_freq must be >= 1 or None, got 0"):
        AVFDataCallback(tmp_path, checkpoint_freq=0)


KILL_SCRIPT = """
import sys
import torch
torch.set_num_threads(1)
from stable_baselines3 import PPO
from advgym import AVFDataCallback, make_training_env

env = make_training_env("advgym/CartPole-v0", n_envs=2, seed=0, env_kwargs={"horizon": 30})
model = PPO("MlpPolicy", env, n_steps=32, batch_size=64, n_epochs=1, policy_kwargs={"net_arch": [8]}, seed=0)
model.learn(10**8, callback=AVFDataCallback(sys.argv[1], flush_every=int(sys.argv[2])))
"""


def test_sigkill_mid_training_leaves_every_flushed_episode(tmp_path: Path) -> None:
    flush_every, wanted_shards = 5, 3
    dataset_dir = tmp_path / "run" / "dataset"
    log = tmp_path / "stderr.txt"
    with log.open("wb") as stderr:  # a file, not a pipe: a full pipe would stall the child
        process = subprocess.Popen(
            [sys.executable, "-c", KILL_SCRIPT, str(tmp_path / "run"), str(flush_every)],
            stdout=subprocess.DEVNULL,
            stderr=stderr,
        )
    try:
        # ~4 s of CPU, but minutes of wall time when the 2 cores are shared with training runs.
        deadline = time.monotonic() + 600
        while len(list(dataset_dir.glob("shard-*.npz"))) < wanted_shards:
            if process.poll() is not None:
                pytest.fail(f"training exited early ({process.returncode}): {log.read_text()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"fewer than {wanted_shards} shards written within 600 s: {log.read_text()[-2000:]}")
            time.sleep(0.05)
        os.kill(process.pid, signal.SIGKILL)
        assert process.wait(timeout=60) == -signal.SIGKILL
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    shards = sorted(dataset_dir.glob("shard-*.npz"))
    assert len(shards) >= wanted_shards
    # No partly written shard is visible: any leftover temp file is hidden and never matches shard-*.npz.
    for path in dataset_dir.iterdir():
        assert path.name == "meta.json" or path in shards or (path.name.startswith(".") and path.suffix == ".tmp")
    ds = FailureDataset.load(dataset_dir)
    assert len(ds) == flush_every * len(shards)
    assert np.all(np.diff(ds.timestep) >= 0)
    assert ds.theta[:, 0].max() < 1e-3  # killed long before the 10^8-step run ended


def _tiny_learn(run: Path, env_kwargs: dict[str, Any], seed: int = 0, **callback_kwargs: Any) -> AVFDataCallback:
    env = make_training_env(CARTPOLE, n_envs=2, seed=seed, env_kwargs=env_kwargs)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=64, n_epochs=1, policy_kwargs=dict(TINY), seed=seed)
    callback = AVFDataCallback(run, flush_every=5, checkpoint_freq=64, **callback_kwargs)
    model.learn(128, callback=callback)
    return callback


def test_a_directory_holding_another_run_is_refused_or_appended_to_on_request(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    first = _tiny_learn(run, CARTPOLE_KWARGS)
    recorded = len(FailureDataset.load(run / "dataset"))
    assert recorded == first.episodes > 0
    with pytest.raises(ValueError, match=r"run already holds a run \(\d+ shard\(s\).*append=True"):
        _tiny_learn(run, CARTPOLE_KWARGS)
    assert len(FailureDataset.load(run / "dataset")) == recorded  # nothing was added by the refused run
    with pytest.raises(ValueError, match=r"meta\.json records env_config .*the same domain"):
        _tiny_learn(run, {"horizon": 40}, append=True)
    # A second run with another seed: the same seed would record the very same episodes again, which the
    # dataset refuses (a row in two shards would be fitted on and held out at once).
    second = _tiny_learn(run, CARTPOLE_KWARGS, seed=1, append=True, verbose=1)
    assert "appending to the" in capsys.readouterr().out
    assert len(FailureDataset.load(run / "dataset")) == recorded + second.episodes
    names = [e["path"] for e in json.loads((run / "checkpoints" / "index.json").read_text())]
    assert len(names) == len(set(names)) == 2  # the second run saved the same checkpoints again: listed once
