"""Hopeless and perfect policies are answered, not refused: the continuation data stops early, p is plain MC."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from advgym.cli import main
from advgym.data.continuation import HOPELESS_MIN_EPISODES, NOISE_FREE_PROBE, PERFECT_MIN_EPISODES, EarlyStop
from advgym.engine.envs import get_initial_condition_wrapper

SYNTHETIC = "advgym/Synthetic-v0"
# One dimension, both actions alike: x is uniform on [0, 1] and fails with probability f*(x), ≈ 1 on [0.05, 0.95].
HOPELESS = {"dim": 1, "center": [0.5], "radius": 0.45, "width": 0.001, "action_scales": [1.0, 1.0]}
# No action ever fails (scales 0): p = 0 exactly, whatever the noise.
PERFECT = {"dim": 1, "action_scales": [0.0, 0.0]}


def untrained_ppo(path: Path, env_config: dict[str, object]) -> Path:
    """An SB3 PPO zip saved without training (on Synthetic its action does not matter: both fail alike)."""
    torch.manual_seed(0)
    PPO("MlpPolicy", gym.make(SYNTHETIC, **env_config), n_steps=64, seed=0, device="cpu",
        policy_kwargs={"net_arch": [8]}).save(path)  # fmt: skip
    return path


def _evaluate(tmp_path: Path, env_config: dict[str, object], episodes: int) -> dict:
    model = untrained_ppo(tmp_path / "model.zip", env_config)
    out = tmp_path / "out"
    args = ["--policy", str(model), "--env", SYNTHETIC, "--env-config", json.dumps(env_config), "--mode", "both",
            "--episodes", str(episodes), "--workers", "1", "--no-progress", "--no-video",
            "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    return json.loads((out / "report.json").read_text())


def test_a_policy_that_fails_nearly_always_is_answered_by_plain_mc(tmp_path: Path) -> None:
    truth = get_initial_condition_wrapper(gym.make(SYNTHETIC, **HOPELESS)).true_failure_probability()
    report = _evaluate(tmp_path, HOPELESS, episodes=400)
    # The rule fires at its first check: 20 episodes without noise, ≈ 90 % of them failures.
    assert report["avf"]["cost"]["continuation_episodes"] == HOPELESS_MIN_EPISODES
    assert report["avf"]["source"] == "none" and "failures are not rare" in report["avf"]["reason"]
    est = report["estimates"]["vmc"]
    assert est["episodes"] == 400 and report["search"]["vmc"]["episodes"] == 1
    # Plain MC at T = 400: sd = sqrt(p (1 - p) / T) ≈ 0.015; the 95 % interval covers the exact p, and the
    # estimate is within 4 sd of it (a fixed seed: a check that cannot flake).
    assert est["ci_low"] <= truth <= est["ci_high"]
    assert abs(est["p"] - truth) < 4 * np.sqrt(truth * (1 - truth) / 400)


def test_a_policy_that_never_fails_is_answered_by_plain_mc(tmp_path: Path) -> None:
    report = _evaluate(tmp_path, PERFECT, episodes=300)
    # 40 episodes without noise, then 59 at the largest level, none failing: the rule fires.
    assert report["avf"]["cost"]["continuation_episodes"] == NOISE_FREE_PROBE + PERFECT_MIN_EPISODES
    assert "no failure to learn an AVF from" in report["avf"]["reason"]
    est = report["estimates"]["vmc"]
    assert est["p"] == 0.0 and est["failures"] == 0 and est["ci_low"] == 0.0
    assert est["ci_high"] == pytest.approx(1 - 0.025 ** (1 / 300), rel=1e-6)  # Clopper-Pearson at 0 of 300
    assert report["search"]["vmc"]["found"] is False


@pytest.mark.parametrize(
    ("f0", "n0", "fires"),
    [(20, 20, True), (16, 20, True), (13, 20, False), (19, 19, False), (60, 100, True), (55, 100, False)],
)
def test_the_hopeless_rule_is_a_one_sided_clopper_pearson_bound_above_one_half(f0: int, n0: int, fires: bool) -> None:
    levels = (0.0, 0.5)
    level_index = np.zeros(n0, dtype=int)
    failure = np.arange(n0) < f0
    verdict = EarlyStop(levels).check(level_index, failure, np.ones(n0, dtype=bool))
    assert (verdict is not None and verdict["answer"] == "fails nearly always") is fires


def test_the_perfect_rule_needs_59_failure_free_episodes_at_the_largest_noise() -> None:
    rule = EarlyStop((0.0, 0.5))
    for n, fires in ((58, False), (59, True)):
        level_index = np.ones(n, dtype=int)
        assert (rule.check(level_index, np.zeros(n, dtype=bool), np.ones(n, dtype=bool)) is not None) is fires
    failure = np.zeros(100, dtype=bool)
    failure[3] = True  # one failure anywhere: an AVF has something to learn from
    assert rule.check(np.ones(100, dtype=int), failure, np.ones(100, dtype=bool)) is None


@pytest.mark.parametrize(
    ("f0", "n0", "budget", "fires"),
    # 95 % one-sided Clopper-Pearson lower bound on p, times the budget, against 10 failures:
    # 2 of 20 -> 0.0181 (x 1200 = 21.7); 1 of 20 -> 0.00256 (3.1); 2 of 40 -> 0.00910 (10.9);
    # 2 of 50 -> 0.00720 (8.6); 4 of 200 -> 0.00683 (8.2 of 1200, but 13.7 of 2000); 19 of 19 fires the
    # hopeless rule's threshold only from 20 episodes on, and not this one either.
    [
        (2, 20, 1200, True),
        (1, 20, 1200, False),
        (2, 40, 1200, True),
        (2, 50, 1200, False),
        (4, 200, 1200, False),
        (4, 200, 2000, True),
        (2, 19, 1200, False),
        (2, 20, None, False),
    ],
)
def test_the_not_rare_rule_is_a_lower_bound_on_the_failures_the_budget_would_see(
    f0: int, n0: int, budget: int | None, fires: bool
) -> None:  # fmt: skip
    failure = np.arange(n0) < f0
    verdict = EarlyStop((0.0, 0.5), budget).check(np.zeros(n0, dtype=int), failure, np.ones(n0, dtype=bool))
    assert (verdict is not None and verdict["answer"] == "not rare for this budget") is fires
