"""AVFCurriculumCallback on real (tiny) SB3 training runs.

The synthetic domain knows its failure region (a disc of radius 0.15 around (0.5, 0.5), made wide
here so that a few thousand one-step episodes hold hundreds of failures), so the tests can check
that proposals land where the agent fails. On CartPole every sub-env is wrapped in a spy that sees
each ``set_next_initial_condition`` call and each reset from the outside, so the recorded ``source``
of every episode is checked against which start the episode really got, whatever its length.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from advgym.wrappers.noise import ExplorationNoise
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import advgym  # noqa: F401  (registers the advgym/* ids)
from advgym import AVF, AVFCurriculumCallback, AVFDataCallback, FailureDataset, make_training_env
from advgym.data.dataset import SOURCE_NAMES, write_shard

torch.set_num_threads(1)

SYNTHETIC, N_ENVS, TOTAL = "advgym/Synthetic-v0", 8, 4000
# Edge check of the domain: 0.15 + 40 * 0.008 = 0.47 <= 0.5. P_X(failure region) = π 0.15² ≈ 0.07.
SYNTHETIC_KWARGS = {"radius": 0.15, "width": 0.008}
CARTPOLE_HORIZON = 15  # short enough that an untrained agent both fails and survives
CENTER, REGION = np.array([0.5, 0.5]), 0.15 + 3 * 0.008  # f* < 0.05 % beyond three logistic widths
REGION_MASS = np.pi * REGION**2
BETA = 0.5
TINY = {"net_arch": [8]}


def _ppo(env: Any, **kwargs: Any) -> PPO:
    settings = {"n_steps": 16, "batch_size": 64, "n_epochs": 1, **kwargs}
    return PPO("MlpPolicy", env, policy_kwargs=dict(TINY), seed=0, **settings)


def _synthetic_env() -> Any:
    return make_training_env(SYNTHETIC, n_envs=N_ENVS, seed=0, env_kwargs=SYNTHETIC_KWARGS)


@dataclass
class SyntheticRun:
    model: BaseAlgorithm
    callback: AVFCurriculumCallback
    dataset: FailureDataset
    directory: Path

    @property
    def first_fit(self) -> int:
        return next(r.timestep for r in self.callback.refits if r.fitted)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> SyntheticRun:
    directory = tmp_path_factory.mktemp("synthetic")
    model = _ppo(_synthetic_env(), tensorboard_log=str(directory / "tb"))
    callback = AVFCurriculumCallback(directory / "run", beta=BETA, refit_every=1000, min_failures=10, seed=0)
    model.learn(TOTAL, callback=callback)
    return SyntheticRun(model, callback, FailureDataset.load(directory / "run" / "dataset"), directory)


def _radius(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x[:, :2] - CENTER, axis=1)


def test_the_configured_fraction_of_episodes_starts_from_proposals(synthetic: SyntheticRun) -> None:
    ds = synthetic.dataset
    # One-step episodes: the refit at step t re-decides the starts queued for the resets of the next
    # vec step, so episodes recorded from t + 2 n_envs on are the first the AVF could choose.
    chosen = ds.timestep >= synthetic.first_fit + 2 * N_ENVS
    assert np.all(ds.source[~chosen] == 0)  # before the first fit: P_X only
    # Each start is an independent Bernoulli(β) coin, so the count is Binomial(n, β): 4 standard
    # deviations (a two-sided miss has probability 6e-5).
    n = int(chosen.sum())
    assert n > 2000
    assert abs(ds.source[chosen].mean() - BETA) <= 4 * np.sqrt(BETA * (1 - BETA) / n)


def test_proposals_land_where_the_avf_and_the_truth_say_the_agent_fails(synthetic: SyntheticRun) -> None:
    ds = synthetic.dataset
    proposal, p_x = ds.source == 1, ds.source == 0
    # P_X starts stay uniform on the box: their share in the failure region is Binomial(n, REGION_MASS).
    n = int(p_x.sum())
    in_region_p_x = (_radius(ds.x[p_x]) < REGION).mean()
    assert abs(in_region_p_x - REGION_MASS) <= 4 * np.sqrt(REGION_MASS * (1 - REGION_MASS) / n)
    # With α = 1, floor 0.1 and an AVF close to f*, q puts ≈ 1 / (1 + 0.1) ≈ 0.9 of its mass in the
    # region (≈ 0.095 under P_X); half is a margin for a rough AVF fitted on a few hundred failures.
    assert (_radius(ds.x[proposal]) < REGION).mean() > 0.5
    avf = synthetic.callback.avf
    assert avf is not None
    assert avf.predict(ds.x[proposal]).mean() > 3 * avf.predict(ds.x[p_x]).mean()
    # And the agent really fails there more often.
    assert ds.failure[proposal].mean() > 3 * ds.failure[p_x].mean()


def test_the_dataset_and_the_run_directory_record_the_curriculum(synthetic: SyntheticRun) -> None:
    ds, callback = synthetic.dataset, synthetic.callback
    assert ds.meta["source_names"] == list(SOURCE_NAMES)
    assert ds.meta["curriculum"]["beta"] == BETA
    assert ds.meta["curriculum"]["theta"] == "final"
    assert ds.source.dtype == np.int8 and set(np.unique(ds.source)) == {0, 1}
    assert callback.episodes.tolist() == [int((ds.source == 0).sum()), int((ds.source == 1).sum())]
    assert callback.failures.tolist() == [int(ds.failure[ds.source == s].sum()) for s in (0, 1)]
    # Every refit saw every episode recorded before it: the shards were flushed first.
    for record in callback.refits:
        assert record.episodes == int((ds.timestep <= record.timestep).sum())
        assert record.wall_time_s > 0
    assert sum(r.fitted for r in callback.refits) == TOTAL // 1000
    loaded = AVF.load(synthetic.directory / "run" / "curriculum" / "avf")
    np.testing.assert_allclose(loaded.predict(ds.x[:50]), callback.avf.predict(ds.x[:50]), rtol=1e-6)  # type: ignore[union-attr]


def test_tensorboard_holds_the_curriculum_scalars_split_by_source(synthetic: SyntheticRun) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (event_file,) = (synthetic.directory / "tb").rglob("events.out.tfevents.*")
    events = EventAccumulator(str(event_file))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    names = ["beta", "active", "proposal_fraction", "failure_rate_p_x", "failure_rate_proposal", "refit_time_s",
             "avf_held_out_auc", "episodes_proposal", "failures_p_x"]  # fmt: skip
    assert {f"advgym/curriculum/{name}" for name in names} <= tags
    ds = synthetic.dataset
    for event in events.Scalars("advgym/curriculum/failures_p_x"):
        assert event.value == ds.failure[(ds.source == 0) & (ds.timestep <= event.step)].sum()


def test_beta_zero_is_plain_p_x_training(synthetic: SyntheticRun, tmp_path: Path) -> None:
    def train(callback: BaseCallback) -> BaseAlgorithm:
        model = _ppo(_synthetic_env())
        model.learn(2000, callback=callback)
        return model

    plain = train(AVFDataCallback(tmp_path / "plain"))
    curriculum = AVFCurriculumCallback(tmp_path / "beta0", beta=0.0, refit_every=500, min_failures=10, seed=0)
    hardened = train(curriculum)
    assert sum(r.fitted for r in curriculum.refits) >= 2  # the AVF was refitted, and changed nothing
    a, b = FailureDataset.load(tmp_path / "plain" / "dataset"), FailureDataset.load(tmp_path / "beta0" / "dataset")
    for name, value in a.arrays().items():
        np.testing.assert_array_equal(b.arrays()[name], value, err_msg=name)
    assert not b.source.any()
    for (name, p), (_, q) in zip(plain.policy.state_dict().items(), hardened.policy.state_dict().items(), strict=True):
        torch.testing.assert_close(q, p, rtol=0, atol=0, msg=name)


class StartSpy(gym.Wrapper):
    """Outermost wrapper noting, at every reset, whether a start was queued and which one."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.queued: np.ndarray | None = None
        self.starts: list[np.ndarray | None] = []

    def set_next_initial_condition(self, x: Any) -> None:
        self.queued = None if x is None else np.asarray(x, dtype=np.float64)
        self.env.get_wrapper_attr("set_next_initial_condition")(x)

    def reset(self, **kwargs: Any) -> Any:
        self.starts.append(self.queued)
        self.queued = None
        return self.env.reset(**kwargs)


