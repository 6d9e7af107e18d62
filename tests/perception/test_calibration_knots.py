"""The pixel map's lookup table against np.interp, bit for bit."""

import numpy as np
import pytest

from perception.calibration import PixelCalibrator
from perception.calibration.knots import KnotTable


def _values(rng, xp, n=4000):
    """Random float32 values in [0, 1], every knot, its float32 neighbours, and the ends."""
    k = xp.astype(np.float32)
    v = np.concatenate([rng.random(n).astype(np.float32), 10.0 ** rng.uniform(-45, 0, n),
                        k, np.nextafter(k, np.float32(0)), np.nextafter(k, np.float32(1)),
                        [0.0, 1.0, 1e-45, 1.17e-38]]).astype(np.float32)
    return v[(v >= 0) & (v <= 1)]


@pytest.mark.parametrize("kind", ["uniform", "float32 knots", "dense", "log-spread", "one"])
def test_table_equals_np_interp(kind):
    rng = np.random.default_rng(len(kind))
    for _ in range(20):
        n = int(rng.integers(2, 300))
        if kind == "uniform":
            xp = rng.random(n)
        elif kind == "float32 knots":
            xp = rng.random(n).astype(np.float32).astype(np.float64)
        elif kind == "dense":  # several knots per bucket: the searched fallback
            xp = 0.5 + np.cumsum(rng.integers(1, 5, n)) * 1e-7
        elif kind == "log-spread":
            xp = 10.0 ** rng.uniform(-40, 0, n)
        else:
            xp = rng.random(1)
        xp = np.unique(xp)
        fp = np.sort(rng.random(xp.size))
        v = _values(rng, xp)
        got = KnotTable(xp, fp)(v)
        want = np.interp(v.astype(np.float64), xp, fp)
        assert got.dtype == np.float64
        np.testing.assert_array_equal(got, want)


def test_table_keeps_the_shape_and_handles_negative_zero():
    xp, fp = np.array([0.1, 0.5, 0.9]), np.array([0.2, 0.3, 0.8])
    v = np.array([[-0.0, 0.3], [0.5, 1.0]], dtype=np.float32)
    got = KnotTable(xp, fp)(v)
    assert got.shape == (2, 2)
    np.testing.assert_array_equal(got, np.interp(v.astype(np.float64), xp, fp))


def test_predict_float32_equals_the_interp_of_before():
    rng = np.random.default_rng(5)
    p = rng.beta(0.3, 6.0, 100_000).astype(np.float32)
    y = rng.uniform(size=p.size) < p.astype(np.float64) ** 1.3
    cal = PixelCalibrator().fit(p, y)
    grid = rng.beta(0.3, 6.0, (3, 50, 60)).astype(np.float32)
    want = np.clip(np.interp(grid.astype(np.float64), cal.x_thresholds_, cal.y_thresholds_),
                   cal.floor_, cal.ceiling_)
    np.testing.assert_array_equal(cal.predict(grid), want)
    # float64 input takes np.interp itself: the same numbers for the same values.
    np.testing.assert_array_equal(cal.predict(grid.astype(np.float64)), want)
    # New knots (a refit, or from_dict) rebuild the table.
    cal2 = PixelCalibrator.from_dict({**cal.to_dict(), "y": (cal.y_thresholds_ ** 2).tolist()})
    want2 = np.clip(np.interp(grid.astype(np.float64), cal2.x_thresholds_,
                              cal2.y_thresholds_), cal2.floor_, cal2.ceiling_)
    np.testing.assert_array_equal(cal2.predict(grid), want2)
    cal.x_thresholds_, cal.y_thresholds_ = cal2.x_thresholds_, cal2.y_thresholds_
    np.testing.assert_array_equal(np.clip(cal.predict(grid), cal2.floor_, cal2.ceiling_),
                                  np.clip(want2, cal.floor_, cal.ceiling_))


def test_the_table_is_not_pickled():
    import pickle

    rng = np.random.default_rng(6)
    p = rng.random(1000).astype(np.float32)
    cal = PixelCalibrator().fit(p, rng.random(1000) < p)
    cal.predict(p)
    assert "_table" in cal.__dict__
    clone = pickle.loads(pickle.dumps(cal))
    assert "_table" not in clone.__dict__
    np.testing.assert_array_equal(clone.predict(p), cal.predict(p))
