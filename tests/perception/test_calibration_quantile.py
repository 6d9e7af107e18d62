"""Quantile remapping: a miscalibrated Gaussian family becomes calibrated on held-out data."""

import json

import numpy as np
import pytest
from scipy.stats import norm

from perception.calibration import QuantileCalibrator
from perception.metrics import max_calibration_deviation, miscalibration_area


def _gaussian_forecasts(rng, n, true_sd=2.0, bias=0.5):
    """Forecasts N(mu, 1) of outcomes y = mu + bias + N(0, true_sd^2): overconfident, biased."""
    mu = rng.normal(0.0, 3.0, n)
    sd = rng.uniform(0.5, 2.0, n)  # heteroscedastic family: each forecast has its own scale
    y = mu + sd * (bias + true_sd * rng.normal(size=n))
    return norm.cdf((y - mu) / sd)


def test_remapping_calibrates_a_miscalibrated_gaussian_family():
    rng = np.random.default_rng(0)
    q_val, q_test = _gaussian_forecasts(rng, 20_000), _gaussian_forecasts(rng, 20_000)
    assert miscalibration_area(q_test) > 0.1
    cal = QuantileCalibrator().fit(q_val)
    remapped = cal.predict(q_test)
    assert miscalibration_area(remapped) < 0.01
    assert max_calibration_deviation(remapped) < 0.02


def test_gaussian_summary_recovers_shift_and_scale():
    rng = np.random.default_rng(1)
    cal = QuantileCalibrator().fit(_gaussian_forecasts(rng, 50_000, true_sd=2.0, bias=0.5))
    assert cal.shift_ == pytest.approx(0.5, abs=0.05)
    assert cal.scale_ == pytest.approx(2.0, abs=0.05)
    z = np.linspace(-4, 4, 81)
    np.testing.assert_allclose(cal.gaussian_cdf(z), norm.cdf((z - 0.5) / 2.0), atol=0.01)
    np.testing.assert_allclose(cal.standard_cdf(z), norm.cdf((z - 0.5) / 2.0), atol=0.01)


def test_calibrated_input_gives_near_identity():
    q = np.random.default_rng(2).uniform(size=50_000)
    cal = QuantileCalibrator().fit(q)
    u = np.linspace(0, 1, 101)
    np.testing.assert_allclose(cal.predict(u), u, atol=0.01)
    assert cal.shift_ == pytest.approx(0.0, abs=0.02) and cal.scale_ == pytest.approx(1, abs=0.02)


def test_map_is_the_interpolated_empirical_cdf():
    cal = QuantileCalibrator().fit([0.2, 0.4, 0.4, 0.9])
    # knots (0,0), (0.2, 1/4), (0.4, 3/4), (0.9, 1), (1, 1)
    np.testing.assert_allclose(cal.predict([0.0, 0.1, 0.2, 0.3, 0.4, 0.65, 0.9, 1.0]),
                               [0, 0.125, 0.25, 0.5, 0.75, 0.875, 1.0, 1.0])


def test_max_knots_bounds_the_interpolation_error():
    q = np.random.default_rng(3).beta(2, 5, 10_000)
    full = QuantileCalibrator(max_knots=20_000).fit(q)
    small = QuantileCalibrator(max_knots=200).fit(q)
    assert small.x_knots_.size <= 202
    u = np.linspace(0, 1, 5001)
    assert np.max(np.abs(full.predict(u) - small.predict(u))) < 1 / 200 + 1e-4


def test_round_trip_and_errors():
    cal = QuantileCalibrator().fit(np.random.default_rng(4).uniform(size=300))
    back = QuantileCalibrator.from_dict(json.loads(json.dumps(cal.to_dict())))
    u = np.linspace(0, 1, 77)
    np.testing.assert_array_equal(back.predict(u), cal.predict(u))
    assert (back.shift_, back.scale_) == (cal.shift_, cal.scale_)
    with pytest.raises(ValueError, match="not fitted"):
        QuantileCalibrator().predict([0.5])
    with pytest.raises(ValueError, match="at least two"):
        QuantileCalibrator().fit([0.5])
    with pytest.raises(ValueError, match="q must lie in"):
        QuantileCalibrator().fit([0.5, 1.5])
    with pytest.raises(ValueError, match="max_knots"):
        QuantileCalibrator(max_knots=1).fit([0.1, 0.2])


def test_degenerate_cdf_values_are_refused_not_mapped_to_the_identity():
    # All q = 1 (every error beyond +8 sd) used to give knots (0, 0), (1, 1): the identity
    # map, i.e. "perfectly calibrated". Constant or only-0/1 values define no remapping.
    for q in (np.ones(50), np.zeros(50), np.full(50, 0.4), np.r_[np.zeros(5), np.ones(5)],
              np.r_[np.full(5, 0.4), np.ones(5)]):
        with pytest.raises(ValueError, match="q must hold at least two distinct values"):
            QuantileCalibrator().fit(q)
    cal = QuantileCalibrator().fit(np.r_[np.full(5, 0.4), np.full(5, 0.6), np.ones(5)])
    np.testing.assert_allclose(cal.predict([0.4, 0.6, 1.0]), [1 / 3, 2 / 3, 1.0])


def test_from_dict_names_each_bad_field():
    state = QuantileCalibrator().fit(np.random.default_rng(5).uniform(size=40)).to_dict()
    for key, value in (("shift", float("nan")), ("scale", float("inf")), ("scale", 0.0),
                       ("shift", "0.1"), ("n_samples", 1.5), ("max_knots", True)):
        bad = dict(state, **{key: value})
        with pytest.raises(ValueError, match=rf"state\['{key}'\]"):
            QuantileCalibrator.from_dict(bad)
    bad = dict(state, x=[*state["x"][:-1], float("nan")])
    with pytest.raises(ValueError, match=r"state\['x'\]\[\d+\]"):
        QuantileCalibrator.from_dict(bad)
