"""Model selection on Synthetic-v0: four agents with known failure probabilities p_a = scale_a · p."""

from __future__ import annotations

import json

import numpy as np
import pytest
from advgym.wrappers.synthetic import ConstantActionPolicy, SyntheticScenario

import advgym  # noqa: F401
from advgym.estimation import AVFEstimator, RolloutOptions, SelectionResult, select_most_reliable, vmc_estimate
from advgym.estimation.selection import SELECTION_NORMALIZER_SAMPLES, checkpoints_from_index, fresh_seed, rank

ENV = SyntheticScenario()  # action_scales (1, 0.5, 0.25, 0.1)
AGENTS = [ConstantActionPolicy(a) for a in range(4)]
TRUE_P = [ENV.true_failure_probability(a) for a in range(4)]


class AgentAwareAVF:
    """f(x, θ) = f*_a(x) for the agent whose θ is (a,): the AVF knows each checkpoint."""

    def predict(self, x, theta=None):
        action = 0 if theta is None else int(np.asarray(theta).reshape(-1)[0])
        return ENV.failure_probability(np.asarray(x), action)


def test_ranks_agents_by_avf_estimated_failure_probability():
    ranking = select_most_reliable(
        AGENTS,
        AgentAwareAVF(),
        "advgym/Synthetic-v0",
        episodes=300,
        thetas=[[a] for a in range(4)],
        seed=1,
        reestimate=False,
        rollout=RolloutOptions(workers=1, progress=False),
    )
    # Adjacent agents differ by 2-2.5× in p; with the exact AVF the estimates' relative standard
    # error at 300 episodes is ≈ 8% (test_estimators), so the order is recovered with room to spare.
    assert [r.index for r in ranking] == [3, 2, 1, 0]
    assert [r.rank for r in ranking] == [1, 2, 3, 4]
    for r in ranking:
        assert isinstance(r, SelectionResult) and r.estimate.method == "avf"
        assert abs(r.estimate.p - TRUE_P[r.index]) < 4 * r.estimate.std_error
        assert r.estimate.ci_low < r.estimate.p < r.estimate.ci_high
    assert json.loads(json.dumps(ranking[0].to_dict()))["theta"] == [3.0]


def _result(index, failures, episodes=200):
    return SelectionResult(0, index, f"ckpt-{index}", None, vmc_estimate(np.arange(episodes) < failures))


def test_rank_orders_by_the_upper_bound_and_draws_the_order_of_ties_from_the_seed():
    # Indices 0-2 have no failure in 200 episodes (the same Clopper–Pearson upper end), 3 has one.
    results = [_result(0, 0), _result(1, 0), _result(2, 0), _result(3, 1)]
    firsts = set()
    for seed in range(20):
        ranking = rank(results, seed=seed)
        assert [r.rank for r in ranking] == [1, 2, 3, 4]
        assert ranking[-1].index == 3 and ranking[-1].tied == [3]
        assert all(r.tied == [0, 1, 2] for r in ranking[:3])
        assert [r.index for r in rank(results, seed=seed)] == [r.index for r in ranking]  # the seed fixes it
        firsts.add(ranking[0].index)
    # Each tied index comes first with probability 1/3: all three appear in 20 draws unless an event of
    # probability 3 (2/3)^20 < 1e-3 happened (the seeds are fixed, so the test is deterministic anyway).
    assert firsts == {0, 1, 2}
    with pytest.raises(ValueError, match="ranking"):
        rank(results, by="median")


def test_the_earliest_of_several_zero_failure_checkpoints_is_the_worst():
    # Checkpoints in training order, each more reliable than the one before: p = 1e-3, 5e-4, 2.5e-4, 1e-4.
    # With 100 VMC episodes each, none fails (seed 0; P(no failure at all) ≈ 0.82): the data cannot
    # tell them apart. Sorting by p̂ and then input order picked the first, the worst; now they are
    # a tied set in a seeded random order.
    ranking = select_most_reliable(
        AGENTS,
        None,
        "advgym/Synthetic-v0",
        episodes=100,
        seed=0,
        reestimate=False,
        rollout=RolloutOptions(workers=1, progress=False),
    )
    assert all(r.estimate.failures == 0 for r in ranking)
    assert all(r.tied == [0, 1, 2, 3] for r in ranking)
    chosen = {
        select_most_reliable(
            AGENTS,
            None,
            "advgym/Synthetic-v0",
            episodes=100,
            seed=s,
            reestimate=False,
            rollout=RolloutOptions(workers=1, progress=False),
        )[0].index
        for s in range(6)
    }
    assert len(chosen) >= 2  # not always the earliest
    # The AVF estimator, queried at each checkpoint's θ, finds the weak ones' failures and separates them.
    ranking = select_most_reliable(
        AGENTS,
        AgentAwareAVF(),
        "advgym/Synthetic-v0",
        episodes=300,
        thetas=[[a] for a in range(4)],
        seed=1,
        rollout=RolloutOptions(workers=1, progress=False),
    )
    assert ranking[0].index == 3 and ranking[-1].index == 0 and ranking[0].tied == [3]


