"""Failure search on Synthetic-v0, where the expected cost of each adversary is known exactly.

Theory. Each AVF-adversary proposal is the argmax of f = f* over n fresh candidates, so it fails
with probability q_n = E[f*(argmax)] (``argmax_failure_probability``, an exact integral) and the
episodes to the first failure are geometric: mean 1/q_n, standard deviation √(1 - q_n)/q_n. VMC is
the case n = 1: mean 1/p. Tolerance: the mean of K searches has standard deviation √(1 - q)/(q√K);
the brief's ±20% is ≥ 3.4 such standard deviations for every K and n below.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from advgym.wrappers.synthetic import ConstantActionPolicy, SyntheticScenario

import advgym  # noqa: F401
from advgym.data.dataset import FailureDataset
from advgym.engine.episode import episode_seeds
from advgym.engine.rollout import RolloutEngine, run_episodes
from advgym.search.adversaries import AVFAdversary, PrioritizedReplayAdversary, VMCAdversary, run_search

ENV = SyntheticScenario()
P = ENV.true_failure_probability()
AGENT = ConstantActionPolicy(0)


class FunctionAVF:
    def __init__(self, fn):
        self.fn = fn

    def predict(self, x, theta=None):
        return self.fn(np.asarray(x))


EXACT = FunctionAVF(ENV.failure_probability)


def seeded_outcomes(xs, seeds):
    """C exactly as Synthetic-v0 draws it (the first uniform of the episode's seeded generator)."""
    return [np.random.default_rng(int(s)).random() < ENV.failure_probability(x) for x, s in zip(xs, seeds, strict=True)]


def bernoulli_outcomes(rng):
    """C ~ Bernoulli(f*(x)) from one generator: the same distribution, vectorised (for long VMC runs)."""
    return lambda xs, seeds: rng.random(len(xs)) < ENV.failure_probability(xs)


def mean_episodes(adversary, searches, evaluate=seeded_outcomes, batch_size=1, max_episodes=100_000):
    results = [
        adversary.run(ENV.sample_initial_conditions, evaluate, max_episodes=max_episodes, seed=k,
                      score=ENV.failure_probability, lookahead=batch_size)
        for k in range(searches)
    ]  # fmt: skip
    assert all(r.found for r in results)
    return np.mean([r.episodes for r in results])


@pytest.mark.parametrize("n", [1000, 100])
def test_avf_adversary_with_exact_avf_matches_theory(n):
    theory = 1 / ENV.argmax_failure_probability(n)  # 1.83 for n = 1000, 10.6 for n = 100
    assert mean_episodes(AVFAdversary(EXACT, n_candidates=n), searches=400) == pytest.approx(theory, rel=0.2)


def test_vmc_adversary_costs_one_over_p_and_avf_is_far_cheaper():
    vmc = mean_episodes(VMCAdversary(), 300, bernoulli_outcomes(np.random.default_rng(0)), batch_size=1024)
    assert vmc == pytest.approx(1 / P, rel=0.2)  # K = 300: sd of the mean 5.8%
    assert mean_episodes(AVFAdversary(EXACT), 100) < vmc / 100


def test_search_through_the_engine_equals_the_simulation_and_replays():
    adversary = AVFAdversary(EXACT, n_candidates=300)
    with RolloutEngine(AGENT, "advgym/Synthetic-v0", workers=1, progress=False) as engine:
        for seed in range(10):
            result = adversary.search(AGENT, "advgym/Synthetic-v0", max_episodes=200, seed=seed, engine=engine)
            expected = adversary.run(ENV.sample_initial_conditions, seeded_outcomes, max_episodes=200, seed=seed)
            assert result.found and result.episodes == expected.episodes
            assert np.array_equal(result.initial_condition, expected.initial_condition)
            assert result.seed == int(episode_seeds(seed, 1, start=result.episodes - 1)[0])
            # Lookahead (proposals sent ahead) does not change the count: it is taken in proposal order.
            ahead = adversary.search(AGENT, "advgym/Synthetic-v0", max_episodes=200, seed=seed, engine=engine,
                                     lookahead=8)  # fmt: skip
            assert ahead.episodes == result.episodes and ahead.seed == result.seed
    replay = run_episodes(AGENT, "advgym/Synthetic-v0", [result.initial_condition], [result.seed], workers=1,
                          progress=False)  # fmt: skip
    assert replay[0].failure


def test_every_reported_failure_replays_as_a_failure():
    result = VMCAdversary().search(AGENT, "advgym/Synthetic-v0", max_episodes=4000, seed=2, workers=1, progress=False,
                                   stop_at_first=False)  # fmt: skip
    assert result.episodes == 4000 and len(result.failures) >= 1
    assert [k for _, _, k in result.failures] == sorted(k for _, _, k in result.failures)
    xs = [x for x, _, _ in result.failures]
    seeds = [s for _, s, _ in result.failures]
    assert all(o.failure for o in run_episodes(AGENT, "advgym/Synthetic-v0", xs, seeds, workers=1, progress=False))


def test_two_workers_give_the_same_search_as_one():
    adversary = AVFAdversary(EXACT, n_candidates=100)
    kwargs = dict(max_episodes=500, progress=False)
    one = [adversary.search(AGENT, "advgym/Synthetic-v0", seed=s, workers=1, **kwargs) for s in range(4)]
    with RolloutEngine(AGENT, "advgym/Synthetic-v0", workers=2, progress=False) as engine:
        two = [adversary.search(AGENT, "advgym/Synthetic-v0", seed=s, engine=engine, **kwargs) for s in range(4)]
    assert [r.episodes for r in one] == [r.episodes for r in two]
    assert [r.seed for r in one] == [r.seed for r in two]


# -- prioritized replay ------------------------------------------------------------------------------
def training_data(x, noise, progress):
    n = len(x)
    return FailureDataset(
        x=np.asarray(x, dtype=np.float64), theta=np.column_stack([progress, noise]), failure=np.ones(n, bool),
        meta={"initial_condition_names": ["x0", "x1"], "theta_names": ["progress", "noise"]},
    )  # fmt: skip


def test_prioritized_replay_orders_least_noise_then_most_recent():
    x = [[0.1, 0.1], [0.2, 0.2], [0.3, 0.3], [0.4, 0.4]]
    adversary = PrioritizedReplayAdversary(training_data(x, noise=[0.2, 0.0, 0.0, 0.2], progress=[0.9, 0.5, 0.7, 0.1]))
    assert adversary.replay_list.tolist() == [[0.3, 0.3], [0.2, 0.2], [0.1, 0.1], [0.4, 0.4]]


def test_prioritized_replay_falls_back_to_vmc_when_its_list_is_exhausted():
    # The training failures lie where f* ≈ 1e-30: replaying them never fails.
    x = np.random.default_rng(0).uniform(0.0, 0.2, size=(30, 2))
    adversary = PrioritizedReplayAdversary(training_data(x, np.zeros(30), np.linspace(0, 1, 30)))
    result = adversary.search(AGENT, "advgym/Synthetic-v0", max_episodes=20_000, seed=4, workers=1, progress=False)
    vmc = VMCAdversary().search(AGENT, "advgym/Synthetic-v0", max_episodes=20_000, seed=4, workers=1, progress=False)
    assert result.found and result.episodes > 30
    # After the list, the proposals are exactly VMC's (same generator): the same x fails.
    stream = adversary.proposals(ENV.sample_initial_conditions, np.random.default_rng([4, 31]))
    proposals = [next(stream) for _ in range(40)]
    assert np.array_equal(proposals[:30], adversary.replay_list)
    vmc_stream = VMCAdversary().proposals(ENV.sample_initial_conditions, np.random.default_rng([4, 31]))
    assert np.array_equal(proposals[30:], [next(vmc_stream) for _ in range(10)])
    replay = run_episodes(AGENT, "advgym/Synthetic-v0", [result.initial_condition], [result.seed], workers=1,
                          progress=False)  # fmt: skip
    assert replay[0].failure and vmc.found


def test_prioritized_replay_finds_a_training_failure_that_still_fails():
    x = [[0.1, 0.1], [0.5, 0.5], [0.9, 0.9]]  # the second lies in the bump: f* ≈ 1
    adversary = PrioritizedReplayAdversary(training_data(x, np.zeros(3), [1.0, 0.5, 0.0]))
    result = adversary.search(AGENT, "advgym/Synthetic-v0", max_episodes=10, seed=0, workers=1, progress=False)
    assert result.found and result.episodes == 2 and result.initial_condition.tolist() == [0.5, 0.5]


def test_prioritized_replay_skips_x_outside_the_env_and_checks_names():
    adversary = PrioritizedReplayAdversary(training_data([[1.5, 0.5], [0.5, 0.5]], np.zeros(2), [1.0, 0.0]))
    with pytest.warns(UserWarning, match="outside"):
        result = adversary.search(AGENT, "advgym/Synthetic-v0", max_episodes=5, seed=0, workers=1, progress=False)
    assert result.episodes == 1
    with pytest.raises(ValueError, match="but the env has"):
        adversary.search(AGENT, lambda: SyntheticScenario(dim=3), max_episodes=5, workers=1, progress=False)
    with pytest.raises(ValueError, match="FailureDataset"):
        PrioritizedReplayAdversary(np.zeros((3, 2)))


# -- a finite P_X through the seam -------------------------------------------------------------------
def test_run_takes_any_sampler_and_evaluator_and_stops_when_a_finite_sampler_runs_dry():
    table = np.array([False, False, True, False])  # items are indices into a table of known outcomes
    left = list(range(4))

    def sample(n, rng):
        return np.array(left[:n])

    def evaluate(items, seeds):
        for i in items:
            left.remove(int(i))
        return table[np.asarray(items)]

    result = VMCAdversary().run(sample, evaluate, max_episodes=10, seed=0)
    assert result.found and result.episodes == 3 and int(result.initial_condition) == 2
    assert result.seed == episode_seeds(0, 3)[2]
    left[:] = [0, 1, 3]
    dry = AVFAdversary(None).run(sample, evaluate, max_episodes=10, seed=0, score=lambda i: np.full(len(i), 0.5))
    assert not dry.found and dry.episodes == 3
    with pytest.raises(ValueError, match="score"):
        AVFAdversary(None).run(sample, evaluate, max_episodes=10, seed=0)


def test_prioritized_replay_proposes_its_items_then_falls_back_to_the_sampler():
    adversary = PrioritizedReplayAdversary(training_data([[0.1, 0.1], [0.9, 0.9]], np.zeros(2), [1.0, 0.0]))
    stream = adversary.proposals(lambda n, rng: np.full((n, 2), 0.5), np.random.default_rng(0))
    assert [next(stream).tolist() for _ in range(3)] == [[0.1, 0.1], [0.9, 0.9], [0.5, 0.5]]  # newest first
    renamed = adversary.with_replay_items(np.array([100, 101]))
    stream = renamed.proposals(lambda n, rng: np.zeros(n, dtype=int), np.random.default_rng(0))
    assert [int(next(stream)) for _ in range(3)] == [100, 101, 0]
    assert adversary.replay_items.shape == (2, 2)  # the original is unchanged


def test_search_result_to_dict_and_errors():
    import json

    stream = AVFAdversary(EXACT).proposals(ENV.sample_initial_conditions, np.random.default_rng(0), EXACT.predict)
    result = run_search(stream, seeded_outcomes, 0, 100)
    assert json.loads(json.dumps(result.to_dict()))["episodes"] == result.episodes
    assert str(result).startswith(f"failure after {result.episodes} episodes")
    with pytest.raises(ValueError, match="max_episodes"):
        run_search(stream, seeded_outcomes, 0, 0)
    with pytest.raises(ValueError, match="n_candidates"):
        AVFAdversary(EXACT, n_candidates=0)
    with pytest.raises(ValueError, match="predict"):
        AVFAdversary(object())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        budget = VMCAdversary().search(AGENT, "advgym/Synthetic-v0", max_episodes=3, seed=0, workers=1, progress=False)
    assert budget.episodes <= 3


@pytest.mark.slow
def test_an_avf_trained_on_weaker_agents_finds_failures_and_estimates_p():
    # The continuation setting of Section 3.3 on Synthetic-v0: earlier, noisier agents fail on a
    # wider disc (radius 0.06 at progress 0, the final agent's 0.0165 at progress 1, wider with
    # noise); an MLP AVF fitted on their episodes is queried at the final agent (θ = (1, 0)).
    from advgym import AVFTrainer
    from advgym.estimation import AVFEstimator

    rng = np.random.default_rng(0)
    n = 30_000
    x, progress, noise = rng.random((n, 2)), rng.random(n), rng.choice([0.0, 0.2, 0.4], n)
    radius = 0.06 - 0.0435 * progress + 0.03 * noise
    c = rng.random(n) < 1 / (1 + np.exp((np.linalg.norm(x - 0.5, axis=1) - radius) / 0.004))
    meta = {"initial_condition_names": ["x0", "x1"], "theta_names": ["progress", "noise"]}
    data = FailureDataset(x=x, theta=np.column_stack([progress, noise]), failure=c, meta=meta)
    avf = AVFTrainer("mlp", max_steps=1500, progress=False, seed=0).fit(data)
    # Failure search: the oracle needs 1.83 episodes on average, VMC 981; allow 3× the oracle.
    cost = mean_episodes(AVFAdversary(avf), searches=30, max_episodes=2000)
    assert cost < 3 / ENV.argmax_failure_probability(1000)
    # Risk estimation: 10 independent estimates of 200 episodes; their mean within 4 standard
    # errors (from the spread of the 10) of the true p, and far tighter than VMC's (sd ≈ 2.2 p).
    estimator = AVFEstimator(avf, normalizer_samples=100_000)
    p_hat = []
    for k in range(10):
        plan = estimator.plan(ENV.sample_initial_conditions, avf.predict, 200, seed=k)
        p_hat.append(plan.estimate(np.array(seeded_outcomes(plan.initial_conditions, episode_seeds(k, 200)))).p)
    assert abs(np.mean(p_hat) - P) < 4 * np.std(p_hat, ddof=1) / np.sqrt(10)
    assert np.std(p_hat) < 0.5 * P
