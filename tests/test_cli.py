"""advgym-evaluate and advgym-replay end to end on a tiny real CartPole run: files, numbers, resume, bad input."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from advgym.wrappers.synthetic import SyntheticScenario
from conftest import default_sigint
from stable_baselines3 import PPO

import advgym
from advgym import AVF, AVFDataCallback, AVFTrainer, FailureDataset, make_training_env
from advgym.cli import main, replay_main

ENV_ID = "advgym/CartPole-v0"
EPISODES = 24  # per method; small, because each CartPole episode costs up to 200 policy calls


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real training run directory: PPO on CartPole for 10k steps with the callback (≈ 20 s)."""
    torch.set_num_threads(1)
    run = tmp_path_factory.mktemp("cartpole-run")
    env = make_training_env(ENV_ID, n_envs=8, noise_levels=[0.4 * i / 7 for i in range(8)], seed=0)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=256, n_epochs=10, gamma=0.98, learning_rate=1e-3,
                seed=0, device="cpu", policy_kwargs={"net_arch": [32, 32]})  # fmt: skip
    callback = AVFDataCallback(run, checkpoint_freq=5000)
    model.learn(10_000, callback=callback)
    model.save(run / "model.zip")
    assert callback.failures > 0 and callback.failures < callback.episodes
    return run


def base_args(run_dir: Path, out: Path) -> list[str]:
    return ["--policy", str(run_dir / "model.zip"), "--episodes", str(EPISODES), "--workers", "1",
            "--compare", "--seed", "3", "--no-progress", "--out", str(out)]  # fmt: skip


@pytest.fixture(scope="session")
def evaluation(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str], str]:
    """One uninterrupted default-mode evaluation (fits the AVF and caches it in the run directory)."""
    out = tmp_path_factory.mktemp("eval") / "out"
    args = base_args(run_dir, out)
    code = main(args)
    assert code == 0
    return out, args, ""


def numbers(report: dict) -> dict:
    """The results of a report without what legitimately differs between runs (times, paths, provenance)."""
    search = {name: {k: v for k, v in s.items() if k != "wall_time_s"} for name, s in report["search"].items()}
    return {"search": search, "estimates": report["estimates"], "seed": report["seed"], "settings": report["settings"]}