def test_the_chosen_policy_is_estimated_again_on_fresh_episodes():
    ranking = select_most_reliable(
        AGENTS,
        AgentAwareAVF(),
        "advgym/Synthetic-v0",
        episodes=200,
        thetas=[[a] for a in range(4)],
        seed=2,
        reestimate_episodes=300,
        rollout=RolloutOptions(workers=1, progress=False),
    )
    best = ranking[0]
    again = best.reestimate
    assert again is not None and again.episodes == 300 and again.method == "avf"
    assert all(r.reestimate is None for r in ranking[1:])
    assert fresh_seed(2) != 2
    # The re-estimate is the estimator's own run at the fresh seed: nothing of the ranking's draws is reused.
    # The ranking's estimator draws the same normaliser for every checkpoint: at least 100,000 x.
    selecting = AVFEstimator(AgentAwareAVF(), normalizer_samples=max(SELECTION_NORMALIZER_SAMPLES, 100 * 200))
    direct = selecting.estimate(
        best.policy,
        "advgym/Synthetic-v0",
        episodes=300,
        seed=fresh_seed(2),
        theta=best.theta,
        rollout=RolloutOptions(workers=1, progress=False),
    )
    assert again.p == direct.p and again.failures == direct.failures
    # Its 95 % interval holds the true p (a 1-in-20 event otherwise, fixed seed).
    assert again.ci_low <= TRUE_P[best.index] <= again.ci_high
    assert json.loads(json.dumps(best.to_dict()))["reestimate"]["episodes"] == 300


def test_reads_checkpoints_and_thetas_from_the_callbacks_index(tmp_path):
    (tmp_path / "index.json").write_text(
        json.dumps([{"path": "ckpt-000001000.zip", "timesteps": 1000, "progress": 0.5, "noise": 0.0}])
    )
    paths, thetas = checkpoints_from_index(tmp_path)
    assert paths == [tmp_path / "ckpt-000001000.zip"] and thetas[0].tolist() == [0.5, 0.0]
    with pytest.raises(FileNotFoundError, match=r"index\.json"):
        checkpoints_from_index(tmp_path / "missing")
    (tmp_path / "index.json").write_text("{not json")
    with pytest.raises(ValueError, match="checkpoint index"):
        checkpoints_from_index(tmp_path)


def test_bad_arguments():
    with pytest.raises(ValueError, match="one θ per policy"):
        select_most_reliable(
            AGENTS, AgentAwareAVF(), "advgym/Synthetic-v0", thetas=[[0]], rollout=RolloutOptions(workers=1)
        )
    with pytest.raises(ValueError, match="at least one"):
        select_most_reliable([], AgentAwareAVF(), "advgym/Synthetic-v0", rollout=RolloutOptions(workers=1))


def test_ranks_checkpoints_with_an_advgym_avf_queried_at_each_theta():
    from advgym.avf.model import CallableAVF

    # θ = (progress, noise) as AVFDataCallback records it; checkpoint a was saved at progress a/3.
    def f(x, theta):
        return ENV.failure_probability(x, round(3 * float(theta[0, 0])))

    avf = CallableAVF(f, ["x0", "x1"], uses_theta=True)
    thetas = [np.array([a / 3, 0.0]) for a in range(4)]
    ranking = select_most_reliable(
        AGENTS,
        avf,
        "advgym/Synthetic-v0",
        episodes=200,
        thetas=thetas,
        seed=2,
        rollout=RolloutOptions(workers=1, progress=False),
    )
    assert [r.index for r in ranking] == [3, 2, 1, 0]
    assert ranking[0].to_dict()["theta"] == [1.0, 0.0]
