"""advgym-evaluate --estimator adaptive end to end on Synthetic-v0 (p exact): report, truth, resume, bad input."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from advgym.wrappers.synthetic import SyntheticScenario

from advgym.cli import main
from advgym.estimation import AdaptiveAVFEstimator
from advgym.estimation.stratified import ADAPTIVE_INTERVAL_ASSUMPTION

SYNTHETIC = {"radius": 0.2, "width": 0.005, "action_scales": [1.0, 1.0]}
# The same P_X, its draws labelled "near" (the box [0.25, 0.75]² around the disc) and "far": two components.
NEAR = {**SYNTHETIC, "near": 0.25}
P = SyntheticScenario(**SYNTHETIC).true_failure_probability()  # ≈ 0.126, whatever the policy does
EPISODES = 400
INTERRUPT_AFTER = 120  # episodes logged before Ctrl-C: the first stage's 100 and 20 of the second's


@pytest.fixture(scope="module")
def run(synthetic_run_factory: Callable[[dict[str, Any]], Path]) -> Path:
    """A run directory on Synthetic-v0: PPO with the callback for 2048 one-step episodes, and a fitted AVF (≈ 5 s)."""
    return synthetic_run_factory(SYNTHETIC)


def args(run: Path, out: Path, *more: str, env_config: dict[str, Any] = NEAR) -> list[str]:
    return ["--policy", str(run / "model.zip"), "--avf", str(run / "avf"), "--env-config", json.dumps(env_config),
            "--mode", "estimate", "--estimator", "adaptive", "--workers", "1", "--no-progress", "--no-video",
            "--out", str(out), *more]  # fmt: skip


@pytest.fixture(scope="module")
def adaptive(run: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    """One uninterrupted adaptive estimate of EPISODES episodes, with VMC beside it (≈ 3 s)."""
    out = tmp_path_factory.mktemp("adaptive") / "out"
    command = args(run, out, "--episodes", str(EPISODES), "--compare-vmc")
    assert main(command) == 0
    return out, command


def test_report_names_the_estimator_its_stages_and_assumption_and_p_is_near_the_truth(
    adaptive: tuple[Path, list[str]],
) -> None:
    out, _ = adaptive
    report = json.loads((out / "report.json").read_text())
    assert report["settings"]["estimator"] == "adaptive" and report["settings"]["alpha"] == "pilot"
    assert set(report["estimates"]) == {"avf-adaptive", "vmc"}
    assert report["episodes"]["per_phase"]["estimate/avf-adaptive"]["episodes"] == EPISODES
    est = report["estimates"]["avf-adaptive"]
    assert est["method"] == "avf-adaptive" and est["episodes"] == EPISODES
    assert est["assumption"] == ADAPTIVE_INTERVAL_ASSUMPTION
    # The stages and their allocation: sizes fixed by T, both components in each, α = ½ in the first.
    design = est["design"]
    assert design["description"] == AdaptiveAVFEstimator(None).describe()
    stages = design["stages"]
    assert [s["episodes"] for s in stages] == AdaptiveAVFEstimator(None).stage_sizes(EPISODES).tolist() == [100, 300]
    assert [s["weight"] for s in stages] == [0.25, 0.75]
    for stage in stages:
        assert [c["component"] for c in stage["cells"]] == ["far", "near"]
        assert sum(c["episodes"] for c in stage["cells"]) == stage["episodes"]
    assert all(c["alpha"] == 0.5 for c in stages[0]["cells"])
    assert sum(c["failures"] for s in stages for c in s["cells"]) == est["failures"]
    # A prefix is an estimate only at a stage's end: the running curve has one point per stage.
    assert est["running"]["episodes"] == [100, 400] and est["running"]["p"][-1] == pytest.approx(est["p"])
    # The truth: the estimator is unbiased, so p̂ lies within 4 of its own standard errors (from its ≈ 330
    # failures) of p but for a chance below 1e-4 (normal p̂); certified_high holds for any AVF at 95 %.
    assert abs(est["p"] - P) < 4 * est["std_error"] and est["std_error"] < 0.1 * P
    assert est["certified_high"] >= P
    # Where p comes from: the same estimator on the same episodes, one component's failures at a time.
    rows = {r["component"]: r for r in report["p_by_component"]["avf-adaptive"]}
    assert sum(r["p"] for r in rows.values()) == pytest.approx(est["p"])
    assert rows["far"]["failures"] == 0 and rows["near"]["failures"] == est["failures"]
    # The failure modes split p̂ by the adaptive estimator's own weights.
    assert sum(m["share_of_p"] for m in report["failure_modes"]) == pytest.approx(1.0)
    md = (out / "report.md").read_text()
    assert "| avf-adaptive |" in md and "## avf-adaptive: stages and allocation over P_X's components" in md
    assert f"- avf-adaptive: the 95% CI {ADAPTIVE_INTERVAL_ASSUMPTION}" in md and design["description"] in md
    assert "stages and allocation" in (out / "report.html").read_text()


def test_interrupted_adaptive_estimate_resumes_to_the_same_result(
    adaptive: tuple[Path, list[str]], tmp_path: Path,
    ctrl_c_after: Callable[[int], contextlib.AbstractContextManager[None]],
) -> None:  # fmt: skip
    full_out, full_args = adaptive
    out = tmp_path / "resumed"
    command = [a if a != str(full_out) else str(out) for a in full_args]
    # Ctrl-C in the second stage, whose proposals depend on the first stage's outcomes.
    with ctrl_c_after(INTERRUPT_AFTER):
        assert main(command) == 130
    assert len((out / "episodes.jsonl").read_text().splitlines()) == INTERRUPT_AFTER
    # The same command again reads the first stage from the log, so it draws the same second stage.
    assert main(command) == 0
    resumed = json.loads((out / "report.json").read_text())
    full = json.loads((full_out / "report.json").read_text())
    assert resumed["estimates"] == full["estimates"]
    assert resumed["episodes"]["resumed_from_log"] == INTERRUPT_AFTER
    assert resumed["episodes"]["run"] == 2 * EPISODES - INTERRUPT_AFTER  # the rest, and VMC's
    assert (out / "failures.csv").read_text() == (full_out / "failures.csv").read_text()


def test_alpha_fixes_the_exponent_in_every_stage(run: Path, tmp_path: Path) -> None:
    assert main(args(run, tmp_path / "out", "--episodes", "60", "--alpha", "1")) == 0
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    design = report["estimates"]["avf-adaptive"]["design"]
    assert report["settings"]["alpha"] == 1.0 and design["description"].endswith("α = 1")
    assert {c["alpha"] for s in design["stages"] for c in s["cells"]} == {1.0}


def test_what_the_adaptive_estimator_cannot_do_is_one_line_exit_2(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bad"
    for more, env_config, message in [
        (["--precision", "3"], NEAR, "--estimator adaptive is a fixed-budget design"),
        (["--certify-below", "0.1"], NEAR, "--estimator adaptive is a fixed-budget design"),
        (["--mode", "search"], NEAR, "--estimator adaptive runs the risk estimation; use --mode estimate or both"),
        (["--mode", "select"], NEAR, "use --mode estimate or both, not select"),
        ([], SYNTHETIC, "stratifies by the components of P_X"),  # Synthetic-v0 without near: one component
        (["--estimator", "nope"], NEAR, "invalid choice: 'nope'"),
    ]:  # fmt: skip
        code = main(args(run, out, *more, env_config=env_config))
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and err[0].startswith("advgym-evaluate: error: "), (more, err)
        assert message in err[0] and "Traceback" not in err[0], (more, err)
