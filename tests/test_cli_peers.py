"""advgym-evaluate --method cem, cem-avf, ams end to end on Synthetic-v0 (p exact): truth, resume, bad input."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from advgym.wrappers.synthetic import SyntheticScenario

from advgym.cli import main

SYNTHETIC = {"radius": 0.2, "width": 0.005, "action_scales": [1.0, 1.0]}
P = SyntheticScenario(**SYNTHETIC).true_failure_probability()  # ≈ 0.126, whatever the policy does


@pytest.fixture(scope="module")
def run(synthetic_run_factory: Callable[[dict[str, Any]], Path]) -> Path:
    return synthetic_run_factory(SYNTHETIC)


def args(run: Path, out: Path, method: str, *more: str) -> list[str]:
    return ["--policy", str(run / "model.zip"), "--avf", str(run / "avf"), "--env-config", json.dumps(SYNTHETIC),
            "--mode", "estimate", "--method", method, "--workers", "1", "--no-progress", "--no-video",
            "--out", str(out), *more]  # fmt: skip


@pytest.mark.parametrize(("method", "name", "episodes"), [("cem", "cem", 400), ("cem-avf", "cem+avf", 400),
                                                          ("ams", "ams", 2000)])  # fmt: skip
def test_peer_method_reports_an_estimate_near_the_truth_and_resumes(
    run: Path, tmp_path: Path, method: str, name: str, episodes: int
) -> None:
    command = args(run, tmp_path / "out", method, "--episodes", str(episodes))
    assert main(command) == 0
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    est = report["estimates"][name]
    assert est["method"] == name and est["episodes"] <= episodes and est["assumption"]
    # Unbiased (cem) or consistent (ams) with the reported standard error: within 4 of them of the truth.
    assert abs(est["p"] - P) < 4 * est["std_error"] + 1e-12
    # Rerun into the same directory: every episode is answered by the log, the same estimate.
    assert main(command) == 0
    again = json.loads((tmp_path / "out" / "report.json").read_text())["estimates"][name]
    assert again["p"] == est["p"] and again["episodes"] == est["episodes"]


def test_peer_methods_only_estimate(run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    command = args(run, tmp_path / "out", "cem", "--episodes", "100")
    command[command.index("estimate")] = "search"
    assert main(command) == 2
    assert "estimator cem is a fixed-budget risk estimate" in capsys.readouterr().err