class SpiedCartPole:
    def __init__(self, level: float) -> None:
        self.level = level

    def __call__(self) -> gym.Env:
        return StartSpy(Monitor(ExplorationNoise(gym.make("advgym/CartPole-v0", horizon=CARTPOLE_HORIZON), self.level)))


@pytest.mark.parametrize(
    ("algorithm", "n_envs", "kwargs", "theta"),
    [
        (PPO, 3, {"n_steps": 32, "batch_size": 96, "n_epochs": 1}, "final"),
        (
            DQN,
            2,
            {"learning_starts": 50, "buffer_size": 1000, "batch_size": 32, "exploration_fraction": 0.5},
            "current",
        ),
    ],
)
def test_each_recorded_source_is_the_start_the_episode_really_got(
    tmp_path: Path, algorithm: type[BaseAlgorithm], n_envs: int, kwargs: dict[str, Any], theta: str
) -> None:
    env = DummyVecEnv([SpiedCartPole(level) for level in np.linspace(0.0, 0.4, n_envs)])
    env.seed(0)
    model = algorithm("MlpPolicy", env, policy_kwargs=dict(TINY), seed=0, **kwargs)
    callback = AVFCurriculumCallback(
        tmp_path / "run", beta=0.6, refit_every=300, min_failures=5, theta=theta, pilot_samples=512, seed=1
    )
    model.learn(1500, callback=callback)
    ds = FailureDataset.load(tmp_path / "run" / "dataset")
    assert sum(r.fitted for r in callback.refits) >= 3
    assert ds.source.sum() > 10
    for i, starts in enumerate(env.get_attr("starts")):
        mine = ds.env_index == i
        # Reset k starts episode k (the first by learn() itself); the last start has not finished.
        assert len(starts) == mine.sum() + 1
        expected = np.array([s is not None for s in starts[:-1]])
        np.testing.assert_array_equal(ds.source[mine], expected)
        # The queued x reached the InitialConditionWrapper through Monitor and ExplorationNoise.
        np.testing.assert_array_equal(ds.x[mine][expected], np.stack([s for s in starts[:-1] if s is not None]))


