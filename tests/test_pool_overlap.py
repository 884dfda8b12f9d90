"""benchmarks/pool_overlap.py on the committed humanoid pools: x-by-x comparison of agents' outcomes."""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from harness.agents import pool_dir
from harness.outcome_pool import OutcomePool
from pool_overlap import aligned, run

AGENTS = ["s0-final", "evalpx_s0-final"]


def test_counts_agree_with_the_pools_and_bound_each_other() -> None:
    result = run("humanoid", AGENTS)
    pools = {name: OutcomePool.load(pool_dir("humanoid", name)) for name in AGENTS}
    n = result["entries"]
    assert n == min(len(p) for p in pools.values())
    assert sum(row["entries"] for row in result["components"]) == n
    for name, pool in pools.items():
        common = np.isin(pool.index, np.arange(n))  # both pools are the same seed's first n entries
        assert sum(row["agents"][name]["failures"] for row in result["components"]) == pool.failure[common].sum()
    for row in result["components"]:
        failures = [row["agents"][name]["failures"] for name in AGENTS]
        assert row["failed_by_all"] <= min(failures) <= max(failures) <= row["failed_by_some"] <= sum(failures)
        for name in AGENTS:  # with two agents: my failures the other survives = mine minus the shared ones
            assert row["agents"][name]["survived_by_another"] == row["agents"][name]["failures"] - row["failed_by_all"]


def test_an_agent_named_twice_or_alone_is_refused() -> None:
    with pytest.raises(SystemExit, match="each --agent once"):
        run("humanoid", ["s0-final", "s0-final"])
    with pytest.raises(SystemExit, match="at least two"):
        run("humanoid", ["s0-final"])


def test_pools_with_different_x_are_refused() -> None:
    pool = OutcomePool.load(pool_dir("humanoid", "evalpx_s0-final"))
    other = copy.copy(pool)
    other.x = pool.x.copy()
    other.x[5] += 0.01
    with pytest.raises(ValueError, match="different x"):
        aligned({"a": pool, "b": other})
