"""What an evaluation records and spends means what it says: tamper-evident logs, honest budgets, whole reports.

Like ``test_faults.py``, each test injects its fault for real (a record of ``episodes.jsonl`` duplicated
or edited, a dataset shard copied under a new name, a file that cannot grow, an impossible budget) and
asserts what the user sees: one line naming the file and line, or the flag, exit code 2, no traceback;
or a run that does what the report says it did.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

from advgym.cli import main

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_early_stop import PERFECT, untrained_ppo  # a policy that never fails: no AVF can be fitted
from test_faults import ENV_ID, SYNTHETIC, train_synthetic_run  # the same run directory as the fault tests
from test_faults_input import one_error_line

LOG = "episodes.jsonl"


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Synthetic-v0 run directory with a fitted AVF, and an estimate of it in ``run/out`` (≈ 10 s)."""
    run = train_synthetic_run(tmp_path_factory.mktemp("synthetic-run"))
    assert main(estimate_args(run, run / "out")) == 0
    return run


def estimate_args(run: Path, out: Path, *more: str) -> list[str]:
    return ["--policy", str(run / "model.zip"), "--avf", str(run / "avf"), "--episodes", "40", "--workers", "1",
            "--mode", "estimate", "--no-video", "--no-progress", "--out", str(out), *more]  # fmt: skip


def numbers(report: dict) -> dict:
    """What a rerun must reproduce: every estimate."""
    return report["estimates"]


# -- the episode log is tamper-evident ------------------------------------------------------------
def _copy_out(run: Path, tmp_path: Path) -> tuple[Path, list[str]]:
    out = tmp_path / "out"
    shutil.copytree(run / "out", out)
    return out, (out / LOG).read_text().splitlines(keepends=True)


def _flipped(line: str) -> str:
    entry = json.loads(line)
    entry["failure"] = not entry["failure"]
    return json.dumps(entry) + "\n"


@pytest.mark.parametrize(
    ("edit", "line"),
    [(lambda lines: [*lines[:5], _flipped(lines[4]), *lines[5:]], 6),  # a copy of line 5, "failure" flipped
     (lambda lines: [*lines[:5], lines[4], *lines[5:]], 6),  # an exact copy of line 5 after it
     (lambda lines: [*lines[:3], lines[4], lines[3], *lines[5:]], 4),  # lines 4 and 5 swapped
     (lambda lines: [*lines[:3], *lines[4:]], 4),  # line 4 removed
     (lambda lines: [*lines[:9], _flipped(lines[9]), *lines[10:]], 10),  # one record's value flipped
     (lambda lines: [*lines[:-1], _flipped(lines[-1])], 40)],  # the last record's value flipped
    ids=["duplicated-flipped", "duplicated", "reordered", "removed", "edited", "last-edited"],
)  # fmt: skip
def test_a_duplicated_reordered_or_edited_record_is_refused_naming_its_line(
    run: Path, tmp_path: Path, edit: object, line: int, capsys: pytest.CaptureFixture[str]
) -> None:
    out, lines = _copy_out(run, tmp_path)
    assert len(lines) == 40
    (out / LOG).write_text("".join(edit(lines)))  # type: ignore[operator]
    capsys.readouterr()
    error = one_error_line(capsys, main(estimate_args(run, out)))
    assert f"{out / LOG} line {line}: the record does not follow from the lines before it" in error, error
    assert "delete the file to run its episodes again" in error


def test_a_log_cut_mid_line_resumes_to_the_uninterrupted_numbers(run: Path, tmp_path: Path) -> None:
    out, lines = _copy_out(run, tmp_path)
    (out / LOG).write_text("".join(lines[:25]) + lines[25][:40])  # killed while writing episode 26
    (out / "report.json").unlink()
    assert main(estimate_args(run, out)) == 0
    resumed = json.loads((out / "report.json").read_text())
    assert resumed["episodes"]["resumed_from_log"] == 25
    assert numbers(resumed) == numbers(json.loads((run / "out" / "report.json").read_text()))
    assert (out / LOG).read_text().splitlines(keepends=True) == lines  # the same records, the same chain