class Interrupt(BaseCallback):
    def __init__(self, at: int) -> None:
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.at:
            raise KeyboardInterrupt
        return True


def test_an_interrupted_run_keeps_every_episode_up_to_the_last_refit(tmp_path: Path) -> None:
    # One-step episodes, 8 sub-envs: every step records 8 episodes, so the counts below are exact.
    callback = AVFCurriculumCallback(tmp_path / "run", beta=BETA, refit_every=512, min_failures=10, seed=0)
    model = _ppo(_synthetic_env())
    with pytest.raises(KeyboardInterrupt):
        model.learn(10_000, callback=CallbackList([callback, Interrupt(1304)]))
    last_refit = callback.refits[-1]
    assert last_refit.timestep == 1024
    on_disk = FailureDataset.load(tmp_path / "run" / "dataset")  # as the interrupt left it
    assert len(on_disk) >= last_refit.episodes == 1024
    callback.flush()  # what the data callback's atexit hook does at exit
    assert len(FailureDataset.load(tmp_path / "run" / "dataset")) == callback.data.episodes == 1304


def test_a_dataset_written_before_the_source_field_loads_as_p_x(synthetic: SyntheticRun, tmp_path: Path) -> None:
    old = synthetic.dataset.subset(slice(0, 20))
    old.save(tmp_path / "old")
    arrays = old.arrays()
    del arrays["source"]
    write_shard(tmp_path / "old" / "shard-000000.npz", arrays)
    loaded = FailureDataset.load(tmp_path / "old")
    assert loaded.source.dtype == np.int8 and not loaded.source.any()
    np.testing.assert_array_equal(loaded.x, old.x)


def test_bad_arguments_and_double_registration_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"beta .* must be in \[0, 1\], got 1.5"):
        AVFCurriculumCallback(tmp_path, beta=1.5)
    with pytest.raises(ValueError, match=r"theta must be one of \('current', 'final'\), got 'best'"):
        AVFCurriculumCallback(tmp_path, theta="best")
    with pytest.raises(ValueError, match="refit_every must be a positive integer, got 0"):
        AVFCurriculumCallback(tmp_path, refit_every=0)
    data = AVFDataCallback(tmp_path / "run")
    model = _ppo(_synthetic_env())
    with pytest.raises(ValueError, match="pass it to AVFCurriculumCallback only"):
        model.learn(256, callback=CallbackList([AVFCurriculumCallback(data), data]))


def test_subprocess_sub_envs_get_fresh_proposals(tmp_path: Path) -> None:
    # SubprocVecEnv pickles env_method's arguments: a generator passed as is would be copied, never
    # advanced, and every rejection-sampling batch would repeat the last one.
    env = make_training_env(SYNTHETIC, n_envs=2, seed=0, env_kwargs=SYNTHETIC_KWARGS, vec_env_cls=SubprocVecEnv)
    try:
        model = _ppo(env, batch_size=32)
        callback = AVFCurriculumCallback(
            tmp_path / "run", beta=BETA, refit_every=200, min_failures=5, proposals_per_draw=8, seed=0
        )
        model.learn(800, callback=callback)
    finally:
        env.close()
    ds = FailureDataset.load(tmp_path / "run" / "dataset")
    proposals = ds.x[ds.source == 1]
    assert len(proposals) > 50
    assert len(np.unique(proposals, axis=0)) == len(proposals)
