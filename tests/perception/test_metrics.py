"""Metrics against hand-worked cases and scikit-learn / scipy references."""

import numpy as np
import pytest
from scipy.stats import kstest
from sklearn.calibration import calibration_curve
from sklearn.metrics import brier_score_loss, log_loss, roc_auc_score

from perception.metrics import (
    auc,
    bin_indices,
    brier,
    ece,
    max_calibration_deviation,
    miscalibration_area,
    nll,
    quantile_calibration_curve,
    reliability_bins,
)


def test_ece_equal_width_hand_worked():
    # Bins of width 0.1: {0, 0.05} -> bin 0, {0.1, 0.15} -> bin 1 (0.1 opens bin 1),
    # {0.95, 1.0} -> bin 9 (p = 1 lands in the last bin).
    p = np.array([0.0, 0.05, 0.1, 0.15, 0.95, 1.0])
    y = np.array([0, 0, 1, 0, 1, 1])
    np.testing.assert_array_equal(bin_indices(p, 10, "width"), [0, 0, 1, 1, 9, 9])
    # gaps: |0.025 - 0| = 0.025, |0.125 - 0.5| = 0.375, |0.975 - 1| = 0.025, two items each
    assert ece(p, y, 10, "width") == pytest.approx((2 * 0.025 + 2 * 0.375 + 2 * 0.025) / 6)
    bins = reliability_bins(p, y, 10, "width")
    assert bins.weight.tolist() == [2, 2, 0, 0, 0, 0, 0, 0, 0, 2]
    assert np.isnan(bins.mean_predicted[2]) and np.isnan(bins.frequency[5])


def test_ece_equal_size_hand_worked():
    # Sorted 0.1, 0.2, 0.3, 0.8, 0.9; k-th -> floor(2 (k + 1/2) / 5) = 0, 0, 1, 1, 1.
    p = np.array([0.9, 0.1, 0.2, 0.8, 0.3])
    y = np.array([1, 0, 0, 1, 1])
    np.testing.assert_array_equal(bin_indices(p, 2, "size"), [1, 0, 0, 1, 1])
    # bin 0: mean 0.15, freq 0; bin 1: mean 2/3, freq 1
    assert ece(p, y, 2, "size") == pytest.approx((2 * 0.15 + 3 * (1 / 3)) / 5)
    bins = reliability_bins(p, y, 2, "size")
    np.testing.assert_allclose(bins.lower, [0.1, 0.3])
    np.testing.assert_allclose(bins.upper, [0.2, 0.9])


def test_equal_size_bins_differ_by_at_most_one():
    p = np.random.default_rng(0).uniform(size=103)
    counts = np.bincount(bin_indices(p, 10, "size"), minlength=10)
    assert counts.sum() == 103 and counts.max() - counts.min() <= 1


def test_empty_bins_carry_no_weight():
    p = np.array([0.01, 0.02, 0.03, 0.04])
    y = np.array([0, 0, 0, 1])
    assert ece(p, y, 15) == pytest.approx(abs(0.025 - 0.25))


def test_ece_width_matches_sklearn_calibration_curve():
    rng = np.random.default_rng(1)
    p = rng.uniform(size=5000)  # continuous: no value sits on an edge
    y = rng.uniform(size=5000) < p**1.5
    freq, mean = calibration_curve(y, p, n_bins=10, strategy="uniform")
    counts = np.histogram(p, bins=np.linspace(0, 1, 11))[0]
    counts = counts[counts > 0]
    expected = np.sum(counts / counts.sum() * np.abs(freq - mean))
    assert ece(p, y, 10, "width") == pytest.approx(expected, rel=1e-12)


def test_weights_equal_repetition():
    rng = np.random.default_rng(2)
    p = rng.uniform(size=50)
    y = rng.integers(0, 2, 50)
    w = rng.integers(1, 5, 50)
    rep_p, rep_y = np.repeat(p, w), np.repeat(y, w)
    assert ece(p, y, 10, "width", w) == pytest.approx(ece(rep_p, rep_y, 10, "width"))
    assert nll(p, y, w) == pytest.approx(nll(rep_p, rep_y))
    assert brier(p, y, w) == pytest.approx(brier(rep_p, rep_y))
    assert auc(p, y, w) == pytest.approx(auc(rep_p, rep_y))