def test_end_to_end_files_and_numbers(evaluation: tuple[Path, list[str], str], run_dir: Path) -> None:
    out, _, _ = evaluation
    for name in ("report.json", "report.md", "failures.csv", "episodes.jsonl", "estimate.png", "avf_scores.png"):
        assert (out / name).is_file(), name
    for png in ("estimate.png", "avf_scores.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "avf" / "avf.json").is_file()
    report = json.loads((out / "report.json").read_text())
    for key in (
        "command",
        "seed",
        "versions",
        "inputs",
        "settings",
        "avf",
        "search",
        "estimates",
        "timings",
        "failures",
    ):
        assert key in report, key
    assert report["seed"] == 3 and report["versions"]["advgym"] == advgym.__version__
    assert report["inputs"]["env_id"] == ENV_ID and report["inputs"]["algorithm"] == "PPO"
    assert report["inputs"]["env_config"] == {"horizon": 200, "hard_fraction": 0.05}  # read from dataset/meta.json
    assert report["avf"]["source"] == "fitted" and Path(report["avf"]["path"]).parent == run_dir / "avf-cache"
    assert report["avf"]["fit_report"]["n_train"] > 0
    assert set(report["search"]) == {"avf", "prioritized_replay", "vmc"}
    assert set(report["estimates"]) == {"avf", "vmc"}
    for est in report["estimates"].values():
        assert 0.0 <= est["ci_low"] <= est["p"] <= est["ci_high"] <= 1.0
        assert 0.0 < est["certified_high"] <= 1.0
        assert est["episodes"] == EPISODES
        running = est["running"]
        assert running["episodes"][-1] == EPISODES
        assert running["p"][-1] == pytest.approx(est["p"]) and running["ci_high"][-1] == pytest.approx(est["ci_high"])
    for search in report["search"].values():  # CartPole may or may not fail in 24 episodes; see the synthetic test
        first = search["episodes_to_first_failure"]
        assert (1 <= first <= EPISODES) if search["found"] else first is None
    # Every logged episode is one line; the phases account for all of them.
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert (
        len(lines) == report["episodes"]["run"] == sum(p["episodes"] for p in report["episodes"]["per_phase"].values())
    )
    md = (out / "report.md").read_text()
    assert "| avf |" in md and "Risk estimation" in md and "seed 3" in md
    assert "certified 95% bound" in md and "avf: the 95% CI assumes the AVF covers the failure regions" in md


# Synthetic-v0 with both actions scaled 1: any agent fails with probability f*(x) at x, so with a disc
# of radius 0.2 its failure probability is exactly p = SyntheticScenario(**SYNTHETIC).true_failure_probability()
# ≈ 0.126, whatever it learned. Episodes are one step: a search budget of 200 costs nothing.
SYNTHETIC = {"radius": 0.2, "width": 0.005, "action_scales": [1.0, 1.0]}


@pytest.fixture(scope="session")
def synthetic_run(synthetic_run_factory: Callable[[dict[str, Any]], Path]) -> Path:
    """A run directory on Synthetic-v0: PPO with the callback for 2048 one-step episodes, and a fitted AVF (≈ 5 s)."""
    return synthetic_run_factory(SYNTHETIC)


def test_every_adversary_finds_a_failure_where_one_is_certain(synthetic_run: Path, tmp_path: Path) -> None:
    budget = 200
    out = tmp_path / "out"
    args = ["--policy", str(synthetic_run / "model.zip"), "--avf", str(synthetic_run / "avf"), "--mode", "search",
            "--episodes", str(budget), "--compare", "--workers", "1", "--seed", "0", "--no-progress",
            "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["inputs"]["env_config"] == {**SYNTHETIC, "center": [0.5, 0.5], "dim": 2}
    truth = SyntheticScenario(**SYNTHETIC)
    p = truth.true_failure_probability()
    # Why each must find one within the budget: VMC misses with probability (1 - p)^200 < 1e-11; prioritized
    # replay first replays the training failures (291 of them, nearly all from x where f* ≈ 1); the AVF
    # adversary runs the AVF's argmax of 1000 draws from P_X, where f* is near 1 for this AVF:
    xs = np.random.default_rng(1).random((100, 1000, 2))
    best = xs[np.arange(100), AVF.load(synthetic_run / "avf").predict(xs.reshape(-1, 2)).reshape(100, 1000).argmax(1)]
    assert (1 - p) ** budget < 1e-11 and truth.failure_probability(best).mean() > 0.9
    assert set(report["search"]) == {"avf", "prioritized_replay", "vmc"}
    for name, search in report["search"].items():
        assert search["found"], name
        assert 1 <= search["episodes_to_first_failure"] <= budget
        x, seed = search["initial_condition"], search["seed"]
        replay = ["--policy", str(synthetic_run / "model.zip"), "--seed", str(seed),
                  "--initial-condition=" + ",".join(map(repr, x))]  # fmt: skip
        assert replay_main(replay) == 0, name  # the reported failure fails again


@pytest.mark.parametrize(
    ("compare", "searches"),
    [
        ([], {"avf"}),
        (["--compare", "prioritized-replay"], {"avf", "prioritized_replay"}),
        (["--compare-vmc"], {"avf", "vmc"}),
    ],
)
def test_baselines_run_only_when_asked(
    synthetic_run: Path, tmp_path: Path, compare: list[str], searches: set[str]
) -> None:  # fmt: skip
    out = tmp_path / "out"
    args = ["--policy", str(synthetic_run / "model.zip"), "--avf", str(synthetic_run / "avf"), "--mode", "search",
            "--episodes", "20", "--workers", "1", "--seed", "0", "--no-progress", "--no-video", "--out", str(out),
            *compare]  # fmt: skip
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert set(report["search"]) == searches
    assert report["settings"]["compare_replay"] == ("prioritized_replay" in searches)
    assert report["settings"]["compare_vmc"] == ("vmc" in searches)
    hint = "baselines not run: --compare runs prioritized replay"
    assert (hint in (out / "report.md").read_text()) == (searches == {"avf"})


def test_an_unknown_baseline_is_one_line_and_exit_2(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["--policy", str(run_dir / "model.zip"), "--compare", "vmc,replay"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "unknown baseline replay" in err and "prioritized-replay" in err


def test_building_the_parser_loads_no_heavy_module() -> None:
    # --help must answer at once: the parser's defaults are literals (advgym.common.defaults), so building it
    # imports neither torch, scipy nor the evaluation code. (Its wall time: benchmarks/bench_cli.py.)
    heavy = ("torch", "scipy", "stable_baselines3", "sklearn", "matplotlib", "advgym.evaluation", "advgym.estimation")
    code = ("import sys; from advgym.cli import evaluate_parser; evaluate_parser().format_help(); "
            f"print(' '.join(m for m in {heavy!r} if m in sys.modules))")  # fmt: skip
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert run.stdout.split() == []


def test_the_parser_defaults_are_the_evaluation_defaults() -> None:
    from advgym.common import defaults
    from advgym.data import continuation
    from advgym.estimation import AdaptiveAVFEstimator, AVFEstimator, CrossEntropyEstimator, SplittingEstimator
    from advgym.evaluation.settings import ESTIMATORS, EvaluationSettings

    assert ESTIMATORS is defaults.ESTIMATORS
    assert (ESTIMATORS["avf"], ESTIMATORS["adaptive"]) == (AVFEstimator.name, AdaptiveAVFEstimator.name)
    assert (ESTIMATORS["cem"], ESTIMATORS["ams"]) == (CrossEntropyEstimator.name, SplittingEstimator.name)
    assert continuation.DEFAULT_CONTINUATION_EPISODES == EvaluationSettings().continuation_episodes
    assert (EvaluationSettings().compare_vmc, EvaluationSettings().compare_replay) == (False, False)


def test_found_failure_replays_as_a_failure(evaluation: tuple[Path, list[str], str], tmp_path: Path) -> None:
    out, _, _ = evaluation
    with open(out / "failures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    logged_failures = {(tuple(e["initial_condition"]), e["seed"]) for e in map(json.loads, open(out / "episodes.jsonl"))
                       if e["failure"]}  # fmt: skip
    assert len(rows) == len(logged_failures) > 0
    # The exact command in the file, run as written (minus the program name), fails again.
    command = shlex.split(rows[0]["command"])
    assert command[0] == "advgym-replay"
    assert replay_main(command[1:]) == 0
    # ... and by row, recording a video of it.
    video = tmp_path / "failure.gif"
    assert replay_main(["--failures", str(out / "failures.csv"), "--row", rows[-1]["row"], "--video", str(video)]) == 0
    assert video.read_bytes()[:3] == b"GIF"


def test_replay_of_a_success_exits_1(evaluation: tuple[Path, list[str], str], run_dir: Path) -> None:
    out, _, _ = evaluation
    success = next(e for e in map(json.loads, open(out / "episodes.jsonl")) if not e["failure"])
    x = ",".join(repr(v) for v in success["initial_condition"])
    args = ["--policy", str(run_dir / "model.zip"), "--seed", str(success["seed"]), f"--initial-condition={x}"]
    assert replay_main(args) == 1  # the env id and config come from the run directory


def test_interrupted_evaluation_resumes_to_the_same_result(
    evaluation: tuple[Path, list[str], str], run_dir: Path, tmp_path: Path,
    ctrl_c_after: Callable[[int], contextlib.AbstractContextManager[None]], capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    full_out, full_args, _ = evaluation
    out = tmp_path / "resumed"
    out.mkdir()
    # A previous run was killed while writing: all but the last 8 episodes logged, the next one half-written.
    lines = (full_out / "episodes.jsonl").read_text().splitlines(keepends=True)
    (out / "episodes.jsonl").write_text("".join(lines[:-8]) + lines[-8][: len(lines[-8]) // 2])
    args = [a if a != str(full_out) else str(out) for a in full_args]
    # This run is interrupted (Ctrl-C) after logging 3 more episodes.
    capsys.readouterr()
    with ctrl_c_after(3):
        assert main(args) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and str(out / "episodes.jsonl") in err and "--out" in err
    assert len((out / "episodes.jsonl").read_text().splitlines()) == len(lines) - 8 + 3
    # The same command again finishes the rest and reports exactly what the uninterrupted run did.
    assert main(args) == 0
    resumed = json.loads((out / "report.json").read_text())
    full = json.loads((full_out / "report.json").read_text())
    assert numbers(resumed) == numbers(full)
    assert resumed["episodes"]["resumed_from_log"] == len(lines) - 8 + 3 and resumed["episodes"]["run"] == 5
    assert resumed["avf"]["source"] == "resumed"
    assert (out / "failures.csv").read_text() == (full_out / "failures.csv").read_text()


def error_line(capsys: pytest.CaptureFixture[str], code: int) -> str:
    captured = capsys.readouterr()
    assert code == 2, captured
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("advgym-evaluate: error: "), captured.err
    assert "Traceback" not in captured.err
    return lines[0]


def test_bad_input_is_one_line_and_exit_2(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # fmt: skip
    model = str(run_dir / "model.zip")
    out = ["--out", str(tmp_path / "out"), "--no-progress", "--workers", "1"]
    assert "does not exist" in error_line(capsys, main(["--policy", str(tmp_path / "missing.zip"), *out]))
    not_a_zip = tmp_path / "notes.zip"
    not_a_zip.write_text("hello")
    assert "isn't a zip file" in error_line(capsys, main(["--policy", str(not_a_zip), "--env", ENV_ID, *out]))
    other_zip = tmp_path / "other.zip"
    with zipfile.ZipFile(other_zip, "w") as z:
        z.writestr("readme.txt", "not a model")
    assert "not a Stable-Baselines3 model" in error_line(
        capsys, main(["--policy", str(other_zip), "--env", ENV_ID, *out])
    )
    assert "unknown env id" in error_line(capsys, main(["--policy", model, "--env", "advgym/Nope-v0", *out]))
    # A policy trained on CartPole evaluated on an env with other spaces (a lone zip: no run directory).
    lone = tmp_path / "lone" / "model.zip"
    lone.parent.mkdir()
    shutil.copy(model, lone)
    line = error_line(capsys, main(["--policy", str(lone), "--env", "advgym/Synthetic-v0", *out]))
    assert "observation space" in line
    assert "--env" in error_line(capsys, main(["--policy", str(lone), *out]))  # no run dir: the env is unknown
    # Data and an AVF from another env.
    synthetic = FailureDataset(
        x=np.random.default_rng(0).random((40, 2)), theta=np.zeros((40, 2)), failure=np.arange(40) % 4 == 0,
        meta={"env_id": "advgym/Synthetic-v0", "env_config": {}, "initial_condition_names": ["x0", "x1"],
              "theta_names": ["progress", "noise"], "versions": {}, "total_timesteps": 1},
    )  # fmt: skip
    synthetic.save(tmp_path / "synthetic-data")
    line = error_line(
        capsys, main(["--policy", model, "--env", ENV_ID, "--data", str(tmp_path / "synthetic-data"), *out])
    )
    assert "advgym/Synthetic-v0" in line
    AVFTrainer("mlp", max_steps=20, eval_every=10, seed=0).fit(synthetic).save(tmp_path / "synthetic-avf")
    line = error_line(capsys, main(["--policy", model, "--avf", str(tmp_path / "synthetic-avf"), *out]))
    assert "AVF" in line and "x0" in line
    # Non-positive budgets and other bad numbers.
    for bad in (["--episodes", "0"], ["--episodes", "-5"], ["--alpha", "0"], ["--seed", "-1"], ["--workers", "0"]):
        assert bad[0] in error_line(capsys, main(["--policy", model, *out, *bad]))  # the last value given counts
    assert not (tmp_path / "out").exists()  # nothing was written for bad input


@pytest.mark.parametrize(
    ("option", "text", "setting", "value"),
    [("--alpha", "inf", "alpha", float("inf")), ("--alpha", "-0.5", "alpha", -0.5), ("--episodes", "0", "episodes", 0),
     ("--seed", "-1", "seed", -1), ("--workers", "0", "workers", 0),
     ("--continuation-episodes", "1", "continuation_episodes", 1)],
)  # fmt: skip
def test_a_bad_number_is_checked_once_and_the_cli_says_the_librarys_message_in_flags(
    option: str, text: str, setting: str, value: float, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from advgym.cli import flag
    from advgym.common.errors import SettingError
    from advgym.evaluation.settings import EvaluationSettings

    with pytest.raises(SettingError) as library:
        EvaluationSettings(**{setting: value})
    if setting == "alpha":  # the estimators' own check is the same one
        with pytest.raises(SettingError) as estimator:
            advgym.AVFEstimator(None, alpha=value)
        assert str(estimator.value) == str(library.value)
    # Refused before the inputs are read (the policy does not exist), in the library's words with flags.
    line = error_line(capsys, main(["--policy", str(tmp_path / "missing.zip"), option, text]))
    assert line == f"advgym-evaluate: error: {library.value.render(flag)} (see advgym-evaluate --help)"


def test_replay_bad_input(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = replay_main(["--policy", str(run_dir / "model.zip"), "--seed", "0", "--initial-condition=9,0,0,0"])
    captured = capsys.readouterr()
    assert code == 2 and captured.err.count("\n") == 1 and "cart_position" in captured.err


def test_help_documents_every_option_with_its_default(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for option in ("--policy", "--env", "--data", "--avf", "--arch", "--mode", "--episodes", "--alpha", "--workers",
                   "--seed", "--deterministic", "--stochastic", "--out", "--compare", "--compare-vmc", "--device",
                   "--backend", "--ray-address", "--no-progress"):  # fmt: skip
        assert option in text, option
    assert text.count("default") >= 12


@pytest.mark.slow
def test_killed_subprocess_resumes_to_the_same_result(
    evaluation: tuple[Path, list[str], str], tmp_path: Path
) -> None:  # fmt: skip
    """A real advgym-evaluate process, Ctrl-C'd (SIGINT) once some episodes are logged, then run again."""
    full_out, full_args, _ = evaluation
    out = tmp_path / "killed"
    args = [a if a != str(full_out) else str(out) for a in full_args]
    command = [sys.executable, "-c", "import sys; from advgym.cli import main; sys.exit(main(sys.argv[1:]))", *args]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=default_sigint)  # fmt: skip
    log = out / "episodes.jsonl"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and (not log.is_file() or len(log.read_text().splitlines()) < 10):
        time.sleep(0.5)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err
    assert "run the same command again" in err.lower()
    assert subprocess.run(command, capture_output=True, text=True, env=dict(os.environ)).returncode == 0
    resumed = json.loads((out / "report.json").read_text())
    assert resumed["episodes"]["resumed_from_log"] >= 10
    assert numbers(resumed) == numbers(json.loads((full_out / "report.json").read_text()))


def test_select_ranks_the_run_checkpoints(
    run_dir: Path, evaluation: tuple[Path, list[str], str], tmp_path: Path
) -> None:
    out = tmp_path / "select"
    args = ["--policy", str(run_dir / "model.zip"), "--mode", "select", "--episodes", "8", "--workers", "1",
            "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    index = json.loads((run_dir / "checkpoints" / "index.json").read_text())
    ranking = report["selection"]
    assert len(ranking) == len(index) + 1  # the checkpoints and model.zip, which the index does not list
    assert sorted(r["rank"] for r in ranking) == list(range(1, len(ranking) + 1))
    # Ranked by the certified upper bound on p (selection.rank), smallest first.
    bounds = [r["certified_high"] for r in sorted(ranking, key=lambda r: r["rank"])]
    assert bounds == sorted(bounds) and all(r["index"] in r["tied"] for r in ranking)
    progress = {Path(e["path"]).stem: e["progress"] for e in index}
    for r in ranking:
        assert 0.0 <= r["ci_low"] <= r["p"] <= r["ci_high"] <= 1.0 and r["episodes"] == 8
        if r["name"] in progress:  # the AVF was queried at the checkpoint's own θ
            assert r["theta"] == [progress[r["name"]], 0.0]
    # The winner is estimated again on fresh episodes (its ranking estimate is biased low by the selection).
    winner = next(r for r in ranking if r["rank"] == 1)
    again = winner["reestimate"]
    assert again is not None and again["episodes"] == 8 and 0.0 <= again["ci_low"] <= again["p"] <= again["ci_high"]
    assert all(r["reestimate"] is None for r in ranking if r["rank"] != 1)
    assert "re-estimated on 8 fresh episodes" in (out / "report.md").read_text()
    assert report["avf"]["source"] == "cache"  # fitted once per dataset and setting


def test_stochastic_failures_replay_with_their_seed(run_dir: Path, evaluation: tuple[Path, list[str], str],
                                                    tmp_path: Path) -> None:  # fmt: skip
    out = tmp_path / "stochastic"
    args = ["--policy", str(run_dir / "model.zip"), "--mode", "search", "--stochastic", "--episodes", "12",
            "--workers", "1", "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    with open(out / "failures.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows, "the AVF adversary found no failure of the stochastic policy in 12 episodes"
    command = shlex.split(rows[0]["command"])
    assert "--stochastic" in command
    assert replay_main(command[1:]) == 0


def test_evaluation_json_sets_the_p_x_to_evaluate_under(run_dir: Path, tmp_path: Path) -> None:
    from advgym.data.rundir import resolve_inputs, write_evaluation_config

    run = tmp_path / "run"
    shutil.copytree(run_dir, run, ignore=shutil.ignore_patterns("avf-cache"))
    assert resolve_inputs(run / "model.zip").env_config == {"horizon": 200, "hard_fraction": 0.05}  # trained on
    write_evaluation_config(run, {"hard_fraction": 0.0})
    assert resolve_inputs(run / "model.zip").env_config == {"hard_fraction": 0.0}
    assert resolve_inputs(run / "model.zip", env_config={}).env_config == {}  # --env-config wins
    (run / "evaluation.json").write_text(json.dumps({"hard_fraction": 0.0}))
    with pytest.raises(ValueError, match=r"evaluation.json: expected"):
        resolve_inputs(run / "model.zip")


def test_rerun_on_other_data_refits_the_avf(evaluation: tuple[Path, list[str], str], run_dir: Path,
                                            tmp_path: Path) -> None:  # fmt: skip
    full_out, full_args, _ = evaluation
    out = tmp_path / "out"
    shutil.copytree(full_out, out)
    args = [a if a != str(full_out) else str(out) for a in full_args] + ["--mode", "search"]
    assert main(args) == 0  # same data: the saved AVF is reused
    assert json.loads((out / "report.json").read_text())["avf"]["source"] == "resumed"
    # The run's data changed (here: half of it) since that AVF was fitted: it must not be reused.
    data = FailureDataset.load(run_dir / "dataset")
    data.subset(np.arange(len(data)) % 2 == 0).save(tmp_path / "half")
    assert main([*args, "--data", str(tmp_path / "half")]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["avf"]["source"] in ("fitted", "cache")
    assert (
        report["avf"]["fit_report"]["n_train"] + report["avf"]["fit_report"]["n_held_out"]
        == len(data) // 2 + len(data) % 2
    )
