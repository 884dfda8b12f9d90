"""The hedged certification (VMC and AVF episodes in one confidence sequence) on domains with p known exactly.

Tolerances: a valid 95 % sequence decides wrongly (or, with p₀ = p, decides at all) in at most 5 % of
runs. Over R independent runs the share is Binomial(R, ≤ 0.05) / R, s.d. ≤ sqrt(0.05 · 0.95 / R)
(1.26 points at R = 300); we allow 5 % + 3 s.d., which an exactly-5 % sequence exceeds 0.2 % of the
time (ours are conservative: far less). A broken sequence (e.g. the AVF's bets scaled by Ẑ⁻ instead
of Ẑ⁺ on the upper side) overshoots it at p₀ = p, where every decision is an error.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from advgym.wrappers.synthetic import SyntheticScenario

import advgym  # noqa: F401
from advgym.engine.episode import episode_seeds
from advgym.estimation import AVFEstimator, Proposal, Seam, VMCEstimator
from advgym.estimation.anytime import check_schedule, decide_runs, hedged_scale, vmc_items

RUNS = 300
TOLERANCE = 0.05 + 3 * math.sqrt(0.05 * 0.95 / RUNS)


# -- a pool with p exact: P_X uniform over N items, C ~ Bernoulli(f_i) ---------------------------------------------
N = 2000
F = np.zeros(N)
F[:40] = 0.5  # 2 % of the items fail half the time: p = 0.01
P = float(F.mean())


def pool_streams(score: np.ndarray, cap: int, seed: int):
    """(VMC's y, the AVF's y, Z⁻/h_min, Z⁺/h_min, split) for RUNS runs, h from ``score`` as the estimator builds it."""
    rng = np.random.default_rng(seed)
    s = np.sqrt(score)  # α = ½
    proposal = Proposal(0.5, 0.1 * s.mean(), float(s.max()))  # floor 0.1, as the estimator's default
    h = proposal(score)
    q = h / h.sum()
    vmc = (rng.random((RUNS, cap)) < F[rng.integers(0, N, (RUNS, cap))]).astype(np.float64)
    items = rng.choice(N, size=(RUNS, cap), p=q)
    avf = (rng.random((RUNS, cap)) < F[items]) * (proposal.min_acceptance / h[items])
    m = 20_000
    draws = h[rng.integers(0, N, m)]  # Ẑ from m draws of P_X, as the estimator's normaliser
    plan = SimpleNamespace(normalizer=draws.mean(), normalizer_variance=draws.var(ddof=1) / m,
                           normalizer_samples=m, proposal=proposal)  # fmt: skip
    scale = hedged_scale(plan, 0.95)
    return vmc, avf, np.full(RUNS, scale.low), np.full(RUNS, scale.high), scale.split


GOOD = F + 1e-3  # the AVF knows where the failures are
MISLEADING = np.where(F > 0, 0.0, 1.0)  # every failure sits at the floor: the largest weights


def looks(cap: int) -> np.ndarray:
    """Every third look of the library's schedule (the sequence holds at every t, so fewer looks stay valid)."""
    return check_schedule(cap)[::3]


@pytest.mark.parametrize("score", [GOOD, MISLEADING], ids=["good-avf", "misleading-avf"])
def test_with_p0_equal_to_p_it_decides_in_at_most_5_percent_of_runs(score):
    """p0 = p: either decision excludes p, so the share of runs that decide at all is the error rate."""
    cap = 4000
    vmc, avf, low, high, split = pool_streams(score, cap, seed=1 + int(score[0] > 0))
    out = decide_runs(vmc, avf, low, high, looks(cap), P, split=split)
    assert (out["decision"] != "undecided").mean() <= TOLERANCE
    assert ((out["low"] <= P) & (P <= out["high"])).mean() >= 1 - TOLERANCE


@pytest.mark.parametrize("score", [GOOD, MISLEADING], ids=["good-avf", "misleading-avf"])
@pytest.mark.parametrize("factor", [2.0, 0.5], ids=["p0=2p", "p0=p/2"])
def test_decisions_at_the_stop_are_wrong_at_most_5_percent(score, factor):
    cap = 8000
    vmc, avf, low, high, split = pool_streams(score, cap, seed=int(10 * factor) + int(score[0] > 0))
    p0 = factor * P
    out = decide_runs(vmc, avf, low, high, looks(cap), p0, split=split)
    decided = out["decision"] != "undecided"
    assert (decided & (out["decision"] != ("p < p0" if P < p0 else "p > p0"))).mean() <= TOLERANCE
    assert ((out["low"] <= P) & (P <= out["high"])).mean() >= 1 - TOLERANCE  # p inside the sequence at the stop
    assert decided.mean() > 0.8  # and it does decide within the cap


def test_with_a_good_avf_it_decides_above_sooner_than_vmc_and_below_as_soon():
    """The same VMC episodes: below, the hedged run is as fast as VMC's (median); above, the AVF decides it sooner."""
    cap = 10_000
    vmc, avf, low, high, split = pool_streams(GOOD, cap, seed=7)
    times = looks(cap)
    for p0, faster in ((3 * P, False), (P / 3, True)):
        hedged = decide_runs(vmc, avf, low, high, times, p0, split=split)["episodes"]
        alone = _vmc_alone(vmc, times, p0)
        if faster:
            assert np.median(hedged) < 0.5 * np.median(alone)
        else:
            assert np.median(hedged) <= np.median(alone)


