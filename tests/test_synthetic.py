"""Synthetic-v0: the domain whose failure probability is known exactly, so the statistics can be checked."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from advgym.wrappers.synthetic import ConstantActionPolicy, SyntheticScenario
from gymnasium.utils.env_checker import check_env
from scipy import integrate

import advgym  # noqa: F401  (registers the ids)
from advgym.engine.rollout import run_episodes
from advgym.estimation.stratified import has_components


def test_passes_gymnasium_env_checker():
    env = gym.make("advgym/Synthetic-v0")
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3, options={"initial_condition": [0.2, 0.7]})
    assert np.allclose(obs, [0.2, 0.7]) and info["failure"] is False
    _, _, terminated, truncated, info = env.step(0)
    assert terminated and not truncated and info["initial_condition"].tolist() == [0.2, 0.7]


def test_true_failure_probability_matches_2d_integration_and_monte_carlo():
    env = SyntheticScenario()
    p = env.true_failure_probability()
    assert 5e-4 < p < 2e-3
    # Independent check 1: 2-D adaptive quadrature of f* over the square around the bump (outside
    # it f* < 1e-30). Its own error estimate is ~1e-12, so agreement to 1e-7 relative is demanded.
    box = (0.5 - 0.25, 0.5 + 0.25)
    v, _ = integrate.dblquad(lambda y, x: float(env.failure_probability([x, y])), *box, *box, epsabs=1e-14)
    assert v == pytest.approx(p, rel=1e-7)
    # Independent check 2: Monte Carlo mean of f*(x) over n = 2e6 uniform draws; its standard
    # error is sd(f*)/sqrt(n), estimated from the draws; 4 standard errors.
    f = env.failure_probability(np.random.default_rng(0).random((2_000_000, 2)))
    assert abs(f.mean() - p) < 4 * f.std() / np.sqrt(len(f))


def test_argmax_failure_probability_matches_simulation():
    env = SyntheticScenario()
    assert env.argmax_failure_probability(1) == pytest.approx(env.true_failure_probability(), rel=1e-12)
    # Simulate Algorithm 2's selection with f = f*: R rounds of n candidates, f* at the argmax.
    # The mean of R values in [0, 1] has standard error sd/sqrt(R); 4 standard errors.
    rng, n, rounds = np.random.default_rng(1), 100, 20_000
    f = env.failure_probability(rng.random((rounds * n, 2))).reshape(rounds, n).max(axis=1)
    assert abs(f.mean() - env.argmax_failure_probability(n)) < 4 * f.std() / np.sqrt(rounds)
    assert env.argmax_failure_probability(1000) > 0.5  # the oracle adversary needs < 2 episodes


def test_episode_fails_with_probability_f_star_from_the_episode_seed():
    env = gym.make("advgym/Synthetic-v0")
    scenario = env.get_wrapper_attr("failure_probability")
    x = np.array([0.5 + 0.0165, 0.5])  # on the bump's edge: f*(x) = 1/2
    assert float(scenario(x)) == pytest.approx(0.5)
    seeds = np.arange(4000)
    outcomes = run_episodes(ConstantActionPolicy(0), env, np.tile(x, (len(seeds), 1)), seeds, workers=1, progress=False)
    c = np.array([o.failure for o in outcomes])
    # Binomial(4000, 1/2): standard error 0.0079; 4 standard errors.
    assert abs(c.mean() - 0.5) < 4 * np.sqrt(0.25 / len(c))
    # The coin is the first uniform of the episode's seeded generator; the array-level tests rely on it.
    assert np.array_equal(c, [np.random.default_rng(int(s)).random() < 0.5 for s in seeds])
    again = run_episodes(ConstantActionPolicy(0), env, np.tile(x, (50, 1)), seeds[:50], workers=1, progress=False)
    assert [o.failure for o in again] == c[:50].tolist()


def test_actions_scale_the_failure_probability():
    env = SyntheticScenario(action_scales=(1.0, 0.25))
    x = np.random.default_rng(2).random((10, 2))
    assert np.allclose(env.failure_probability(x, 1), 0.25 * env.failure_probability(x, 0))
    assert env.true_failure_probability(1) == pytest.approx(0.25 * env.true_failure_probability(0))
    c = [o.failure for o in run_episodes(ConstantActionPolicy(1), env, [[0.5, 0.5]] * 2000, range(2000), workers=1,
                                         progress=False)]  # fmt: skip
    # f = 0.25 * f*(center) ≈ 0.25; Binomial(2000, 0.25) standard error 0.0097; 4 standard errors.
    assert abs(np.mean(c) - float(env.failure_probability([0.5, 0.5], 1))) < 4 * np.sqrt(0.25 * 0.75 / 2000)


def test_other_dimensions():
    one = SyntheticScenario(dim=1)
    v, _ = integrate.quad(lambda t: float(one.failure_probability([t])), 0.0, 1.0, points=[0.5], limit=200)
    assert one.true_failure_probability() == pytest.approx(v, rel=1e-7)
    three = SyntheticScenario(dim=3)  # the third component is irrelevant: p is the 2-D one
    assert three.true_failure_probability() == pytest.approx(SyntheticScenario().true_failure_probability())
    assert three.sample_initial_conditions(5, np.random.default_rng(0)).shape == (5, 3)


def test_near_labels_two_components_of_the_same_p_x():
    plain, near = SyntheticScenario(), SyntheticScenario(dim=3, near=0.1)
    assert plain.sample_components(4, np.random.default_rng(0))[1].tolist() == ["P_X"] * 4 and not has_components(plain)
    x, labels = near.sample_components(20_000, np.random.default_rng(0))
    assert np.array_equal(x, near.sample_initial_conditions(20_000, np.random.default_rng(0)))  # P_X is unchanged
    assert labels.tolist() == near.component_of(x).tolist() and has_components(near)
    # "near" is the box of half-width 0.1 around the center in x0, x1 (x2 is irrelevant): share 0.2² = 0.04,
    # within 4 binomial standard errors.
    inside = np.all(np.abs(x[:, :2] - 0.5) <= 0.1, axis=1)
    assert np.array_equal(labels == "near", inside)
    assert abs(inside.mean() - 0.04) < 4 * np.sqrt(0.04 * 0.96 / len(x))
    assert near.config()["near"] == 0.1 and "near" not in plain.config()
    with pytest.raises(ValueError, match="near must be a positive number"):
        SyntheticScenario(near=0.0)


def test_bad_configuration_and_inputs_raise_value_errors():
    with pytest.raises(ValueError, match="center"):
        SyntheticScenario(center=(0.5,))
    with pytest.raises(ValueError, match="inside the unit box"):
        SyntheticScenario(center=(0.05, 0.5))
    with pytest.raises(ValueError, match="action_scales"):
        SyntheticScenario(action_scales=(1.5,))
    env = gym.make("advgym/Synthetic-v0")
    with pytest.raises(ValueError, match="outside"):
        env.reset(seed=0, options={"initial_condition": [1.5, 0.5]})
    with pytest.raises(ValueError, match="action"):
        SyntheticScenario().true_failure_probability(action=7)
