"""Where p comes from: p split over P_X's components, on CartPole's mixture with a failure rule known exactly."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import advgym  # noqa: F401  (registers the env ids)
from advgym.engine.envs import get_initial_condition_wrapper
from advgym.estimation import AVFEstimator, Seam, VMCEstimator
from advgym.report.components import component_shares, component_table

# CartPole's P_X: nominal box ±0.05 w.p. 0.95, wide box (pole angle ±0.06 rad) w.p. 0.05. Let an episode
# fail exactly when |pole_angle| > 0.05: only wide-box x can, so p_nominal = 0 and
# p_hard = 0.05 · P(|U(-0.06, 0.06)| > 0.05) = 0.05 / 6 ≈ 8.3e-3 = p.
P_HARD = 0.05 / 6


@pytest.fixture(scope="module")
def wrapper():
    return get_initial_condition_wrapper(gym.make("advgym/CartPole-v0"))


def fails(x: np.ndarray) -> np.ndarray:
    return np.abs(np.asarray(x)[:, 2]) > 0.05


def evaluate(items: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    return fails(items)


def test_importance_sampling_split_adds_up_and_covers_the_truth(wrapper) -> None:
    estimator = AVFEstimator(None, floor=0.1, normalizer_samples=200_000)
    score = lambda x: np.where(np.abs(x[:, 2]) > 0.04, 0.9, 0.01)  # noqa: E731  (an AVF that knows roughly where)
    record = estimator.run(Seam(wrapper.sample_initial_conditions, evaluate, score=score), episodes=400, seed=1)
    shares = component_shares(wrapper, seed=0)
    rows = component_table(wrapper.component_of(record.initial_conditions), record.failure, shares, record.plan)
    by = {r["component"]: r for r in rows}
    assert list(by) == ["nominal", "hard"]  # largest share of P_X first
    assert sum(r["p"] for r in rows) == pytest.approx(record.estimate.p)  # a partition: the p_c add up to p
    assert sum(r["episodes"] for r in rows) == 400 and sum(r["failures"] for r in rows) == record.estimate.failures
    assert by["nominal"]["failures"] == 0 and by["nominal"]["p"] == 0.0 and by["hard"]["share_of_p"] == 1.0
    # The interval is the estimator's own (measured to cover; 95 %), so at this fixed seed it holds p_hard.
    assert by["hard"]["ci_low"] <= P_HARD <= by["hard"]["ci_high"]
    # π_hard from 1e5 draws: sd √(0.05 · 0.95 / 1e5) ≈ 7e-4; allow 5 sd. The rate within hard is ≈ 1/6.
    assert by["hard"]["share_of_P_X"] == pytest.approx(0.05, abs=3.5e-3)
    assert by["hard"]["rate"]["ci_low"] <= 1 / 6 <= by["hard"]["rate"]["ci_high"]


def test_vmc_split_counts_each_components_episodes(wrapper) -> None:
    record = VMCEstimator().run(Seam(wrapper.sample_initial_conditions, evaluate), episodes=4000, seed=2)
    labels = wrapper.component_of(record.initial_conditions)
    rows = component_table(labels, record.failure, {"nominal": 0.95, "hard": 0.05})
    by = {r["component"]: r for r in rows}
    assert by["hard"]["episodes"] == int((labels == "hard").sum()) and by["hard"]["failures"] == int(
        record.failure.sum()
    )
    # VMC: p_c is the share of all episodes that failed from c, with its exact interval.
    assert by["hard"]["p"] == pytest.approx(record.failure.mean())
    assert by["hard"]["ci_low"] <= P_HARD <= by["hard"]["ci_high"]


def test_bad_input_is_one_line() -> None:
    with pytest.raises(ValueError, match="labels and failure must have one shape"):
        component_table(np.array(["a", "b"], dtype=object), np.array([True]), {"a": 1.0})