def test_a_log_without_digests_is_refused_as_a_whole(run: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out, lines = _copy_out(run, tmp_path)
    legacy = [json.dumps({k: v for k, v in json.loads(line).items() if k != "digest"}) + "\n" for line in lines]
    (out / LOG).write_text("".join(legacy))
    capsys.readouterr()
    error = one_error_line(capsys, main(estimate_args(run, out)))
    assert f"{out / LOG} was written by an advgym without the digests" in error
    assert "new output directory" in error


# -- dataset shards: no row repeated across shards ------------------------------------------------
def test_a_shard_copied_under_a_new_name_is_refused_naming_both(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("avf-cache", "out"))
    shards = sorted((copy / "dataset").glob("shard-*.npz"))
    assert len(shards) >= 2
    shutil.copy(shards[0], copy / "dataset" / "shard-000099.npz")
    args = ["--policy", str(copy / "model.zip"), "--episodes", "20", "--workers", "1", "--no-progress", "--no-video",
            "--out", str(tmp_path / "out")]  # fmt: skip
    error = one_error_line(capsys, main(args))
    assert f"{copy / 'dataset' / 'shard-000099.npz'}: all its" in error and f"rows of {shards[0].name}" in error
    assert "remove the copy" in error and not (tmp_path / "out" / LOG).exists()  # before any fitting or episode


def test_rows_repeated_inside_one_shard_are_kept(tmp_path: Path) -> None:
    import numpy as np

    from advgym import FailureDataset

    # A dataset made by hand, without timesteps: the same x and outcome may legitimately appear twice.
    x = np.array([[0.1], [0.1], [0.2]])
    FailureDataset(x=x, theta=np.zeros((3, 2)), failure=[True, True, False]).save(tmp_path / "d")
    assert len(FailureDataset.load(tmp_path / "d")) == 3


# -- budgets mean what they say -------------------------------------------------------------------
def test_ams_refuses_a_cap_below_its_first_level_before_any_episode(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    error = one_error_line(capsys, main(estimate_args(run, out, "--method", "ams", "--episodes", "1")))
    assert "--estimator ams needs --episodes >= 200" in error and "a cap of 1 cannot hold" in error
    assert not (out / LOG).exists()


def test_ams_spends_at_most_its_cap(run: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(estimate_args(run, out, "--method", "ams", "--episodes", "230")) == 0
    report = json.loads((out / "report.json").read_text())
    assert 200 <= report["estimates"]["ams"]["episodes"] <= 230
    assert len((out / LOG).read_text().splitlines()) == report["estimates"]["ams"]["episodes"]


@pytest.mark.parametrize("method", ["avf", "vmc-only", "cem", "cem-avf", "adaptive"])
def test_a_huge_fixed_budget_is_refused_at_once(
    run: Path, tmp_path: Path, method: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    more = ["--compare", "vmc"] if method == "vmc-only" else ["--method", method]
    error = one_error_line(capsys, main(estimate_args(run, out, "--episodes", "1000000000000", *more)))
    assert "--episodes 1,000,000,000,000 is more than a fixed budget can plan (at most 10,000,000" in error
    assert "--precision or --certify-below" in error and not out.exists()


def test_huge_continuation_data_is_refused_at_once(run: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(run / "model.zip", alone / "model.zip")  # no run directory beside it: continuation data is made
    out = tmp_path / "out"
    args = ["--policy", str(alone / "model.zip"), "--env", ENV_ID, "--env-config", json.dumps(SYNTHETIC),
            "--mode", "search", "--continuation-episodes", "1000000000000", "--no-progress", "--out",
            str(out)]  # fmt: skip
    error = one_error_line(capsys, main(args))
    assert "--continuation-episodes 1,000,000,000,000 is more than a fixed budget can plan" in error
    assert not out.exists()
    with pytest.raises(ValueError, match="continuation episodes 1,000,000,000,000 is more than a fixed budget"):
        from advgym.data.continuation import continuation_dataset

        continuation_dataset(lambda obs: 0, ENV_ID, tmp_path, episodes=10**12)


def test_a_huge_cap_with_a_target_or_for_a_search_starts_at_once(run: Path, tmp_path: Path) -> None:
    args = estimate_args(run, tmp_path / "a", "--episodes", "1000000000000", "--precision", "3")
    assert main(args) in (0, 5)  # certified, or stopped undecided at its own limit
    search = estimate_args(run, tmp_path / "b", "--episodes", "1000000000000", "--mode", "search")
    assert main(search) == 0  # a search streams its episodes and stops at the first failure


def test_the_library_refuses_a_huge_fixed_budget_in_one_line() -> None:
    from advgym import VMCEstimator
    from advgym.estimation import Seam

    with pytest.raises(ValueError, match="more than a fixed budget can plan"):
        VMCEstimator().run(Seam(lambda n, rng: rng.random((n, 1)), lambda xs, seeds: iter(())), episodes=10**12)


# -- what is reported is what ran -----------------------------------------------------------------
@pytest.fixture(scope="module")
def never_fails(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A policy that never fails: its continuation data has no failure, so no AVF can be fitted."""
    return untrained_ppo(tmp_path_factory.mktemp("perfect") / "model.zip", PERFECT)


def _no_avf_args(policy: Path, out: Path, method: str) -> list[str]:
    return ["--policy", str(policy), "--env", ENV_ID, "--env-config", json.dumps(PERFECT), "--mode", "estimate",
            "--method", method, "--episodes", "200", "--workers", "1", "--no-progress", "--no-video",
            "--out", str(out)]  # fmt: skip


@pytest.mark.parametrize("method", ["cem", "ams"])
def test_a_peer_method_without_an_avf_runs_as_reported(never_fails: Path, tmp_path: Path, method: str,
                                                       capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "out"
    assert main(_no_avf_args(never_fails, out, method)) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["avf"]["source"] == "none" and report["settings"]["estimator"] == method
    assert list(report["estimates"]) == [method] and report["estimates"][method]["method"] == method
    printed = capsys.readouterr().out
    assert f"p by {method}" in printed and f"p is {method}'s" in printed


def test_cem_avf_without_an_avf_is_refused(never_fails: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    error = one_error_line(capsys, main(_no_avf_args(never_fails, tmp_path / "out", "cem-avf")))
    assert "--method cem-avf steers cross-entropy by the AVF, and no AVF can be fitted" in error
    assert "--method cem runs it from P_X" in error


# -- --mode select refuses before any episode -----------------------------------------------------
def test_select_without_checkpoints_is_refused_before_any_episode(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(run / "model.zip", alone / "model.zip")  # no run directory beside it: no checkpoints, no data
    out = tmp_path / "out"
    args = ["--policy", str(alone / "model.zip"), "--env", ENV_ID, "--env-config", json.dumps(SYNTHETIC),
            "--mode", "select", "--workers", "1", "--no-progress", "--no-video", "--out", str(out)]  # fmt: skip
    error = one_error_line(capsys, main(args))
    assert "--mode select ranks the checkpoints in checkpoints/index.json" in error
    assert not (out / LOG).exists()  # no continuation episode ran


# -- a full disk: the file named, the command to resume, the report set whole -------------------
def _under_file_size_limit(limit: int, args: list[str]) -> int:
    """``main(args)`` with files limited to ``limit`` bytes, as under ``ulimit -f``."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))  # Python ignores SIGXFSZ: writes fail with EFBIG
    try:
        return main(args)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))


def test_a_file_size_limit_names_the_file_and_the_command_and_the_rerun_resumes(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    full = tmp_path / "full"
    assert main(estimate_args(run, full, "--episodes", "80")) == 0  # the uninterrupted run
    out = tmp_path / "out"
    args = estimate_args(run, out, "--episodes", "80")
    # Files may grow to 20 kB: the AVF's weights (14 kB) fit, the episode log stops after ~60 episodes.
    error = one_error_line(capsys, _under_file_size_limit(20_000, args))
    logged = (out / LOG).read_text().count("\n")  # whole records (the one being written may be cut short)
    assert f"file too large writing into {out} ({LOG})" in error and "raise the file size limit" in error
    assert f"it resumes from the {logged} episodes in {out / LOG}): advgym-evaluate --policy" in error
    assert error.endswith(f"--out {out} --episodes 80")
    assert 0 < logged < 80
    assert main(args) == 0
    resumed = json.loads((out / "report.json").read_text())
    assert resumed["episodes"]["resumed_from_log"] == logged
    assert numbers(resumed) == numbers(json.loads((full / "report.json").read_text()))


def test_a_file_size_limit_on_the_avf_copy_names_it(run: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "out"
    error = one_error_line(capsys, _under_file_size_limit(10_000, estimate_args(run, out)))  # weights: 14 kB
    assert f"file too large writing into {out} ({Path('avf') / 'weights.safetensors'})" in error
    assert "(no episode had finished): advgym-evaluate" in error and not list((out / "avf").glob("*.tmp"))


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full here to write a full disk to")
def test_a_report_rewrite_that_fails_leaves_the_previous_report_set_whole(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = _copy_out(run, tmp_path)
    names = ("report.json", "report.md", "report.html", "failures.csv")
    before = {name: (out / name).read_bytes() for name in names}
    (out / "report.json.tmp").symlink_to("/dev/full")  # the last file of the set cannot be written: ENOSPC
    # A rerun with a larger budget (its first 40 episodes from the log) writes a report unlike the previous one.
    error = one_error_line(capsys, main(estimate_args(run, out, "--episodes", "60")))
    assert f"no space left on device writing into {out} (report.json)" in error
    assert {name: (out / name).read_bytes() for name in names} == before  # none of the four replaced
    assert not list(out.glob("*.tmp"))
    assert main(estimate_args(run, out, "--episodes", "60")) == 0
    assert all((out / name).read_bytes() != before[name] for name in ("report.json", "report.md", "report.html"))