def _vmc_alone(vmc: np.ndarray, times: np.ndarray, p0: float) -> np.ndarray:
    """VMC's own anytime run (the library's sequence on C) on each row: the episodes to a decision."""
    from advgym.estimation.anytime import bounds_path

    path = bounds_path(vmc, times)
    hit = (path[:, :, 1] < p0) | (path[:, :, 0] > p0)
    return np.where(hit.any(axis=1), times[np.argmax(hit, axis=1)], times[-1] + 1)


# -- the library run on Synthetic-v0 ------------------------------------------------------------------------------
ENV = SyntheticScenario(radius=0.05, width=0.008)


class Domain:
    """Synthetic-v0 as sampler and evaluator; an episode's coin is its seed / 2³², so (x, seed) fixes its outcome."""

    def __init__(self, fstar=ENV.failure_probability) -> None:
        self.fstar = fstar

    def sample(self, n, rng):
        return ENV.sample_initial_conditions(n, rng)

    def evaluate(self, items, seeds):
        u = (np.asarray(seeds, dtype=np.float64) + 0.5) / 2.0**32
        yield from (bool(c) for c in u < self.fstar(np.asarray(items)))


def test_with_no_failure_the_hedged_run_is_vmcs_run_to_the_episode():
    seam = Domain(lambda x: np.zeros(len(x)))
    vmc = VMCEstimator().run_anytime(Seam(seam.sample, seam.evaluate), episodes=5000, certify_below=0.01)
    hedged = AVFEstimator(None, normalizer_samples=20_000, pilot_samples=2000).run_anytime(
        Seam(seam.sample, seam.evaluate, score=ENV.failure_probability), episodes=5000, certify_below=0.01
    )
    a, b = vmc.estimate.anytime, hedged.estimate.anytime
    assert b.decision == a.decision == "p < p0"
    assert b.episodes == a.episodes and b.high == pytest.approx(a.high, rel=1e-5)
    assert np.array_equal(hedged.initial_conditions, vmc.initial_conditions)  # VMC's own episodes, in order
    assert hedged.estimate.p == 0.0 and any("hedged" in note for note in b.notes)
    alone = (
        AVFEstimator(None, normalizer_samples=20_000, pilot_samples=2000)
        .run_anytime(
            Seam(seam.sample, seam.evaluate, score=ENV.failure_probability),
            episodes=50_000,
            certify_below=0.01,
            hedge=False,
        )
        .estimate.anytime
    )
    assert alone.episodes > 5 * a.episodes  # the AVF alone pays its largest weight


def test_the_hedged_run_decides_above_on_the_avf_and_records_both_sources():
    seam = Domain()
    p = ENV.true_failure_probability()
    record = AVFEstimator(None, normalizer_samples=20_000, pilot_samples=2000).run_anytime(
        Seam(seam.sample, seam.evaluate, score=ENV.failure_probability), episodes=20_000, seed=3, certify_below=p / 4
    )
    result = record.estimate.anytime
    assert result.decision == "p > p0" and result.low > p / 4
    assert len(record.failure) == result.episodes == len(record.acceptance)
    weights = record.plan.weights
    assert np.any(weights == 1.0) and np.any(weights != 1.0)  # VMC episodes (weight 1), then the AVF's
    assert record.estimate.p == pytest.approx(np.mean(weights * record.failure))


@pytest.mark.parametrize("factor", [0.25, 4.0], ids=["above", "below"])
def test_the_live_run_and_the_vectorised_rule_agree_on_the_same_episodes(factor):
    """run_hedged (episodes run as asked for) and decide_runs (stored outcomes, many runs) are one loop."""
    seam, cap, seed = Domain(), 20_000, 3
    p0 = factor * ENV.true_failure_probability()
    estimator = AVFEstimator(None, normalizer_samples=20_000, pilot_samples=2000)
    live = Seam(seam.sample, seam.evaluate, score=ENV.failure_probability)
    record = estimator.run_anytime(live, episodes=cap, seed=seed, certify_below=p0)
    # The same episodes as stored streams: VMC's episode i and the AVF's episode j run with seed i and j.
    plan = estimator.anytime_plan(seam.sample, ENV.failure_probability, cap, seed)
    seeds = episode_seeds(seed, cap)
    vmc = np.fromiter(seam.evaluate(np.asarray(vmc_items(seam.sample, cap, seed)), seeds), bool, cap)
    avf_c = np.fromiter(seam.evaluate(np.asarray(plan.initial_conditions[:cap]), seeds), bool, cap)
    avf = avf_c * (plan.proposal.min_acceptance / np.asarray(plan.acceptance[:cap]))
    scale = hedged_scale(plan, 0.95)
    # Run 1 is the live run's; runs 0 and 2 are other streams beside it (their rows must not change it).
    rng = np.random.default_rng(0)
    vmc_rows = np.stack([rng.random(cap) < 0.01, vmc, rng.random(cap) < 1e-4]).astype(np.float64)
    avf_rows = np.stack([avf[rng.permutation(cap)], avf, np.zeros(cap)])
    out = decide_runs(vmc_rows, avf_rows, np.full(3, scale.low), np.full(3, scale.high), check_schedule(cap), p0,
                      split=scale.split)  # fmt: skip
    result = record.estimate.anytime
    assert result.decision == out["decision"][1] == ("p > p0" if factor < 1 else "p < p0")
    assert result.episodes == out["episodes"][1] == len(record.failure)
    assert (result.low, result.high) == (out["low"][1], out["high"][1])
    n_vmc, n_avf = int(out["vmc_episodes"][1]), int(out["avf_episodes"][1])
    assert f"hedged: {n_vmc} VMC episodes and {n_avf} AVF episodes" in " ".join(result.notes)
    assert factor > 1 or n_avf > 0  # the run that decides above does so on AVF episodes
