"""The headline rule "never worse than plain Monte Carlo", measured on a domain whose p is known exactly.

docs/statistics.md states the rule. Here: a policy whose failures are not rare for the budget (Synthetic-v0, p ≈ 0.053)
(p ≈ 0.080, near the 0.074 of highway-env's DQN recipe on its own highway-fast-v0) is evaluated from scratch,
continuation data and all, over many seeds. The continuation must stop early, the
headline must be plain Monte Carlo on the evaluation's own fresh episodes, its 95 % interval must cover the exact p
as often as a 95 % interval should, and it must be at most 1.25× as wide as plain MC's Clopper-Pearson interval
at the same total episodes, continuation included.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from scipy.stats import beta
from stable_baselines3 import PPO

from advgym.data.continuation import NOISE_FREE_PROBE
from advgym.data.dataset import FailureDataset
from advgym.data.rundir import resolve_inputs
from advgym.engine.envs import get_initial_condition_wrapper
from advgym.evaluation.pipeline import evaluate
from advgym.evaluation.settings import EvaluationSettings

SYNTHETIC = "advgym/Synthetic-v0"
# A disc of radius 0.16 in the unit square, both actions alike: p = π 0.16² ≈ 0.080 whatever the noise.
COMMON = {"dim": 2, "center": [0.5, 0.5], "radius": 0.16, "width": 0.005, "action_scales": [1.0, 1.0]}
EPISODES = 200
MARGIN = 1.25


def clopper_pearson_width(failures: int, n: int) -> float:
    low = 0.0 if failures == 0 else float(beta.ppf(0.025, failures, n - failures + 1))
    high = 1.0 if failures == n else float(beta.ppf(0.975, failures + 1, n - failures))
    return high - low


def _coverage(tmp_path: Path, seeds: range) -> tuple[int, list[tuple[bool, float]], float]:
    torch.manual_seed(0)
    model = tmp_path / "model.zip"
    PPO("MlpPolicy", gym.make(SYNTHETIC, **COMMON), n_steps=64, seed=0, device="cpu",
        policy_kwargs={"net_arch": [8]}).save(model)  # fmt: skip
    truth = get_initial_condition_wrapper(gym.make(SYNTHETIC, **COMMON)).true_failure_probability()
    inputs = resolve_inputs(model, SYNTHETIC, COMMON)
    covered, ratios = 0, []
    for seed in seeds:
        settings = EvaluationSettings(mode="estimate", episodes=EPISODES, seed=seed, workers=1)
        result = evaluate(inputs, tmp_path / f"out{seed}", settings, progress=False)
        assert result.avf is None and "not rare for this budget" in result.avf_info["reason"]
        headline = result.estimates["vmc"]
        assert headline.episodes == EPISODES  # fresh episodes only: none of the continuation's is counted
        covered += headline.ci_low <= truth <= headline.ci_high
        total = result.cost["total_episodes"]
        # Plain MC on the same total episodes, at the headline's own failure rate.
        width = clopper_pearson_width(round(headline.p * total), total)
        noise = FailureDataset.load(result.dataset_info["path"]).theta[:, 1]
        ratios.append((bool(noise.max() > 0), (headline.ci_high - headline.ci_low) / width))
    return covered, ratios, truth


def _check(covered: int, runs: int, ratios: list[tuple[bool, float]]) -> None:
    # A 95 % interval covers at least 95 % of the time (Clopper-Pearson: more). The count of covering runs is
    # Binomial(runs, ≥ 0.95): its sd is sqrt(runs · 0.95 · 0.05); we allow 3 sd below 0.95 · runs.
    assert covered >= 0.95 * runs - 3 * np.sqrt(runs * 0.95 * 0.05)
    # The width promise, run by run, whenever the continuation stopped on noise-free episodes alone (it does unless
    # the first 40 saw no failure, probability (1 - p)^NOISE_FREE_PROBE ≈ 3.5 % here; then the "never fails" probe
    # at the largest noise runs first, 59 episodes more, and the ratio is at most ≈ 1.5: 1.46 in 300 runs).
    short = [ratio for noisy, ratio in ratios if not noisy]
    assert NOISE_FREE_PROBE == 40
    assert len(short) >= runs * (1 - 0.035) - 3 * np.sqrt(runs * 0.035 * 0.965)
    assert max(short) <= MARGIN and max(ratio for _, ratio in ratios) <= 1.5


def test_a_policy_whose_failures_are_not_rare_gets_plain_mc_and_covers(tmp_path: Path) -> None:
    runs = 20
    covered, ratios, truth = _coverage(tmp_path, range(runs))
    assert truth == pytest.approx(np.pi * 0.16**2, rel=0.01)
    _check(covered, runs, ratios)


@pytest.mark.slow
def test_the_rule_covers_over_300_runs(tmp_path: Path) -> None:
    runs = 300
    covered, ratios, _ = _coverage(tmp_path, range(100, 100 + runs))
    values = [ratio for _, ratio in ratios]
    noisy = sum(n for n, _ in ratios)
    print(f"coverage {covered}/{runs}, width ratio to plain MC at the same cost: median {np.median(values):.3f}, "
          f"max {max(values):.3f}, above {MARGIN}: {sum(v > MARGIN for v in values)}; the never-fails probe ran in "
          f"{noisy}")  # fmt: skip
    _check(covered, runs, ratios)
