"""benchmarks/harness/pool_stats.py: the AVF adversary's exact cost on a pool, and the pool bootstrap."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from harness.pool_stats import bootstrap_search, exact_search, is_variance_ratio, search_summary


def test_exact_cost_is_the_argmax_of_n_draws_with_ties_broken_in_draw_order() -> None:
    # Every one of the 6^3 equally likely candidate triples, the argmax as AVFAdversary takes it
    # (np.argmax: the first of the tied highest in draw order).
    failure = np.array([0, 1, 0, 1, 1, 0], dtype=bool)
    scores = np.array([0.9, 0.5, 0.5, 0.5, 0.1, 0.9])
    hits = [failure[list(c)[int(np.argmax(scores[list(c)]))]] for c in itertools.product(range(6), repeat=3)]
    exact = exact_search(failure, scores, 3)
    assert exact["q_pool"] == pytest.approx(np.mean(hits), abs=1e-12)
    assert exact["expected_episodes"] == pytest.approx(1 / np.mean(hits))


def test_n_one_is_vmc_and_a_large_n_leaves_few_entries_deciding() -> None:
    rng = np.random.default_rng(0)
    failure = rng.random(20_000) < 0.02
    scores = rng.random(20_000)
    assert exact_search(failure, scores, 1)["q_pool"] == pytest.approx(failure.mean())
    # ≈ 2N/n entries share the argmax: ≥ 200 at N = 100 n, ≈ 4 at n = N/2 (the humanoid's former n0).
    assert exact_search(failure, scores, 200)["effective_entries"] == pytest.approx(200, rel=0.05)
    assert exact_search(failure, scores, 10_000)["effective_entries"] == pytest.approx(4, rel=0.05)


def test_bootstrap_ranges_hold_the_pool_values_and_shrink_with_the_pool() -> None:
    def summary(n_pool: int) -> dict:
        rng = np.random.default_rng(1)
        scores = rng.random(n_pool)
        failure = rng.random(n_pool) < 0.05 * scores  # f ranks failures: the AVF helps
        return search_summary(failure, scores, [10], replicates=200, seed=0)

    small, large = summary(4_000), summary(64_000)
    for s in (small, large):
        lo, hi = s["avf"]["10"]["range95"]
        assert lo <= s["avf"]["10"]["expected_episodes"] <= hi
        lo, hi = s["vmc"]["range95"]
        assert lo <= s["vmc"]["expected_episodes"] <= hi
    # A pool 16x larger knows 1/p about 4x better (binomial s.e. ∝ 1/√N); 2.5x leaves room for noise.
    width = {k: s["vmc"]["range95"][1] / s["vmc"]["range95"][0] - 1 for k, s in (("small", small), ("large", large))}
    assert width["small"] > 2.5 * width["large"]


def test_bootstrap_replicates_are_reproducible() -> None:
    failure = np.array([1, 0, 0, 0, 1, 0, 0, 0], dtype=bool)
    scores = np.linspace(0, 1, 8)
    a = bootstrap_search(failure, scores, [2], replicates=20, seed=3)
    b = bootstrap_search(failure, scores, [2], replicates=20, seed=3)
    assert np.array_equal(a["avf"][2], b["avf"][2]) and np.array_equal(a["vmc"], b["vmc"])


def test_importance_sampling_variance_ratio() -> None:
    failure = np.array([1, 0, 0, 0], dtype=bool)
    assert is_variance_ratio(failure, np.ones(4)) == pytest.approx(1.0)  # q = P_X: VMC itself
    assert is_variance_ratio(failure, np.array([1.0, 1e-9, 1e-9, 1e-9])) > 1e6  # q ≈ the failure: ≈ no variance


def test_crossing_is_interpolated_in_log_t_after_the_last_point_above_delta() -> None:
    from harness.curves import crossing, sweep_grid

    ts = np.array([10, 20, 40, 80, 160])
    # Last point at or above 5 %: T = 40 (6 %); next 80 (1 %): a fifth of the way in log T.
    assert crossing(ts, np.array([1.0, 0.04, 0.06, 0.01, 0.0])) == pytest.approx(40 * 2**0.2)
    assert crossing(ts, np.array([0.01, 0.0, 0.0, 0.0, 0.0])) == 10.0
    assert crossing(ts, np.array([1.0, 0.5, 0.2, 0.1, 0.06])) is None
    grid = sweep_grid(1e-3)
    assert grid[0] == 10 and grid[-1] == 100_000 and 60 <= len(grid) <= 66  # 16 points a decade


def test_vmc_every_t_reading_finds_the_last_excursion_a_grid_misses() -> None:
    from harness.curves import crossing, vmc_exact, vmc_exact_every_t

    p = 328 / 20_000  # highway ckpt 40k
    ts = np.arange(1, 2001)
    above = ts[vmc_exact(p, ts) >= 0.05]
    assert vmc_exact_every_t(p, 2000) == above.max() + 1 == 382  # an excursion above 5 % at T = 381
    coarse = np.array([200, 289, 300, 350, 421, 500])
    assert crossing(coarse, vmc_exact(p, coarse)) < 300  # the grid steps over it
