"""Beta calibration against the betacal reference package and closed-form facts."""

import warnings

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.special import expit

from perception.calibration import BetaCalibrator
from perception.metrics import nll

betacal = pytest.importorskip("betacal")


def _beta_data(seed, n, a, b, c, shape=(1.0, 1.0)):
    rng = np.random.default_rng(seed)
    p = rng.beta(*shape, n)
    truth = expit(c + a * np.log(p) - b * np.log1p(-p))
    return p, (rng.uniform(size=n) < truth).astype(int)


CASES = [
    # seed, n, a, b, c, beta shape of the scores
    (0, 3000, 2.0, 0.5, 0.3, (1.0, 1.0)),
    (1, 2000, 0.5, 2.5, -1.0, (0.5, 0.5)),
    (2, 1500, 1.0, 1.0, 0.0, (2.0, 5.0)),
    (3, 2500, -0.6, 1.2, 0.2, (1.0, 1.0)),   # a < 0: refit with a = 0
    (4, 2500, 1.5, -0.8, -0.4, (1.0, 2.0)),  # b < 0: refit with b = 0
    (5, 800, 0.3, 0.2, 1.5, (3.0, 1.0)),
]


@pytest.mark.parametrize("case", CASES)
def test_matches_betacal_and_reaches_its_likelihood(case):
    p, y = _beta_data(*case)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # its lbfgs may warn about iterations
        ref = betacal.BetaCalibration(parameters="abm").fit(p, y)
    mine = BetaCalibrator().fit(p, y)
    grid = np.linspace(1e-4, 1 - 1e-4, 2001)
    np.testing.assert_allclose(mine.predict(grid), ref.predict(grid), atol=1e-3)
    a_ref, b_ref = ref.calibrator_.map_[:2]
    assert mine.a_ == pytest.approx(a_ref, abs=0.02) and mine.b_ == pytest.approx(b_ref, abs=0.02)
    assert mine.a_ >= 0 and mine.b_ >= 0
    # An exact maximiser is at least as likely as the reference's (loose) solution.
    assert nll(mine.predict(p), y) <= nll(ref.predict(p), y) + 1e-10


def test_recovers_known_parameters():
    p, y = _beta_data(10, 200_000, 1.7, 0.6, -0.5)
    cal = BetaCalibrator().fit(p, y)
    assert (cal.a_, cal.b_, cal.c_) == pytest.approx((1.7, 0.6, -0.5), abs=0.05)


def test_identity_data_give_identity_map():
    rng = np.random.default_rng(11)
    p = rng.uniform(size=100_000)
    y = rng.uniform(size=p.size) < p
    cal = BetaCalibrator().fit(p, y)
    grid = np.linspace(0.01, 0.99, 99)
    np.testing.assert_allclose(cal.predict(grid), grid, atol=0.02)


def test_constrained_fit_is_optimal_on_the_faces():
    # Scores anti-related to the labels at the top: unconstrained b < 0. The result must be at
    # least as likely as every feasible restricted fit, here each single-feature fit.
    p, y = _beta_data(12, 3000, 1.5, -1.0, 0.0)
    cal = BetaCalibrator().fit(p, y)
    best = nll(cal.predict(p), y)
    for a, b in [(0.0, None), (None, 0.0)]:
        def loss(theta, a=a, b=b):
            aa = max(theta[0], 0) if a is None else 0.0
            bb = max(theta[0], 0) if b is None else 0.0
            return nll(expit(theta[1] + aa * np.log(p) - bb * np.log1p(-p)), y)

        ref = minimize(loss, [0.5, 0.0], method="Nelder-Mead",
                       options={"xatol": 1e-9, "fatol": 1e-12, "maxiter": 4000})
        assert best <= ref.fun + 1e-9
    assert cal.a_ >= 0 and cal.b_ >= 0


def test_zero_and_one_inputs_give_probabilities():
    rng = np.random.default_rng(13)
    p = np.r_[np.zeros(50), np.ones(50), rng.uniform(size=400)]
    y = np.r_[rng.uniform(size=50) < 0.05, rng.uniform(size=50) < 0.95,
              rng.uniform(size=400) < p[100:]].astype(int)
    cal = BetaCalibrator().fit(p, y)
    out = cal.predict(np.array([0.0, 1e-300, 0.5, 1.0]))
    assert np.all(np.isfinite(out)) and np.all((out >= 0) & (out <= 1))
    assert out[0] < out[2] < out[3]
    # p = 0 and p = 1 are moved to eps and 1 - eps, as in the reference package
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = betacal.BetaCalibration(parameters="abm").fit(p, y)
    np.testing.assert_allclose(cal.predict(p), ref.predict(p), atol=2e-3)


def test_single_class_is_a_clear_error():
    with pytest.raises(ValueError, match="both classes"):
        BetaCalibrator().fit(np.linspace(0.1, 0.9, 20), np.ones(20))


def test_constant_input_gives_the_base_rate():
    y = np.r_[np.ones(30), np.zeros(70)]
    cal = BetaCalibrator().fit(np.full(100, 0.8), y)
    assert cal.a_ == 0 and cal.b_ == 0
    assert cal.predict(np.array([0.8, 0.1]))[0] == pytest.approx(0.3)


def test_separable_data_give_a_finite_monotone_map():
    p = np.linspace(0.01, 0.99, 200)
    y = (p > 0.5).astype(int)
    cal = BetaCalibrator().fit(p, y)
    out = cal.predict(np.linspace(0, 1, 101))
    assert np.all(np.isfinite([cal.a_, cal.b_, cal.c_]))
    assert np.all(np.diff(out) >= 0) and out[10] < 0.01 and out[90] > 0.99


def test_sample_weight_equals_repetition():
    p, y = _beta_data(14, 300, 1.0, 1.5, 0.2)
    w = np.random.default_rng(15).integers(1, 4, 300)
    a = BetaCalibrator().fit(p, y, sample_weight=w)
    b = BetaCalibrator().fit(np.repeat(p, w), np.repeat(y, w))
    assert (a.a_, a.b_, a.c_) == pytest.approx((b.a_, b.b_, b.c_), rel=1e-6, abs=1e-8)


def test_unfitted_and_bad_input():
    with pytest.raises(ValueError, match="not fitted"):
        BetaCalibrator().predict([0.5])
    with pytest.raises(ValueError, match="p must lie in"):
        BetaCalibrator().fit([0.1, 1.5], [0, 1])
    with pytest.raises(ValueError, match="y must have shape"):
        BetaCalibrator().fit([0.1, 0.5], [0, 1, 1])


def test_dict_round_trip_is_exact():
    p, y = _beta_data(16, 500, 1.0, 2.0, 0.5)
    cal = BetaCalibrator().fit(p, y)
    back = BetaCalibrator.from_dict(cal.to_dict())
    np.testing.assert_array_equal(back.predict(p), cal.predict(p))
    with pytest.raises(ValueError, match="state"):
        BetaCalibrator.from_dict({"kind": "beta", "a": -1.0, "b": 0, "c": 0, "n_samples": 1})
