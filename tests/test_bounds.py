"""The finite-sample bounds of advgym.estimation.intervals, checked against distributions whose mean is known.

Coverage tolerances: a bound that held with probability exactly 1 - δ = 0.95 would hold in
Binomial(R, 0.95) of R independent trials, standard deviation sqrt(0.95 · 0.05 / R): 0.49 points at
R = 2000. We demand ≥ 94 % (2 s.d. below the nominal level); both bounds are conservative, so they
pass with room to spare, and the seeds are fixed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from advgym.estimation import betting_upper_bound, empirical_bernstein_upper_bound


@pytest.mark.parametrize(
    ("name", "draw", "mean"),
    [
        ("bernoulli 1e-3", lambda rng, n: (rng.random(n) < 1e-3).astype(float), 1e-3),
        ("bernoulli 0.3", lambda rng, n: (rng.random(n) < 0.3).astype(float), 0.3),
        ("rare and small", lambda rng, n: (rng.random(n) < 0.02) * rng.beta(1, 20, n), 0.02 / 21),
        ("beta(2, 5)", lambda rng, n: rng.beta(2, 5, n), 2 / 7),
    ],
)
def test_betting_bound_holds_for_any_distribution_on_the_unit_interval(name, draw, mean):
    rng = np.random.default_rng(7)
    held = [betting_upper_bound(draw(rng, 500), 0.05) >= mean for _ in range(2000)]
    assert np.mean(held) >= 0.94


def test_betting_bound_without_events_is_the_rule_of_three_over_the_truncation():
    # All bets at the truncation c = 0.9: ln K(m) ≈ n ln(1 + 0.9 m), so U ≈ ln(1/δ) / (0.9 n), up
    # to the first few bets, which the plug-in keeps smaller.
    bound = betting_upper_bound(np.zeros(1000), 0.05)
    assert math.log(20) / 1000 < bound < 1.05 * math.log(20) / (0.9 * 1000)
    # Never below the exact binomial bound for the same data (nothing beats Clopper–Pearson there).
    assert bound >= stats.beta.ppf(0.95, 1, 1000)


def test_betting_bound_grows_with_the_events_and_adapts_to_their_size():
    base = np.zeros(2000)
    one, many, small = base.copy(), base.copy(), base.copy()
    one[0], many[:20], small[:20] = 1.0, 1.0, 0.01
    assert betting_upper_bound(base, 0.05) < betting_upper_bound(one, 0.05) < betting_upper_bound(many, 0.05)
    # Twenty events of size 0.01 are far less evidence of a large mean than twenty of size 1.
    assert betting_upper_bound(small, 0.05) < 0.2 * betting_upper_bound(many, 0.05)
    assert betting_upper_bound(np.ones(10), 0.05) == 1.0


def test_empirical_bernstein_bound_holds():
    rng = np.random.default_rng(3)
    held = []
    for _ in range(2000):
        x = rng.beta(0.5, 20, 300)
        held.append(empirical_bernstein_upper_bound(x.mean(), x.var(ddof=1), len(x), 0.05) >= 0.5 / 20.5)
    assert np.mean(held) >= 0.94


def test_bad_inputs_raise_value_errors():
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        betting_upper_bound(np.array([0.5, 2.0]), 0.05)
    with pytest.raises(ValueError, match="delta"):
        betting_upper_bound(np.zeros(3), 1.5)
    with pytest.raises(ValueError, match="at least one"):
        betting_upper_bound(np.zeros(0), 0.05)
    with pytest.raises(ValueError, match="n >= 2"):
        empirical_bernstein_upper_bound(0.1, 0.0, 1, 0.05)
