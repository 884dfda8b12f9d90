"""benchmarks/p_curve.py: p of every checkpoint of a run, resumable, on the committed CartPole run."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import p_curve
from harness.agents import REPO

from advgym.engine.envs import EnvSpec
from advgym.estimation import RolloutOptions, VMCEstimator

RUN = REPO / "examples" / "agents" / "cartpole"


def test_curve_lists_every_policy_matches_vmc_and_resumes(tmp_path: Path) -> None:
    argv = [str(RUN), "--name", "t", "--episodes", "40", "--seed", "3", "--results", str(tmp_path)]
    assert p_curve.main(argv) == 0
    results = json.loads((tmp_path / "p_curve_t.json").read_text())
    rows = results["runs"]["examples/agents/cartpole"]
    # The four tagged checkpoints and the final model (100k steps, from config.json), oldest first.
    assert [r["timesteps"] for r in rows] == [20_000, 40_000, 60_000, 80_000, 100_000]
    assert rows[-1]["policy"] == "model.zip"
    # Each row is VMC at that seed: the same x and episode seeds as VMCEstimator gives directly.
    first = VMCEstimator().estimate(
        str(RUN / "checkpoints" / "ckpt-000020000.zip"),
        EnvSpec("advgym/CartPole-v0").make,
        episodes=40,
        seed=3,
        rollout=RolloutOptions(workers=1, progress=False),
    )
    assert (rows[0]["failures"], rows[0]["episodes"]) == (first.failures, 40)
    assert np.isclose(rows[0]["ci_high"], first.ci_high)
    assert "| 20,000 |" in (tmp_path / "p_curve_t.md").read_text()
    assert (tmp_path / "p_curve_t.png").stat().st_size > 0

    # A second run measures nothing again: every file's hash is on record.
    stamp = {r["sha256"]: r["seconds"] for r in rows}
    assert p_curve.main(argv) == 0
    again = json.loads((tmp_path / "p_curve_t.json").read_text())["runs"]["examples/agents/cartpole"]
    assert {r["sha256"]: r["seconds"] for r in again} == stamp

    # Another results name with the same settings reuses the measurements; other settings do not.
    assert p_curve.main([*argv[:2], "t2", *argv[3:]]) == 0
    other = json.loads((tmp_path / "p_curve_t2.json").read_text())["runs"]["examples/agents/cartpole"]
    assert {r["sha256"]: r["seconds"] for r in other} == stamp
    assert p_curve.measured_elsewhere(tmp_path, {"episodes": 41, "seed": 3, "env_config": {}}) == {}
