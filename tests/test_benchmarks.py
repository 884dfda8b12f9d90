"""The benchmark harness on a small CartPole preset: a 400-episode pool of the committed 20k-step checkpoint.

Builds the pool for real (RolloutEngine, one process), then checks what the benchmark relies on:
the pool is a fixed, resumable sequence whose x are what ran, its failures replay under the plain
library policy, and the failure-search and risk-estimation replays agree with their known
distributions. ≈ 1 minute on a loaded 2-core machine.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import advgym  # noqa: F401  (registers the env ids)
from advgym.engine.envs import get_initial_condition_wrapper, make_env
from advgym.engine.episode import episode_seeds
from advgym.estimation import AVFEstimator, Seam, VMCEstimator
from advgym.search.adversaries import AVFAdversary, VMCAdversary

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import strata
from harness import curves, pool_components
from harness.agent_pools import fit_avf, load_agents
from harness.agents import REPO, Agent, get_domain
from harness.outcome_pool import OutcomePool, SearchSeam, block_path
from harness.pool_builder import build
from run_all import run_domain

ENV = "advgym/CartPole-v0"
AGENT = Agent(
    "s0-ckpt020k", "examples/agents/cartpole/checkpoints/ckpt-000020000.zip", min_episodes=400, min_failures=1
)
BLOCK, BLOCKS = 100, 4


@pytest.fixture(scope="module")
def pools(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("pools")
    build(root / "cartpole" / AGENT.name, ENV, AGENT, seed=0, block_size=BLOCK, verify=5, fixed_blocks=BLOCKS)
    return root


def test_pool_is_the_fixed_sequence_and_x_is_what_ran(pools: Path) -> None:
    pool = OutcomePool.load(pools / "cartpole" / AGENT.name)
    assert len(pool) == BLOCK * BLOCKS
    assert np.array_equal(pool.seed, episode_seeds(0, BLOCK * BLOCKS))
    assert np.array_equal(pool.x, pool.x.astype(np.float32).astype(np.float64))  # stored float32 = what ran
    space = get_initial_condition_wrapper(make_env(ENV)).initial_condition_space
    assert np.all((pool.x >= space.low) & (pool.x <= space.high))
    assert pool.failures >= 1, "the preset needs a failure (p ≈ 7e-3 for this checkpoint, fixed seed)"


def test_interrupted_build_resumes_to_the_same_pool(pools: Path) -> None:
    directory = pools / "cartpole" / AGENT.name
    before = OutcomePool.load(directory)
    block_path(directory, 2).unlink()  # as if the builder had been killed during block 2
    assert len(OutcomePool.load(directory)) == 2 * BLOCK  # the contiguous prefix is still a pool
    build(directory, ENV, AGENT, seed=0, block_size=BLOCK, verify=0, fixed_blocks=BLOCKS)
    after = OutcomePool.load(directory)
    for name in ("x", "seed", "failure", "length", "episode_return"):
        assert np.array_equal(getattr(before, name), getattr(after, name)), name
    with pytest.raises(ValueError, match="seed"):
        build(directory, ENV, AGENT, seed=1, block_size=BLOCK, verify=0, fixed_blocks=BLOCKS)


def test_failures_replay_with_the_library_policy(pools: Path) -> None:
    meta = json.loads((pools / "cartpole" / AGENT.name / "meta.json").read_text())
    pool = OutcomePool.load(pools / "cartpole" / AGENT.name)
    assert meta["verification"]["failures_replayed"] == pool.failures
    assert meta["verification"]["mismatches"] == []
    assert meta["seconds_per_episode"] > 0


def test_vmc_replay_matches_the_binomial_law(pools: Path) -> None:
    pool = OutcomePool.load(pools / "cartpole" / AGENT.name)
    ts = curves.grid(4000, points=8)
    trials = 400
    measured = curves.vmc_curve(pool, ts, trials, seed=0)
    exact = curves.vmc_exact(pool.p, ts)
    # Each point is a mean of 400 Bernoulli trials: 5 standard errors (plus one trial) is a safe band.
    band = 5 * np.sqrt(exact * (1 - exact) / trials) + 1 / trials
    assert np.all(np.abs(measured - exact) <= band)


def test_the_benchmark_runs_the_library_estimators_on_the_pool(pools: Path) -> None:
    pool = OutcomePool.load(pools / "cartpole" / AGENT.name)
    scores = np.linspace(0.01, 0.5, len(pool))  # any positive f gives an unbiased estimator
    estimator = AVFEstimator(None, normalizer_samples=curves.NORMALIZER_SAMPLES)
    record = estimator.run(Seam(pool.sample, pool.evaluate, score=pool.scorer(scores)), episodes=300, seed=7)
    assert np.array_equal(record.failure, pool.failure[record.initial_conditions])
    # One trial of the curve at seed 7 is that run: its point at T = 300 is the run's estimate.
    miss = curves.avf_curve(pool, scores, np.array([50, 300]), trials=1, seed=7)
    assert miss[-1] == float(curves.outside(np.array([record.estimate.p]), pool.p)[0])
    vmc = VMCEstimator().run(Seam(pool.sample, pool.evaluate), episodes=500, seed=3)
    assert vmc.estimate.p == pool.failure[vmc.initial_conditions].mean()


def test_pool_search_hands_out_each_entry_once(pools: Path) -> None:
    pool = OutcomePool.load(pools / "cartpole" / AGENT.name)
    for adversary in (VMCAdversary(), AVFAdversary(None, n_candidates=50)):
        seam = SearchSeam(np.zeros(len(pool), bool))  # a pool that never fails
        result = adversary.run(seam.sample, seam.evaluate, max_episodes=10 * len(pool), seed=1,
                               score=lambda i: np.full(len(i), 0.5), lookahead=1)  # fmt: skip
        assert not result.found and result.episodes == len(pool) and seam.left == 0


def test_episodes_needed_takes_the_last_crossing() -> None:
    ts = np.array([10, 20, 40, 80, 160])
    assert curves.episodes_needed(ts, np.array([1.0, 0.04, 0.06, 0.01, 0.0])) == 80
    assert curves.episodes_needed(ts, np.array([1.0, 0.5, 0.2, 0.1, 0.06])) is None


def test_run_all_writes_the_tables_and_plot(pools: Path, tmp_path: Path) -> None:
    text = run_domain("cartpole", tmp_path, search_seeds=20, pr_seeds=1, trials=40, avf_arch="mlp", avf_seed=0,
                      pools_root=pools, avf_max_steps=200)  # fmt: skip
    assert text is not None and "failure search" in text and "risk estimation" in text
    search = json.loads((tmp_path / "failure_search_cartpole.json").read_text())
    row = search["agents"][0]
    pool = OutcomePool.load(pools / "cartpole" / AGENT.name)
    assert row["p"] == pool.p and row["pool_episodes"] == len(pool)
    assert 1 <= row["avf_episodes"] <= len(pool)
    assert row["acceleration"] <= row["acceleration_bound"] + 1e-9  # no adversary beats 1 episode
    assert row["pr_list_length"] == int(load_agents(get_domain("cartpole"), pools)[0].train.failure.sum())
    # VMC without replacement on the pool: E = (N + 1)/(F + 1); 20 searches, sd ≈ E, so 5 s.e.
    expected = (len(pool) + 1) / (pool.failures + 1)
    assert abs(row["vmc_pool_replayed"] - expected) <= 5 * expected / np.sqrt(20)
    assert (tmp_path / "risk_estimation_cartpole.png").stat().st_size > 10_000
    assert (pools / "cartpole" / AGENT.name / "replay.npz").is_file()  # PR outcomes cached beside the pool
    components = json.loads((tmp_path / "strata_cartpole.json").read_text())[AGENT.name]
    assert sum(c["failures"] for c in components["components"]) == pool.failures
    assert sum(c["avf_proposal_share"] for c in components["components"]) == pytest.approx(1.0)
    risk = json.loads((tmp_path / "risk_estimation_cartpole.json").read_text())["agents"][0]
    assert risk["component_only_limit"] == components["component_only_limit"] and "by P_X component" in text
    assert set(risk["avf_episodes_to_95_by_alpha"]) == {"0.25", "0.5", "1.0"}
    assert risk["avf_episodes_to_95_by_alpha"]["0.5"] == risk["avf_episodes_to_95"]


def test_avf_scores_are_at_the_agents_theta(pools: Path) -> None:
    agent = load_agents(get_domain("cartpole"), pools)[0]
    fit_avf(agent, max_steps=50)
    assert agent.theta.tolist() == [0.2, 0.0]
    assert agent.scores is not None
    assert np.allclose(agent.scores, agent.avf.predict(agent.pool.x, [0.2, 0.0]))
    assert len(agent.train) == int((np.asarray(agent.train.timestep) <= 20_000).sum())


def test_components_are_recovered_from_the_pool_seed(pools: Path) -> None:
    pool = OutcomePool.load(pools / "cartpole" / AGENT.name)
    labels = pool_components.components(pool)
    nominal = labels == "nominal"
    assert set(labels) == {"nominal", "hard"}
    assert np.all(np.abs(pool.x[nominal]) <= 0.05 + 1e-6)  # the nominal box of CartPole's P_X
    assert np.all(np.abs(pool.x[~nominal]).max(axis=1) > 0.05)  # wide-box draws (inside the nominal box w.p. 1e-4)
    pool.x[0] += 0.01  # an x that its seed does not give
    with pytest.raises(ValueError, match="does not re-draw"):
        pool_components.components(pool)


def test_component_only_limit_is_the_best_stratified_sampler() -> None:
    failure = np.zeros(1000, dtype=bool)
    failure[:18] = failure[900:950] = True  # component "a": 90% of P_X, p_a = 0.02; "b": 10%, p_b = 0.5
    labels = np.array(["a"] * 900 + ["b"] * 100, dtype=object)
    p = failure.mean()
    table = strata.component_table(SimpleNamespace(p=p, failure=failure, failures=int(failure.sum())), labels)
    # Brute force over proposals q = (1 - q_b, q_b): IS variance per episode Σ π_c² p_c / q_c - p².
    q_b = np.linspace(1e-4, 1 - 1e-4, 99_999)
    second_moment = 0.9**2 * 0.02 / (1 - q_b) + 0.1**2 * 0.5 / q_b
    best = second_moment.min() - p**2
    assert table["component_only_limit"] == pytest.approx(p * (1 - p) / best, rel=1e-6)
    assert table["components"][1]["optimal_proposal_share"] == pytest.approx(q_b[np.argmin(second_moment)], abs=1e-4)
    assert [c["share_of_failures"] for c in table["components"]] == pytest.approx([18 / 68, 50 / 68])


def _toy_pool(failure: np.ndarray, start: float) -> OutcomePool:
    n = len(failure)
    zeros = np.zeros(n)
    x = (start + np.arange(n, dtype=np.float64))[:, None]
    return OutcomePool(x, np.arange(n), failure.astype(bool), zeros, zeros.astype(np.int32), np.arange(n))


def test_mixture_pool_draws_p_x_at_the_mixing_weights_and_its_p_is_exact() -> None:
    from harness.outcome_pool import MixturePool

    rng = np.random.default_rng(0)
    hard, benign = _toy_pool(rng.random(200) < 0.5, 0.0), _toy_pool(rng.random(5000) < 0.01, 1000.0)
    mixture = MixturePool([hard, benign], [0.02, 0.98])
    assert mixture.p == pytest.approx(0.02 * hard.p + 0.98 * benign.p)
    assert mixture.entry_probability.sum() == pytest.approx(1.0)
    n = 200_000
    items = mixture.sample(n, np.random.default_rng(1))
    in_hard = items < len(hard)
    # The share of hard draws is Binomial(n, 0.02): within 4 standard deviations.
    assert abs(in_hard.mean() - 0.02) < 4 * np.sqrt(0.02 * 0.98 / n)
    # The library's VMC on the mixture is unbiased for its exact p (4 s.e. of 20k Bernoulli draws).
    record = VMCEstimator().run(Seam(mixture.sample, mixture.evaluate), episodes=20_000, seed=3)
    assert abs(record.estimate.p - mixture.p) < 4 * np.sqrt(mixture.p * (1 - mixture.p) / 20_000)
    with pytest.raises(ValueError, match="sum to 1"):
        MixturePool([hard, benign], [0.5, 0.6])


def test_mixture_search_seam_hands_out_each_entry_once() -> None:
    from harness.outcome_pool import MixturePool

    hard, benign = _toy_pool(np.zeros(30, bool), 0.0), _toy_pool(np.zeros(50, bool), 100.0)
    seam = MixturePool([hard, benign], [0.3, 0.7]).search_seam()
    rng, seen = np.random.default_rng(0), []
    for _ in range(40):
        items = seam.sample(1, rng)
        seam.evaluate(items, items)
        seen.extend(items.tolist())
    assert len(seen) == len(set(seen)) == 40
    with pytest.raises(RuntimeError, match="twice"):
        seam.evaluate(np.array([seen[0]]), np.array([0]))


def test_percentile_range_is_numpys_and_inf_where_replicates_are() -> None:
    from harness.pool_stats import percentile_range

    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 40, 1000):
        values = rng.exponential(size=n)
        assert np.allclose(percentile_range(values), np.quantile(values, [0.025, 0.975]))
    # A search that found no failure in some bootstrap replicates costs inf there; np.quantile gives nan.
    assert percentile_range(np.array([1.0, 2.0, 3.0, np.inf])) == [pytest.approx(1.075), np.inf]
    assert percentile_range(np.full(5, np.inf)) == [np.inf, np.inf]


def test_peers_reruns_one_method_and_keeps_the_others(tmp_path: Path) -> None:
    import peers

    out = tmp_path / "peers"
    small = ["--domain", "synthetic", "--trials", "2", "--search-budget", "100", "--t-cap", "150",
             "--synthetic-episodes", "2000", "--out", str(out)]  # fmt: skip
    assert peers.main(small) == 0
    first = json.loads(out.with_suffix(".json").read_text())
    assert set(first["rows"][0]["estimation"]) == set(peers.METHODS)
    assert peers.main([*small, "--method", "avf"]) == 0
    second = json.loads(out.with_suffix(".json").read_text())
    assert len(second["rows"]) == 1 and len(second["commands"]) == 2
    for m in set(peers.METHODS) - {"avf"}:  # kept as the first run wrote them
        assert second["rows"][0]["estimation"][m] == first["rows"][0]["estimation"][m]
    written = out.with_suffix(".md").read_text()
    assert "synthetic / action0" in written
    out.with_suffix(".md").unlink()
    assert peers.main(["--render", "--out", str(out)]) == 0  # the table again from the JSON alone
    assert out.with_suffix(".md").read_text() == written
    with pytest.raises(SystemExit, match="was run with 2 trials"):
        peers.main([*small[:3], "3", *small[4:], "--method", "avf"])


def test_peers_fits_the_avf_on_other_data_in_a_row_of_its_own(tmp_path: Path) -> None:
    # The committed InvertedDoublePendulum pool, its AVF fitted on the run's own training data given as --avf-data:
    # a second row for the same pool, naming the data and its episodes, with VMC and the methods that use the AVF.
    import peers

    out = tmp_path / "peers"
    data = REPO / "examples/agents/idp_ppo_s0/dataset"
    small = ["--domain", "idp", "--trials", "2", "--search-budget", "100", "--t-cap", "150", "--out", str(out)]
    assert peers.main([*small, "--method", "vmc"]) == 0
    assert peers.main([*small, "--avf-data", str(data), "--avf-data-label", "its training data"]) == 0
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    assert [r["agent"] for r in rows] == ["s0-final", "s0-final, AVF on its training data"]
    other = rows[1]
    assert other["avf_data"] == "examples/agents/idp_ppo_s0/dataset" and other["avf_data_episodes"] == 4964
    assert set(other["estimation"]) == set(peers.AVF_METHODS) and rows[0]["p"] == other["p"]
    assert other["search"]["vmc"] == rows[0]["search"]["vmc"]
    written = out.with_suffix(".md").read_text().split("AVF on its training data")[1]  # the second row's section
    assert "(4,964 episodes of the policy, not counted below" in written and "| cem |" not in written
    with pytest.raises(SystemExit):
        peers.main(["--domain", "synthetic", "--avf-data", str(data), "--out", str(out)])


def test_stock_envs_lockstep_monte_carlo_runs_the_same_episodes_batched() -> None:
    """B stock envs stepped together with one batched predict: the episodes one-at-a-time gives, seed for seed."""
    import gymnasium as gym
    import stock_envs
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, policy_kwargs={"net_arch": [8]}, seed=0)
    model.learn(128)
    seeds = [5, 6, 7, 8]
    one = [
        stock_envs._run_lockstep([gym.make("CartPole-v1")], lambda o: model.predict(o, deterministic=True)[0], [s],
                                 batched=False)[0]
        for s in seeds
    ]  # fmt: skip
    envs = [gym.make("CartPole-v1") for _ in seeds]
    batched = stock_envs._run_lockstep(envs, lambda o: model.predict(o, deterministic=True)[0], seeds, batched=True)
    assert batched == one and len({e["length"] for e in one}) > 1  # episodes of different lengths, all kept apart
