"""The example training scripts on bad input, a rerun into the same run directory and Ctrl-C: one line each."""

from __future__ import annotations

import importlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import default_sigint

from advgym import FailureDataset

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
TINY = ["--total-timesteps", "512", "--n-envs", "2", "--checkpoint-freq", "256"]


def _script(name: str, *args: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Run example ``name`` as its ``__main__`` does, in this process; its exit code and stderr."""
    sys.path.insert(0, str(EXAMPLES))
    try:
        module = importlib.import_module(name.removesuffix(".py"))
        common = importlib.import_module("_common")
    finally:
        sys.path.remove(str(EXAMPLES))
    capsys.readouterr()
    try:
        common.run(module.main, module.Config, list(args))
        code = 0
    except SystemExit as e:
        code = int(e.code or 0)
    return code, capsys.readouterr().err


def test_a_rerun_into_a_run_directory_is_refused_and_adds_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    assert _script("train_cartpole.py", "--run-dir", str(run), *TINY, capsys=capsys)[0] == 0
    recorded = len(FailureDataset.load(run / "dataset"))
    index = (run / "checkpoints" / "index.json").read_text()
    for script in ("train_cartpole.py", "train_hardened.py", "train_highway.py"):
        code, stderr = _script(script, "--run-dir", str(run), *TINY, capsys=capsys)
        assert code == 2, stderr
        assert stderr.strip() == (f"error: {run} already holds a run (dataset, checkpoints, model.zip): give a "
                                        "new --run-dir, or delete this one to start over")  # fmt: skip
    assert len(FailureDataset.load(run / "dataset")) == recorded
    assert (run / "checkpoints" / "index.json").read_text() == index


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--env-config", "{horizon: 3}"], "error: --env-config is not valid JSON"),
        (
            ["--env-config", '{"horizon": "abc"}'],
            "error: advgym/CartPole-v0 horizon must be an integer (default 200), got 'abc'",
        ),
        (["--net-arch", "[64, -1]"], "error: --net-arch must be a JSON list of positive layer sizes"),
        (["--beta", "2"], "error: beta (the fraction of episodes from the AVF proposal) must be in [0, 1], got 2.0"),
        (["--env-id", "nowhere/Nothing-v0"], "error: Namespace nowhere not found"),
    ],
)
def test_bad_options_to_train_hardened_end_in_one_line(
    tmp_path: Path, option: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, stderr = _script("train_hardened.py", "--run-dir", str(tmp_path / "run"), *TINY, *option, capsys=capsys)
    assert code == 2
    assert stderr.strip().splitlines()[-1].startswith(message), stderr


def test_ctrl_c_keeps_what_was_recorded_in_one_line(tmp_path: Path) -> None:
    run = tmp_path / "run"
    process = subprocess.Popen([sys.executable, str(EXAMPLES / "train_cartpole.py"), "--run-dir", str(run),
                                "--total-timesteps", "10000000", "--n-envs", "2"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (run / "dataset" / "meta.json").is_file():  # training has started
            assert process.poll() is None and time.monotonic() < deadline, "training did not start"
            time.sleep(0.2)
        time.sleep(3)  # a few hundred episodes, some of them not yet flushed
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 130
    assert stderr.strip().splitlines()[-1] == f"interrupted: the episodes recorded so far are kept in {run}"
    assert "Traceback" not in stderr
    assert len(FailureDataset.load(run / "dataset")) > 0  # flushed on the way out


def test_train_stock_ppo_records_the_stock_env_and_resumes_without_counting_twice(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # fmt: skip
    run = tmp_path / "run"
    ppo = '{"n_steps": 128, "batch_size": 64, "n_epochs": 1, "policy_kwargs": {"net_arch": [8]}}'
    args = ["--env-id", "InvertedDoublePendulum-v5", "--run-dir", str(run), "--checkpoint-freq", "256",
            "--ppo-kwargs", ppo]  # fmt: skip
    assert _script("train_stock_ppo.py", *args, "--total-timesteps", "512", capsys=capsys)[0] == 0
    first = FailureDataset.load(run / "dataset")
    assert first.meta["env_id"] == "advgym/StockLocomotion-v0"
    assert first.meta["env_config"]["env_id"] == "InvertedDoublePendulum-v5" and first.failure.any()
    (run / "model.zip").unlink()  # as if stopped after its last checkpoint, at 512 steps
    code, stderr = _script("train_stock_ppo.py", *args, "--total-timesteps", "768", capsys=capsys)
    assert code == 0, stderr
    resumed = FailureDataset.load(run / "dataset")
    # The episodes after the checkpoint were dropped and recorded again, once each.
    arrays = [np.load(shard) for shard in sorted((run / "dataset").glob("shard-*.npz"))]
    timesteps = np.concatenate([a["timestep"] for a in arrays])
    assert len(np.unique(timesteps)) == len(timesteps) and timesteps.max() <= 768 + 128
    assert len(resumed) > len(first) and resumed.meta["total_timesteps"] == 768
    assert json.loads((run / "train.json").read_text())["steps"] >= 768
