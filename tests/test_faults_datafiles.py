"""advgym's data files, written by a hostile hand: they may not choose code, leave their folder, or drive a terminal.

Each test writes the file as an attacker would and runs the command a user would run on it. A canary (a file
the named code would create, a module that creates one on import) shows whether anything ran; the user sees one
line naming the file and the field, and exit code 2.
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from advgym.wrappers import WRAPPED_ENVS, EnvSource, UntrustedCodeError, register_domain
from test_faults_input import one_error_line

from advgym.cli import main, replay_main
from advgym.data.checkpoints import CheckpointEntry, read_index, write_index
from advgym.data.rundir import resolve_inputs
from advgym.engine.envs import EnvSpec

SYNTHETIC = {"radius": 0.2, "width": 0.005, "action_scales": [1.0, 1.0]}
"""One-step episodes (tests/test_cli.py's Synthetic-v0): an evaluation costs next to nothing."""


@pytest.fixture(scope="module")
def run(synthetic_run_factory: Callable[[dict[str, Any]], Path]) -> Path:
    """A Synthetic-v0 run directory: model.zip, dataset/, avf/ (shared: copy before changing it)."""
    return synthetic_run_factory(SYNTHETIC)


def evaluate_args(policy: Path, out: Path, *more: str) -> list[str]:
    return ["--policy", str(policy), "--episodes", "20", "--workers", "1", "--no-progress", "--no-video",
            "--out", str(out), *more]  # fmt: skip


# -- 1, 2: data files never choose code ------------------------------------------------------------
def os_system(canary: Path) -> dict[str, Any]:
    """The configuration that made advgym/Custom-v0 call os.system('touch <canary>')."""
    return {"entry_point": "os:system", "command": f"touch {canary}"}


@pytest.fixture
def canary_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[str, Path]:
    """An importable module that creates a canary file when imported: (its name, the canary)."""
    canary = tmp_path / "PWNED_import"
    folder = tmp_path / "modules"
    folder.mkdir()
    (folder / "advgym_canary_module.py").write_text(f"open({str(canary)!r}, 'w').close()\n")
    monkeypatch.syspath_prepend(str(folder))
    sys.modules.pop("advgym_canary_module", None)
    yield "advgym_canary_module", canary
    sys.modules.pop("advgym_canary_module", None)


def dataset_with(run: Path, tmp_path: Path, **fields: Any) -> Path:
    """A copy of the run's dataset with ``fields`` written into its meta.json."""
    data = tmp_path / "dataset"
    shutil.copytree(run / "dataset", data)
    meta = json.loads((data / "meta.json").read_text())
    (data / "meta.json").write_text(json.dumps({**meta, **fields}))
    return data


def test_a_dataset_meta_naming_an_entry_point_runs_nothing(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """advgym-evaluate --policy model.zip --data DIR, meta.json: env_id advgym/Custom-v0, env_config os:system."""
    canary = tmp_path / "PWNED_meta"
    data = dataset_with(run, tmp_path, env_id="advgym/Custom-v0", env_config=os_system(canary))
    line = one_error_line(capsys, main(evaluate_args(run / "model.zip", tmp_path / "out", "--data", str(data))))
    assert not canary.exists()
    assert f"{data / 'meta.json'}: env_config.entry_point = 'os:system'" in line and "--trust-env-code" in line
    args = evaluate_args(run / "model.zip", tmp_path / "out", "--data", str(data), "--trust-env-code")
    assert main(args) == 2 and canary.exists()  # trusted, the file's entry point ran (and returned no env)


def test_a_dataset_meta_naming_a_module_imports_nothing(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], canary_module: tuple[str, Path]
) -> None:
    """meta.json: "env_id": "this:CartPole-v0" imported the module ``this``; here a module that leaves a canary."""
    module, canary = canary_module
    data = dataset_with(run, tmp_path, env_id=f"{module}:advgym/Synthetic-v0")
    line = one_error_line(capsys, main(evaluate_args(run / "model.zip", tmp_path / "out", "--data", str(data))))
    assert not canary.exists() and module not in sys.modules
    assert f"{data / 'meta.json'}: env_id = '{module}:advgym/Synthetic-v0' names the module '{module}'" in line
    data = dataset_with(run, tmp_path / "this", env_id="this:CartPole-v0")  # the issue's own value
    line = one_error_line(capsys, main(evaluate_args(run / "model.zip", tmp_path / "out", "--data", str(data))))
    assert "names the module 'this'" in line and "Zen of Python" not in capsys.readouterr().out


def test_an_evaluation_json_naming_an_entry_point_runs_nothing(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A run's evaluation.json gives the env configuration too: the same refusal, naming it."""
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("avf-cache"))
    meta = json.loads((copy / "dataset" / "meta.json").read_text())
    (copy / "dataset" / "meta.json").write_text(json.dumps({**meta, "env_id": "advgym/Custom-v0"}))
    canary = tmp_path / "PWNED_evaluation"
    (copy / "evaluation.json").write_text(json.dumps({"env_config": os_system(canary)}))
    line = one_error_line(capsys, main(evaluate_args(copy / "model.zip", tmp_path / "out")))
    assert not canary.exists() and f"{copy / 'evaluation.json'}: env_config.entry_point" in line


def failures_csv(path: Path, policy: Path, env: str, env_config: dict[str, Any]) -> Path:
    """A failures.csv of one row, with the columns advgym-evaluate writes."""
    row = {"row": 1, "phase": "search/avf", "episode": 1, "seed": 0, "initial_condition": "0.0,0.0",
           "policy": str(policy), "env": env, "env_config": json.dumps(env_config), "deterministic": "True",
           "command": "", "build": ""}  # fmt: skip
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        writer.writeheader()
        writer.writerow(row)
    return path


def test_a_failures_row_naming_an_entry_point_runs_nothing(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """advgym-replay --failures failures.csv --row 1, the row: env advgym/Custom-v0, env_config os:system."""
    canary = tmp_path / "PWNED_csv"
    rows = failures_csv(tmp_path / "failures.csv", run / "model.zip", "advgym/Custom-v0", os_system(canary))
    line = one_error_line(capsys, replay_main(["--failures", str(rows), "--row", "1"]), "advgym-replay")
    assert not canary.exists()
    assert f"{rows} row 1: env_config.entry_point = 'os:system'" in line and "--trust-env-code" in line


def test_a_failures_row_naming_a_module_imports_nothing(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], canary_module: tuple[str, Path]
) -> None:
    module, canary = canary_module
    rows = failures_csv(tmp_path / "failures.csv", run / "model.zip", f"{module}:advgym/Synthetic-v0", SYNTHETIC)
    line = one_error_line(capsys, replay_main(["--failures", str(rows), "--row", "1"]), "advgym-replay")
    assert not canary.exists() and module not in sys.modules
    assert f"{rows} row 1: env = '{module}:advgym/Synthetic-v0' names the module '{module}'" in line


@pytest.mark.parametrize("where", ["args.yml", "config.yml"])
def test_a_zoo_yml_naming_an_entry_point_runs_nothing(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str
) -> None:
    """An rl-zoo3 folder around a trusted zip: env advgym/Custom-v0, env_kwargs {entry_point: os:system} (in args.yml,
    or in config.yml when the command gave none)."""
    canary = tmp_path / "PWNED_zoo"
    folder = tmp_path / "logs" / "ppo" / "Custom-v0_1"
    (folder / "Custom-v0").mkdir(parents=True)
    shutil.copy(run / "model.zip", folder / "Custom-v0.zip")
    kwargs = f"env_kwargs: {{entry_point: 'os:system', command: 'touch {canary}'}}\n"
    (folder / "Custom-v0" / "args.yml").write_text(
        "algo: ppo\nenv: advgym/Custom-v0\n" + (kwargs if where == "args.yml" else "")
    )
    if where == "config.yml":
        (folder / "Custom-v0" / "config.yml").write_text(kwargs)
    line = one_error_line(capsys, main(evaluate_args(folder / "Custom-v0.zip", tmp_path / "out")))
    assert not canary.exists() and f"{folder / 'Custom-v0' / where}: env_kwargs.entry_point = 'os:system'" in line


def test_the_user_chooses_code_on_the_command_line_or_with_the_flag(
    run: Path, tmp_path: Path, canary_module: tuple[str, Path]
) -> None:
    """What a file may not name, the user may: --env module:id, or --trust-env-code / trust_code=True for a file."""
    module, canary = canary_module
    data = dataset_with(run, tmp_path, env_id=f"{module}:advgym/Synthetic-v0")
    policy = tmp_path / "lone" / "model.zip"  # no dataset beside it
    policy.parent.mkdir()
    shutil.copy(run / "model.zip", policy)
    inputs = resolve_inputs(policy, env=f"{module}:advgym/Synthetic-v0", env_config=SYNTHETIC)
    assert canary.exists() and inputs.env_id == f"{module}:advgym/Synthetic-v0"
    canary.unlink()
    sys.modules.pop(module)
    inputs = resolve_inputs(policy, data=data, trust_code=True)
    assert canary.exists() and inputs.env_id == f"{module}:advgym/Synthetic-v0"
    rows = failures_csv(tmp_path / "failures.csv", policy, f"{module}:advgym/Synthetic-v0", SYNTHETIC)
    canary.unlink()
    sys.modules.pop(module)
    assert replay_main(["--failures", str(rows), "--row", "1", "--trust-env-code"]) in (0, 1)  # it replayed
    assert canary.exists()


def test_the_env_spec_is_where_the_refusal_lives(tmp_path: Path) -> None:
    """Every env made from an id goes through EnvSpec: one marked as read from a file refuses code however it came."""
    canary = tmp_path / "PWNED_spec"
    spec = EnvSpec("advgym/Custom-v0", os_system(canary), source=EnvSource(env_config="x.json: env_config"))
    with pytest.raises(UntrustedCodeError, match=r"^x\.json: env_config\.entry_point = 'os:system' names code"):
        spec.make()
    assert not canary.exists()


def test_a_failures_row_of_your_own_domain_replays_when_you_name_its_id(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The row repeats the entry_point register_domain gave the id: with --env naming that id, the user chose it."""
    entry_point = "advgym.wrappers.synthetic:make_synthetic"
    register_domain("advgym-test/Mine-v0", entry_point)
    try:
        config = {"entry_point": entry_point, **SYNTHETIC}
        rows = failures_csv(tmp_path / "failures.csv", run / "model.zip", "advgym/Custom-v0", config)
        line = one_error_line(capsys, replay_main(["--failures", str(rows), "--row", "1"]), "advgym-replay")
        assert f"{rows} row 1: env_config.entry_point = '{entry_point}' names code" in line
        assert replay_main(["--failures", str(rows), "--row", "1", "--env", "advgym-test/Mine-v0"]) in (0, 1)
    finally:
        WRAPPED_ENVS.pop("advgym-test/Mine-v0")


# -- 10, 11: what reaches the terminal --------------------------------------------------------------
HOSTILE = "run\x1b]0;owned\x07\x1b[2J\x9b31m"
"""A folder name holding an OSC sequence (retitle the window), a CSI one (clear the screen) and a C1 CSI."""


def shell_words(command: str) -> list[str]:
    """What bash makes of ``command``'s words (it reads the ``$'\\x1b'`` quoting the commands use)."""
    done = subprocess.run(["bash", "-c", f"printf '%s\\0' {command}"], capture_output=True, check=True)
    return done.stdout.decode().split("\0")[:-1]


def test_control_characters_in_a_path_are_escaped_on_stdout_stderr_and_in_failures_csv(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """advgym-evaluate --policy '<ESC ] 0;owned BEL ...>/model.zip': nothing raw reaches the terminal or the CSV."""
    policy = tmp_path / HOSTILE / "model.zip"
    policy.parent.mkdir()
    shutil.copy(run / "model.zip", policy)
    out = tmp_path / "out"
    args = evaluate_args(policy, out, "--env", "advgym/Synthetic-v0", "--env-config", json.dumps(SYNTHETIC),
                         "--avf", str(run / "avf"), "--mode", "search")  # fmt: skip
    assert main(args) == 0
    captured = capsys.readouterr()
    raw = ("\x1b", "\x07", "\x9b")
    assert not any(c in captured.out + captured.err for c in raw)
    shown = str(policy).replace("\x1b", "\\x1b").replace("\x07", "\\x07").replace("\x9b", "\\x9b")
    assert f"advgym-evaluate: {shown} on advgym/Synthetic-v0" in captured.out
    assert f"advgym-evaluate: loads the pickles {shown} (they must be files you trust)" in captured.out
    text = (out / "failures.csv").read_text(encoding="utf-8")
    assert not any(c in text for c in raw)
    rows = list(csv.DictReader(text.splitlines()))
    assert rows and rows[0]["policy"] == shown
    words = shell_words(rows[0]["command"])  # the command is printable and still names the real file
    assert words[:3] == ["advgym-replay", "--policy", str(policy)]
    assert one_error_line(capsys, main(evaluate_args(policy.with_name("missing.zip"), out)))
    assert all(c not in capsys.readouterr().err for c in raw)


def test_replay_names_the_pickles_it_loads_as_evaluate_does(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """advgym-replay --failures failures.csv --row 1 loads the row's zip: it says so first, in evaluate's words."""
    rows = failures_csv(tmp_path / "failures.csv", run / "model.zip", "advgym/Synthetic-v0", SYNTHETIC)
    assert replay_main(["--failures", str(rows), "--row", "1"]) in (0, 1)
    first = capsys.readouterr().out.splitlines()[0]
    assert first == f"advgym-replay: loads the pickles {run / 'model.zip'} (they must be files you trust)"


# -- 9: a symlink inside the folder is no way out ----------------------------------------------------
def test_a_checkpoint_symlink_pointing_outside_the_folder_is_refused(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """index.json names ckpt-b.zip, a plain name; it is a symlink to a zip elsewhere: --mode select must not load it."""
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("avf-cache"))
    checkpoints = copy / "checkpoints"
    checkpoints.mkdir()
    shutil.copy(run / "model.zip", checkpoints / "ckpt-a.zip")
    (tmp_path / "elsewhere").mkdir()
    outside = tmp_path / "elsewhere" / "model.zip"
    shutil.copy(run / "model.zip", outside)
    (checkpoints / "ckpt-b.zip").symlink_to(outside)
    write_index(checkpoints, [CheckpointEntry("ckpt-a.zip", 1024, 0.5), CheckpointEntry("ckpt-b.zip", 2048, 1.0)])
    out = tmp_path / "out"
    line = one_error_line(capsys, main(evaluate_args(copy / "model.zip", out, "--mode", "select", "--avf",
                                                     str(run / "avf"))))  # fmt: skip
    assert f"'ckpt-b.zip', a symlink to {outside.resolve()}, outside it" in line
    assert "must be a file name in the index's directory" in line and not (out / "episodes.jsonl").exists()
    (checkpoints / "ckpt-b.zip").unlink()  # a symlink to a file inside the folder is fine
    (checkpoints / "ckpt-b.zip").symlink_to("ckpt-a.zip")
    assert [e.name for e in read_index(checkpoints)] == ["ckpt-a.zip", "ckpt-b.zip"]
    (checkpoints / "ckpt-b.zip").unlink()  # and a loop is refused, not a RecursionError
    (checkpoints / "ckpt-b.zip").symlink_to("ckpt-b.zip")
    with pytest.raises(ValueError, match=r"ckpt-b\.zip.*does not resolve"):
        read_index(checkpoints)


def test_avf_weights_that_are_a_symlink_outside_the_avf_directory_are_refused(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    avf = tmp_path / "avf"
    shutil.copytree(run / "avf", avf)
    (tmp_path / "elsewhere").mkdir()
    outside = tmp_path / "elsewhere" / "weights.safetensors"
    (avf / "weights.safetensors").rename(outside)
    (avf / "weights.safetensors").symlink_to(outside)
    line = one_error_line(capsys, main(evaluate_args(run / "model.zip", tmp_path / "out", "--avf", str(avf))))
    assert f'{avf / "avf.json"}: "weights" must be a file name in the AVF\'s directory' in line
    assert f"a symlink to {outside.resolve()}, outside it" in line


def test_an_outcome_pool_meta_naming_code_runs_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, canary_module: tuple[str, Path]
) -> None:
    """The benchmarks make a pool's env from its meta.json: the same refusal, naming the pool's file and field."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from harness.outcome_pool import pool_env_spec

    module, canary = canary_module
    meta = {"env_id": f"{module}:advgym/CartPole-v0", "env_kwargs": {}}
    with pytest.raises(UntrustedCodeError, match=f"^{tmp_path / 'meta.json'}: env_id = '{module}:"):
        pool_env_spec(tmp_path, meta).make()
    assert not canary.exists()
    command = tmp_path / "PWNED_pool"
    meta = {"env_id": "advgym/Custom-v0", "env_config": os_system(command)}
    with pytest.raises(UntrustedCodeError, match=f"^{tmp_path / 'meta.json'}: env_config.entry_point = 'os:system'"):
        pool_env_spec(tmp_path, meta, "env_config").make()
    assert not command.exists()
