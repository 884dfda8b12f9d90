"""The stratified, staged AVF estimator on a known-truth mixture built from Synthetic-v0.

P_X here is a mixture of two components: ``"wide"`` (share 0.2), uniform on the unit box where
Synthetic-v0's failure bump lives, and ``"nominal"`` (share 0.8), uniform on [0, 0.3] × [0, 1],
at least 0.18 from the bump's edge, where f* ≤ expit(-45) ≈ 3e-20. So p = 0.2 · p_Synthetic
exactly, up to 3e-20 (the label is the draw's, not a function of x, as for CartPole's overlapping
boxes). Outcomes are drawn exactly as the env draws them (tests/test_estimators.simulate).

Tolerances, as in test_estimators: the mean of R independent estimates lies within 4σ/√R of p
(σ from the same trials) for an unbiased estimator, a false alarm below 1e-4; coverage over
R = 200 trials of an exact 95 % interval is Binomial(200, 0.95), sd 1.54 points, so ≥ 92 %
(2 sd below nominal).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import numpy as np
import pytest
from advgym.wrappers.synthetic import ConstantActionPolicy
from test_estimators import BLURRED, CONSTANT, ENV, EXACT, MISPLACED, P, simulate

from advgym.estimation import AdaptiveAVFEstimator, RolloutOptions, Seam
from advgym.estimation.importance import NORMALIZER_FLOOR
from advgym.estimation.stratified import allocate

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from harness.outcome_pool import OutcomePool

WIDE_SHARE = 0.2
P_MIXTURE = WIDE_SHARE * P
AVFS = {"exact": EXACT, "blurred": BLURRED, "constant": CONSTANT, "misplaced": MISPLACED}


def mixture(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    wide = rng.random(n) < WIDE_SHARE
    x = rng.random((n, 2))
    x[~wide, 0] *= 0.3
    return x, np.where(wide, "wide", "nominal")


def trials(avf, n_trials: int, episodes: int, **options) -> list:
    estimator = AdaptiveAVFEstimator(avf, pilot_samples=5000, normalizer_samples=20_000, **options)
    return [
        estimator.run(Seam(None, simulate, sample_components=mixture, score=avf.predict), episodes=episodes, seed=t)
        for t in range(n_trials)
    ]


@functools.cache
def default_trials(name: str, stages: int, alpha: float | str) -> list:
    return trials(AVFS[name], 200, 100, stages=stages, alpha=alpha)


def check(records, min_coverage: float = 0.92) -> np.ndarray:
    p_hat = np.array([r.estimate.p for r in records])
    assert abs(p_hat.mean() - P_MIXTURE) < 4 * p_hat.std(ddof=1) / np.sqrt(len(p_hat))
    assert np.mean([r.estimate.ci_low <= P_MIXTURE <= r.estimate.ci_high for r in records]) >= min_coverage
    assert np.mean([P_MIXTURE <= r.estimate.certified_high for r in records]) >= min_coverage
    return p_hat


@pytest.mark.parametrize("name", ["exact", pytest.param("misplaced", marks=pytest.mark.slow)])
def test_stratified_estimator_is_unbiased_and_covers(name):
    # One stage, α = 1/2: importance sampling inside each component, episodes by Neyman on the AVF's rates.
    # The misplaced AVF puts the failures below its floor in "wide": still unbiased, and both upper ends hold.
    records = default_trials(name, 1, 0.5)
    check(records)
    allocation = records[0].plan.stages[0].cells
    assert [c.component for c in allocation] == ["nominal", "wide"]
    if name == "exact":  # the exact AVF says "nominal" never fails: it gets only its minimum share
        assert [c.episodes for c in allocation] == [2, 98]


def test_stages_with_alpha_from_the_pilot_stage_are_unbiased():
    # Three stages; from stage 2 on, "wide" has seen ≥ 5 failures, so its α is chosen from them and its
    # rate recalibrated: the proposals of stages 2-3 depend on stage 1's outcomes, and the combination
    # with fixed weights n_k / T stays unbiased.
    records = default_trials("exact", 3, "pilot")
    check(records)
    weights = [s.weight for s in records[0].plan.stages]
    assert weights == [0.25, 0.38, 0.37]  # T = 100: 25, then 75 split evenly
    chosen = {c.alpha for r in records for c in r.plan.stages[-1].cells if c.component == "wide"}
    assert len(chosen) > 1  # the data chose, and not always the same α
    assert all(c.alpha == 0.5 for r in records for c in r.plan.stages[0].cells)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["blurred", "constant"])
@pytest.mark.parametrize("stages,alpha", [(1, 0.5), (3, "pilot")])
def test_every_avf_and_design_is_unbiased_and_covers(name, stages, alpha):
    check(default_trials(name, stages, alpha))


def test_allocate_sums_and_keeps_every_minimum():
    n = allocate(100, np.array([0.0, 1.0, 3.0]), 0.05)
    assert n.sum() == 100 and n.min() >= 5 and n.tolist() == [5, 26, 69]  # 5 each, then 85 split 1 : 3
    assert allocate(3, np.array([1.0, 0.0, 0.0]), 0.5).tolist() == [1, 1, 1]
    with pytest.raises(ValueError, match="cannot give each of 3 components one"):
        allocate(2, np.ones(3), 0.0)


def test_a_component_the_pilot_missed_is_an_error_not_a_bias():
    def rare(n, rng):
        x, labels = mixture(n, rng)
        labels[rng.random(n) < 2e-4] = "rare"
        return x, labels

    estimator = AdaptiveAVFEstimator(EXACT, pilot_samples=100, normalizer_samples=50_000)
    with pytest.raises(ValueError, match=r"\['rare'\] never appeared in the pilot"):
        estimator.run(Seam(None, simulate, sample_components=rare, score=EXACT.predict), episodes=50)


def test_a_prefix_is_no_estimate_and_the_options_are_checked():
    record = trials(EXACT, 1, 40, stages=2)[0]
    assert len(record.failure) == len(record.seeds) == len(record.labels) == 40
    with pytest.raises(ValueError, match="a prefix of its episodes is no estimate"):
        record.running_p()
    for bad in ({"alpha": "best"}, {"stages": 0}, {"first_stage": 1.0}, {"min_share": 2.0}):
        with pytest.raises(ValueError):
            AdaptiveAVFEstimator(EXACT, **bad)


def test_live_run_uses_the_wrappers_components_and_equals_simulation():
    # Synthetic-v0's P_X is not a mixture: one component, "P_X"; the live run is the seam run on the env.
    estimator = AdaptiveAVFEstimator(EXACT, pilot_samples=2000, normalizer_samples=20_000)
    est = estimator.estimate(
        ConstantActionPolicy(0),
        "advgym/Synthetic-v0",
        episodes=120,
        seed=3,
        rollout=RolloutOptions(workers=1, progress=False),
    )
    record = estimator.run(
        Seam(None, simulate, sample_components=ENV.sample_components, score=EXACT.predict), episodes=120, seed=3
    )
    assert est.p == record.estimate.p and est.failures == record.estimate.failures > 0
    assert {c.component for s in record.plan.stages for c in s.cells} == {"P_X"}


def test_on_an_outcome_pool_it_is_unbiased_for_the_pools_failure_fraction():
    # The benchmark's seam: a finite P_X (uniform over stored entries, p their failure fraction),
    # with each entry's component (OutcomePool.component_sampler). 4 standard errors of the mean of
    # 150 unbiased estimates, as above.
    rng = np.random.default_rng(5)
    x, labels = mixture(40_000, rng)
    c = simulate(x, np.arange(40_000))
    n = len(c)
    pool = OutcomePool(x=x, seed=np.arange(n), failure=c, episode_return=np.zeros(n), length=np.ones(n, int),
                       index=np.arange(n))  # fmt: skip
    score, sample_components = pool.scorer(EXACT.predict(x)), pool.component_sampler(labels)
    estimator = AdaptiveAVFEstimator(None, pilot_samples=5000, normalizer_samples=20_000)
    records = [
        estimator.run(
            Seam(pool.sample, pool.evaluate, score=score, sample_components=sample_components), episodes=60, seed=t
        )
        for t in range(150)
    ]
    p_hat = np.array([r.estimate.p for r in records])
    assert abs(p_hat.mean() - pool.p) < 4 * p_hat.std(ddof=1) / np.sqrt(len(p_hat))
    record = records[0]
    assert np.array_equal(record.failure, c[record.initial_conditions])
    assert np.array_equal(record.labels, labels[record.initial_conditions])
    with pytest.raises(ValueError, match="one component per pool entry"):
        pool.component_sampler(labels[:10])


def test_default_normalizer_uses_the_avf_estimators_rule(monkeypatch):
    # Without normalizer_samples, every stage's m is the plain AVF estimator's rule, one call per cell
    # with the cell's episodes and its component's share, and m is the most over the cells.
    from advgym.estimation import AVFEstimator

    rule, calls = AVFEstimator.default_normalizer_samples, []

    def spy(h_pilot, episodes, f_pilot=None, share=1.0):
        calls.append((episodes, share, rule(h_pilot, episodes, f_pilot, share)))
        return calls[-1][2]

    monkeypatch.setattr(AVFEstimator, "default_normalizer_samples", staticmethod(spy))
    estimator = AdaptiveAVFEstimator(BLURRED, pilot_samples=5000)
    record = estimator.run(Seam(None, simulate, sample_components=mixture, score=BLURRED.predict), episodes=200, seed=3)
    assert len(calls) == sum(len(stage.cells) for stage in record.plan.stages) == 4
    for k, stage in enumerate(record.plan.stages):
        stage_calls = calls[2 * k : 2 * k + 2]
        assert [(c.episodes, c.normalizer_samples) for c in stage.cells] == [
            (episodes, max(m for _, _, m in stage_calls)) for episodes, _, _ in stage_calls
        ]
        assert sorted(share for _, share, _ in stage_calls) == pytest.approx([WIDE_SHARE, 1 - WIDE_SHARE], abs=0.02)


def test_normalizer_rule_for_a_component_is_the_rule_on_its_indicator():
    # Ẑ_c averages h · 1[c] over all of P_X: the share only changes u, to that of the indicator's h.
    from advgym.estimation import AVFEstimator

    rng = np.random.default_rng(0)
    f = rng.beta(0.5, 20, size=4000)
    h = np.maximum(np.sqrt(f), 0.01)
    share, episodes = 0.2, 60_000  # enough episodes that the rule, not its floor of 100,000, sets m
    m = AVFEstimator.default_normalizer_samples(h, episodes, f, share)
    h_all = np.concatenate([h, np.zeros(16_000)])  # the other component's draws: h · 1[c] = 0
    u = h_all.var() / h_all.mean() ** 2
    v = h.mean() * (f / h).mean() / f.mean() ** 2 - 1
    assert abs(m - np.ceil(10 * episodes * u / v)) <= 1
    assert m > AVFEstimator.default_normalizer_samples(h, episodes, f)  # fewer draws land in the component


def test_adaptive_default_normalizer_is_unbiased_and_covers():
    records = [
        AdaptiveAVFEstimator(BLURRED, pilot_samples=5000).run(
            Seam(None, simulate, sample_components=mixture, score=BLURRED.predict), episodes=100, seed=t
        )
        for t in range(200)
    ]
    check(records)
    assert min(cell.normalizer_samples for r in records for s in r.plan.stages for cell in s.cells) >= NORMALIZER_FLOOR
