"""The guide 'Your own env' runs as shown: its files train a policy with plain SB3, advgym-evaluate takes the id."""

from __future__ import annotations

import json
import re
import runpy
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import advgym
from advgym.cli import main
from advgym.engine.envs import get_initial_condition_wrapper

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "guide" / "your-own-env.md"
EXAMPLE = ROOT / "examples" / "custom_env"


@pytest.fixture
def drift_env(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.syspath_prepend(str(EXAMPLE))
    sys.modules.pop("drift_env", None)
    import drift_env

    yield drift_env
    sys.modules.pop("drift_env", None)
    advgym.wrappers.WRAPPED_ENVS.pop("Drift-v0", None)
    gym.registry.pop("Drift-v0", None)


def test_the_guide_shows_the_example_files() -> None:
    included = re.findall(r'^--8<-- "([^"]+)"$', GUIDE.read_text(), re.MULTILINE)
    assert included == ["examples/custom_env/drift_env.py", "examples/custom_env/train_drift.py"]


def test_the_domain_keeps_the_contract(drift_env) -> None:
    """Same spaces as the user's env; same x and seed replay; P_X is what DriftEnv.reset draws."""
    domain, stock = advgym.wrappers.make_domain("Drift-v0"), gym.make("Drift-v0")
    assert domain.observation_space == stock.observation_space and domain.action_space == stock.action_space
    wrapper = get_initial_condition_wrapper(domain)
    x = np.array([0.7, 0.9])

    def run(seed: int) -> list[float]:
        obs, _ = domain.reset(seed=seed, options={"initial_condition": x})
        trace = [float(obs[0])]
        for _ in range(20):
            obs, *_ = domain.step(1)
            trace.append(float(obs[0]))
        return trace

    assert run(3) == run(3) and run(3) != run(4)  # the seed fixes the gusts
    starts = np.array([stock.reset(seed=s)[0] for s in range(400)])
    ours = wrapper.sample_initial_conditions(400, np.random.default_rng(0))
    # Both uniform on the same box: the means agree within 4 standard errors (sd of U[a, b] is (b - a)/sqrt(12)).
    se = np.array([1.6, 2.0]) / np.sqrt(12) * np.sqrt(2 / 400)
    assert np.all(np.abs(starts.mean(axis=0) - ours.mean(axis=0)) < 4 * se)


def test_train_then_evaluate_as_the_guide_says(
    drift_env, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:  # fmt: skip
    model = tmp_path / "drift.zip"
    monkeypatch.setattr(sys, "argv", ["train_drift.py", str(model), "512"])
    runpy.run_path(str(EXAMPLE / "train_drift.py"), run_name="__main__")
    assert model.is_file()
    out = tmp_path / "out"
    argv = ["--policy", str(model), "--env", "drift_env:Drift-v0", "--mode", "estimate", "--episodes", "40",
            "--continuation-episodes", "40", "--workers", "1", "--no-progress", "--no-video",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["inputs"]["env_id"] == "advgym/Custom-v0"
    assert report["inputs"]["env_config"] == {"entry_point": "drift_env:DriftDomain"}
    # The reported estimate: the AVF's, or plain Monte Carlo's where the AVF fitted on 40 continuation episodes
    # fails the quality gate (docs/statistics.md, "Never worse than plain Monte Carlo").
    ((method, estimate),) = report["estimates"].items()
    assert method in ("avf", "safeguard-vmc")
    assert 0.0 <= estimate["ci_low"] <= estimate["p"] <= estimate["ci_high"] <= 1.0
