"""examples/train_highway.py --algo dqn: real DQN on the real highway domain, a few hundred steps."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from stable_baselines3 import DQN

from advgym.data.dataset import FailureDataset

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "examples" / "train_highway.py"


def test_dqn_run_writes_a_dqn_model_and_its_training_episodes(tmp_path: Path) -> None:
    run = tmp_path / "run"
    command = [sys.executable, str(SCRIPT), "--algo", "dqn", "--run-dir", str(run), "--total-timesteps", "400",
               "--n-envs", "2", "--checkpoint-freq", "200", "--seed", "0"]  # fmt: skip
    subprocess.run(command, check=True, cwd=REPO, capture_output=True, text=True, timeout=600)
    model = DQN.load(run / "model.zip", device="cpu")  # our own file from this test: trusted
    assert model.num_timesteps >= 400
    dataset = FailureDataset.load(run / "dataset")
    assert len(dataset) >= 10  # 20-step episodes at most, so 400 steps end at least 20 of them
    assert dataset.meta["algorithm"] == "DQN"


def test_an_unknown_algorithm_or_a_dqn_continuation_is_a_one_line_error(tmp_path: Path) -> None:
    for extra, message in ((["--algo", "sac"], "--algo must be ppo or dqn"),
                           (["--algo", "dqn", "--continue-training"], "--continue-training is PPO only")):  # fmt: skip
        command = [sys.executable, str(SCRIPT), "--run-dir", str(tmp_path / "run"), *extra]
        result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=120)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and len(lines) == 1 and lines[0].startswith(f"error: {message}"), result.stderr
        assert not (tmp_path / "run").exists()  # refused before anything is written
