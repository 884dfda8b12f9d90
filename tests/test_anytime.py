"""Anytime-valid confidence sequences and the runs that stop on them, on Synthetic-v0 (p and f* exact).

Coverage tolerances: a confidence sequence at 95 % must contain p at *every* look in at least 95 % of
runs. With R independent runs the share that do is Binomial(R, ≥ 0.95)/R, standard deviation at most
sqrt(0.95 · 0.05 / R) (1.26 points at R = 300); we demand ≥ 95 % minus 2 standard deviations, which
an exactly 95 % sequence fails 2 % of the time and a conservative one (ours) far less often.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from advgym.wrappers.synthetic import ConstantActionPolicy, SyntheticScenario
from scipy import optimize, stats

import advgym  # noqa: F401
from advgym.estimation import AVFEstimator, RolloutOptions, Seam, VMCEstimator, clopper_pearson
from advgym.estimation.anytime import BettingConfidenceSequence, bounds_path, check_schedule, stopping_rule
from advgym.estimation.anytime.sequence import UPPER_STAKES, UPPER_WEIGHTS

ENV = SyntheticScenario(radius=0.05, width=0.008)  # p ≈ 0.01: the default's rare regime at a tenth of the cost
P = ENV.true_failure_probability()


class Domain:
    """Synthetic-v0 as sampler and evaluator; episode i's coin is its seed / 2³² (the seeds are SplitMix64 outputs).

    So an episode's outcome depends on its (x, seed) alone, as a live episode's does, and a resumed run
    sees the same outcomes; ``calls`` counts the episodes evaluated.
    """

    def __init__(self, fstar=ENV.failure_probability) -> None:
        self.fstar, self.calls = fstar, 0

    def sample(self, n, rng):
        return ENV.sample_initial_conditions(n, rng)

    def evaluate(self, items, seeds):
        u = (np.asarray(seeds, dtype=np.float64) + 0.5) / 2.0**32
        fails = u < self.fstar(np.asarray(items))
        for c in fails:  # one at a time, as a live engine yields them: a stop cancels the rest
            self.calls += 1
            yield bool(c)


def never_fails(x):
    return np.zeros(len(x))


def sure_bound(delta, t, upper_weights=UPPER_WEIGHTS):
    """The upper bound after t event-free rounds, from the capital's closed form Σ w_c ((1 - (1 - c) m) / (1 - m))^t."""

    def excess(log_m):
        m = math.exp(log_m)
        logs = [math.log(w) + t * (math.log1p(-(1 - c) * m) - math.log1p(-m))
                for c, w in zip(UPPER_STAKES, upper_weights, strict=True)]  # fmt: skip
        top = max(logs)
        return top + math.log(sum(math.exp(v - top) for v in logs)) - math.log(2 / delta)

    return math.exp(optimize.brentq(excess, math.log(1e-9), math.log(0.5), xtol=1e-12))


def test_no_event_upper_bound_is_the_closed_form_and_beats_nothing_it_should_not():
    cs = BettingConfidenceSequence(0.95)
    cs.update(np.zeros(2000))
    low, high = cs.bounds()
    assert low == 0.0
    assert high == pytest.approx(sure_bound(0.05, 2000), rel=1e-3)
    # Never below the exact binomial limit at this n (one-sided, δ/2), nor above ln(4/δ)/n.
    assert 1 - 0.025 ** (1 / 2000) < high < math.log(4 / 0.05) / 2000


def test_bounds_path_is_the_sequence_updated_to_each_time():
    """The vectorised path (the benchmarks' trials) and the live sequence give the same bounds, row by row."""
    rng = np.random.default_rng(3)
    y = np.where(rng.random((3, 3000)) < [[0.01], [0.002], [0.0]], rng.uniform(0.05, 1.0, (3, 3000)), 0.0)
    times = check_schedule(3000)
    path = bounds_path(y, times)
    for row in range(3):
        cs, start = BettingConfidenceSequence(), 0
        for j, t in enumerate(times):
            cs.update(y[row, start:t])
            start = t
            assert cs.bounds() == tuple(path[row, j])  # exactly: one computation serves both
    assert np.array_equal(bounds_path(y[0], times), path[0])
    assert np.all(np.diff(path[..., 0]) >= 0) and np.all(np.diff(path[..., 1]) <= 0)  # running intersection


def test_bad_input_gets_one_line_errors():
    with pytest.raises(ValueError, match="precision must be a factor rho > 1"):
        stopping_rule(1.0, None)
    with pytest.raises(ValueError, match="certify_below must be a threshold p0 in"):
        stopping_rule(None, 1.5)
    with pytest.raises(ValueError, match="exactly one of"):
        stopping_rule(2.0, 0.01)
    with pytest.raises(ValueError, match="observations in"):
        BettingConfidenceSequence().update([0.5, 2.0])
    with pytest.raises(ValueError, match="safeguard"):
        AVFEstimator(None, safeguard=True).run_anytime(
            Seam(Domain().sample, Domain().evaluate, score=ENV.failure_probability), episodes=10, precision=2.0
        )


