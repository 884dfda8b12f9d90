"""benchmarks/curriculum_mix.py: per stretch of training, which P_X component and source the episodes started from."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from curriculum_mix import main, mix

import advgym  # noqa: F401
from advgym.data.dataset import FailureDataset
from advgym.engine.envs import get_initial_condition_wrapper, make_env


def _dataset(directory: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A CartPole dataset of 400 episodes in two 100-step bins, with known components, sources and failures."""
    env = make_env(gym.make("advgym/CartPole-v0", hard_fraction=0.3))
    wrapper = get_initial_condition_wrapper(env)
    rng = np.random.default_rng(0)
    x, _ = wrapper.sample_components(400, rng)
    labels = wrapper.component_of(x)  # the component mix() labels x with: the likelier of the two boxes
    timestep = np.repeat([50, 150], 200)
    source = (rng.random(400) < 0.25).astype(np.int8)
    failure = rng.random(400) < np.where(labels == "hard", 0.6, 0.1)
    names = [f"x{i}" for i in range(x.shape[1])]
    meta = {"env_id": "advgym/CartPole-v0", "env_config": wrapper.config(), "initial_condition_names": names,
            "theta_names": ["progress", "noise"]}  # fmt: skip
    FailureDataset(x, np.zeros((400, 2)), failure, meta, timestep=timestep, source=source).save(directory / "dataset")
    env.close()
    return labels, timestep, source, failure


def test_shares_and_rates_are_the_datasets_counts(tmp_path: Path) -> None:
    labels, timestep, source, failure = _dataset(tmp_path)
    result = mix(tmp_path, 100)
    assert result["components"] == sorted(set(labels.tolist()))
    assert [b["episodes"] for b in result["bins"]] == [200, 200]
    for b, rows in zip(result["bins"], (timestep < 100, timestep >= 100), strict=True):
        prop = rows & (source == 1)
        assert b["proposal"] == pytest.approx(prop.sum() / rows.sum())
        for name in result["components"]:
            c = rows & (labels == name)
            assert b[name]["episodes"] == c.sum()
            assert b[name]["share"] == pytest.approx(c.sum() / rows.sum())
            assert b[name]["share_of_proposal"] == pytest.approx((c & prop).sum() / prop.sum())
            assert b[name]["failure_rate"] == pytest.approx(failure[c].mean())
        assert sum(b[name]["share"] for name in result["components"]) == pytest.approx(1.0)


def test_a_directory_without_a_dataset_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([str(tmp_path), "--name", "unused"])
    assert exit_info.value.code == 2
    assert "has no dataset/ directory" in capsys.readouterr().err
