"""Strict inputs, injected for real: every value is checked where it enters, never coerced, and named when refused.

Each test gives ``advgym-evaluate`` or ``advgym-replay`` one bad input the way a user or a damaged file
gives it (a module that fails on import, a config nested 100 000 deep, ``NaN``, a negative duration,
``true`` for a number, two keys for one setting, random bytes for a CSV, a directory for a policy) and
asserts what the user sees: one line on stderr naming the flag, file, row or field, at most 200
characters of the offending value, exit code 2, and nothing run or written. The policies are the
shipped agents; every refusal here comes before the first episode, so each test takes a second or two.
"""

from __future__ import annotations

import csv
import ctypes.util
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from advgym.cli import main, replay_main
from advgym.engine.episode import EpisodeOutcome
from advgym.engine.episode_log import EpisodeLog

AGENTS = Path(__file__).resolve().parents[1] / "examples" / "agents"
CARTPOLE = AGENTS / "cartpole" / "model.zip"
HIGHWAY = AGENTS / "highway_fast_dqn_s0" / "model.zip"  # trained on highway-fast-v0; a lone zip (no run beside it)
HUMANOID = AGENTS / "humanoid" / "model.zip"


def one_error_line(capsys: pytest.CaptureFixture[str], code: int, prog: str = "advgym-evaluate") -> str:
    """The one line of stderr of a refused command (exit 2); at most 200 characters of any value in it."""
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err
    assert "error: Error:" not in lines[0] and "Traceback" not in err
    return lines[0]


def evaluate(tmp_path: Path, policy: Path, *more: str) -> list[str]:
    return ["--policy", str(policy), "--episodes", "5", "--workers", "1", "--mode", "search", "--no-video",
            "--no-progress", "--out", str(tmp_path / "out"), *more]  # fmt: skip


# -- 6: a module named by --env module:id that fails on import ------------------------------------------
@pytest.mark.parametrize(
    ("source", "expected"),
    [("raise RuntimeError('boom at import')\n", "raised RuntimeError: boom at import"),
     ("def broken(:\n", "raised SyntaxError: invalid syntax"),
     ("import sys\nsys.exit(7)\n", "exited (sys.exit(7))")],
)  # fmt: skip
def test_a_module_that_fails_on_import_is_one_line_naming_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], source: str, expected: str
) -> None:
    name = f"failing_{abs(hash(source))}"
    (tmp_path / f"{name}.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))  # as PYTHONPATH=. advgym-evaluate --env module:id
    line = one_error_line(capsys, main(evaluate(tmp_path, CARTPOLE, "--env", f"{name}:CartPole-v0")))
    assert f"importing module '{name}' named in env id '{name}:CartPole-v0' {expected}" in line, line
    assert not (tmp_path / "out").exists()


# -- 7, 14, 19: --env-config is strict JSON -----------------------------------------------------------
@pytest.mark.parametrize(
    ("config", "expected"),
    [('{"a":' * 100_000 + "1" + "}" * 100_000, "nested deeper than 20 levels"),
     ('{"a":' * 25 + "1" + "}" * 25, "nested deeper than 20 levels"),
     ('{"horizon": Infinity}', "field horizon is Infinity, not a finite number"),
     ('{"hard_fraction": NaN}', "field hard_fraction is NaN, not a finite number"),
     ('{"hard_fraction": -Infinity}', "field hard_fraction is -Infinity, not a finite number"),
     ('{"hard_fraction": 1e999}', "field hard_fraction is 1e999, not a finite number"),
     ('{"horizon": 100, "horizon": 200}', "the key 'horizon' is given twice (100 and 200)")],
)  # fmt: skip
def test_env_config_that_is_not_strict_json_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], config: str, expected: str
) -> None:
    line = one_error_line(capsys, main(evaluate(tmp_path, CARTPOLE, "--env-config", config)))
    assert f"argument --env-config: {expected}" in line and len(line) < 400, line
    assert not (tmp_path / "out").exists()


