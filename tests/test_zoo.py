"""rl-zoo3 run folders, complete: one way to build the policy (vecnormalize.pkl on every path), env_kwargs, --env."""

from __future__ import annotations

import csv
import json
import pickle
import shlex
from collections import OrderedDict
from pathlib import Path
from typing import Any

import highway_env  # noqa: F401  (rl-zoo3's --gym-packages highway_env: registers highway-env's ids)
import numpy as np
import pytest
import yaml
from advgym.wrappers import WRAPPED_ENVS
from zoo_runs import train_zoo_run

from advgym.cli import main, replay_main
from advgym.data.rundir import resolve_inputs
from advgym.data.zoo import build_policy_for, find_zoo_run
from advgym.engine.envs import env_spec, get_initial_condition_wrapper
from advgym.engine.replay import replay_episode

CARTPOLE = "advgym/CartPole-v0"


@pytest.fixture(scope="module")
def normalized_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real PPO trained for 2,048 steps on CartPole-v1 with VecNormalize, in rl-zoo3's folder layout."""
    return train_zoo_run(tmp_path_factory.mktemp("zoo"), "ppo", "CartPole-v1", n_timesteps=2048, normalize=True)


def test_a_normalized_zoo_run_failure_replays_as_a_failure(
    normalized_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # fmt: skip
    out = tmp_path / "out"
    args = ["--policy", str(normalized_run), "--mode", "search", "--episodes", "40", "--continuation-episodes", "50",
            "--workers", "1", "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["inputs"]["zoo"]["vecnormalize"] == str((normalized_run.parent / "CartPole-v1" /
                                                           "vecnormalize.pkl").resolve())  # fmt: skip
    with open(out / "failures.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert rows, "the evaluation met no failure to replay"
    # The GIFs run the policy as the evaluation did: each shows its failure again.
    assert report["videos"]["videos"] and all(v["failed_again"] for v in report["videos"]["videos"])
    capsys.readouterr()
    assert replay_main(["--failures", str(out / "failures.csv"), "--row", "1"]) == 0  # failed again, as recorded
    assert "failed again" in capsys.readouterr().out
    assert replay_main(shlex.split(rows[0]["command"])[1:]) == 0  # the row's own command
    # Every row replays as met (length and all); the bare zip, without the statistics, does not: the test
    # would catch a path that forgot vecnormalize.pkl.
    env_config = json.loads(rows[0]["env_config"])
    built = build_policy_for(normalized_run, CARTPOLE, env_config)
    differ = 0
    for row in rows:
        x, seed = [float(v) for v in row["initial_condition"].split(",")], int(row["seed"])
        again = replay_episode(built, CARTPOLE, x, seed, env_config)
        assert again.failure and again.length == int(row["length"])
        bare = replay_episode(normalized_run, CARTPOLE, x, seed, env_config)
        differ += int(bare.length != again.length or not bare.failure)
    assert differ > 0


def _rewrite_args(model: Path, **changes: object) -> Path:
    stats = find_zoo_run(model)
    assert stats is not None
    path = stats.stats_dir / "args.yml"
    args = dict(yaml.load(path.read_text(), Loader=yaml.UnsafeLoader))  # our own test file
    args.update(changes)
    path.write_text(yaml.dump(OrderedDict(sorted(args.items()))))
    return path


def test_zoo_env_kwargs_define_the_env_and_bad_ones_are_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # fmt: skip
    # rl-zoo3 trained on the advgym domain itself (--gym-packages advgym --env-kwargs horizon:50).
    model = train_zoo_run(tmp_path, "ppo", CARTPOLE, n_timesteps=128, env_kwargs={"horizon": 50})
    assert model.name == "advgym-CartPole-v0.zip"
    inputs = resolve_inputs(model)
    assert inputs.env_id == CARTPOLE and inputs.env_config == {"horizon": 50}
    assert resolve_inputs(model, env_config={"horizon": 70}).env_config == {"horizon": 70}  # --env-config wins
    for bad, named in (({"horizon": "abc"}, "horizon"), ({"no_such_option": 1}, "no_such_option")):
        args_file = _rewrite_args(model, env_kwargs=bad)
        code = main(["--policy", str(model), "--no-progress", "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and str(args_file) in err[0] and named in err[0], err
        assert not (tmp_path / "out").exists() or not (tmp_path / "out" / "report.json").exists()


def test_env_naming_the_domain_works_with_a_zoo_folder_and_worker_processes(
    normalized_run: Path, tmp_path: Path
) -> None:  # fmt: skip
    out = tmp_path / "out"
    args = ["--policy", str(normalized_run), "--env", CARTPOLE, "--mode", "estimate", "--episodes", "20",
            "--continuation-episodes", "40", "--workers", "2", "--no-progress", "--no-video",
            "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["inputs"]["env_id"] == CARTPOLE and report["inputs"]["zoo"]["env_id"] == "CartPole-v1"


def _zoo_env_of(tmp_path: Path, env_id: str) -> Any:
    """The env evaluation builds for a PPO zoo folder of ``env_id`` (untrained: its spaces are what matter)."""
    from advgym.evaluation.pipeline import _make_env

    return _make_env(resolve_inputs(train_zoo_run(tmp_path, "ppo", env_id, n_timesteps=0)))


@pytest.mark.parametrize("env_id", sorted(WRAPPED_ENVS))
def test_every_mapped_id_from_a_zoo_folder_is_rebuilt_in_workers_by_id(tmp_path: Path, env_id: str) -> None:
    """Worker processes rebuild the env from its id and kwargs, never a pickled instance (which may not pickle)."""
    env = _zoo_env_of(tmp_path, env_id)
    env.unwrapped.not_picklable = lambda: None  # whatever an instance holds, the recipe is what workers get
    spec = env_spec(env)
    assert spec.factory is None and spec.env_id == env.spec.id and spec.kwargs == env.spec.kwargs
    rebuilt = pickle.loads(pickle.dumps(spec)).make()
    assert rebuilt.spec == env.spec
    x = get_initial_condition_wrapper(env).sample_initial_conditions(1, np.random.default_rng(0))[0]
    first, again = (e.reset(seed=3, options={"initial_condition": x})[0] for e in (env, rebuilt))
    np.testing.assert_array_equal(first, again)


def test_a_cartpole_v1_zoo_folder_evaluates_with_the_default_workers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # fmt: skip
    """rl-zoo3's CartPole-v1 folder as a user has it: the default worker count, an AVF fitted on continuation data."""
    model = train_zoo_run(tmp_path, "ppo", "CartPole-v1", n_timesteps=2048)
    out = tmp_path / "out"
    args = ["--policy", str(model), "--mode", "estimate", "--episodes", "40", "--continuation-episodes", "60",
            "--workers", "2", "--no-progress", "--no-video", "--out", str(out)]  # fmt: skip
    assert main(args) == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["settings"]["workers"] == 2 and report["inputs"]["zoo"]["env_id"] == "CartPole-v1"


@pytest.mark.slow
@pytest.mark.parametrize("env_id", sorted(WRAPPED_ENVS))
def test_every_mapped_id_zoo_folder_evaluates_with_two_workers(
    tmp_path: Path, env_id: str, capsys: pytest.CaptureFixture[str]
) -> None:  # fmt: skip
    model = train_zoo_run(tmp_path, "ppo", env_id, n_timesteps=0)
    out = tmp_path / "out"
    args = ["--policy", str(model), "--mode", "estimate", "--episodes", "6", "--continuation-episodes", "12",
            "--workers", "2", "--no-progress", "--no-video", "--out", str(out)]  # fmt: skip
    assert main(args) == 0, capsys.readouterr().err
    assert json.loads((out / "report.json").read_text())["avf"]["cost"]["total_episodes"] > 0


def unsendable_cartpole() -> Any:
    """A CartPole domain holding state that does not pickle, registered under an id that is not advgym's."""
    from advgym.wrappers.cartpole import CartPoleScenario

    env = CartPoleScenario()
    env.unwrapped.not_picklable = lambda: None
    return env


def test_an_env_workers_cannot_rebuild_is_refused_before_the_continuation_episodes(tmp_path: Path) -> None:
    import gymnasium as gym

    from advgym.evaluation.pipeline import evaluate
    from advgym.evaluation.settings import EvaluationSettings

    if "UnsendableCartPole-v0" not in gym.registry:
        gym.register("UnsendableCartPole-v0", entry_point=unsendable_cartpole)
    model = train_zoo_run(tmp_path, "ppo", "CartPole-v1", n_timesteps=0)
    inputs = resolve_inputs(model, env="UnsendableCartPole-v0")
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="cannot be sent to worker processes"):
        evaluate(inputs, out, EvaluationSettings(mode="estimate", workers=2), progress=False)
    assert not (out / "continuation").exists() and not (out / "episodes.jsonl").exists()
