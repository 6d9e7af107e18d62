"""Fuzzing BEVGrid and perceive(grid): every input gives the right answer or an error naming it.

"Right answer" is checked against an independent route to the same result: a read-only,
strided or Fortran-ordered array against its contiguous copy, an integer or float16 grid
against its float64/float32 conversion, a torch tensor against ``tensor.numpy()``, a grid at
any resolution against the same grid at resolution 1 with the metres scaled.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from perception import BEVGrid, perceive

FUZZ = settings(max_examples=25, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

shapes = st.tuples(st.integers(1, 3), st.integers(3, 20), st.integers(3, 20))


def blobby(shape, seed):
    """A (T, H, W) grid with a few blobs, a saturated patch and faint noise (ties included)."""
    rng = np.random.default_rng(seed)
    t, h, w = shape
    rows, cols = np.mgrid[0:h, 0:w]
    probs = rng.uniform(0, 0.02, shape)
    for k in range(t):
        for _ in range(rng.integers(1, 4)):
            r, c, s = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(0.5, 2.0)
            probs[k] += 0.9 * np.exp(-((rows - r) ** 2 + (cols - c) ** 2) / (2 * s * s))
        if rng.uniform() < 0.3:
            r, c = rng.integers(0, h), rng.integers(0, w)
            probs[k, r : r + 2, c : c + 3] = 1.0
    return np.clip(probs, 0.0, 1.0)


grids = st.builds(blobby, shapes, st.integers(0, 2**32 - 1))


def summary(per):
    """Everything a Perception reports per timestep, for exact comparisons."""
    return [[(d.mean.tolist(), d.cov.tolist(), d.presence, d.mask.tobytes())
             for d in per.objects(t)] for t in range(per.n_timesteps)]


# ------------------------------------------------------------------------------- layouts
@FUZZ
@given(grids, st.sampled_from(["readonly", "strided", "fortran", "reversed"]))
def test_memory_layout_never_changes_the_answer(probs, layout):
    want = summary(perceive(np.ascontiguousarray(probs)))
    if layout == "readonly":
        arr = probs.copy()
        arr.flags.writeable = False
    elif layout == "strided":
        big = np.zeros((probs.shape[0], 2 * probs.shape[1], 3 * probs.shape[2]))
        big[:, ::2, ::3] = probs
        arr = big[:, ::2, ::3]
        assert not arr.flags.c_contiguous
    elif layout == "fortran":
        arr = np.asfortranarray(probs)
    else:
        arr = probs[:, ::-1, ::-1].copy()[:, ::-1, ::-1]  # negative strides, same values
    assert summary(perceive(arr)) == want


# ------------------------------------------------------------------------------- bad values
@FUZZ
@given(grids, st.sampled_from([np.nan, np.inf, -np.inf, -1e-9, 1.0 + 1e-9, 7.0]),
       st.data())
def test_non_probabilities_anywhere_are_refused_by_name(probs, bad, data):
    idx = tuple(data.draw(st.integers(0, n - 1)) for n in probs.shape)
    probs = probs.copy()
    probs[idx] = bad
    with pytest.raises(ValueError, match="probs"):
        BEVGrid(probs)
    with pytest.raises(ValueError, match="probs"):
        perceive(probs)


# ------------------------------------------------------------------------------- dtypes
@FUZZ
@given(hnp.arrays(np.int64, st.tuples(st.integers(3, 15), st.integers(3, 15)),
                  elements=st.integers(0, 1)),
       st.sampled_from([np.int8, np.uint8, np.int32, np.int64]))
def test_integer_grids_equal_their_float64_conversion(cells, dtype):
    arr = cells.astype(dtype)
    grid = BEVGrid(arr)
    assert grid.probs.dtype == np.float64
    assert summary(perceive(arr)) == summary(perceive(cells.astype(np.float64)))


@FUZZ
@given(grids)
def test_float16_grids_equal_their_float32_conversion(probs):
    half = probs.astype(np.float16)
    assert BEVGrid(half).probs.dtype == np.float32
    assert summary(perceive(half)) == summary(perceive(half.astype(np.float32)))


@pytest.mark.parametrize("dtype", [bool, np.complex64, complex, object, "U4", "S4",
                                   "datetime64[s]", "timedelta64[s]"])
def test_non_real_dtypes_are_type_errors_naming_probs(dtype):
    with pytest.raises(TypeError, match="probs"):
        BEVGrid(np.zeros((5, 5), dtype=dtype))
    with pytest.raises(TypeError, match="probs"):
        perceive(np.zeros((5, 5), dtype=dtype))


def test_ragged_and_non_array_inputs_are_type_errors_naming_probs():
    for bad in ([[0.1, 0.2], [0.3]], "grid", None, {"a": 1}):
        with pytest.raises(TypeError, match="probs"):
            BEVGrid(bad)


# ------------------------------------------------------------------------------- shapes
@FUZZ
@given(st.lists(st.integers(0, 4), min_size=0, max_size=5))
def test_every_shape_is_a_grid_or_a_value_error_naming_probs(shape):
    arr = np.zeros(shape)
    if len(shape) in (2, 3) and 0 not in shape:
        grid = BEVGrid(arr)
        assert grid.probs.shape == (1, *shape) if len(shape) == 2 else tuple(shape)
        assert perceive(arr).n_timesteps == grid.n_timesteps
    else:
        with pytest.raises(ValueError, match="probs"):
            BEVGrid(arr)


def test_centres_of_the_wrong_size_are_refused_by_name():
    probs = blobby((2, 12, 14), 1)
    for centres in (np.zeros((12, 13)), np.zeros((3, 12, 14)), np.zeros(12),
                    np.zeros((1, 1, 12, 14))):
        with pytest.raises(ValueError, match="centres"):
            perceive(probs, centres)


# ------------------------------------------------------------------------------- geometry
@FUZZ
@given(grids, st.floats(-160, 160))
def test_any_resolution_is_the_unit_grid_scaled_or_a_value_error(probs, log10_res):
    res = 10.0**log10_res
    origin = (probs.shape[1] / 2, probs.shape[2] / 2)
    unit = perceive(BEVGrid(probs, 1.0, origin))
    try:
        grid = BEVGrid(probs, res, origin)
    except ValueError as exc:
        assert "resolution" in str(exc)
        assert res < 1.5e-154 or res * max(probs.shape) > 1e150
        return
    try:
        per = perceive(grid)
    except ValueError as exc:
        # Location variances above 1e30 m² (a standard deviation of 1e15 m) are refused by the
        # covariance rule (perception.gaussian), naming the resolution as the likely cause.
        assert "resolution" in str(exc)
        assert res > 1e13
        return
    for t in range(unit.n_timesteps):
        for a, b in zip(unit.objects(t), per.objects(t), strict=True):
            assert b.presence == a.presence
            np.testing.assert_array_equal(b.mask, a.mask)
            np.testing.assert_allclose(b.mean, a.mean * res, rtol=1e-12, atol=0)
            if res >= 1e-6:
                # Below a micrometre per cell the covariance floor (1e-12 m², a micrometre
                # standard deviation) dominates, so only the scale-free parts compare there.
                np.testing.assert_allclose(b.cov, a.cov * res**2, rtol=1e-12, atol=0)
            else:
                assert np.all(np.linalg.eigvalsh(b.cov) >= 1e-12 * (1 - 1e-4))


@FUZZ
@given(grids, st.floats(-500, 500), st.floats(-500, 500))
def test_an_origin_off_the_grid_only_translates_the_detections(probs, r0, c0):
    base = perceive(BEVGrid(probs, 0.5, (0.0, 0.0)))
    moved = perceive(BEVGrid(probs, 0.5, (r0, c0)))
    for t in range(base.n_timesteps):
        for a, b in zip(base.objects(t), moved.objects(t), strict=True):
            np.testing.assert_allclose(b.mean, a.mean + 0.5 * np.array([r0, c0]), atol=1e-9)
            np.testing.assert_array_equal(b.cov, a.cov)
            assert b.presence == a.presence


# ------------------------------------------------------------------------------- torch
class ArrayLike:
    """A minimal torch-like object: exposes only ``__array__``."""

    def __init__(self, arr):
        self.arr = arr

    def __array__(self, dtype=None, copy=None):
        return self.arr if dtype is None else self.arr.astype(dtype)


class Broken:
    def __array__(self, dtype=None, copy=None):
        raise RuntimeError("device lost")


def test_array_like_objects_are_read_through_their_array_protocol():
    probs = blobby((2, 10, 12), 4)
    assert summary(perceive(ArrayLike(probs))) == summary(perceive(probs))
    with pytest.raises(TypeError, match="probs must be an array"):
        BEVGrid(Broken())


torch_dtypes = ["float16", "bfloat16", "float32", "float64"]


@FUZZ
@given(grids, st.sampled_from(torch_dtypes), st.booleans())
def test_torch_tensors_equal_their_numpy_conversion(probs, dtype, grad):
    torch = pytest.importorskip("torch")
    tensor = torch.tensor(probs, dtype=getattr(torch, dtype), requires_grad=grad)
    grid = BEVGrid(tensor)
    want = tensor.detach().to(torch.float64 if dtype == "float64" else torch.float32).numpy()
    assert grid.probs.dtype == want.dtype
    np.testing.assert_array_equal(grid.probs, want)
    assert summary(perceive(tensor)) == summary(perceive(want))
    # A torch centre heatmap is accepted as well.
    assert (summary(perceive(want, centres=tensor))
            == summary(perceive(want, centres=want.astype(np.float64))))


def test_torch_tensors_that_cannot_be_grids_are_type_errors_naming_probs():
    torch = pytest.importorskip("torch")
    for bad in (torch.zeros(4, 4, dtype=torch.bool), torch.zeros(4, 4, dtype=torch.complex64),
                torch.zeros(4, 4, device="meta")):
        with pytest.raises(TypeError, match="probs"):
            BEVGrid(bad)
    with pytest.raises(ValueError, match="probs must lie in"):
        BEVGrid(torch.full((4, 4), 2.0))


def test_strided_and_sparse_torch_tensors():
    torch = pytest.importorskip("torch")
    probs = blobby((1, 9, 13), 7)[0]
    t = torch.tensor(probs.T.copy()).T  # a transposed, non-contiguous view
    assert not t.is_contiguous()
    assert summary(perceive(t)) == summary(perceive(probs))
    assert summary(perceive(torch.tensor(probs).to_sparse())) == summary(perceive(probs))


def test_cuda_tensors_are_copied_to_the_host():
    torch = pytest.importorskip("torch")
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    probs = blobby((2, 16, 16), 8)
    for dtype in (torch.float16, torch.bfloat16, torch.float32, torch.float64):
        tensor = torch.tensor(probs, dtype=dtype, device="cuda", requires_grad=True)
        want = tensor.detach().cpu().to(torch.float64 if dtype == torch.float64
                                        else torch.float32).numpy()
        assert summary(perceive(tensor)) == summary(perceive(want))
