"""Risk estimators on Synthetic-v0, where p and f* are known exactly.

Most tests run the estimators' own proposal code (``AVFEstimator.plan``) and draw each outcome
exactly as the env does, C = default_rng(seed).random() < f*(x) (test_synthetic checks that
coupling), so many independent trials are cheap; a few go end to end through the rollout engine.

Tolerances: the mean of R independent estimates has standard deviation σ/√R, with σ estimated
from the same R trials (relative error ≈ 1/√(2R)); we allow 4σ/√R, a false alarm below 1e-4
for an unbiased estimator. Coverage: if an interval covered exactly 95%, the number of covering
trials out of R = 500 would be Binomial(500, 0.95), standard deviation 0.97 percentage points, so
demanding ≥ 93% (2 standard deviations below nominal) fails an exact 95% interval 2% of the time and
a conservative one far less often; with R = 200, sd 1.54 points, 2 sd below nominal is 92%.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from advgym.wrappers.synthetic import ConstantActionPolicy, SyntheticScenario
from scipy import integrate, stats

import advgym  # noqa: F401
from advgym.engine.episode import episode_seeds
from advgym.estimation import (
    AVFEstimator,
    RolloutOptions,
    Seam,
    VMCEstimator,
    betting_upper_bound,
    certified_upper_bound,
    clopper_pearson,
    importance_sampling_estimate,
    vmc_estimate,
)
from advgym.estimation.importance import NORMALIZER_FLOOR
from advgym.estimation.intervals import floor_rate_upper
from advgym.estimation.proposal import AVF_INTERVAL_ASSUMPTION

ENV = SyntheticScenario()
P = ENV.true_failure_probability()


class FunctionAVF:
    """The smallest AVF: ``predict(x, theta)`` from a function of x."""

    def __init__(self, fn):
        self.fn = fn

    def predict(self, x, theta=None):
        return self.fn(np.asarray(x))


EXACT = FunctionAVF(ENV.failure_probability)
# An AVF trained on weaker agents typically over-estimates and is blurred: wider, offset by 1.2 radii.
_BLURRED = SyntheticScenario(center=(0.52, 0.5), radius=0.04, width=0.01)
BLURRED = FunctionAVF(_BLURRED.failure_probability)
CONSTANT = FunctionAVF(lambda x: np.full(len(x), 0.01))
# A confidently wrong AVF: a sharp bump three radii away from the true one.
_MISPLACED = SyntheticScenario(center=(0.55, 0.5))
MISPLACED = FunctionAVF(_MISPLACED.failure_probability)


def simulate(xs, seeds):
    """C exactly as Synthetic-v0 draws it for an agent taking action 0."""
    u = np.array([np.random.default_rng(int(s)).random() for s in seeds])
    return u < ENV.failure_probability(xs)


def avf_trials(avf, trials, episodes, normalizer_samples, pilot_samples=10_000):
    estimator = AVFEstimator(avf, normalizer_samples=normalizer_samples, pilot_samples=pilot_samples)
    out = []
    for trial in range(trials):
        plan = estimator.plan(ENV.sample_initial_conditions, avf.predict, episodes, seed=trial)
        out.append(plan.estimate(simulate(plan.initial_conditions, episode_seeds(trial, episodes))))
    return out


@functools.cache
def default_trials(name):
    """500 independent AVF estimates with T = 100 episodes each (shared by the tests below)."""
    avf = {"exact": EXACT, "blurred": BLURRED, "constant": CONSTANT, "misplaced": MISPLACED}[name]
    return avf_trials(avf, trials=500, episodes=100, normalizer_samples=20_000, pilot_samples=5000)


def check_unbiased_and_covering(estimates, min_coverage=0.93, p=P):
    p_hat = np.array([e.p for e in estimates])
    assert abs(p_hat.mean() - p) < 4 * p_hat.std(ddof=1) / np.sqrt(len(p_hat))
    coverage = np.mean([e.ci_low <= p <= e.ci_high for e in estimates])
    if min_coverage is not None:
        assert coverage >= min_coverage
        # The certified bound is one-sided at the same level: the same tolerance applies.
        assert np.mean([p <= e.certified_high for e in estimates]) >= min_coverage
    return p_hat, coverage


# -- VMC -------------------------------------------------------------------------------------------
def test_clopper_pearson_is_the_exact_interval():
    for k, n in [(0, 1000), (1, 1000), (7, 300), (300, 300)]:
        ci = stats.binomtest(k, n).proportion_ci(0.95, method="exact")
        assert clopper_pearson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)
    assert clopper_pearson(0, 1000)[1] == pytest.approx(1 - 0.025 ** (1 / 1000))


def test_vmc_intervals_cover_p():
    rng = np.random.default_rng(0)
    n, trials = 3000, 2000  # about 3 failures per trial: the regime where normal intervals fail
    counts = rng.binomial(n, P, size=trials)
    estimates = [vmc_estimate(np.arange(n) < k) for k in counts]
    check_unbiased_and_covering(estimates, min_coverage=0.94)  # Bin(2000, 0.95): sd 0.49 points
    zero = next(e for e in estimates if e.failures == 0)
    assert zero.ci_low == 0.0 and zero.ci_high == pytest.approx(1 - 0.025 ** (1 / n)) and zero.warnings


def test_vmc_estimator_end_to_end_equals_simulation():
    est = VMCEstimator().estimate(
        ConstantActionPolicy(0),
        "advgym/Synthetic-v0",
        episodes=4000,
        seed=5,
        rollout=RolloutOptions(workers=1, progress=False),
    )
    xs = ENV.sample_initial_conditions(4000, np.random.default_rng([5, 11]))
    assert est.failures == int(simulate(xs, episode_seeds(5, 4000)).sum())
    assert est.episodes == 4000 and est.method == "vmc" and est.details is None


# -- the AVF estimator's proposal --------------------------------------------------------------------
def test_rejection_sampler_draws_from_q():
    # f(x) = x0^4, so f^α = x0² (α = 1/2): the proposal's x0-marginal is ∝ h(x0) = min(max(x0², ε), cap)/cap,
    # with ε and cap fixed by the pilot; its CDF is computed by quadrature and compared by KS and χ².
    avf = FunctionAVF(lambda x: x[:, 0] ** 4)
    estimator = AVFEstimator(avf, normalizer_samples=10_000)
    plan = estimator.plan(ENV.sample_initial_conditions, avf.predict, 5000, seed=1)
    h = plan.proposal
    assert h.epsilon == pytest.approx(0.1 / 3, rel=0.05)  # floor 0.1 × E[x0²] = 1/30
    density = lambda t: float(h(np.array([t**4]))[0])  # noqa: E731
    total = integrate.quad(density, 0, 1, points=[np.sqrt(h.epsilon)])[0]
    cdf = np.vectorize(lambda t: integrate.quad(density, 0, min(max(t, 0), 1), points=[np.sqrt(h.epsilon)])[0] / total)
    x0 = plan.initial_conditions[:, 0]
    # Under the null hypothesis the p-values are uniform: a false alarm has probability 1e-3 each.
    assert stats.kstest(x0, cdf).pvalue > 1e-3
    edges = np.linspace(0, 1, 21)
    expected = np.diff(cdf(edges)) * len(x0)
    assert stats.chisquare(np.histogram(x0, edges)[0], expected).pvalue > 1e-3
    # The acceptance probabilities are h at the proposals, and the second coordinate stays uniform.
    assert np.allclose(plan.acceptance, h(avf.predict(plan.initial_conditions)))
    assert stats.kstest(plan.initial_conditions[:, 1], "uniform").pvalue > 1e-3
    # Draws per proposal: 1/E_{P_X}[h] (negative binomial mean); the normaliser estimates E[h].
    assert plan.proposal_draws / 5000 == pytest.approx(1 / plan.normalizer, rel=0.1)
    assert plan.normalizer == pytest.approx(total, rel=0.05)


# -- the AVF estimator: bias and coverage --------------------------------------------------------------
@pytest.mark.parametrize("name", ["exact", "blurred", "constant", "misplaced"])
def test_avf_estimator_is_unbiased_and_its_intervals_cover(name):
    # The misplaced AVF puts the true failures below its floor: the interval allows for them through
    # the floor's P_X mass and the AVF's calibration trend, so it covers too (wide: ≈ 500 p at T = 100).
    check_unbiased_and_covering(default_trials(name))
    assert all(e.assumption == AVF_INTERVAL_ASSUMPTION for e in default_trials(name))


def test_avf_estimator_with_the_exact_avf_beats_vmc():
    estimates = default_trials("exact")
    p_hat = np.array([e.p for e in estimates])
    # VMC with 100 episodes has relative standard deviation sqrt((1 - p) / (100 p)) ≈ 3.1.
    assert p_hat.std() / P < 0.5
    assert min(e.failures for e in estimates) > 10
    assert np.median([e.details.failure_effective_sample_size for e in estimates]) > 10


def test_avf_estimator_warns_about_a_misplaced_avf():
    # Its failures carry very uneven weights, and the estimator says so.
    assert np.mean([bool(e.warnings) for e in default_trials("misplaced")]) > 0.5


# A second failure mode at (0.25, 0.25), worth 30% of p, that the exact AVF of the main one does not know:
# the proposal meets it only through the floor, so its failures are rarely seen at T = 1000.
_SIDE = SyntheticScenario(center=(0.25, 0.25), radius=0.0165 * np.sqrt(0.43), width=0.004 * np.sqrt(0.43))
P_TWO_MODES = P + _SIDE.true_failure_probability()


def test_certified_bound_holds_for_an_avf_that_misses_a_failure_region_entirely():
    estimator = AVFEstimator(EXACT, normalizer_samples=20_000, pilot_samples=5000)
    estimates = []
    for trial in range(200):
        plan = estimator.plan(ENV.sample_initial_conditions, EXACT.predict, 1000, seed=trial)
        u = np.array([np.random.default_rng(int(s)).random() for s in episode_seeds(trial, 1000)])
        f = ENV.failure_probability(plan.initial_conditions) + _SIDE.failure_probability(plan.initial_conditions)
        estimates.append(plan.estimate(u < f))
    assert _SIDE.true_failure_probability() / P_TWO_MODES == pytest.approx(0.3, abs=0.01)
    # Unbiased still (the floor keeps the missed mode in q's support) ...
    _, coverage = check_unbiased_and_covering(estimates, min_coverage=None, p=P_TWO_MODES)
    # ... but the headline interval's assumption fails: it misses p most of the time, from below.
    assert coverage < 0.6 and np.mean([e.ci_high < P_TWO_MODES for e in estimates]) > 0.4
    # The certified bound assumes nothing about where failures are: Binomial(200, 0.95) has sd 1.5
    # points, so 92% is 2 sd below nominal.
    assert np.mean([P_TWO_MODES <= e.certified_high for e in estimates]) >= 0.92


def test_certified_bound_arithmetic():
    # No failures: the betting bound on y = C h_min / h = 0, scaled by Z / h_min (exact Z: all of δ to it).
    h = np.full(500, 0.5)
    bound = certified_upper_bound(np.zeros(500, bool), h, 0.2, min_acceptance=0.01)
    assert bound == pytest.approx(0.2 / 0.01 * betting_upper_bound(np.zeros(500), 0.05))
    # ≈ w_max × the rule of three: wide in the rare regime, as documented.
    assert 20 * np.log(20) / 500 < bound < 20 * 1.05 * np.log(20) / (0.9 * 500)
    # With an estimated Z it is larger (0.1 δ goes to Z's empirical-Bernstein bound).
    assert certified_upper_bound(np.zeros(500, bool), h, 0.2, 1e-6, min_acceptance=0.01,
                                 normalizer_samples=100_000) > bound  # fmt: skip
    # Normaliser draws that never reached the floor shrink the range to 1 / (their smallest h).
    narrow = certified_upper_bound(np.zeros(500, bool), h, 0.2, 1e-6, min_acceptance=0.01,
                                   normalizer_samples=100_000, normalizer_min_acceptance=0.1)  # fmt: skip
    assert narrow < 0.15 * bound
    # No floor, no finite bound.
    assert certified_upper_bound(np.zeros(5, bool), np.ones(5), 1.0, min_acceptance=0.0) == 1.0
    # VMC: the exact Clopper–Pearson upper end.
    assert vmc_estimate(np.zeros(1000, bool)).certified_high == pytest.approx(1 - 0.025 ** (1 / 1000))


def test_floor_rate_follows_the_avfs_calibration_trend():
    rng = np.random.default_rng(0)
    h = np.exp(rng.uniform(np.log(0.01), 0.0, 5000))  # acceptances spread over two decades above the floor
    sharp = rng.random(5000) < h**2  # failure rate falls as h²: the floor's rate is ~1e-6
    flat = rng.random(5000) < 0.05  # no trend: the floor fails as often as anywhere
    assert floor_rate_upper(sharp, h, 0.001) < 1e-3
    assert 0.04 < floor_rate_upper(flat, h, 0.001) < 0.2
    assert floor_rate_upper(np.zeros(5000, bool), h, 0.001) == 1.0  # no failure, no trend: assume nothing


@pytest.mark.slow
@pytest.mark.parametrize("avf", [EXACT, BLURRED, CONSTANT, MISPLACED], ids=["exact", "blurred", "constant", "wrong"])
def test_avf_estimator_unbiased_and_covering_many_trials(avf):
    # Bin(1000, 0.95) has sd 0.69 points: 93.5% is 2.2 sd below nominal.
    estimates = avf_trials(avf, trials=1000, episodes=1000, normalizer_samples=200_000)
    check_unbiased_and_covering(estimates, min_coverage=0.935)


# -- the AVF estimator: arrays, diagnostics ------------------------------------------------------------
def test_constant_avf_reduces_to_vmc():
    est = avf_trials(CONSTANT, trials=1, episodes=2000, normalizer_samples=1000)[0]
    assert est.details.normalizer == 1.0 and est.details.max_weight == 1.0 and est.details.proposal_draws == 2000
    assert est.p == est.failures / 2000 and est.details.effective_sample_size == pytest.approx(2000)


def test_zero_failures_give_an_upper_bound_through_the_largest_weight():
    h = np.full(500, 0.5)
    est = importance_sampling_estimate(np.zeros(500, bool), h, normalizer=0.2, min_acceptance=0.01)
    # Largest possible weight Z / h_min = 20; one failure at that weight in 500 episodes is 0.04;
    # the gamma (Poisson) 97.5% quantile for 0 observed events is -ln(0.025) ≈ 3.69 such units.
    assert est.p == 0.0 and est.ci_low == 0.0
    assert est.ci_high == pytest.approx(-np.log(0.025) * 20 / 500, rel=1e-6)
    assert est.failures == 0 and "no failures" in est.warnings[0]


def test_uneven_weights_raise_warnings():
    c = np.zeros(1000, bool)
    c[:3] = True
    h = np.full(1000, 0.5)
    h[0] = 0.001  # one failure with a 500× larger weight
    est = importance_sampling_estimate(c, h, normalizer=0.3, min_acceptance=0.001)
    assert est.details.failure_effective_sample_size < 1.1
    assert any("effective failures" in w for w in est.warnings)
    assert any("one failure carries" in w for w in est.warnings)


def test_estimate_to_dict_is_json():
    import json

    est = avf_trials(EXACT, trials=1, episodes=50, normalizer_samples=10_000)[0]
    d = json.loads(json.dumps(est.to_dict()))
    assert d["p"] == est.p and d["method"] == "avf" and d["proposal_draws"] > 50
    assert d["certified_high"] == est.certified_high > 0 and d["assumption"] == AVF_INTERVAL_ASSUMPTION


def test_estimators_run_on_any_sampler_and_evaluator_and_are_unbiased_on_a_finite_p_x():
    # A finite P_X through the seam: items are indices into a table of stored outcomes (an outcome
    # pool), sampled uniformly; the AVF is read per item. p is then the table's failure fraction.
    rng = np.random.default_rng(3)
    xs = rng.random((50_000, 2))
    c = simulate(xs, np.arange(50_000))
    f = ENV.failure_probability(xs)

    def sample(n, rng):
        return rng.integers(len(c), size=n)

    def evaluate(items, seeds):
        return c[items]

    avf = [
        AVFEstimator(None).run(Seam(sample, evaluate, score=lambda i: f[i]), episodes=100, seed=k) for k in range(300)
    ]
    vmc = [VMCEstimator().run(Seam(sample, evaluate), episodes=5000, seed=k) for k in range(300)]
    for records in (avf, vmc):
        p_hat = np.array([r.estimate.p for r in records])
        # The mean of 300 unbiased estimates: 4 of its standard errors is a 6e-5 two-sided band.
        assert abs(p_hat.mean() - c.mean()) < 4 * p_hat.std(ddof=1) / np.sqrt(len(p_hat))
    record = avf[0]
    assert np.array_equal(record.failure, c[record.initial_conditions])
    assert record.estimate.p == record.plan.estimate(record.failure).p
    prefix = record.plan.estimate(record.failure[:10])  # a prefix: the estimate from the first 10 episodes
    assert prefix.episodes == 10 and record.running_p()[9] == pytest.approx(prefix.p, rel=1e-12)
    assert vmc[0].running_p()[-1] == vmc[0].estimate.p
    with pytest.raises(ValueError, match="score"):
        AVFEstimator(None).run(Seam(sample, evaluate), episodes=10)


# -- end to end -------------------------------------------------------------------------------------
def test_avf_estimator_end_to_end_equals_simulation():
    seen = []
    est = AVFEstimator(EXACT, normalizer_samples=20_000).estimate(
        ConstantActionPolicy(0),
        "advgym/Synthetic-v0",
        episodes=200,
        seed=7,
        rollout=RolloutOptions(workers=1, progress=False, on_outcome=seen.append),
    )
    plan = AVFEstimator(EXACT, normalizer_samples=20_000).plan(ENV.sample_initial_conditions, EXACT.predict, 200, 7)
    assert len(seen) == 200 and [o.index for o in seen] == list(range(200))
    assert np.array_equal([o.failure for o in seen], simulate(plan.initial_conditions, episode_seeds(7, 200)))
    assert est.p == plan.estimate(np.array([o.failure for o in seen])).p
    assert est.ci_low <= P <= est.ci_high


def test_safeguard_reports_vmc_when_failures_are_common():
    easy = SyntheticScenario(radius=0.25, width=0.005)  # p ≈ 0.2: VMC sees plenty of failures
    avf = FunctionAVF(easy.failure_probability)
    est = AVFEstimator(avf, safeguard=True, normalizer_samples=10_000).estimate(
        ConstantActionPolicy(0),
        functools.partial(SyntheticScenario, radius=0.25, width=0.005),
        episodes=400,
        rollout=RolloutOptions(workers=1, progress=False),
    )
    assert est.method == "vmc (safeguard)" and est.episodes == 200
    rare = AVFEstimator(EXACT, safeguard=True, normalizer_samples=10_000).estimate(
        ConstantActionPolicy(0), "advgym/Synthetic-v0", episodes=400, rollout=RolloutOptions(workers=1, progress=False)
    )
    assert rare.method == "avf (safeguard)" and rare.episodes == 200


def test_bad_arguments_raise_value_errors():
    with pytest.raises(ValueError, match="predict"):
        AVFEstimator(object())
    with pytest.raises(ValueError, match="alpha"):
        AVFEstimator(EXACT, alpha=0)
    with pytest.raises(ValueError, match="confidence"):
        VMCEstimator(confidence=95)
    bad = AVFEstimator(FunctionAVF(lambda x: np.full(len(x), 2.0)))
    with pytest.raises(ValueError, match="probabilities"):
        bad.plan(ENV.sample_initial_conditions, bad.avf.predict, 10)
    with pytest.raises(ValueError, match="episodes"):
        VMCEstimator().estimate(
            ConstantActionPolicy(0), "advgym/Synthetic-v0", episodes=0, rollout=RolloutOptions(workers=1)
        )


# -- the normaliser's sample count --------------------------------------------------------------------
@pytest.mark.parametrize("avf", [EXACT, BLURRED, CONSTANT], ids=["exact", "blurred", "constant"])
def test_the_default_normaliser_takes_the_draws_the_variance_needs(avf):
    estimator = AVFEstimator(avf, pilot_samples=5000)
    f_pilot, h = estimator.pilot(ENV.sample_initial_conditions, avf.predict, seed=0)
    h_pilot, episodes = h(f_pilot), 100
    m = estimator.default_normalizer_samples(h_pilot, episodes, f_pilot)
    z, u = h_pilot.mean(), h_pilot.var() / h_pilot.mean() ** 2
    v = z * (f_pilot / h_pilot).mean() / f_pilot.mean() ** 2 - 1
    # Ẑ's predicted share of p̂'s relative variance (u / m against v / T) is at most 1/11, and m no larger
    # than that needs, or the floor of 100,000 draws (fewer left Ẑ uncertain by over 10 % on the committed
    # CartPole agent, whose AVF is miscalibrated): more than the floor for the exact AVF (a peaked h on a
    # rare failure), the floor for the others.
    assert u / m <= v / (10 * episodes) * (1 + 1e-9)
    assert m == max(NORMALIZER_FLOOR, int(np.ceil(10 * episodes * u / v)))
    # Without the AVF on the pilot (a sequential run), the former rule: 2 % relative error, at least 1e5.
    assert estimator.default_normalizer_samples(h_pilot, episodes) == max(int(u / 0.02**2), 100_000)


def test_the_estimate_with_the_default_normaliser_is_unbiased_and_covers():
    # 200 trials, T = 100, m from the pilot (tolerances: the module docstring's, R = 200: 92 %).
    estimates = avf_trials(BLURRED, trials=200, episodes=100, normalizer_samples=None, pilot_samples=5000)
    check_unbiased_and_covering(estimates, min_coverage=0.92)
    assert min(e.details.normalizer_samples for e in estimates) >= NORMALIZER_FLOOR
