"""Pixel-wise isotonic calibration against scikit-learn's IsotonicRegression on raw cells."""

import numpy as np
import pytest
from sklearn.isotonic import IsotonicRegression

from perception.calibration import PixelCalibrator, PixelCounts


def _cells(seed, n, dtype=np.float64):
    rng = np.random.default_rng(seed)
    p = rng.beta(0.3, 6.0, n).astype(dtype)
    # Overestimated probabilities, as a BEV model's: the truth is about p^1.3.
    y = rng.uniform(size=n) < p.astype(np.float64) ** 1.3
    return p, y


@pytest.mark.parametrize(("seed", "n", "decimals"), [(0, 50_000, None), (1, 200_000, 3),
                                                     (2, 2_000, 2)])
def test_equals_sklearn_isotonic_on_every_cell(seed, n, decimals):
    p, y = _cells(seed, n)
    if decimals is not None:
        p = np.round(p, decimals)  # many ties: the histogram fit must still be exact
    ref = IsotonicRegression(out_of_bounds="clip").fit(p, y)
    cal = PixelCalibrator(floor=0.0).fit(p, y)
    query = np.r_[np.random.default_rng(seed).uniform(size=5000), p[:1000], 0.0, 1.0]
    np.testing.assert_allclose(cal.predict(query), ref.predict(query), rtol=0, atol=1e-12)


def test_floor_is_one_over_the_number_of_validation_cells():
    p, y = _cells(3, 40_000)
    y[np.argmax(p)] = True  # the top isotonic block is all positives: a raw fit gives 1
    ref = IsotonicRegression(out_of_bounds="clip").fit(p, y)
    cal = PixelCalibrator().fit(p, y)
    assert cal.floor_ == pytest.approx(1 / 40_000) and cal.n_val_ == 40_000
    assert cal.ceiling_ == pytest.approx(1 - 1 / 40_000)
    query = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(cal.predict(query),
                               np.clip(ref.predict(query), 1 / 40_000, 1 - 1 / 40_000),
                               atol=1e-12)
    assert ref.predict([1.0])[0] == 1.0
    assert cal.predict(np.array([0.0, 1.0])) == pytest.approx([1 / 40_000, 1 - 1 / 40_000])
    uncapped = PixelCalibrator(ceiling=None).fit(p, y)
    assert uncapped.predict(np.array([1.0]))[0] == 1.0


def test_counts_built_frame_by_frame_equal_one_fit():
    p, y = _cells(4, 60_000, np.float32)
    counts = PixelCounts()
    for chunk in range(6):
        counts.add(p[chunk::6].reshape(-1, 100), y[chunk::6].reshape(-1, 100))
    assert counts.n_cells == 60_000 and counts.positives.sum() == y.sum()
    a = PixelCalibrator().fit_counts(counts)
    b = PixelCalibrator().fit(p, y)
    np.testing.assert_array_equal(a.x_thresholds_, b.x_thresholds_)
    np.testing.assert_array_equal(a.y_thresholds_, b.y_thresholds_)


def test_fitted_map_preserves_the_positive_rate():
    # A property of isotonic regression (PAV pools preserve sums): mean fitted = mean label.
    p, y = _cells(5, 100_000)
    cal = PixelCalibrator(floor=0.0).fit(p, y)
    assert cal.predict(p).mean() == pytest.approx(y.mean(), rel=1e-9)


def test_predict_keeps_shape_and_is_monotone():
    p, y = _cells(6, 20_000)
    cal = PixelCalibrator().fit(p, y)
    grid = np.random.default_rng(0).uniform(size=(3, 20, 20))
    out = cal.predict(grid)
    assert out.shape == grid.shape and np.all((out >= cal.floor_) & (out <= 1))
    order = np.argsort(grid.ravel())
    assert np.all(np.diff(out.ravel()[order]) >= 0)


def test_dict_round_trip_is_exact():
    import json

    p, y = _cells(7, 30_000, np.float32)
    cal = PixelCalibrator().fit(p, y)
    back = PixelCalibrator.from_dict(json.loads(json.dumps(cal.to_dict())))
    np.testing.assert_array_equal(back.predict(p), cal.predict(p))


