"""Risk over training: ``--mode select`` plots p against timesteps and writes it into the run's TensorBoard log."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from stable_baselines3 import PPO
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import advgym  # noqa: F401  (registers the env ids)
from advgym import AVFDataCallback, AVFTrainer, FailureDataset, make_training_env
from advgym.cli import main

# Synthetic-v0 with a wide failure disc: one-step episodes, so training and every estimate cost seconds.
SYNTHETIC = {"radius": 0.2, "width": 0.005, "action_scales": [1.0, 0.5]}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """PPO on Synthetic-v0 with the callback, checkpoints every 512 steps and TensorBoard in <run>/tb (≈ 5 s)."""
    torch.set_num_threads(1)
    run = tmp_path_factory.mktemp("risk-run")
    env = make_training_env("advgym/Synthetic-v0", n_envs=4, seed=0, env_kwargs=SYNTHETIC)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=256, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={"net_arch": [8]}, tensorboard_log=str(run / "tb"))  # fmt: skip
    model.learn(1536, callback=AVFDataCallback(run, checkpoint_freq=512))
    model.save(run / "model.zip")
    AVFTrainer("mlp", max_steps=200, seed=0).fit(FailureDataset.load(run / "dataset")).save(run / "avf")
    return run


def scalars(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    events = EventAccumulator(str(log_dir))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def test_select_writes_the_risk_curve_and_tensorboard_scalars(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "select"
    args = ["--policy", str(run_dir / "model.zip"), "--avf", str(run_dir / "avf"), "--mode", "select",
            "--episodes", "60", "--workers", "1", "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    risk = report["risk_over_training"]
    index = json.loads((run_dir / "checkpoints" / "index.json").read_text())
    # Every checkpoint of the index at its timesteps; model.zip, not in the index, was saved at 1536 steps
    # like the last checkpoint, so it adds no point (TensorBoard keeps one value per step).
    steps = sorted(e["timesteps"] for e in index)
    assert steps == [512, 1024, 1536]
    assert [p["timesteps"] for p in risk["points"]] == steps
    by_name = {r["name"]: r for r in report["selection"]}
    for point in risk["points"]:
        assert point["p"] == by_name[point["name"]]["p"] and point["ci_high"] == by_name[point["name"]]["ci_high"]
    assert (out / "risk_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "risk_curve.png" in report["files"][
        "plots"
    ]
    assert "![risk_curve](risk_curve.png)" in (out / "report.md").read_text()
    # The scalars are in the run's own TensorBoard run (SB3's PPO_1), beside its training scalars.
    assert Path(risk["tensorboard_dir"]) == run_dir / "tb" / "PPO_1"
    logged = scalars(run_dir / "tb" / "PPO_1")
    assert "rollout/ep_rew_mean" in logged or "time/fps" in logged  # SB3's own, in the same run
    for tag in ("p", "ci_high"):
        expected = [(p["timesteps"], pytest.approx(p[tag], rel=1e-6)) for p in risk["points"]]
        assert logged[f"advgym/eval/{tag}"] == expected
    # A second run of the same evaluation replaces its scalars rather than adding a second copy.
    assert main(args) == 0
    assert len(scalars(run_dir / "tb" / "PPO_1")["advgym/eval/p"]) == len(steps)


def test_without_a_tensorboard_log_the_scalars_go_beside_the_report(run_dir: Path, tmp_path: Path) -> None:
    from advgym.report.risk_curve import tensorboard_dir, write_tensorboard

    assert tensorboard_dir(None, tmp_path) == tmp_path / "tb"
    assert tensorboard_dir(tmp_path / "no-run", tmp_path) == tmp_path / "tb"
    points = [{"timesteps": 10, "p": 0.5, "ci_low": 0.1, "ci_high": 0.9, "certified_high": None}]
    write_tensorboard(points, tmp_path / "tb", "key")
    assert scalars(tmp_path / "tb")["advgym/eval/ci_high"] == [(10, pytest.approx(0.9))]
    assert "advgym/eval/certified_high" not in scalars(tmp_path / "tb")  # None is not written