def test_vmc_sequence_covers_at_every_look_where_a_rechecked_interval_does_not():
    """300 runs of 5000 Bernoulli(P) episodes, looked at 139 times each (P ≈ 0.01)."""
    rng = np.random.default_rng(0)
    runs, n = 300, 5000
    c = rng.random((runs, n)) < P
    times = check_schedule(n)
    path = bounds_path(c.astype(np.float64), times)
    always = np.all((path[:, :, 0] <= P) & (P <= path[:, :, 1]), axis=1)
    assert always.mean() >= 0.95 - 2 * math.sqrt(0.95 * 0.05 / runs)
    # The fixed-n 95 % interval, re-checked at the same looks, misses p at some look far more often:
    # what the sequence is for (this fails if the looks were too few to matter).
    k = np.cumsum(c, axis=1)[:, times - 1]
    low = np.where(k > 0, stats.beta.ppf(0.025, np.maximum(k, 1), times - k + 1), 0.0)
    high = np.where(k < times, stats.beta.ppf(0.975, k + 1, np.maximum(times - k, 1)), 1.0)
    assert (low[0, -1], high[0, -1]) == pytest.approx(clopper_pearson(int(k[0, -1]), n))
    missed = np.any((P < low) | (P > high), axis=1)
    assert missed.mean() > 0.10


def test_avf_weights_sequence_covers_at_every_look():
    """The AVF estimator's bet-on variable y = C h_min / h, 200 runs of 2000 proposals from one plan (fast).

    Given the plan (h and Ẑ), the runs' proposals are i.i.d. from q, so the sequence must cover
    E_q[y] = h_min p / Z at every look in ≥ 95 % of runs; Z from 3·10⁵ fresh P_X draws (≈ 0.3 % error,
    against bounds a factor ≈ 2 apart).
    """
    runs, n = 200, 2000
    estimator = AVFEstimator(None, normalizer_samples=300_000, pilot_samples=2000)
    plan = estimator.plan(ENV.sample_initial_conditions, ENV.failure_probability, runs * n, seed=0)
    seeds = np.random.default_rng(1).integers(0, 2**32, runs * n)
    c = np.fromiter(Domain().evaluate(plan.initial_conditions, seeds), dtype=bool)
    y = (c * plan.proposal.min_acceptance / plan.acceptance).reshape(runs, n)
    mu = plan.proposal.min_acceptance * P / plan.normalizer
    path = bounds_path(y, check_schedule(n), split=0.9)
    always = np.all((path[:, :, 0] <= mu) & (mu <= path[:, :, 1]), axis=1)
    assert always.mean() >= 0.95 - 2 * math.sqrt(0.95 * 0.05 / runs)
    assert np.median(path[:, -1, 1] / path[:, -1, 0]) < 6  # and not vacuous (4.5 here)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["exact", "misplaced", "constant"])
def test_avf_sequence_covers_at_the_stopping_time_for_any_avf(name):
    """100 AVF runs each at precision 3: p in the sequence at the stop; the estimate within 3x if so stopped.

    Tolerance for R = 100: 2 standard deviations, 4.4 points, below 95 %. The misplaced AVF (a sharp
    bump 2.4 radii from the true one) and a constant one put the failures where q rarely looks;
    their runs may end at the cap, undecided, but their bounds must hold all the same.
    """
    avf = {
        "exact": ENV.failure_probability,
        "misplaced": SyntheticScenario(center=(0.62, 0.5), radius=0.05, width=0.008).failure_probability,
        "constant": lambda x: np.full(len(x), 0.01),
    }[name]
    estimator = AVFEstimator(None, normalizer_samples=20_000, pilot_samples=2000)
    runs, covered, precise, within = 100, 0, 0, 0
    for trial in range(runs):
        seam = Domain()
        record = estimator.run_anytime(
            Seam(seam.sample, seam.evaluate, score=avf), episodes=4000, seed=trial, precision=3.0
        )
        result = record.estimate.anytime
        covered += result.low <= P <= result.high
        precise += result.stopped == "precision"
        within += result.stopped == "precision" and P / 3 <= result.estimate <= 3 * P
        assert seam.calls == result.episodes == len(record.failure)  # stopped where it says, nothing beyond
    tolerance = 2 * math.sqrt(0.95 * 0.05 / runs)
    assert covered / runs >= 0.95 - tolerance
    assert precise >= 20 and within / precise >= 0.95 - 2 * math.sqrt(0.95 * 0.05 / precise)


def test_a_run_stops_at_the_first_look_that_meets_the_target():
    seam = Domain()
    record = VMCEstimator().run_anytime(Seam(seam.sample, seam.evaluate), episodes=5000, seed=4, precision=3.0)
    result = record.estimate.anytime
    full = VMCEstimator().run_anytime(Seam(Domain().sample, Domain().evaluate), episodes=5000, seed=4, precision=1.01)
    times = check_schedule(5000)
    path = bounds_path(full.failure.astype(np.float64), times)
    first = int(np.argmax(path[:, 1] <= 9 * path[:, 0] * (path[:, 0] > 0)))
    assert result.stopped == "precision" and result.episodes == times[first]
    assert (result.low, result.high) == pytest.approx(tuple(path[first]), rel=1e-12)
    assert record.failure.tolist() == full.failure[: result.episodes].tolist()  # the same episodes, a prefix


