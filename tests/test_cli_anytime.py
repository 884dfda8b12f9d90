"""advgym-evaluate --precision / --certify-below end to end on Synthetic-v0 (p exact): exit codes, report, resume."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from advgym.wrappers.synthetic import SyntheticScenario

from advgym.cli import CERTIFIED_ABOVE, EXIT_CODES, UNDECIDED, main

SYNTHETIC = {"radius": 0.2, "width": 0.005, "action_scales": [1.0, 1.0]}
P = SyntheticScenario(**SYNTHETIC).true_failure_probability()  # ≈ 0.126, whatever the policy does


@pytest.fixture(scope="module")
def run(synthetic_run_factory: Callable[[dict[str, Any]], Path]) -> Path:
    """A run directory on Synthetic-v0: PPO with the callback for 2048 one-step episodes, and a fitted AVF (≈ 5 s)."""
    return synthetic_run_factory(SYNTHETIC)


def args(run: Path, out: Path, *more: str) -> list[str]:
    return ["--policy", str(run / "model.zip"), "--avf", str(run / "avf"), "--mode", "estimate", "--workers", "1",
            "--no-progress", "--no-video", "--out", str(out), *more]  # fmt: skip


def anytime(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())["estimates"]["avf"]["anytime"]


def test_exit_codes_are_documented_and_distinct():
    assert {0, 2, 3, CERTIFIED_ABOVE, UNDECIDED, 130} == set(EXIT_CODES)
    assert (CERTIFIED_ABOVE, UNDECIDED) == (4, 5)


def test_certify_below_exits_0_4_or_5_as_decided(run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    assert main(args(run, tmp_path / "below", "--certify-below", "0.5", "--episodes", "3000")) == 0
    result = anytime(tmp_path / "below")
    assert result["decision"] == "p < p0" and result["high"] < 0.5 and result["low"] <= P
    assert "certified: p < 0.5 at 95 %" in capsys.readouterr().out
    assert main(args(run, tmp_path / "above", "--certify-below", "0.02", "--episodes", "3000")) == CERTIFIED_ABOVE
    result = anytime(tmp_path / "above")
    assert result["decision"] == "p > p0" and result["low"] > 0.02 and result["high"] >= P
    assert "certified: p > 0.02 at 95 %" in capsys.readouterr().out
    # p0 = p: no sequence can decide it; at the cap the run says so, exit 5.
    assert main(args(run, tmp_path / "cap", "--certify-below", f"{P:.6f}", "--episodes", "300")) == UNDECIDED
    result = anytime(tmp_path / "cap")
    assert result["decision"] == "undecided" and result["episodes"] == 300
    assert "undecided" in capsys.readouterr().out
    text = (tmp_path / "cap" / "report.md").read_text()
    assert "anytime-valid" in text and "valid for any AVF" in text


def test_precision_resumes_from_the_log_with_a_tighter_target(run: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]):  # fmt: skip
    out = tmp_path / "out"
    assert main(args(run, out, "--precision", "3", "--episodes", "4000")) == 0
    first = json.loads((out / "report.json").read_text())
    n1 = first["estimates"]["avf"]["anytime"]["episodes"]
    assert first["estimates"]["avf"]["anytime"]["stopped"] == "precision" and n1 < 4000
    assert main(args(run, out, "--precision", "2", "--episodes", "8000")) == 0
    second = json.loads((out / "report.json").read_text())
    result = second["estimates"]["avf"]["anytime"]
    assert result["stopped"] == "precision" and result["high"] <= 2**2 * result["low"]
    assert result["low"] <= P <= result["high"]
    # Every episode of the first run came from the log; only the rest ran.
    assert second["episodes"]["resumed_from_log"] >= n1
    assert second["episodes"]["run"] == result["episodes"] - n1
    # A cap too small for the target: exit 5, and the report says why it stopped; the command says what to do.
    capsys.readouterr()
    assert main(args(run, tmp_path / "small", "--precision", "1.1", "--episodes", "50")) == UNDECIDED
    assert anytime(tmp_path / "small")["stopped"] == "cap"
    said = [line for line in capsys.readouterr().out.splitlines() if line.startswith("avf: precision 1.1 not")]
    assert len(said) == 1 and said[0].endswith("; raise --episodes to go on")
    assert "--episodes" not in anytime(tmp_path / "small")["message"]  # the library's message names no flag


def test_bad_targets_are_one_line_exit_2(run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    out = ["--out", str(tmp_path / "bad")]
    for bad, message in [(["--precision", "1"], "--precision must be a factor rho > 1"),
                         (["--certify-below", "1.5"], "--certify-below must be a threshold p0 in (0, 1)"),
                         (["--precision", "2", "--certify-below", "0.1"], "not allowed with argument"),
                         (["--precision", "2", "--mode", "search"], "use --mode estimate or both")]:  # fmt: skip
        code = main(["--policy", str(run / "model.zip"), "--avf", str(run / "avf"), "--no-progress", *bad, *out])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and message in err[0], (bad, err)


def test_a_huge_cap_draws_the_plan_as_the_episodes_need_it(run: Path, tmp_path: Path):
    # The cap bounds the episodes, it does not size an up-front plan: 10^12 starts at once and stops at its target.
    for target in (["--precision", "2"], ["--certify-below", "0.5"]):
        out = tmp_path / target[0].strip("-")
        assert main(args(run, out, *target, "--episodes", "1000000000000", "--compare-vmc")) == 0
        result = anytime(out)
        assert result["stopped"] in ("precision", "below") and result["episodes"] < 20_000
        assert result["cap"] == 10**12 and result["low"] <= P <= result["high"]


def test_block_sequences_draw_only_the_blocks_read():
    from advgym.engine.episode import episode_seeds
    from advgym.estimation.anytime import BlockRows, EpisodeSeeds, vmc_items

    draws: list[int] = []
    items = vmc_items(lambda n, rng: (draws.append(n), rng.random((n, 2)))[1], 10**12, seed=3)
    first = items[:5]
    assert len(items) == 10**12 and draws == [4096] and first.shape == (5, 2)
    # The same rows as one eager draw of the first block (a prefix for every cap).
    np.testing.assert_array_equal(items[4090:4100][:6], vmc_items(lambda n, rng: rng.random((n, 2)), 4096, 3)[4090:])
    assert draws == [4096, 4096]
    np.testing.assert_array_equal(EpisodeSeeds(7, 10**12)[10:20], episode_seeds(7, 30)[10:20])
    rows = BlockRows(10, 4, lambda b: (np.arange(4) + 4 * b,))
    assert rows.column(0)[2:10].tolist() == list(range(2, 10)) and rows.blocks_drawn == 3
    with pytest.raises(TypeError, match="read by slices"):
        np.asarray(items)
