"""Robustness values, the peer methods (cross-entropy IS, multilevel splitting) and their known-truth checks."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from advgym.wrappers.synthetic import ConstantActionPolicy

from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper, make_env
from advgym.engine.episode import EpisodeOutcome, episode_seeds, run_episode
from advgym.engine.episode_log import EpisodeLog
from advgym.engine.rollout import run_episodes
from advgym.estimation import CrossEntropyEstimator, FiniteSpace, LatentSpace, RolloutOptions, Seam, SplittingEstimator
from advgym.estimation.peers import GaussianMixture
from advgym.evaluation.settings import EvaluationSettings

REPO = Path(__file__).resolve().parents[1]


def balance(obs: np.ndarray) -> int:
    return int(obs[2] + 0.5 * obs[3] > 0)


def test_cartpole_robustness_is_at_most_zero_exactly_at_failures() -> None:
    env = make_env("advgym/CartPole-v0")
    wrapper = get_initial_condition_wrapper(env)
    xs = wrapper.sample_initial_conditions(40, np.random.default_rng(0))
    xs[:10] = wrapper.initial_condition_space.high  # corners: falls
    outcomes = [run_episode(balance, env, x, int(s)) for x, s in zip(xs, episode_seeds(0, 40), strict=True)]
    c = np.array([o.failure for o in outcomes])
    r = np.array([o.robustness for o in outcomes])
    assert c.any() and not c.all()
    assert np.all(r[c] <= 0.0) and np.all(r[~c] > 0.0) and np.all(r <= 1.0)


@pytest.mark.parametrize("env_id", ["InvertedDoublePendulum-v5", "InvertedPendulum-v5"])
def test_pendulum_robustness_is_at_most_zero_exactly_at_failures(env_id: str) -> None:
    wide = {"push_fraction": 1.0, "push_scale": 0.3 if env_id == "InvertedDoublePendulum-v5" else 0.03}  # 3× P_X
    env = EnvSpec("advgym/StockLocomotion-v0", {"env_id": env_id, "max_episode_steps": 15, **wide}).make()
    wrapper = get_initial_condition_wrapper(env)
    xs = wrapper.sample_initial_conditions(40, np.random.default_rng(0))  # wide starts: both outcomes
    outcomes = [run_episode(lambda obs: np.zeros(1, dtype=np.float32), env, x, int(s))
                for x, s in zip(xs, episode_seeds(0, 40), strict=True)]  # fmt: skip
    c = np.array([o.failure for o in outcomes])
    r = np.array([o.robustness for o in outcomes])
    assert c.any() and not c.all()
    assert np.all(r[c] <= 0.0) and np.all(r[~c] > 0.0)


def test_synthetic_robustness_is_exact() -> None:
    env = make_env("advgym/Synthetic-v0")
    rng = np.random.default_rng(1)
    xs = 0.5 + rng.uniform(-0.03, 0.03, size=(2000, 2))  # around the disc's edge: both outcomes
    outcomes = run_episodes(ConstantActionPolicy(0), env, xs, episode_seeds(1, 2000), workers=1, progress=False)
    c = np.array([o.failure for o in outcomes])
    r = np.array([o.robustness for o in outcomes])
    assert 100 < c.sum() < 1900
    assert np.array_equal(c, r < 0.0)


def test_outcome_and_episode_log_carry_robustness(tmp_path: Path) -> None:
    outcome = EpisodeOutcome(0, np.array([0.1, 0.2]), 3, True, -1.0, 1, robustness=-0.25)
    assert EpisodeOutcome.from_dict(outcome.to_dict()) == outcome
    old = {k: v for k, v in outcome.to_dict().items() if k != "robustness"}
    assert EpisodeOutcome.from_dict(old).robustness is None  # records without it still load
    log = EpisodeLog(tmp_path / "episodes.jsonl")
    log.append("ctx", "p", 1, outcome, [0.1, 0.2])
    log.close()
    again = EpisodeLog(tmp_path / "episodes.jsonl")
    looked_up = again.lookup("ctx", [0.1, 0.2], 3)
    assert looked_up is not None and looked_up.robustness == -0.25
    again.close()


def test_latent_map_gives_p_x() -> None:
    """CartPole's unit-cube map: the wide box w.p. hard_fraction, uniform inside the chosen box."""
    wrapper = get_initial_condition_wrapper(make_env("advgym/CartPole-v0"))
    n = 40_000
    x = LatentSpace(wrapper).items(np.random.default_rng(2).standard_normal((n, 5)))
    hard = np.any(np.abs(x) > 0.05, axis=1)
    # P(a wide-box point lies outside the nominal box) = 1 - (0.05/0.6)^3 (0.05/0.06) ≈ 0.9995, so the
    # outside fraction is ≈ 0.05; its binomial s.e. is sqrt(0.05 * 0.95 / n) ≈ 1.1e-3: 4 s.e. below.
    assert abs(hard.mean() - 0.05 * 0.9995) < 4 * np.sqrt(0.05 * 0.95 / n)
    inside = x[~hard]
    assert np.all(np.abs(inside) <= 0.05) and abs(inside.mean()) < 4 * 0.05 / np.sqrt(3 * len(inside))
    assert np.all(wrapper.initial_condition_space.contains(row) for row in x[:100])