def test_a_non_finite_value_in_a_data_file_is_refused_naming_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    shutil.copytree(AGENTS / "cartpole", run, ignore=shutil.ignore_patterns("avf-cache", "checkpoints"))
    meta = run / "dataset" / "meta.json"
    recorded = json.loads(meta.read_text())
    recorded["env_config"]["hard_fraction"] = "NOT A NUMBER"
    meta.write_text(json.dumps(recorded).replace('"NOT A NUMBER"', "NaN"))  # as json.dumps writes float("nan")
    line = one_error_line(capsys, main(evaluate(tmp_path, run / "model.zip")))
    assert f"{meta} field env_config.hard_fraction is NaN, not a finite number" in line, line
    failures = _failures_csv(tmp_path, env_config='{"hard_fraction": Infinity}')
    line = one_error_line(capsys, replay_main(["--failures", str(failures), "--row", "1"]), "advgym-replay")
    assert f"{failures} row 1: env_config field hard_fraction is Infinity, not a finite number" in line, line


# -- 8: highway-env never imports what other_vehicles_type names --------------------------------------
def test_other_vehicles_type_is_refused_before_highway_env_imports_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    canary = tmp_path / "IMPORTED"
    (tmp_path / "canary_vehicles.py").write_text(f"open({str(canary)!r}, 'w').close()\nclass Car: pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for named in ("os.system", "canary_vehicles.Car"):
        config = json.dumps({"other_vehicles_type": named})
        line = one_error_line(
            capsys, main(evaluate(tmp_path, HIGHWAY, "--env", "roundabout-v0", "--env-config", config))
        )
        assert f"roundabout-v0: other_vehicles_type '{named}' is not supported" in line, line
    assert not canary.exists(), "highway-env imported the module a config named"
    assert "canary_vehicles" not in sys.modules


# -- 15: configs that make the episodes meaningless ----------------------------------------------------
@pytest.mark.parametrize(
    ("env", "config", "expected"),
    [("highway-fast-v0", {"duration": -5}, "highway-fast-v0 config duration must be a positive number"),
     ("highway-fast-v0", {"simulation_frequency": 0}, "simulation_frequency must be a positive number (Hz), got 0"),
     ("highway-fast-v0", {"policy_frequency": 10}, "policy_frequency (10) exceeds simulation_frequency (5)"),
     ("highway-fast-v0", {"vehicles_count": 0}, "vehicles_count must be a positive integer, got 0"),
     ("highway-fast-v0", {"max_episode_steps": -1}, "max_episode_steps must be a positive integer"),
     ("advgym/CartPole-v0", {"max_episode_steps": -1}, "max_episode_steps must be a positive integer"),
     ("advgym/CartPole-v0", {"max_episode_steps": 0}, "max_episode_steps must be a positive integer"),
     ("Hopper-v5", {"frame_skip": 0}, "Hopper-v5 frame_skip must be a positive integer, got 0"),
     ("Hopper-v5", {"reset_noise_scale": -0.1}, "Hopper-v5 reset_noise_scale must be a positive number")],
)  # fmt: skip
def test_a_config_that_makes_episodes_meaningless_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], env: str, config: dict, expected: str
) -> None:
    policy = CARTPOLE if env.startswith("advgym/") else HIGHWAY  # refused before the policy meets the env
    args = evaluate(tmp_path, policy, "--env", env, "--env-config", json.dumps(config))
    line = one_error_line(capsys, main(args))
    assert expected in line, line
    assert not (tmp_path / "out" / "report.json").exists()


# -- 19: no coercion, no silent conflicts ---------------------------------------------------------------
@pytest.mark.parametrize(
    ("env", "config", "expected"),
    [("Hopper-v5", {"reset_noise_scale": True}, "reset_noise_scale must be a number (default 0.005), got True"),
     ("Hopper-v5", {"terminate_when_unhealthy": 1}, "terminate_when_unhealthy must be true or false"),
     ("highway-fast-v0", {"lanes_count": 3.0}, "lanes_count must be a positive integer, got 3.0"),
     ("highway-fast-v0", {"duration": "30"}, "duration must be a number (default 30), got '30'"),
     ("highway-fast-v0", {"vehicles_count": 5, "config": {"vehicles_count": 7}},
      "both config.vehicles_count (7) and vehicles_count (5) are given; give one")],
)  # fmt: skip
def test_a_value_of_the_wrong_type_or_given_twice_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], env: str, config: dict, expected: str
) -> None:
    policy = CARTPOLE if env.startswith("advgym/") else HIGHWAY
    line = one_error_line(capsys, main(evaluate(tmp_path, policy, "--env", env, "--env-config", json.dumps(config))))
    assert expected in line, line