def test_errors():
    with pytest.raises(ValueError, match="not fitted"):
        PixelCalibrator().predict([0.2])
    with pytest.raises(ValueError, match="floor"):
        PixelCalibrator(floor=2.0).fit([0.1, 0.2], [0, 1])
    with pytest.raises(ValueError, match="ceiling"):
        PixelCalibrator(floor=0.3, ceiling=0.2).fit([0.1, 0.2], [0, 1])
    with pytest.raises(ValueError, match="p must lie in"):
        PixelCalibrator().fit([0.1, 1.2], [0, 1])
    with pytest.raises(ValueError, match="y must have the shape"):
        PixelCalibrator().fit(np.zeros((2, 2)), np.zeros(4))


@pytest.mark.slow
def test_tens_of_millions_of_cells():
    # 200 frames x 5 timesteps x 200 x 200 = 40 M float32 cells, added frame by frame.
    rng = np.random.default_rng(8)
    counts = PixelCounts()
    total_pos = 0
    for _ in range(200):
        p = rng.beta(0.3, 6.0, (5, 200, 200)).astype(np.float32)
        y = rng.uniform(size=p.shape) < p**1.3
        total_pos += int(y.sum())
        counts.add(p, y)
    cal = PixelCalibrator().fit_counts(counts)
    assert cal.n_val_ == 40_000_000
    fitted = np.interp(counts.values, cal.x_thresholds_, cal.y_thresholds_)
    assert np.dot(fitted, counts.counts) == pytest.approx(total_pos, rel=1e-9)
    # Against the truth p^1.3 where the data are dense: with >= 20 000 cells within ±0.02 the
    # binomial noise of a block is below 0.004, so 0.02 is a 5-sigma bound.
    grid = np.linspace(0.01, 0.9, 60)
    near = np.array([counts.counts[np.abs(counts.values - g) <= 0.02].sum() for g in grid])
    dense = grid[near >= 20_000]
    assert dense.size >= 30
    np.testing.assert_allclose(cal.predict(dense), dense**1.3, atol=0.02)


def test_mixed_binary_and_weighted_chunks():
    p, y = _cells(9, 10_000)
    counts = PixelCounts()
    counts.add(p[:6000], y[:6000])
    # the rest as a pre-aggregated histogram: distinct values, frequencies, counts
    values, inverse = np.unique(p[6000:], return_inverse=True)
    n = np.bincount(inverse).astype(float)
    freq = np.bincount(inverse, weights=y[6000:]) / n
    counts.add(values, freq, sample_weight=n)
    a = PixelCalibrator().fit_counts(counts)
    b = PixelCalibrator().fit(p, y)
    np.testing.assert_allclose(a.predict(p), b.predict(p), atol=1e-12)
    assert a.n_val_ == 10_000


def test_predict_takes_torch_tensors_like_their_numpy_values():
    torch = pytest.importorskip("torch")
    p, y = _cells(7, 5_000)
    cal = PixelCalibrator().fit(p, y)
    grid = np.random.default_rng(8).uniform(size=(2, 30, 30))
    for dtype in (torch.float16, torch.bfloat16, torch.float32, torch.float64):
        tensor = torch.tensor(grid, dtype=dtype, requires_grad=True)
        host = tensor.detach().to(torch.float64 if dtype == torch.float64
                                  else torch.float32).numpy()
        np.testing.assert_array_equal(cal.predict(tensor), cal.predict(host))


def test_counts_of_binary_and_weighted_cells_match_a_direct_count():
    # The binary cells go through the evaluation's histogram, the weighted ones are counted
    # per value; together they must equal one np.unique over every cell with its weight.
    rng = np.random.default_rng(3)
    p = np.round(rng.random((3, 20, 20)), 2).astype(np.float32)
    y = rng.random(p.shape) < p
    pw, yw, w = np.round(rng.random(50), 2), rng.random(50), rng.random(50)
    counts = PixelCounts()
    counts.add(p[:2], y[:2])
    counts.add(pw, yw, sample_weight=w)
    counts.add(p[2:], y[2:])
    allp = np.r_[p.ravel().astype(np.float64), pw]
    ally = np.r_[y.ravel().astype(float), yw]
    allw = np.r_[np.ones(p.size), w]
    values, inverse = np.unique(allp, return_inverse=True)
    np.testing.assert_array_equal(counts.values, values)
    np.testing.assert_allclose(counts.counts, np.bincount(inverse, allw), rtol=1e-12)
    np.testing.assert_allclose(counts.positives, np.bincount(inverse, allw * ally), rtol=1e-12)