def test_weighted_size_bins_never_split_an_entry():
    # Histogram input: four distinct values with counts 5, 1, 1, 5 -> two bins of 6.
    p = np.array([0.1, 0.2, 0.3, 0.4])
    w = np.array([5.0, 1.0, 1.0, 5.0])
    np.testing.assert_array_equal(bin_indices(p, 2, "size", w), [0, 0, 1, 1])


def test_frequencies_as_labels_equal_expanded_labels():
    # 0.2 seen 4 times with 1 positive, 0.7 seen 2 times with 2 positives
    p, y, w = np.array([0.2, 0.7]), np.array([0.25, 1.0]), np.array([4.0, 2.0])
    rep_p = np.array([0.2] * 4 + [0.7] * 2)
    rep_y = np.array([1, 0, 0, 0, 1, 1])
    for strategy in ("width", "size"):
        assert ece(p, y, 5, strategy, w) == pytest.approx(ece(rep_p, rep_y, 5, "width"))
    assert nll(p, y, w) == pytest.approx(nll(rep_p, rep_y))


def test_nll_brier_auc_match_sklearn():
    rng = np.random.default_rng(3)
    p = np.round(rng.uniform(0.01, 0.99, 400), 2)  # rounding makes ties for the AUC
    y = (rng.uniform(size=400) < p).astype(int)
    assert nll(p, y) == pytest.approx(log_loss(y, p), rel=1e-12)
    assert brier(p, y) == pytest.approx(brier_score_loss(y, p), rel=1e-12)
    assert auc(p, y) == pytest.approx(roc_auc_score(y, p), rel=1e-12)
    w = rng.uniform(0.1, 2.0, 400)
    assert auc(p, y, w) == pytest.approx(roc_auc_score(y, p, sample_weight=w), rel=1e-10)


def test_nll_is_infinite_for_a_certain_wrong_prediction():
    assert nll([0.0, 0.5], [1, 1]) == np.inf
    assert nll([0.0, 1.0], [0, 1]) == 0.0


def test_auc_needs_both_classes():
    with pytest.raises(ValueError, match="both classes"):
        auc([0.1, 0.4], [1, 1])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"p": [0.1, 1.2], "y": [0, 1]}, "p must lie in"),
        ({"p": [0.1, np.nan], "y": [0, 1]}, "p contains NaN"),
        ({"p": [0.1, 0.2], "y": [0, 2]}, "y must lie in"),
        ({"p": [0.1, 0.2], "y": [0]}, "y must have one label"),
        ({"p": [], "y": []}, "at least one"),
        ({"p": [0.1], "y": [0], "n_bins": 0}, "n_bins"),
        ({"p": [0.1], "y": [0], "strategy": "quantile"}, "strategy"),
        ({"p": [0.1], "y": [0], "sample_weight": [-1.0]}, "sample_weight"),
    ],
)
def test_bad_input_names_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ece(**kwargs)


def test_quantile_curve_counts_values_at_or_below_each_level():
    q = np.array([0.1, 0.5, 0.5, 0.9])
    levels, observed = quantile_calibration_curve(q, [0.0, 0.1, 0.49, 0.5, 1.0])
    np.testing.assert_allclose(observed, [0.0, 0.25, 0.25, 0.75, 1.0])


def test_miscalibration_area_hand_worked_and_numeric():
    # One value at 0.5: F̂ = 0 then 1, area = 2 * ∫_0^0.5 u du = 0.25.
    assert miscalibration_area([0.5]) == pytest.approx(0.25)
    assert miscalibration_area([0.0] * 3) == pytest.approx(0.5)
    q = np.random.default_rng(4).beta(2, 3, 300)
    u = (np.arange(400_000) + 0.5) / 400_000
    numeric = np.mean(np.abs(np.searchsorted(np.sort(q), u, side="right") / q.size - u))
    assert miscalibration_area(q) == pytest.approx(numeric, abs=1e-5)


def test_max_deviation_is_the_ks_statistic():
    q = np.random.default_rng(5).beta(1.3, 1.0, 500)
    assert max_calibration_deviation(q) == pytest.approx(kstest(q, "uniform").statistic)


def test_uniform_cdf_values_are_calibrated():
    q = np.random.default_rng(6).uniform(size=20_000)
    assert miscalibration_area(q) < 0.01
    assert max_calibration_deviation(q) < 0.02