def test_estimator_and_method_naming_two_methods_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    line = one_error_line(capsys, main(evaluate(tmp_path, CARTPOLE, "--estimator", "avf", "--method", "ams")))
    assert "--estimator avf and --method ams name two methods; give one" in line
    assert not (tmp_path / "out").exists()


def _failures_csv(tmp_path: Path, **values: str) -> Path:
    """A failures.csv row for the CartPole agent, as advgym-evaluate writes one, with ``values`` edited in."""
    row = {"row": "1", "phase": "search/avf", "episode": "0", "seed": "0", "initial_condition": "0.1,0,0.2,0",
           "policy": str(CARTPOLE), "env": "advgym/CartPole-v0", "env_config": "{}", "deterministic": "True",
           **values}  # fmt: skip
    path = tmp_path / "failures.csv"
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        writer.writeheader()
        writer.writerow(row)
    return path


@pytest.mark.parametrize("value", ["maybe", "true", "1", ""])
def test_a_replay_row_whose_action_mode_is_not_true_or_false_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], value: str
) -> None:
    path = _failures_csv(tmp_path, deterministic=value)
    line = one_error_line(capsys, replay_main(["--failures", str(path), "--row", "1"]), "advgym-replay")
    assert f"{path} row 1: deterministic must be True or False, got {value!r}" in line, line


@pytest.mark.parametrize("robustness", ["0.5", True])
def test_a_logged_robustness_that_is_not_a_number_is_refused_naming_the_line(
    tmp_path: Path, robustness: object
) -> None:
    path = tmp_path / "episodes.jsonl"
    outcome = EpisodeOutcome(0, np.zeros(2), 3, False, 1.0, 10, robustness=0.25)
    with EpisodeLog(path) as log:
        log.append("ctx", "search/vmc", 0, outcome, [0.0, 0.0])
    entry = json.loads(path.read_text())
    entry["robustness"] = robustness
    path.write_text(json.dumps(entry) + "\n")
    with pytest.raises(ValueError, match=rf'line 1: "robustness" must be a number, got {json.dumps(robustness)}'):
        EpisodeLog(path)


# -- 20: every message names its file, field or row, and shows at most 200 characters of a value ---------
def test_a_hopper_range_that_is_not_a_pair_names_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = evaluate(tmp_path, HIGHWAY, "--env", "Hopper-v5", "--env-config", '{"healthy_z_range": "abc"}')
    line = one_error_line(capsys, main(args))
    assert "Hopper-v5 healthy_z_range must be a pair of numbers [low, high] (default (0.7, inf)), got 'abc'" in line
    args = evaluate(tmp_path, HIGHWAY, "--env", "Hopper-v5", "--env-config", '{"healthy_z_range": [1.0, 0.5]}')
    assert "healthy_z_range must be [low, high] with low < high" in one_error_line(capsys, main(args))


def test_highway_counts_name_their_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = evaluate(tmp_path, HIGHWAY, "--env", "highway-fast-v0", "--env-config", '{"lanes_count": 0}')
    assert "highway-fast-v0 config lanes_count must be a positive integer, got 0" in one_error_line(capsys, main(args))
    args = evaluate(tmp_path, HIGHWAY, "--env", "highway-fast-v0", "--env-config", '{"simulation_frequency": NaN}')
    line = one_error_line(capsys, main(args))
    assert "argument --env-config: field simulation_frequency is NaN, not a finite number" in line, line


def test_a_failures_csv_of_random_bytes_names_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "failures.csv"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    line = one_error_line(capsys, replay_main(["--failures", str(path), "--row", "1"]), "advgym-replay")
    assert f"{path} is not a failures.csv written by advgym-evaluate (not CSV text" in line, line


