"""The compiled mixture fit (optional, numba) against the numpy path, and the switch.

The kernel runs the numpy path's arithmetic formula for formula (k-means distances with the
same fused multiply-adds as OpenBLAS's product, so ties between equidistant centres fall the
same way); the fits agree to rounding, held here to 1e-9.
"""

import numpy as np
import pytest

import perception.compiled as compiled
import perception.detect as detect
from perception.detect import detect_timesteps, stratified_samples
from perception.grid import BEVGrid
from perception.scenes.render import render_gaussian_blobs


def _fits(args):
    compiled.use_compiled_fit(False)
    try:
        a = detect._fit_checked(*args)
    finally:
        compiled.use_compiled_fit(True)
    b = detect._fit_checked(*args)
    return a, b


def _relative(a, b):
    return float(np.max(np.abs(a - b)) / np.max(np.abs(a)))


@pytest.fixture
def kernel():
    pytest.importorskip("numba")
    state = dict(compiled._STATE)
    compiled.use_compiled_fit(True)
    yield compiled.compiled_kernel()
    compiled._STATE.clear()
    compiled._STATE.update(state)


def _scene(seed, n_blobs=12):
    """A 100×100 grid (0.5 m cells) of pedestrian-sized blobs and faint noise."""
    rng = np.random.default_rng(seed)
    means = rng.uniform(-22, 22, (n_blobs, 2))
    covs = np.array([np.diag(rng.uniform(0.1, 0.6, 2)) for _ in range(n_blobs)])
    probs = render_gaussian_blobs(means, covs, rng.uniform(1.0, 2.0, n_blobs), shape=(100, 100),
                                  origin=(49.5, 49.5))
    return np.clip(probs + rng.uniform(0, 0.01, probs.shape), 0, 1)


@pytest.mark.parametrize("seed", range(6))
def test_compiled_fit_equals_numpy(kernel, seed):
    probs = _scene(seed)
    peaks = detect.find_centres(probs, 0.1)
    cells, counts = stratified_samples(probs, 100)
    a, b = _fits((cells, counts, peaks, 1e-6, 1e-3, 100))
    assert (a.n_iter, a.converged) == (b.n_iter, b.converged)
    assert _relative(a.means, b.means) < 1e-9
    assert _relative(a.covariances, b.covariances) < 1e-9
    assert _relative(a.weights, b.weights) < 1e-9
    assert abs(a.lower_bound - b.lower_bound) < 1e-9


def test_compiled_fit_equals_numpy_on_random_weighted_samples(kernel):
    rng = np.random.default_rng(11)
    for _ in range(20):
        k = int(rng.integers(1, 8))
        X = np.concatenate([rng.normal(rng.uniform(-20, 20, 2), rng.uniform(0.5, 3), (40, 2))
                            for _ in range(k)])
        w = rng.uniform(0.1, 5.0, len(X))
        means = X[rng.choice(len(X), k, replace=False)]
        a, b = _fits((X, w, means, 1e-6, 1e-6, 50))
        assert (a.n_iter, a.converged) == (b.n_iter, b.converged)
        assert _relative(a.means, b.means) < 1e-9
        assert _relative(a.covariances, b.covariances) < 1e-9


def test_compiled_detections_equal_numpy(kernel):
    grid = BEVGrid(np.stack([_scene(20 + t) for t in range(2)]).astype(np.float32))
    compiled.use_compiled_fit(False)
    ref = detect_timesteps(grid)
    compiled.use_compiled_fit(True)
    got = detect_timesteps(grid)
    assert sum(len(d) for d in ref) >= 10
    for per_a, per_b in zip(ref, got, strict=True):
        assert len(per_a) == len(per_b)
        for a, b in zip(per_a, per_b):
            np.testing.assert_allclose(b.mean, a.mean, rtol=1e-9)
            np.testing.assert_allclose(b.cov, a.cov, rtol=1e-9)
            assert b.presence == pytest.approx(a.presence, rel=1e-9)
            np.testing.assert_array_equal(b.mask, a.mask)


def test_compiled_fit_refuses_a_singular_covariance(kernel):
    # reg_covar = 0 and one component on a single cell: ill-defined, as in numpy.
    X = np.array([[0.0, 0.0], [5.0, 5.0], [5.0, 6.0], [6.0, 5.0]])
    with pytest.raises(ValueError, match="reg_covar"):
        detect._fit_checked(X, np.ones(4), np.array([[0.0, 0.0], [5.0, 5.0]]), 0.0, 1e-3, 10)


def test_switch():
    state = dict(compiled._STATE)
    try:
        assert compiled.use_compiled_fit(False) is False
        assert compiled.compiled_kernel() is None
        compiled._STATE.update(enabled=True, module=None)  # as without numba
        assert compiled.use_compiled_fit() is False
        with pytest.raises(TypeError, match="enabled"):
            compiled.use_compiled_fit("yes")
    finally:
        compiled._STATE.clear()
        compiled._STATE.update(state)


def test_environment_switch(monkeypatch):
    state = dict(compiled._STATE)
    try:
        compiled._STATE.clear()
        monkeypatch.setenv("CALPERUN_NUMBA", "0")
        assert compiled.compiled_kernel() is None
        assert compiled._STATE["enabled"] is False
        compiled._STATE.clear()
        monkeypatch.delenv("CALPERUN_NUMBA")
        assert compiled.compiled_kernel() is None  # opt-in: off unless asked for
        assert compiled._STATE["enabled"] is False
        compiled._STATE.clear()
        monkeypatch.setenv("CALPERUN_NUMBA", "1")
        compiled.compiled_kernel()
        assert compiled._STATE["enabled"] is True
    finally:
        compiled._STATE.clear()
        compiled._STATE.update(state)
