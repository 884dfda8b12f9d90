"""Failure modes: planted failure regions of the synthetic domain are found, counted and described."""

from __future__ import annotations

import json
import shlex
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from advgym.wrappers.synthetic import SyntheticScenario

from advgym.cli import main, replay_main
from advgym.report.failure_modes import find_failure_modes

# Two discs of the synthetic domain's f*, of radii 0.05 and 0.035, far apart in [0, 1]^3 (x2 is a
# component no failure depends on). Their failure probabilities are exact integrals.
REGIONS = [SyntheticScenario(dim=3, center=[0.25, 0.3], radius=0.05, width=0.002),
           SyntheticScenario(dim=3, center=[0.7, 0.75], radius=0.035, width=0.002)]  # fmt: skip


def planted_failures(n: int, regions: list[SyntheticScenario], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Episodes from x ~ P_X that fail with probability Σ f*_i(x): the failing x and the region each is in."""
    rng = np.random.default_rng(seed)
    x = rng.random((n, 3))
    f = np.stack([region.failure_probability(x) for region in regions])
    failed = rng.random(n) < f.sum(axis=0)
    return x[failed], f[:, failed].argmax(axis=0)


def test_two_planted_regions_are_two_modes_with_their_share_of_p() -> None:
    x, region = planted_failures(40_000, REGIONS)
    space = REGIONS[0].initial_condition_space
    reference = np.random.default_rng(1).random((4096, 3))
    result = find_failure_modes(x, space, names=("x0", "x1", "x2"), weights=np.ones(len(x)), reference=reference)
    assert len(result.modes) == 2 and result.bic[2] < min(v for k, v in result.bic.items() if k != 2)
    # Each mode is one region, whole: its failures are exactly that region's.
    p = np.array([r.true_failure_probability() for r in REGIONS])  # ≈ 7.9e-3 and 3.9e-3
    for mode in result.modes:
        assert len(set(region[mode.members])) == 1
    by_region = {int(region[m.members[0]]): m for m in result.modes}
    assert sorted(by_region) == [0, 1]
    # The share of p of region 0's mode, with VMC weights, is a binomial proportion of the failures:
    # true value p0 / (p0 + p1); 4 standard errors of it (n ≈ 470 failures) is about 0.09.
    n, share = len(x), p[0] / p.sum()
    assert by_region[0].share_of_p == pytest.approx(share, abs=4 * np.sqrt(share * (1 - share) / n))
    assert by_region[0].mode == 1  # modes are numbered by share of p
    for i, mode in by_region.items():
        # Set apart by the two components the region lives on, with a range around its centre; x2 is noise.
        names = {f["name"] for f in mode.features}
        assert names == {"x0", "x1"}, mode.features
        for f in mode.features:
            c = REGIONS[i].center[int(f["name"][1])]
            assert f["low"] < c < f["high"] and f["high"] - f["low"] < 2 * REGIONS[i].radius
        rep = mode.representative
        assert np.linalg.norm(rep.initial_condition[:2] - REGIONS[i].center) < REGIONS[i].radius + 0.01
        assert np.array_equal(rep.initial_condition, x[rep.index])


def test_one_region_is_one_mode() -> None:
    x, _ = planted_failures(40_000, REGIONS[:1])
    result = find_failure_modes(x, REGIONS[0].initial_condition_space, names=("x0", "x1", "x2"))
    assert len(result.modes) == 1 and result.modes[0].failures == len(x)
    assert result.modes[0].share_of_p is None  # no weights, no share


def test_weights_give_the_share_of_p_and_search_failures_count_without_weight() -> None:
    x, region = planted_failures(40_000, REGIONS)
    weights = np.where(region == 0, 3.0, 1.0)
    weights[:10] = 0.0  # e.g. met in a search
    result = find_failure_modes(x, REGIONS[0].initial_condition_space, names=("x0", "x1", "x2"), weights=weights)
    for mode in result.modes:
        assert mode.share_of_p == pytest.approx(weights[mode.members].sum() / weights.sum())
    assert sum(m.failures for m in result.modes) == len(x)


def test_few_failures_are_one_mode_and_bad_input_is_one_line() -> None:
    space = REGIONS[0].initial_condition_space
    x = np.array([[0.1, 0.1, 0.5], [0.9, 0.9, 0.5], [0.1, 0.12, 0.4]])
    assert len(find_failure_modes(x, space, names=("a", "b", "c")).modes) == 1  # fewer than 10: k = 1 only
    assert find_failure_modes(np.zeros((0, 3)), space, names=("a", "b", "c")).modes == []
    with pytest.raises(ValueError, match=r"x must have shape \(n, 2\)"):
        find_failure_modes(x, space, names=("a", "b"))
    with pytest.raises(ValueError, match="weights must be 3 non-negative numbers"):
        find_failure_modes(x, space, names=("a", "b", "c"), weights=np.array([1.0, -1.0, 0.0]))


def test_a_mode_is_compared_with_its_own_components_draws() -> None:
    # P_X: "nominal" x0 ~ U(0, 0.1), "hard" x0 ~ U(0.5, 1); x1 ~ U(0, 1) in both. Failures: hard x with x0 > 0.9.
    # Against all of P_X every hard x stands out in x0 (and x1 not at all); against the hard draws, only
    # x0 > 0.9 does, and the reported P_X range is the hard draws' (≈ 0.52–0.98), not the mixture's.
    rng = np.random.default_rng(5)
    hard = rng.random(8192) < 0.3
    reference = np.stack([np.where(hard, rng.uniform(0.5, 1.0, 8192), rng.uniform(0.0, 0.1, 8192)),
                          rng.random(8192)], axis=1)  # fmt: skip
    x = np.stack([rng.uniform(0.9, 1.0, 200), rng.random(200)], axis=1)
    space = SyntheticScenario(dim=2).initial_condition_space
    kinds = np.where(hard, "hard", "nominal").astype(object)
    result = find_failure_modes(x, space, names=("x0", "x1"), reference=reference,
                                components=np.full(200, "hard", dtype=object), reference_components=kinds)  # fmt: skip
    (mode,) = result.modes
    assert mode.component == "hard" and mode.component_share == 1.0
    (feature,) = mode.features
    assert feature["name"] == "x0" and feature["compared_with"] == "P_X's hard draws"
    assert 0.5 < feature["p_x_low"] < 0.6 and 0.9 < feature["low"] < feature["high"] <= 1.0
    assert mode.description().startswith("hard: x0 0.9")


def test_a_modes_representative_is_a_failure_of_the_component_it_is_labelled_with() -> None:
    # One blob of failures around x = (0.5, 0.5): 6 from "hard" on its rim, 1 "nominal" at its centre.
    # The mode is labelled hard (6 of 7); its representative, the GIF the report shows, must be a hard
    # failure, although the nominal one is the nearest to the mean.
    angles = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    rim = 0.5 + 0.02 * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    x = np.vstack([rim, [[0.5, 0.5]]])
    kinds = np.array(["hard"] * 6 + ["nominal"], dtype=object)
    space = SyntheticScenario(dim=2).initial_condition_space
    (mode,) = find_failure_modes(x, space, names=("x0", "x1"), components=kinds, seeds=np.arange(7)).modes
    assert mode.component == "hard" and mode.component_share == pytest.approx(6 / 7)
    assert kinds[mode.representative.index] == "hard" and mode.representative.seed != 6


# Two discs of radius 0.1 planted in Synthetic-v0 (both actions scaled 1, so any agent fails with f*):
# p = 2 × 0.0315 ≈ 0.063, each disc half of it.
TWO_DISCS = {"centers": [[0.25, 0.3], [0.7, 0.75]], "radius": 0.1, "width": 0.003, "action_scales": [1.0, 1.0]}


@pytest.fixture(scope="module")
def two_disc_run(synthetic_run_factory: Callable[[dict[str, Any]], Path]) -> Path:
    """PPO with the callback on the two-disc Synthetic-v0 for 2048 one-step episodes, and a fitted AVF (≈ 5 s)."""
    return synthetic_run_factory(TWO_DISCS)


def test_evaluation_reports_the_two_planted_modes(two_disc_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = ["--policy", str(two_disc_run / "model.zip"), "--avf", str(two_disc_run / "avf"), "--episodes", "300",
            "--workers", "1", "--seed", "0", "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    modes, truth = report["failure_modes"], SyntheticScenario(**TWO_DISCS)
    assert report["failure_modes_method"]["modes"] == len(modes) == 2
    discs = set()
    for mode in modes:
        x = np.array(list(mode["representative"]["initial_condition"].values()))
        (disc,) = np.flatnonzero(np.linalg.norm(truth.centers - x, axis=1) < truth.radius + 0.02)
        discs.add(int(disc))
        assert {f["name"] for f in mode["features"]} <= {"x0", "x1"} and mode["features"]
        # The representative replays as a failure (exit code 0 of advgym-replay).
        assert replay_main(shlex.split(mode["representative"]["replay"])[1:]) == 0
    assert discs == {0, 1}
    # Each disc carries half of p. The share is a weighted proportion of the estimate's failures, so its
    # standard error is at most √(1/4 / ESS_f) with ESS_f the failures' effective sample size; allow 3.
    est = report["estimates"]["avf"]
    assert est["failure_effective_sample_size"] >= 20
    assert sum(m["share_of_p"] for m in modes) == pytest.approx(1.0)
    for mode in modes:
        assert mode["share_of_p"] == pytest.approx(0.5, abs=3 * np.sqrt(0.25 / est["failure_effective_sample_size"]))
    # Where p comes from: one P_X component, which carries all of p.
    (row,) = report["p_by_component"]["avf"]
    assert row["component"] == "P_X" and row["p"] == pytest.approx(est["p"]) and row["episodes"] == 300
    md = (out / "report.md").read_text()
    assert "## Failure modes" in md and "## Where p comes from" in md and "mode 2:" in md
    # The modes group the search's failure too, so they count one more than the estimate: the report says so.
    sources = report["failure_modes_method"]["sources"]
    assert sources == {"search": 1, "estimate": est["failures"]}
    assert sum(m["failures"] for m in modes) == sum(sources.values())
    assert f"(1 in the failure search and {est['failures']} in the estimate)" in md