def test_finite_space_kernel_is_reversible_for_the_uniform_law() -> None:
    """Counting moves i -> j of the kNN Metropolis kernel from the uniform law: the flow matrix is symmetric."""
    space = FiniteSpace(np.random.default_rng(3).random((300, 2)), neighbours=4)
    i = np.repeat(np.arange(300), 200)
    j, log_c = space.propose(i, np.random.default_rng(4), 0.5)
    accepted = np.isfinite(log_c)
    flow = np.zeros((300, 300))
    np.add.at(flow, (i[accepted], j[accepted]), 1.0)
    # Each accepted pair (i, j) is proposed w.p. 1/k from each side, so E flow[i, j] = E flow[j, i] = 200/k.
    assert np.all((flow > 0) == (flow.T > 0))
    assert GaussianMixture.standard(2).logpdf(np.zeros((1, 2)))[0] == pytest.approx(-np.log(2 * np.pi))


def synthetic_pool(n: int = 4000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A finite P_X with a known p: n real Synthetic-v0 episodes (a wide disc, p ≈ 0.007), answered by lookup."""
    env = EnvSpec("advgym/Synthetic-v0", {"radius": 0.05, "width": 0.01}).make()
    x = get_initial_condition_wrapper(env).sample_initial_conditions(n, np.random.default_rng(0))
    outcomes = run_episodes(ConstantActionPolicy(0), env, x, episode_seeds(0, n), workers=1, progress=False)
    return x, np.array([o.failure for o in outcomes]), np.array([o.robustness for o in outcomes])


def lookup(c: np.ndarray, r: np.ndarray) -> Any:
    def evaluate(items: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        out = np.empty(len(items), dtype=[("failure", bool), ("robustness", np.float64)])
        out["failure"], out["robustness"] = c[items], r[items]
        return out

    return evaluate


@pytest.mark.slow
def test_cross_entropy_is_unbiased_and_covers_on_a_known_truth() -> None:
    x, c, r = synthetic_pool()
    p = c.mean()
    space, evaluate = FiniteSpace(x), lookup(c, r)
    runs = 60
    est = [
        CrossEntropyEstimator().run(Seam(None, evaluate, space=space), episodes=300, seed=s).estimate
        for s in range(runs)
    ]
    p_hat = np.array([e.p for e in est])
    # Unbiased (the final stage's weights are exact): the mean of 60 runs is within 4 of its standard
    # errors of p (the s.e. measured from the runs; 4 s.e. is a two-sided false-alarm rate of 6e-5).
    assert abs(p_hat.mean() - p) < 4 * p_hat.std(ddof=1) / np.sqrt(runs)
    # Coverage: at least 95 % less 3 binomial s.e. over 60 runs (0.95 - 3 sqrt(0.95 0.05 / 60) = 0.866).
    covered = np.mean([e.ci_low <= p <= e.ci_high for e in est])
    assert covered >= 0.95 - 3 * np.sqrt(0.95 * 0.05 / runs)
    assert all(e.certified_high >= e.p for e in est)


def test_cross_entropy_on_a_finite_space_depends_only_on_its_seed() -> None:
    """A space reused across runs (as the benchmarks' trials reuse the pool's) gives each seed's run as a fresh one.

    The space caches the proposal q of the last mixture; keyed by id(), a new mixture that took a freed one's
    address was served the old q, so the same seed gave other numbers from run to run.
    """
    x, c, r = synthetic_pool(2000)
    evaluate = lookup(c, r)

    def p_hat(space: FiniteSpace, seed: int) -> float:
        return CrossEntropyEstimator().run(Seam(None, evaluate, space=space), episodes=400, seed=seed).estimate.p

    shared = FiniteSpace(x)
    reused = [p_hat(shared, s) for s in range(20)]
    assert reused == [p_hat(FiniteSpace(x), s) for s in range(20)]
    # And directly: a mixture made where a freed one was (CPython reuses the address at once) gets its own q.
    far = GaussianMixture(np.ones(1), np.full((1, 2), 3.0), np.eye(2)[None])
    shared.log_ratio(far, np.arange(5))
    address = id(far)
    del far
    g = GaussianMixture.standard(2)
    for _ in range(100):
        if id(g) == address:
            break
        g = GaussianMixture.standard(2)
    assert np.array_equal(shared.log_ratio(g, np.arange(5)), FiniteSpace(x).log_ratio(g, np.arange(5)))


@pytest.mark.slow
def test_splitting_is_unbiased_on_a_known_truth() -> None:
    """Splitting on initial conditions: the mean of 60 runs within 4 s.e. of p (no coverage claimed)."""
    x, c, r = synthetic_pool()
    p = c.mean()
    space, evaluate = FiniteSpace(x), lookup(c, r)
    runs = 60
    p_hat = np.array([
        SplittingEstimator(particles=200, moves=10).run(Seam(None, evaluate, space=space), seed=s).estimate.p
        for s in range(runs)
    ])  # fmt: skip
    assert abs(p_hat.mean() - p) < 4 * p_hat.std(ddof=1) / np.sqrt(runs)


def test_hybrid_starts_from_the_avf() -> None:
    """The hybrid's g_0 sits on the failure region of the AVF (here the exact f*), at no episode cost."""
    env = make_env("advgym/Synthetic-v0")
    wrapper = get_initial_condition_wrapper(env)
    space = LatentSpace(wrapper)
    g0 = CrossEntropyEstimator().start(space, lambda x: wrapper.failure_probability(x), seed=0)
    centre = space.items(g0.means[np.argmax(g0.weights)][None])[0]
    assert np.linalg.norm(centre - wrapper.center) < 0.05


def test_peer_methods_run_live_on_synthetic() -> None:
    env = make_env("advgym/Synthetic-v0")
    est = CrossEntropyEstimator().estimate(
        ConstantActionPolicy(0), env, episodes=400, rollout=RolloutOptions(workers=1, progress=False)
    )
    assert est.episodes == 400 and est.method == "cem" and est.ci_low <= est.p <= est.ci_high
    ams = SplittingEstimator(particles=50, moves=2).estimate(
        ConstantActionPolicy(0), env, episodes=3000, rollout=RolloutOptions(workers=1, progress=False)
    )
    assert ams.method == "ams" and ams.episodes <= 3000


def test_peer_estimators_need_a_fixed_budget_estimate() -> None:
    with pytest.raises(ValueError, match="estimator cem is a fixed-budget risk estimate"):
        EvaluationSettings(mode="search", estimator="cem")
    with pytest.raises(ValueError, match="no map from the unit cube"):
        LatentSpace(get_initial_condition_wrapper(make_env("advgym/Highway-v0")))


def test_pools_with_and_without_robustness_load() -> None:
    sys.path.insert(0, str(REPO / "benchmarks"))
    from harness.outcome_pool import OutcomePool

    old = OutcomePool.load(REPO / "benchmarks/pools/highway/s0-ckpt010k")
    assert old.robustness is None
    with pytest.raises(ValueError, match="records no robustness"):
        old.evaluate_robustness(np.array([0]), np.array([0]))
    for pool in ("cartpole/s0-ckpt020k", "highway/s0-final"):  # robustness ≤ 0 exactly where the episode failed
        new = OutcomePool.load(REPO / "benchmarks/pools" / pool)
        assert new.robustness is not None and np.all(new.robustness[new.failure] <= 0.0)
        assert np.all(new.robustness[~new.failure] > 0.0)


def test_splitting_record_keeps_what_ran() -> None:
    """Each logged episode's (item, C, robustness) is what the evaluator answered for it, in order."""
    x, c, r = synthetic_pool(2000)
    asked: list[np.ndarray] = []
    evaluate = lookup(c, r)

    def recording(items: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        asked.append(np.array(items, copy=True))
        return evaluate(items, seeds)

    record = SplittingEstimator(particles=40, moves=2).run(Seam(None, recording, space=FiniteSpace(x)), seed=0)
    items = np.concatenate(asked)
    assert np.array_equal(record.initial_conditions, items)
    assert np.array_equal(record.failure, c[items]) and np.array_equal(record.robustness, r[items])
    first = record.first_failure
    assert first is None or (c[items[first - 1]] and not c[items[: first - 1]].any())


@pytest.mark.parametrize("domain", ["highway", pytest.param("cartpole", marks=pytest.mark.slow)])  # 312,000 entries
def test_a_pool_based_estimate_equals_its_committed_figure(domain: str) -> None:
    """The committed peers table's first splitting point, run again on the same pool with the same seeds: the same
    numbers (``benchmarks/peers.py``: trial t with seed t, 20 particles, the pool's rank-Gaussianised space)."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    from harness.outcome_pool import OutcomePool

    row = next(r for r in json.loads((REPO / "benchmarks/results/peers.json").read_text())["rows"]
               if r["domain"] == domain and r["agent"] == "s0-final")  # fmt: skip
    point = row["estimation"]["ams"]["points"][0]
    pool = OutcomePool.load(REPO / "benchmarks/pools" / domain / "s0-final")
    seam = Seam(None, pool.evaluate_robustness, space=FiniteSpace(pool.x))
    runs = [SplittingEstimator(particles=point["knob"]).run(seam, seed=s).estimate for s in range(row["trials"])]
    p_hat, p = np.array([e.p for e in runs]), float(pool.failure.mean())
    assert p == row["p"]
    assert float(np.mean([e.episodes for e in runs])) == point["episodes"]
    assert float(p_hat.mean() / p) == pytest.approx(point["mean_p_hat_over_p"], rel=1e-12)
    assert float(np.mean((p_hat <= p / 3) | (p_hat >= 3 * p))) == point["outside"]


def test_a_cross_entropy_estimate_on_a_pool_equals_its_committed_figure() -> None:
    """The committed peers table's first adaptive cross-entropy point on highway (T = 225: one stage of 100, then
    the final stage), run again: the same numbers (``benchmarks/peers.py``: trial t with seed t, one space for all)."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    from harness.outcome_pool import OutcomePool

    row = next(r for r in json.loads((REPO / "benchmarks/results/peers.json").read_text())["rows"]
               if r["domain"] == "highway" and r["agent"] == "s0-final")  # fmt: skip
    point = next(q for q in row["estimation"]["cem"]["points"] if q["knob"] == 225)
    pool = OutcomePool.load(REPO / "benchmarks/pools/highway/s0-final")
    seam = Seam(None, pool.evaluate_robustness, space=FiniteSpace(pool.x))
    p_hat = np.array([CrossEntropyEstimator().run(seam, episodes=225, seed=s).estimate.p for s in range(row["trials"])])
    p = float(pool.failure.mean())
    assert float(p_hat.mean() / p) == pytest.approx(point["mean_p_hat_over_p"], rel=1e-12)
    assert float(np.mean((p_hat <= p / 3) | (p_hat >= 3 * p))) == point["outside"]
