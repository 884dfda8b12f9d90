"""The rollout engine: exact (x, seed) episodes, ordered streaming, worker-count independence, clean shutdown."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from advgym.wrappers.synthetic import ConstantActionPolicy
from stable_baselines3 import PPO

import advgym
from advgym.engine.envs import EnvSpec, env_spec, get_initial_condition_wrapper, make_env
from advgym.engine.episode import EpisodeOutcome, episode_seeds, run_episode
from advgym.engine.rollout import RolloutEngine, run_episodes

ENV_ID = "advgym/CartPole-v0"


# Module-level so that worker processes can unpickle them.
def pd_policy(obs: np.ndarray) -> int:
    """A hand-written balancer: push toward the side the pole is falling to."""
    return int(obs[2] + 0.5 * obs[3] > 0)


class SeedRecordingPolicy:
    """pd_policy that writes one file per started episode, to count episodes run in the workers."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory

    def on_episode_start(self, seed: int) -> None:
        (self.directory / f"{seed}").touch()

    def __call__(self, obs: np.ndarray) -> int:
        return pd_policy(obs)


class ExitingPolicy:
    """Kills its worker process (as a segfault would) in the episode with seed 13."""

    def on_episode_start(self, seed: int) -> None:
        if seed == 13:
            os._exit(3)

    def __call__(self, obs: np.ndarray) -> int:
        return pd_policy(obs)


class StallingPolicy:
    """Hangs (as a stuck simulator would) in every episode with a seed of 3 or more."""

    def on_episode_start(self, seed: int) -> None:
        if seed >= 3:
            time.sleep(120)

    def __call__(self, obs: np.ndarray) -> int:
        return pd_policy(obs)


def cartpole_factory() -> gym.Env:
    return gym.make(ENV_ID)


