"""Model selection on Synthetic-v0: four agents with known failure probabilities p_a = scale_a · p."""

from __future__ import annotations

import json

import numpy as np
import pytest
from advgym.wrappers.synthetic import ConstantActionPolicy, SyntheticScenario

import advgym  # noqa: F401
from advgym.selection import SelectionResult, checkpoints_from_index, select_most_reliable

ENV = SyntheticScenario()  # action_scales (1, 0.5, 0.25, 0.1)
AGENTS = [ConstantActionPolicy(a) for a in range(4)]
TRUE_P = [ENV.true_failure_probability(a) for a in range(4)]


class AgentAwareAVF:
    """f(x, θ) = f*_a(x) for the agent whose θ is (a,): the AVF knows each checkpoint."""

    def predict(self, x, theta=None):
        action = 0 if theta is None else int(np.asarray(theta).reshape(-1)[0])
        return ENV.failure_probability(np.asarray(x), action)


def test_ranks_agents_by_avf_estimated_failure_probability():
    ranking = select_most_reliable(AGENTS, AgentAwareAVF(), "advgym/Synthetic-v0", episodes=300,
                                   thetas=[[a] for a in range(4)], seed=1, workers=1, progress=False)  # fmt: skip
    # Adjacent agents differ by 2-2.5× in p; with the exact AVF the estimates' relative standard
    # error at 300 episodes is ≈ 8% (test_estimators), so the order is recovered with room to spare.
    assert [r.index for r in ranking] == [3, 2, 1, 0]
    assert [r.rank for r in ranking] == [1, 2, 3, 4]
    for r in ranking:
        assert isinstance(r, SelectionResult) and r.estimate.method == "avf"
        assert abs(r.estimate.p - TRUE_P[r.index]) < 4 * r.estimate.std_error
        assert r.estimate.ci_low < r.estimate.p < r.estimate.ci_high
    assert json.loads(json.dumps(ranking[0].to_dict()))["theta"] == [3.0]


def test_vmc_ranking_breaks_ties_by_the_upper_bound_then_order():
    ranking = select_most_reliable(AGENTS[::-1], None, "advgym/Synthetic-v0", episodes=200, seed=0, workers=1,
                                   progress=False)  # fmt: skip
    zero = [r for r in ranking if r.estimate.failures == 0]
    assert len(zero) >= 2  # 200 episodes at p ≤ 1e-3: VMC cannot tell these agents apart
    assert [r.index for r in zero] == sorted(r.index for r in zero)
    assert all(r.estimate.method == "vmc" for r in ranking)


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
        select_most_reliable(AGENTS, AgentAwareAVF(), "advgym/Synthetic-v0", thetas=[[0]], workers=1)
    with pytest.raises(ValueError, match="at least one"):
        select_most_reliable([], AgentAwareAVF(), "advgym/Synthetic-v0", workers=1)


def test_ranks_checkpoints_with_an_advgym_avf_queried_at_each_theta():
    from advgym.avf import CallableAVF

    # θ = (progress, noise) as AVFDataCallback records it; checkpoint a was saved at progress a/3.
    def f(x, theta):
        return ENV.failure_probability(x, round(3 * float(theta[0, 0])))

    avf = CallableAVF(f, ["x0", "x1"], uses_theta=True)
    thetas = [np.array([a / 3, 0.0]) for a in range(4)]
    ranking = select_most_reliable(AGENTS, avf, "advgym/Synthetic-v0", episodes=200, thetas=thetas, seed=2,
                                   workers=1, progress=False)  # fmt: skip
    assert [r.index for r in ranking] == [3, 2, 1, 0]
    assert ranking[0].to_dict()["theta"] == [1.0, 0.0]
