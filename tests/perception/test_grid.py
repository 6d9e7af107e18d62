"""BEVGrid geometry and input validation."""

import numpy as np
import pytest

from perception import BEVGrid


def test_default_geometry_matches_fiery_convention():
    grid = BEVGrid(np.zeros((200, 200)))
    # The ego sits between the four centre cells; cell (99, 99) is ahead-left of it.
    np.testing.assert_allclose(grid.to_metric([[99, 99], [100, 100]]), [[0.25, 0.25],
                                                                         [-0.25, -0.25]])
    # Row 0 is the far front, column 0 the far left.
    np.testing.assert_allclose(grid.to_metric([[0, 0]]), [[49.75, 49.75]])
    assert grid.extent == (-50.0, 50.0, -50.0, 50.0)
    np.testing.assert_allclose(grid.row_x()[[0, 199]], [49.75, -49.75])
    np.testing.assert_allclose(grid.col_y()[[0, 199]], [49.75, -49.75])


def test_metric_cell_round_trip():
    rng = np.random.default_rng(0)
    grid = BEVGrid(np.zeros((3, 120, 80)), resolution=0.4, origin=(60.0, 30.5))
    pts = rng.uniform(-20, 20, (50, 2))
    np.testing.assert_allclose(grid.to_metric(grid.to_cell(pts)), pts)
    cells, inside = grid.cell_index(pts)
    centres = grid.to_metric(cells.astype(float))
    # The containing cell's centre is within half a cell on each axis.
    assert np.all(np.abs(centres - pts)[inside] <= 0.2 + 1e-12)
    assert grid.n_timesteps == 3 and grid.shape == (120, 80)


def test_covariance_units():
    grid = BEVGrid(np.zeros((10, 10)), resolution=0.5)
    cov = np.array([[2.0, -0.4], [-0.4, 1.0]])
    np.testing.assert_allclose(grid.cov_to_metric(cov), cov * 0.25)
    np.testing.assert_allclose(grid.cov_to_cells(grid.cov_to_metric(cov)), cov)


@pytest.mark.parametrize(
    "probs, match",
    [
        (np.full((4, 4), np.nan), "probs contains NaN"),
        (np.full((4, 4), np.inf), "probs contains NaN or infinite"),
        (np.full((4, 4), 1.5), r"probs must lie in \[0, 1\]"),
        (np.full((4, 4), -0.1), r"probs must lie in \[0, 1\]"),
        (np.zeros(4), "probs must have ndim"),
        (np.zeros((2, 2, 2, 2)), "probs must have ndim"),
        (np.zeros((0, 4)), "probs must not be empty"),
    ],
)
def test_bad_probabilities_are_rejected(probs, match):
    with pytest.raises(ValueError, match=match):
        BEVGrid(probs)


@pytest.mark.parametrize("dtype", [bool, complex, object, "U3", "datetime64[s]"])
def test_non_real_dtypes_are_type_errors(dtype):
    with pytest.raises(TypeError, match="probs must hold real floating-point"):
        BEVGrid(np.zeros((4, 4), dtype=dtype))


def test_narrow_and_integer_dtypes_are_widened():
    h = np.linspace(0, 1, 16).reshape(4, 4)
    assert BEVGrid(h.astype(np.float16)).probs.dtype == np.float32
    np.testing.assert_array_equal(BEVGrid(h.astype(np.float16)).probs[0],
                                  h.astype(np.float16).astype(np.float32))
    assert BEVGrid(h.astype(np.float32)).probs.dtype == np.float32
    assert BEVGrid(np.eye(4, dtype=np.uint8)).probs.dtype == np.float64
    with pytest.raises(ValueError, match=r"probs must lie in \[0, 1\]"):
        BEVGrid(np.full((4, 4), 2, dtype=np.int16))


def test_bad_geometry_and_timestep():
    with pytest.raises(ValueError, match="resolution"):
        BEVGrid(np.zeros((4, 4)), resolution=0.0)
    # Extents beyond 1e150 m (squares overflow) and cell areas below the normal range.
    for resolution, origin in ((1e300, (1.5, 1.5)), (1.0, (1e200, 0.0)), (1e-200, (1.5, 1.5))):
        with pytest.raises(ValueError, match="resolution"):
            BEVGrid(np.zeros((4, 4)), resolution=resolution, origin=origin)
    with pytest.raises(ValueError, match="origin"):
        BEVGrid(np.zeros((4, 4)), origin=(1.0, np.nan))
    grid = BEVGrid(np.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match=r"t must be in \[0, 1\]"):
        grid.frame(2)
    with pytest.raises(TypeError, match="t must be an integer"):
        grid.frame(0.5)


def test_torch_stays_optional():
    # torch is imported only when a tensor is passed, never by importing the package.
    import subprocess
    import sys

    code = ("import sys, numpy as np, perception, perception.calibration\n"
            "perception.perceive(np.eye(8))\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    subprocess.run([sys.executable, "-c", code], check=True)