@pytest.fixture(scope="session")
def ppo_zip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny real PPO, trained for 512 steps: it balances sometimes and fails often."""
    model = PPO(
        "MlpPolicy", gym.make(ENV_ID), n_steps=256, batch_size=128, n_epochs=4, seed=0, policy_kwargs=dict(net_arch=[8])
    )
    model.learn(512)
    path = tmp_path_factory.mktemp("ppo") / "ppo_cartpole.zip"
    model.save(path)
    return path


@pytest.fixture(scope="module")
def episodes() -> tuple[np.ndarray, np.ndarray]:
    # Uniform over the whole initial-condition space (not P_X, under which failures are rare), so
    # that episodes differ: some fail early, some late, some never.
    space = get_initial_condition_wrapper(make_env(ENV_ID)).initial_condition_space
    xs = np.random.default_rng(0).uniform(space.low, space.high, size=(24, 4))
    return xs, episode_seeds(0, len(xs))


def _key(outcomes: list[EpisodeOutcome]) -> list[tuple[int, bool, float, int]]:
    return [(o.index, o.failure, o.episode_return, o.length) for o in outcomes]


def test_episode_seeds_extend_and_depend_only_on_master_seed_and_index() -> None:
    seeds = episode_seeds(7, 100)
    assert seeds.dtype == np.int64 and seeds.shape == (100,) and (seeds >= 0).all()
    np.testing.assert_array_equal(episode_seeds(7, 10), seeds[:10])
    np.testing.assert_array_equal(episode_seeds(7, 20, start=80), seeds[80:])
    assert len(set(seeds.tolist())) == 100
    assert not np.array_equal(episode_seeds(8, 100), seeds)


def test_each_episode_starts_at_exactly_its_initial_condition_and_replays() -> None:
    env = make_env(ENV_ID)
    x = np.array([0.3, -0.2, 0.05, 0.1])
    first_obs: list[np.ndarray] = []

    def policy(obs: np.ndarray) -> int:
        if not first_obs:
            first_obs.append(np.array(obs))
        return pd_policy(obs)

    outcome = run_episode(policy, env, x, seed=123, index=4)
    np.testing.assert_array_equal(outcome.initial_condition, x)
    np.testing.assert_array_equal(first_obs[0], x.astype(np.float32))
    assert (outcome.index, outcome.seed) == (4, 123)
    assert run_episode(pd_policy, make_env(ENV_ID), x, seed=123, index=4) == outcome
    assert run_episode(pd_policy, make_env(ENV_ID), x + 1e-9, seed=123, index=4) != outcome


@pytest.mark.parametrize("kind", ["model", "zip", "callable"])
def test_outcomes_do_not_depend_on_worker_count(kind: str, ppo_zip: Path, episodes: tuple) -> None:
    xs, seeds = episodes
    policy = {"model": PPO.load(ppo_zip), "zip": ppo_zip, "callable": pd_policy}[kind]
    one = run_episodes(policy, ENV_ID, xs, seeds, workers=1, progress=False)
    two = run_episodes(policy, ENV_ID, xs, seeds, workers=2, progress=False, chunk_size=3)
    assert [o.index for o in two] == list(range(len(xs)))
    assert _key(one) == _key(two)
    for outcome, x, seed in zip(two, xs, seeds, strict=True):
        np.testing.assert_array_equal(outcome.initial_condition, x)
        assert outcome.seed == seed
    # Episodes of many different lengths, so the comparison means something.
    assert len({o.length for o in one}) >= 3


def test_zip_and_model_give_the_same_episodes(ppo_zip: Path, episodes: tuple) -> None:
    xs, seeds = episodes
    from_zip = run_episodes(ppo_zip, ENV_ID, xs[:10], seeds[:10], workers=1, progress=False)
    from_model = run_episodes(PPO.load(ppo_zip), ENV_ID, xs[:10], seeds[:10], workers=1, progress=False)
    assert _key(from_zip) == _key(from_model)


def test_stochastic_rollouts_are_reproducible_and_leave_global_rngs_alone(ppo_zip: Path, episodes: tuple) -> None:
    xs, seeds = episodes
    xs, seeds = xs[:12], seeds[:12]
    torch_state, np_state = torch.get_rng_state(), np.random.get_state()  # noqa: NPY002
    one = run_episodes(ppo_zip, ENV_ID, xs, seeds, workers=1, deterministic=False, progress=False)
    assert torch.equal(torch.get_rng_state(), torch_state)
    assert np.random.get_state()[1].tolist() == np_state[1].tolist()  # noqa: NPY002
    again = run_episodes(ppo_zip, ENV_ID, xs, seeds, workers=1, deterministic=False, progress=False)
    two = run_episodes(ppo_zip, ENV_ID, xs, seeds, workers=2, deterministic=False, progress=False)
    deterministic = run_episodes(ppo_zip, ENV_ID, xs, seeds, workers=1, progress=False)
    assert _key(one) == _key(again) == _key(two)
    assert _key(one) != _key(deterministic)


def test_early_break_stops_work_and_leaves_no_processes(tmp_path: Path) -> None:
    env = make_env(ENV_ID)
    xs = get_initial_condition_wrapper(env).sample_initial_conditions(2000, np.random.default_rng(1))
    seeds = np.arange(len(xs))
    policy = SeedRecordingPolicy(tmp_path)
    with RolloutEngine(policy, ENV_ID, workers=2, progress=False, chunk_size=2) as engine:
        seen = []
        for outcome in engine.run(xs, seeds):
            seen.append(outcome.index)
            if len(seen) == 5:
                break
        assert seen == [0, 1, 2, 3, 4]
        pids = engine.backend.worker_pids()  # type: ignore[attr-defined]
        assert len(pids) == 2
        # The engine is still usable after a break.
        assert [o.index for o in engine.run(xs[:3], seeds[:3])] == [0, 1, 2]
    started = len(list(tmp_path.iterdir()))
    # At most max_in_flight (2 per worker) chunks of 2 beyond what was consumed, per run.
    assert started <= 5 + 2 * 2 * 2 + 3
    for pid in pids:
        status = Path(f"/proc/{pid}/status")
        assert not status.exists() or "State:\tZ" not in status.read_text(), f"worker {pid} left behind"
        assert not status.exists(), f"worker {pid} still running after close()"


def test_close_kills_stuck_workers() -> None:
    xs = np.zeros((20, 4))
    engine = RolloutEngine(StallingPolicy(), ENV_ID, workers=2, progress=False, chunk_size=1)
    for outcome in engine.run(xs, np.arange(20)):
        if outcome.index == 2:
            break
    pids = engine.backend.worker_pids()  # type: ignore[attr-defined]
    start = time.monotonic()
    engine.backend.close(timeout=1.0)  # type: ignore[call-arg]
    assert time.monotonic() - start < 15
    assert pids and not any(Path(f"/proc/{pid}").exists() for pid in pids)


def test_worker_crash_is_a_runtime_error_not_a_hang() -> None:
    xs = np.zeros((20, 4))
    with pytest.raises(RuntimeError, match="worker process died"):
        run_episodes(ExitingPolicy(), ENV_ID, xs, np.arange(20), workers=2, progress=False)


def invalid_action_policy(obs: np.ndarray) -> int:
    return 7  # not a CartPole action: CartPole asserts action_space.contains(action)


@pytest.mark.parametrize("workers", [1, 2])
def test_exceptions_in_episodes_reach_the_caller(workers: int) -> None:
    with pytest.raises(AssertionError, match="invalid"):
        run_episodes(invalid_action_policy, ENV_ID, np.zeros((2, 4)), [0, 1], workers=workers, progress=False)


def test_env_as_id_factory_and_instance_give_the_same_episodes(episodes: tuple) -> None:
    xs, seeds = episodes
    results = [
        _key(run_episodes(pd_policy, env, xs[:8], seeds[:8], workers=workers, progress=False))
        for env, workers in [(ENV_ID, 1), (cartpole_factory, 2), (gym.make(ENV_ID), 2), (gym.make(ENV_ID), 1)]
    ]
    assert all(r == results[0] for r in results)


def test_bad_input_is_a_one_line_value_error() -> None:
    with pytest.raises(ValueError, match=r"unknown env id 'advgym/Nope-v0'; registered advgym ids: .*CartPole"):
        RolloutEngine(pd_policy, "advgym/Nope-v0", workers=1)
    with pytest.raises(ValueError, match="no InitialConditionWrapper"):  # a stock env no domain wraps
        RolloutEngine(pd_policy, "Pendulum-v1", workers=1)
    with RolloutEngine(pd_policy, ENV_ID, workers=1, progress=False) as engine:
        with pytest.raises(ValueError, match=r"shape \(3, 5\), expected \(n, 4\)"):
            list(engine.run(np.zeros((3, 5)), [0, 1, 2]))
        with pytest.raises(ValueError, match="one seed per initial condition"):
            list(engine.run(np.zeros((3, 4)), [0, 1]))
        with pytest.raises(ValueError, match="non-negative integers"):
            list(engine.run(np.zeros((2, 4)), [0, -1]))
        outside = np.zeros((3, 4))
        outside[2, 2] = 0.5
        with pytest.raises(ValueError, match=r"initial_conditions\[2\].*'pole_angle'"):
            list(engine.run(outside, [0, 1, 2]))
    with pytest.raises(ValueError, match="unknown backend 'dask'"):
        RolloutEngine(pd_policy, ENV_ID, backend="dask")
    with pytest.raises(ValueError, match="not picklable"):
        RolloutEngine(lambda obs: 0, ENV_ID, workers=2)
    with pytest.raises(ValueError, match="not picklable"):
        RolloutEngine(pd_policy, lambda: gym.make(ENV_ID), workers=2)


def test_missing_ray_is_a_one_line_import_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError, as without the extra
    with pytest.raises(ImportError, match=r"^backend='ray' needs Ray.*pip install 'advgym\[ray\]'") as error:
        RolloutEngine(pd_policy, ENV_ID, workers=2, progress=False, backend="ray")
    assert "\n" not in str(error.value)


def test_backends_sit_below_the_engine() -> None:
    # The engine (advgym.engine.rollout) imports its backends; a backend imports only what runs an episode.
    code = (
        "import sys, advgym.engine.episode, advgym.engine.ray_backend;"
        " print(sorted(m for m in sys.modules if 'rollout' in m))"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "[]", run.stderr


# -- scripts as users write them: workers re-run the main script, so it needs the guard -------------
SCRIPT = """\
import json
from advgym.engine.rollout import RolloutEngine
from advgym.engine.episode import episode_seeds
from advgym.wrappers.synthetic import ConstantActionPolicy

