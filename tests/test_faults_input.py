"""Tampered files, a bad environment and bad flags, injected for real: one line naming the culprit each.

Like ``test_faults.py``: each test breaks something the way it breaks in the field (a value edited in
``episodes.jsonl`` or a shard, a ``failures.csv`` row, ``MUJOCO_GL``, ``--device``) and asserts
what the user sees: one line naming the file (and row) or the flag, exit code 2, no traceback.
Values are checked, never coerced: ``"failure": "false"`` is not a failure, and not a success either.
"""

from __future__ import annotations

import csv
import ctypes.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from advgym.cli import _pickles, main, replay_main

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_faults import train_synthetic_run  # the same run directory as the fault tests

ENV_ID = "advgym/Synthetic-v0"
HUMANOID = Path(__file__).resolve().parents[1] / "examples" / "agents" / "humanoid" / "model.zip"


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Synthetic-v0 run directory with a fitted AVF, and an evaluation of it in ``run/out`` (≈ 10 s)."""
    run = train_synthetic_run(tmp_path_factory.mktemp("synthetic-run"))
    assert main(evaluate_args(run, run / "out")) == 0
    return run


def evaluate_args(run: Path, out: Path, *more: str) -> list[str]:
    return ["--policy", str(run / "model.zip"), "--avf", str(run / "avf"), "--episodes", "40", "--workers", "1",
            "--mode", "search", "--no-video", "--no-progress", "--out", str(out), *more]  # fmt: skip


def one_error_line(capsys: pytest.CaptureFixture[str], code: int, prog: str = "advgym-evaluate") -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err
    return lines[0]


# -- the environment and the flags ----------------------------------------------------------------
def test_a_device_torch_cannot_use_is_one_line(run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    line = one_error_line(capsys, main(evaluate_args(run, tmp_path / "out", "--device", "bogus")))
    assert "--device 'bogus' is not a torch device" in line
    if not torch.cuda.is_available():
        line = one_error_line(capsys, main(evaluate_args(run, tmp_path / "out", "--device", "cuda")))
        assert "--device cuda: this torch has no CUDA device" in line and "--device cpu" in line
        replay = ["--failures", str(run / "out" / "failures.csv"), "--row", "1", "--device", "cuda"]
        assert "--device cuda" in one_error_line(capsys, replay_main(replay), "advgym-replay")
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_an_invalid_mujoco_gl_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    monkeypatch.setenv("MUJOCO_GL", "bogus")
    args = ["--policy", str(HUMANOID), "--mode", "search", "--episodes", "1", "--no-video", "--out", str(tmp_path)]
    line = one_error_line(capsys, main(args))
    assert "MUJOCO_GL='bogus' is not one of MuJoCo's renderers" in line and "MUJOCO_GL=egl" in line
    replay = ["--policy", str(HUMANOID), "--seed", "0", "--initial-condition", ",".join(["0"] * 45)]
    assert "MUJOCO_GL='bogus'" in one_error_line(capsys, replay_main(replay), "advgym-replay")


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is not None, reason="OSMesa is installed here: it would render")
def test_a_renderer_whose_library_is_missing_is_one_line_without_del_tracebacks(tmp_path: Path) -> None:
    x = ",".join(["0"] * 45)  # any 45 numbers: the renderer is checked before x
    program = "import sys; from advgym.cli import replay_main; sys.exit(replay_main(sys.argv[1:]))"
    replay = [sys.executable, "-c", program,
              "--policy", str(HUMANOID), "--seed", "0", "--initial-condition", x,
              "--video", str(tmp_path / "v.gif")]  # fmt: skip
    result = subprocess.run(replay, capture_output=True, text=True, timeout=300,
                            env={**os.environ, "MUJOCO_GL": "osmesa"})  # fmt: skip
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert "MuJoCo cannot render off-screen with MUJOCO_GL=osmesa" in lines[0] and "MUJOCO_GL=egl" in lines[0]
    assert "Exception ignored" not in result.stderr and not (tmp_path / "v.gif").exists()


# -- tampered files -------------------------------------------------------------------------------
def _edited_failures(run: Path, tmp_path: Path, **values: str) -> Path:
    with open(run / "out" / "failures.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert rows, "the evaluation found no failure to replay"
    rows[0].update(values)
    path = tmp_path / "failures.csv"
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path


@pytest.mark.parametrize("env_config", ["[1, 2]", "5", "{horizon"])
def test_a_failures_row_with_a_bad_env_config_is_one_line(
    run: Path, tmp_path: Path, env_config: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _edited_failures(run, tmp_path, env_config=env_config)
    line = one_error_line(capsys, replay_main(["--failures", str(path), "--row", "1"]), "advgym-replay")
    assert f"{path} row 1: env_config" in line and repr(env_config) in line


def _rerun_with_log(run: Path, tmp_path: Path, edit: dict[str, object], drop: str | None = None) -> Path:
    out = tmp_path / "out"
    shutil.copytree(run / "out", out)
    log = out / "episodes.jsonl"
    lines = log.read_text().splitlines()
    entry = json.loads(lines[0])
    entry.update(edit)
    if drop:
        del entry[drop]
    lines[0] = json.dumps(entry)
    log.write_text("\n".join(lines) + "\n")
    return out


@pytest.mark.parametrize(
    ("edit", "drop", "message"),
    [({}, "failure", 'line 1: the record has no "failure"'),
     ({"failure": "false"}, None, 'line 1: "failure" must be true or false, got "false"'),
     ({"failure": 1}, None, 'line 1: "failure" must be true or false, got 1'),
     ({"seed": 1.5}, None, 'line 1: "seed" must be a non-negative integer, got 1.5'),
     ({"initial_condition": ["0.1", 0.2]}, None, 'line 1: "initial_condition" must be a list of finite numbers')],
)  # fmt: skip
def test_a_tampered_episode_log_is_one_line_naming_file_line_and_field(
    run: Path, tmp_path: Path, edit: dict[str, object], drop: str | None, message: str,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    out = _rerun_with_log(run, tmp_path, edit, drop)
    capsys.readouterr()
    line = one_error_line(capsys, main(evaluate_args(run, out)))
    assert f"{out / 'episodes.jsonl'} {message}" in line, line


def _tampered_run(run: Path, tmp_path: Path) -> tuple[Path, Path]:
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("avf-cache", "out"))
    return copy, sorted((copy / "dataset").glob("shard-*.npz"))[0]


@pytest.mark.parametrize(
    ("array", "value", "message"),
    [("failure", 0.5, "failure of row 4 is 0.5, not a failure flag"),
     ("failure", 2, "failure of row 4 is 2, not a failure flag"),
     ("x", np.nan, "x of row 4 is [nan, "),
     ("length", 1.5, "length of row 4 is 1.5, not an integer")],
)  # fmt: skip
def test_a_shard_with_a_value_it_cannot_hold_is_one_line_naming_file_and_row(
    run: Path, tmp_path: Path, array: str, value: float, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    copy, shard = _tampered_run(run, tmp_path)
    with np.load(shard, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    arrays[array] = arrays[array].astype(np.float64 if isinstance(value, float) else np.int64)
    arrays[array][4] = value
    np.savez(shard, **arrays)
    args = ["--policy", str(copy / "model.zip"), "--episodes", "20", "--workers", "1", "--no-progress", "--out",
            str(tmp_path / "out")]  # fmt: skip
    line = one_error_line(capsys, main(args))
    assert f"{shard}: {message}" in line, line


def test_a_shard_of_random_bytes_is_one_line_that_never_advises_unpickling(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    copy, shard = _tampered_run(run, tmp_path)
    shard.write_bytes(np.random.default_rng(0).bytes(4096))
    args = ["--policy", str(copy / "model.zip"), "--episodes", "20", "--workers", "1", "--no-progress", "--out",
            str(tmp_path / "out")]  # fmt: skip
    line = one_error_line(capsys, main(args))
    assert str(shard) in line and "corrupt or truncated shard" in line and "never unpickles" in line
    assert "allow_pickle" not in line and "unsafely" not in line


# -- the pickles advgym loads, named -----------------------------------------------------------------
def test_every_pickle_loaded_is_named_in_help_and_in_the_output(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for program in (main, replay_main):
        assert program(["--help"]) == 0
        text = " ".join(capsys.readouterr().out.split())
        assert "SB3 .zip" in text and "vecnormalize.pkl are pickles" in text and "only files you trust" in text
    out = tmp_path / "out"
    shutil.copytree(run / "out", out)  # its episode log answers every episode: only the messages are new
    assert main(evaluate_args(run, out)) == 0
    assert f"loads the pickles {run / 'model.zip'} (they must be files you trust)" in capsys.readouterr().out
    zoo = SimpleNamespace(policy=run / "model.zip", run_dir=run, zoo=SimpleNamespace(vecnormalize=run / "v.pkl"))
    assert _pickles(zoo, "select") == [run / "model.zip", run / "checkpoints" / "*.zip", run / "v.pkl"]


# -- a full disk -----------------------------------------------------------------------------------
@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full here to write a full disk to")
def test_a_full_disk_while_the_report_is_written_is_one_line_and_leaves_no_partial_file(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    shutil.copytree(run / "out", out)  # its episode log: the rerun runs no episode, only writes the report
    for name in ("report.json", "report.html"):
        (out / name).unlink()
    (out / "report.html.tmp").symlink_to("/dev/full")  # writes there fail as on a full disk: ENOSPC
    line = one_error_line(capsys, main(evaluate_args(run, out)))
    assert f"no space left on device writing into {out}" in line and "run the same command again" in line
    assert f"episodes in {out / 'episodes.jsonl'}" in line
    assert not os.path.lexists(out / "report.html.tmp") and not (out / "report.html").exists()
    assert not (out / "report.json").exists()  # it would list a report.html that is not there
    assert main(evaluate_args(run, out)) == 0 and (out / "report.html").is_file()


# -- messages that speak in flags, and say what to do ------------------------------------------------
def test_settings_errors_name_the_flags_and_adaptive_names_its_minimum_before_any_work(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    line = one_error_line(capsys, main(evaluate_args(run, out, "--precision", "2")))
    assert "--precision and --certify-below stop the risk estimation; use --mode estimate" in line
    line = one_error_line(capsys, main([*evaluate_args(run, out), "--continuation-episodes", "1"]))
    assert "--continuation-episodes must be an integer >= 2, got 1" in line
    cartpole = Path(__file__).resolve().parents[1] / "examples" / "agents" / "cartpole" / "model.zip"
    for episodes in ("1", "5"):
        args = ["--policy", str(cartpole), "--estimator", "adaptive", "--mode", "estimate", "--episodes", episodes,
                "--out", str(out)]  # fmt: skip
        line = one_error_line(capsys, main(args))
        assert "--estimator adaptive needs --episodes >= 6 on advgym/CartPole-v0" in line
        assert "P_X's 2 components (hard, nominal)" in line and f"got {episodes}" in line
    assert not out.exists()  # refused before the AVF was loaded or fitted: nothing left behind


def test_a_corrupt_avf_cache_entry_says_to_delete_it(run: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("out", "avf"))
    args = ["--policy", str(copy / "model.zip"), "--mode", "search", "--episodes", "5", "--workers", "1",
            "--no-video", "--no-progress"]  # fmt: skip
    assert main([*args, "--out", str(tmp_path / "first")]) == 0  # fits the AVF into the run's cache
    entry = next(p for p in (copy / "avf-cache").iterdir() if p.is_dir())  # the cache also holds a .gitignore
    (entry / "avf.json").write_text("{not json")
    line = one_error_line(capsys, main([*args, "--out", str(tmp_path / "second")]))
    assert f"the cached AVF {entry} cannot be read" in line and "delete that directory and run again" in line
