"""Metrics against hand-worked cases and scikit-learn / scipy references."""

import numpy as np
import pytest
from scipy.stats import kstest
from sklearn.calibration import calibration_curve
from sklearn.metrics import brier_score_loss, log_loss, roc_auc_score

from perception.metrics import (
    BinaryHistogram,
    auc,
    bin_indices,
    brier,
    ece,
    histogram_metrics,
    histogram_reliability_bins,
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


# ---------------------------------------------------------------------------------------------
# Histogram-aggregated events
def _cells(rng, n=20_000, dtype=np.float32):
    """Cells with many ties (a coarse grid of values), exact 0s and 1s, and random labels."""
    p = rng.choice(np.r_[0.0, 1.0, rng.uniform(0, 1, 300), rng.uniform(0, 1e-3, 300)], n)
    p = p.astype(dtype)
    y = rng.uniform(size=n) < np.clip(p * 0.8 + 0.05, 0, 1)
    y[p == 0] = False  # a certain miss would make the NLL infinite
    y[p == 1] = True
    return p, y


def test_binary_histogram_matches_np_unique():
    rng = np.random.default_rng(0)
    h = BinaryHistogram()
    parts = [_cells(rng, 5000) for _ in range(3)] + [_cells(rng, 3000, np.float64)]
    for p, y in parts:
        h.add(p.reshape(50, -1), y.reshape(50, -1))  # any shape
    p = np.concatenate([q.astype(np.float64) for q, _ in parts])
    y = np.concatenate([q for _, q in parts])
    values, inverse = np.unique(p, return_inverse=True)
    np.testing.assert_array_equal(h.values, values)
    np.testing.assert_array_equal(h.counts, np.bincount(inverse))
    np.testing.assert_array_equal(h.positives, np.bincount(inverse, weights=y))


def test_binary_histogram_float32_negative_zero_and_adding_after_reading():
    h = BinaryHistogram()
    h.add(np.array([-0.0, 0.0, 0.5], dtype=np.float32), np.array([True, False, False]))
    np.testing.assert_array_equal(h.values, [0.0, 0.5])
    np.testing.assert_array_equal(h.counts, [2, 1])
    h.add(np.array([0.25], dtype=np.float32), np.array([1]))
    np.testing.assert_array_equal(h.values, [0.0, 0.25, 0.5])
    np.testing.assert_array_equal(h.positives, [1, 1, 0])


@pytest.mark.parametrize(("p", "y", "error", "name"), [
    (np.array([0.5, np.nan]), np.array([0, 1]), ValueError, "p"),
    (np.array([0.5, 1.5]), np.array([0, 1]), ValueError, "p"),
    (np.array([0.5, 0.2]), np.array([0, 2]), ValueError, "y"),
    (np.array([0.5, 0.2]), np.array([0, 1, 1]), ValueError, "y"),
    ("x", np.array([0]), ValueError, "p"),  # as perception.validation.probability_array
])
def test_binary_histogram_bad_input(p, y, error, name):
    with pytest.raises(error, match=name):
        BinaryHistogram().add(p, y)
    with pytest.raises(ValueError, match="no cells"):
        _ = BinaryHistogram().values


@pytest.mark.parametrize("n_bins", [1, 7, 15])
def test_histogram_metrics_equal_the_metric_functions(n_bins):
    rng = np.random.default_rng(n_bins)
    p, y = _cells(rng)
    h = BinaryHistogram()
    h.add(p, y)
    v, n, pos = h.values, h.counts, h.positives
    freq = pos / n
    cal = np.sqrt(v)  # a non-decreasing map keeps the order: the fast path
    tilted = np.where(v > 0.5, 0.1, v)  # out of order: the general path
    got = histogram_metrics({"raw": v, "sqrt": cal, "tilted": tilted}, n, pos, n_bins)
    cells = p.astype(np.float64)
    for name, values, per_cell in (("raw", v, cells), ("sqrt", cal, np.sqrt(cells)),
                                   ("tilted", tilted, np.where(cells > 0.5, 0.1, cells))):
        r = got[name]
        for strategy in ("width", "size"):
            assert r[f"ece_{strategy}"] == pytest.approx(
                ece(values, freq, n_bins, strategy, n), rel=1e-9, abs=1e-15), (name, strategy)
        # ECE width and NLL of the histogram are those of the cells themselves...
        assert r["ece_width"] == pytest.approx(ece(per_cell, y, n_bins, "width"), rel=1e-9)
        assert r["nll"] == pytest.approx(nll(per_cell, y), rel=1e-9)
        assert r["nll"] == pytest.approx(log_loss(y, per_cell), rel=1e-9)
        # ...and so is the Brier score, which the per-value frequencies would understate.
        assert r["brier"] == pytest.approx(brier_score_loss(y, per_cell), rel=1e-9)
        assert r["mean_predicted"] == pytest.approx(per_cell.mean(), rel=1e-12)
    assert got["raw"]["brier"] > brier(v, freq, n)  # ties with mixed labels exist here


def test_histogram_metrics_single_entry_and_certain_mistakes():
    r = histogram_metrics(np.array([0.25]), np.array([4.0]), np.array([1.0]), 10)
    assert r["ece_width"] == r["ece_size"] == 0.0
    assert r["brier"] == pytest.approx(brier_score_loss([1, 0, 0, 0], [0.25] * 4))
    # A prediction of 0 for a positive: the honest NLL is infinite (nothing clipped).
    r = histogram_metrics(np.array([0.0, 0.5]), np.array([2.0, 2.0]), np.array([1.0, 1.0]))
    assert np.isinf(r["nll"])


@pytest.mark.parametrize(("args", "name"), [
    ((np.array([0.5]), np.array([0.0]), np.array([0.0])), "counts"),
    ((np.array([0.5]), np.array([2.0]), np.array([3.0])), "positives"),
    ((np.array([0.5]), np.array([np.nan]), np.array([0.0])), "counts"),
    ((np.array([0.5, 0.6]), np.array([2.0]), np.array([1.0])), "p"),
    ((np.array([1.5]), np.array([2.0]), np.array([1.0])), "p"),
])
def test_histogram_metrics_bad_input(args, name):
    with pytest.raises(ValueError, match=name):
        histogram_metrics(*args)


@pytest.mark.parametrize("strategy", ["width", "size"])
@pytest.mark.parametrize("n_bins", [1, 6, 15])
def test_histogram_reliability_bins_equal_reliability_bins(strategy, n_bins):
    rng = np.random.default_rng(10 + n_bins)
    h = BinaryHistogram()
    h.add(*_cells(rng, 8000))
    v, n, pos = h.values, h.counts, h.positives
    for values in (v, np.sqrt(v), np.where(v > 0.5, 0.1, v)):  # sorted, monotone, unsorted
        got = histogram_reliability_bins(values, n, pos, n_bins, strategy)
        want = reliability_bins(values, pos / n, n_bins, strategy, n)
        np.testing.assert_array_equal(got.weight, want.weight)
        for field in ("lower", "upper", "mean_predicted", "frequency"):
            np.testing.assert_allclose(getattr(got, field), getattr(want, field), rtol=1e-10,
                                       atol=1e-15, err_msg=field)
        assert got.ece == pytest.approx(want.ece, rel=1e-9, abs=1e-15)
    with pytest.raises(ValueError, match="strategy"):
        histogram_reliability_bins(v, n, pos, n_bins, "quantile")