def test_zero_failures_vmc_certifies_at_its_rule_and_the_avf_pays_its_largest_weight():
    """No failure at all: VMC certifies p < p0 after ≈ 4.3 / p0 episodes, the AVF alone (any AVF) w_max × later."""
    p0 = 0.01
    vmc = (
        VMCEstimator()
        .run_anytime(Seam(Domain(never_fails).sample, Domain(never_fails).evaluate), episodes=1000, certify_below=p0)
        .estimate.anytime
    )
    n = next(t for t in range(300, 5000) if sure_bound(0.05, t) < p0)  # the first n whose bound is below p0
    assert vmc.decision == "p < p0" and n <= vmc.episodes <= math.ceil(n * 1.05) + 1
    avf = (
        AVFEstimator(None, normalizer_samples=20_000, pilot_samples=2000)
        .run_anytime(
            Seam(Domain(never_fails).sample, Domain(never_fails).evaluate, score=ENV.failure_probability),
            episodes=10_000,
            certify_below=p0,
            hedge=False,
        )
        .estimate.anytime
    )
    # The AVF alone (not hedged with VMC, see tests/test_hedged.py): y = C h_min / h; with none seen its bound on p
    # is w_max × the zero-event bound at δ' = 0.9 δ.
    w_max = avf.max_weight
    n_avf = next(t for t in range(n, 20 * n) if w_max * sure_bound(0.9 * 0.05, t) < p0)
    assert avf.decision == "p < p0" and w_max > 1 + 1 / 0.1 * 0.5  # floor 0.1: Z / h_min ≈ 1 + 1/floor
    assert n_avf <= avf.episodes <= math.ceil(n_avf * 1.05) + 1
    assert avf.episodes > 0.9 * w_max * vmc.episodes
    assert any("covering every failure region" in note for note in avf.notes)


def test_certify_decides_both_ways_on_the_known_p():
    seam = Domain()
    below = AVFEstimator(None, normalizer_samples=20_000, pilot_samples=2000).run_anytime(
        Seam(seam.sample, seam.evaluate, score=ENV.failure_probability), episodes=10_000, certify_below=10 * P
    )
    above = AVFEstimator(None, normalizer_samples=20_000, pilot_samples=2000).run_anytime(
        Seam(seam.sample, seam.evaluate, score=ENV.failure_probability), episodes=10_000, certify_below=P / 5
    )
    assert below.estimate.anytime.decision == "p < p0" and below.estimate.anytime.message.startswith("certified: p <")
    assert above.estimate.anytime.decision == "p > p0" and above.estimate.anytime.message.startswith("certified: p >")
    # p0 = p cannot be decided: at the cap the run says so.
    undecided = VMCEstimator().run_anytime(Seam(Domain().sample, Domain().evaluate), episodes=2000, certify_below=P)
    assert undecided.estimate.anytime.decision == "undecided" and undecided.estimate.anytime.episodes == 2000


def test_resume_with_a_tighter_precision_reuses_the_episodes_and_extends_them():
    """A run stopped at ρ = 3, resumed at ρ = 2 with a larger cap: the first run's episodes are the second's prefix."""
    cached: dict[tuple[tuple[float, ...], int], bool] = {}
    seam = Domain()

    def evaluate(items, seeds):  # an episode log: answer the logged episodes, run the rest
        for x, s in zip(items, seeds, strict=True):
            key = (tuple(x), int(s))
            if key not in cached:
                cached[key] = next(iter(seam.evaluate(x[None, :], [s])))
            yield cached[key]

    estimator = AVFEstimator(None, normalizer_samples=20_000, pilot_samples=2000)
    first = estimator.run_anytime(
        Seam(seam.sample, evaluate, score=ENV.failure_probability), episodes=2000, seed=1, precision=3.0
    )
    ran = seam.calls
    second = estimator.run_anytime(
        Seam(seam.sample, evaluate, score=ENV.failure_probability), episodes=8000, seed=1, precision=2.0
    )
    n1 = first.estimate.anytime.episodes
    assert second.initial_conditions[:n1].tolist() == first.initial_conditions.tolist()
    assert second.failure[:n1].tolist() == first.failure.tolist()
    assert seam.calls == ran + second.estimate.anytime.episodes - n1  # only the new episodes ran
    assert second.plan.normalizer == first.plan.normalizer  # Ẑ does not depend on the cap
    assert second.estimate.anytime.high / second.estimate.anytime.low <= 4.0


def test_estimate_with_precision_runs_live_to_the_target():
    easy = functools.partial(SyntheticScenario, radius=0.25, width=0.005)  # p ≈ 0.2
    est = VMCEstimator().estimate(
        ConstantActionPolicy(0), easy, episodes=3000, precision=3.0, rollout=RolloutOptions(workers=1, progress=False)
    )
    assert est.anytime.stopped == "precision" and est.episodes == est.anytime.episodes < 3000
    assert est.anytime.low <= est.p <= est.anytime.high
