"""examples/train_humanoid.py with AVF-guided hardening: real PPO on the real humanoid (slow)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from advgym.data.dataset import FailureDataset

REPO = Path(__file__).resolve().parents[1]
CKPT = REPO / "examples" / "agents" / "humanoid_evalpx_s0" / "checkpoints" / "ckpt-001000000.zip"


@pytest.mark.slow
def test_curriculum_run_refits_and_records_proposal_episodes(tmp_path: Path) -> None:
    # A 1M-step agent with large exploration noise fails often enough for the AVF to be fitted at
    # the first refit; from then on about β of the episodes start from its proposal.
    run = tmp_path / "run"
    command = [sys.executable, str(REPO / "examples" / "train_humanoid.py"), "--run-dir", str(run),
               "--total-timesteps", "40000", "--checkpoint-freq", "20000", "--max-noise", "0.5",
               "--init-from", str(CKPT), "--curriculum-beta", "0.5", "--curriculum-refit-every", "20000"]  # fmt: skip
    subprocess.run(command, check=True, cwd=REPO, capture_output=True, text=True, timeout=900)
    refits = json.loads((run / "curriculum" / "refits.json").read_text())
    assert [r["timestep"] for r in refits] == [20000, 40000]
    assert refits[0]["fitted"], refits[0]
    dataset = FailureDataset.load(run / "dataset")
    assert dataset.timestep is not None and dataset.source is not None
    after = dataset.timestep > 20000
    assert not dataset.source[~after].any()  # before the first fit every x comes from P_X
    share = dataset.source[after].mean()
    n = int(after.sum())
    assert n >= 50
    assert abs(share - 0.5) < 4 * np.sqrt(0.25 / n), (share, n)