def test_a_zip_without_the_policy_weights_names_the_missing_entry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    stripped = tmp_path / "model.zip"
    with zipfile.ZipFile(CARTPOLE) as src, zipfile.ZipFile(stripped, "w") as dst:
        for item in src.namelist():
            if item != "policy.pth":
                dst.writestr(item, src.read(item))
    line = one_error_line(capsys, main(evaluate(tmp_path, stripped, "--env", "advgym/CartPole-v0")))
    assert f"the zip file {stripped} has no 'policy.pth' entry (the policy's weights)" in line, line


def test_a_policy_that_is_a_directory_or_a_symlink_loop_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "agent"
    folder.mkdir()
    shutil.copy(CARTPOLE, folder / "model.zip")
    line = one_error_line(capsys, main(evaluate(tmp_path, folder)))
    assert f"policy {folder} is a directory, not a file; pass the .zip in it, e.g. {folder / 'model.zip'}" in line
    loop = tmp_path / "loop.zip"
    loop.symlink_to(tmp_path / "loop2.zip")
    (tmp_path / "loop2.zip").symlink_to(loop)
    line = one_error_line(capsys, main(evaluate(tmp_path, loop)))
    assert f"policy {loop} is a symlink loop" in line, line
    dangling = tmp_path / "gone.zip"
    dangling.symlink_to(tmp_path / "nowhere.zip")
    line = one_error_line(capsys, main(evaluate(tmp_path, dangling)))
    assert f"policy {dangling} is a symlink to {tmp_path / 'nowhere.zip'}, which does not exist" in line, line
    line = one_error_line(capsys, replay_main(["--policy", str(folder), "--seed", "0", "--initial-condition", "0,0,0,0",
                                               "--env", "advgym/CartPole-v0"]), "advgym-replay")  # fmt: skip
    assert "is a directory, not a file" in line


HUGE = "x" * 10_000_000


@pytest.mark.parametrize(
    "edit",
    [{"env_id": HUGE}, {"algorithm": [HUGE]}, {"env_config": {"horizon": HUGE}},
     {"env_config": {HUGE: 1}}, {"env_id": "advgym/Custom-v0", "env_config": {"entry_point": HUGE}}],
)  # fmt: skip
def test_a_huge_value_in_meta_json_is_shown_cut_to_200_characters(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], edit: dict
) -> None:
    run = tmp_path / "run"
    shutil.copytree(AGENTS / "cartpole", run, ignore=shutil.ignore_patterns("avf-cache", "checkpoints"))
    meta_path = run / "dataset" / "meta.json"
    meta_path.write_text(json.dumps({**json.loads(meta_path.read_text()), **edit}))
    line = one_error_line(capsys, main(evaluate(tmp_path, run / "model.zip")))
    assert len(line) < 1000 and "characters)" in line and "x" * 201 not in line, line[:1000]


def test_messages_never_start_error_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = tmp_path / "notes.zip"
    text.write_text("not a model")
    line = one_error_line(capsys, main(evaluate(tmp_path, text, "--env", "advgym/CartPole-v0")))
    assert line.startswith(f"advgym-evaluate: error: the file {text} isn't a zip file"), line


# -- 18: a renderer whose library is missing costs the GIFs, never the evaluation ------------------------
@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is not None, reason="OSMesa is installed here: it would render")
def test_evaluate_without_the_renderers_library_writes_its_report_and_warns(tmp_path: Path) -> None:
    program = "import sys; from advgym.cli import main; sys.exit(main(sys.argv[1:]))"
    out = tmp_path / "out"
    args = [sys.executable, "-c", program, "--policy", str(HUMANOID), "--mode", "search", "--episodes", "30",
            "--workers", "1", "--no-progress", "--out", str(out)]  # fmt: skip
    result = subprocess.run(args, capture_output=True, text=True, timeout=600,
                            env={**os.environ, "MUJOCO_GL": "osmesa"})  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["failures"]["count"] >= 1, "no failure found to render: the test would prove nothing"
    videos = report["videos"]["videos"]
    assert all(v["file"] is None and "MUJOCO_GL=osmesa" in v["error"] for v in videos)
    warnings = [line for line in result.stderr.splitlines() if line.startswith("advgym-evaluate: warning: no video")]
    assert len(warnings) == len(videos) and "MUJOCO_GL=egl" in warnings[0], result.stderr
    assert "Traceback" not in result.stderr and "Exception ignored" not in result.stderr