xs = [[0.5, 0.5], [0.5 + 0.0165, 0.5], [0.1, 0.1]] * 4  # f* = 1, 1/2, 0: failures that depend on the seed
with RolloutEngine(ConstantActionPolicy(0), "advgym/Synthetic-v0", workers=2, progress=False) as engine:
    failures = [o.failure for o in engine.run(xs, episode_seeds(0, len(xs)))]
print(json.dumps({"workers": engine.workers, "failures": failures}))
"""


def guarded(script: str) -> str:
    head, body = script.split("\n\n", 1)
    return head + '\n\nif __name__ == "__main__":\n' + "".join(f"    {line}\n" for line in body.splitlines())


@pytest.mark.parametrize(
    ("how", "workers", "warning"),
    [
        ("guarded stdin", 1, "(<stdin>) is not a file"),
        ("guarded file", 2, None),
        ("guarded module", 2, None),
    ],
)
def test_scripts_run_as_written(how: str, workers: int, warning: str | None, tmp_path: Path) -> None:
    source = guarded(SCRIPT)
    script = tmp_path / "evaluate.py"
    script.write_text(source)
    command = {"guarded stdin": [sys.executable, "-"], "guarded file": [sys.executable, str(script)],
               "guarded module": [sys.executable, "-m", "evaluate"]}[how]  # fmt: skip
    run = subprocess.run(command, input=source if how.endswith("stdin") else None, capture_output=True, text=True,
                         cwd=tmp_path, timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr
    xs = [[0.5, 0.5], [0.5 + 0.0165, 0.5], [0.1, 0.1]] * 4
    expected = run_episodes(ConstantActionPolicy(0), "advgym/Synthetic-v0", xs, episode_seeds(0, 12), workers=1,
                            progress=False)  # fmt: skip
    assert json.loads(run.stdout) == {"workers": workers, "failures": [o.failure for o in expected]}
    lines = run.stderr.splitlines()
    if warning is None:
        assert lines == []
        return
    # One warning, at the script's line that started the engine (the first frame outside advgym).
    assert len(lines) == 1, run.stderr
    line = 1 + next(i for i, text in enumerate(source.splitlines()) if "with RolloutEngine(" in text)
    assert lines[0].startswith(f"<stdin>:{line}: RuntimeWarning: advgym runs the episodes in this process, not in 2")
    assert warning in lines[0] and "to use workers (workers=1 silences this)" in lines[0]


def test_a_script_that_evaluates_outside_the_guard_is_stopped_in_its_workers(tmp_path: Path) -> None:
    """Each worker runs the main script again: one line from each worker, before any episode; the run fails."""
    script = tmp_path / "evaluate.py"
    script.write_text(SCRIPT)
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert run.returncode != 0 and run.stdout == ""
    mine = [line for line in run.stderr.splitlines() if line.startswith("advgym: a worker process")]
    assert mine and all('outside `if __name__ == "__main__":`; put the script\'s code under it' in m for m in mine)
    assert "WorkerError: a rollout worker process died" in run.stderr
    assert "bootstrapping phase" not in run.stderr  # refused before Python's own check, which is a page long


def test_lambda_policy_and_factory_work_in_process() -> None:
    outcomes = run_episodes(lambda obs: pd_policy(obs), lambda: gym.make(ENV_ID), np.zeros((2, 4)), [0, 1], workers=1)
    assert [o.length for o in outcomes] == [200, 200]  # the balancer holds the upright start


def test_progress_bar_shows_episodes_and_failures(capsys: pytest.CaptureFixture[str]) -> None:
    xs = np.zeros((4, 4))
    xs[1] = [0.0, 0.6, 0.06, 0.6]  # moving and falling right: the balancer cannot recover it
    outcomes = run_episodes(pd_policy, ENV_ID, xs, [0, 1, 2, 3], workers=1, progress=True)
    assert [o.failure for o in outcomes] == [False, True, False, False]
    err = capsys.readouterr().err
    assert "4/4" in err and "failures=1" in err


def test_a_phase_that_stops_before_its_budget_ends_full_with_the_budget_beside(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A search that found its failure at episode 7 of 500 ended its bar at "7/500 ... failures=0": the counts
    # were refreshed at most every 0.5 s, and the bar looked cut off.
    from advgym.engine.episode_log import CachedEngine, EpisodeLog

    xs = np.zeros((2, 4))
    xs[1] = [0.0, 0.6, 0.06, 0.6]  # the balancer cannot recover it
    with RolloutEngine(pd_policy, ENV_ID, workers=1) as engine, EpisodeLog(tmp_path / "episodes.jsonl") as log:
        cached = CachedEngine(engine, log, "pd", progress=True)
        with cached.phase("search/pd", 500):
            assert [o.failure for o in cached.run(xs, [0, 1])] == [False, True]
    last = capsys.readouterr().err.split("\r")[-1]
    assert "2/2" in last and "failures=1" in last and "budget=500" in last


def test_outcome_round_trips_through_json() -> None:
    outcome = run_episode(pd_policy, make_env(ENV_ID), [0.1, 0.0, 0.02, 0.0], seed=5)
    restored = EpisodeOutcome.from_dict(json.loads(json.dumps(outcome.to_dict())))
    assert restored == outcome and restored.seed == 5


def test_env_spec_rebuilds_the_env() -> None:
    assert env_spec(ENV_ID) == EnvSpec(env_id=ENV_ID)
    rebuilt = env_spec(gym.make(ENV_ID, horizon=50)).make()
    assert get_initial_condition_wrapper(rebuilt).config()["horizon"] == 50
    assert isinstance(
        get_initial_condition_wrapper(env_spec(cartpole_factory).make()), advgym.wrappers.InitialConditionWrapper
    )
