"""BEV probability grids and their ego-frame geometry.

Conventions (docs/design.md §3.1): arrays are ``probs[..., row, col]``; the ego sits at the
fractional cell coordinate ``origin`` (FIERY: (99.5, 99.5), between the four centre cells of a
200×200 grid); x points forward and y to the left (ISO 8855), both in metres. Row index
decreases as x grows and column index decreases as y grows, so the centre of cell ``(i, j)`` is at

    x = (origin_row - i) * resolution,    y = (origin_col - j) * resolution.
"""

from __future__ import annotations

import numpy as np

from perception.validation import finite_array, index, positive, probability_array

#: Largest magnitude allowed for a metric coordinate of the grid: squares of distances (and
#: covariances in m²) must stay finite.
_MAX_METRES = 1e150
_MIN_RESOLUTION = float(np.sqrt(np.finfo(np.float64).tiny))


def as_numpy(value, name: str):
    """``value`` as a numpy array when it is a torch tensor, else ``value`` unchanged.

    A tensor (CPU or CUDA, with or without grad) is detached and copied to host memory once;
    float32 and float64 are kept, float16 and bfloat16 become float32 (numpy has no bfloat16,
    and the detection arithmetic needs more than 11 bits). torch is imported only when the
    object's type comes from a torch module, so it stays an optional dependency.

    Raises
    ------
    TypeError
        If the tensor cannot be converted (complex, meta or otherwise not host-copyable),
        naming ``name``.
    """
    if not type(value).__module__.startswith("torch"):
        return value
    import torch

    if not isinstance(value, torch.Tensor):
        return value
    try:
        t = value.detach()
        if t.layout != torch.strided:
            t = t.to_dense()
        if t.is_complex():
            raise TypeError(f"{name} must hold real probabilities, got a {t.dtype} tensor")
        t = t.cpu()  # copy the narrow dtype, widen on the host
        if t.dtype in (torch.float16, torch.bfloat16):
            t = t.to(torch.float32)
        return t.numpy(force=True)
    except (RuntimeError, NotImplementedError) as exc:
        raise TypeError(f"{name} could not be converted from a torch tensor "
                        f"({value.dtype}, {value.device}): {exc}") from exc


def grid_extent(shape, resolution: float, origin) -> tuple[float, float, float, float]:
    """Metric bounds ``(x_min, x_max, y_min, y_max)`` of the outer cell edges of a grid."""
    h, w = shape
    r0, c0 = origin
    return ((r0 - h + 0.5) * resolution, (r0 + 0.5) * resolution,
            (c0 - w + 0.5) * resolution, (c0 + 0.5) * resolution)


def grid_geometry(resolution, origin, shape) -> tuple[float, tuple[float, float]]:
    """Check the geometry of an (H, W) grid: the one home of these checks.

    :class:`BEVGrid` and the logged :class:`perception.io.Frame` both call it, so a frame is
    refused for the same geometry a grid would refuse.

    Parameters
    ----------
    resolution : float
        Cell side in metres: positive, and its square (the cell area) a normal float64.
    origin : array_like of shape (2,)
        Fractional (row, col) cell coordinate of the ego: finite.
    shape : tuple of int
        The grid's (H, W); with ``resolution`` and ``origin`` its extent must lie within
        +-1e150 m, so that squared distances stay finite.

    Returns
    -------
    resolution : float
    origin : tuple of float

    Raises
    ------
    TypeError, ValueError
        Naming ``resolution`` or ``origin`` (both where their combination is out of range).
    """
    resolution = positive(resolution, "resolution")
    origin = tuple(finite_array(origin, "origin", shape=(2,)).tolist())
    # Metric coordinates, cell areas and covariances in m² must stay finite and nonzero.
    if resolution < _MIN_RESOLUTION:
        raise ValueError(f"resolution must be >= {_MIN_RESOLUTION:.3g} (its square, the "
                         f"cell area, must be a normal float64), got {resolution}")
    if not max(abs(v) for v in grid_extent(shape, resolution, origin)) <= _MAX_METRES:
        raise ValueError(f"resolution={resolution} and origin={origin} put the "
                         f"grid's extent beyond +-{_MAX_METRES:g} m")
    return resolution, origin


def grid_probabilities(value, name: str = "probs") -> np.ndarray:
    """Check and convert a (T, H, W) or (H, W) grid of probabilities.

    Real floating dtypes are kept (float16 widened to float32, wider than float64 narrowed to
    float64), integers become float64; bool, complex, object and other dtypes raise
    ``TypeError``. Values must be finite and in [0, 1] (``ValueError``). Returns a
    ``(T, H, W)`` array, a view of ``value`` where no conversion was needed.
    """
    value = as_numpy(value, name)
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError, RuntimeError) as exc:  # incl. a failing __array__
        raise TypeError(f"{name} must be an array of probabilities, got "
                        f"{type(value).__name__}: {exc}") from exc
    kind = arr.dtype.kind
    if kind not in "fiu":
        raise TypeError(f"{name} must hold real floating-point probabilities, "
                        f"got dtype {arr.dtype}")
    if kind == "f" and arr.dtype.itemsize < 4:
        arr = arr.astype(np.float32)
    elif kind == "f" and arr.dtype.itemsize > 8:
        arr = arr.astype(np.float64)
    arr = probability_array(arr, name, ndim=(2, 3))
    if arr.ndim == 2:
        arr = arr[None]
    if 0 in arr.shape:
        raise ValueError(f"{name} must not be empty, got shape {arr.shape}")
    return arr


class BEVGrid:
    """Probabilistic BEV segmentation with its metric geometry.

    Parameters
    ----------
    probs : array_like or torch.Tensor of shape (H, W) or (T, H, W)
        Per-cell probability that an object overlaps the cell, for the current frame (t = 0)
        and optionally future timesteps. Values must be finite and in [0, 1]. A torch tensor
        (any device, with or without grad) is converted to numpy once, see :func:`as_numpy`;
        float16 becomes float32, integers float64, and bool, complex or object dtypes raise
        ``TypeError``.
    resolution : float, default=0.5
        Cell side in metres.
    origin : tuple of float, default=(99.5, 99.5)
        Fractional (row, col) cell coordinate of the ego-frame origin.

    Attributes
    ----------
    probs : ndarray of shape (T, H, W)
        The probabilities, always with a leading time axis.

    Examples
    --------
    >>> import numpy as np
    >>> grid = BEVGrid(np.zeros((200, 200)))
    >>> grid.to_metric([[99, 99]])
    array([[0.25, 0.25]])
    """

    def __init__(self, probs, resolution: float = 0.5, origin=(99.5, 99.5)):
        self.probs = grid_probabilities(probs, "probs")
        self.resolution, self.origin = grid_geometry(resolution, origin, self.shape)

    # ----------------------------------------------------------------------------------------
    @property
    def n_timesteps(self) -> int:
        """Number of timesteps T (1 for a single frame)."""
        return self.probs.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        """Spatial shape (H, W)."""
        return self.probs.shape[1], self.probs.shape[2]

    @property
    def cell_area(self) -> float:
        """Area of one cell in square metres."""
        return self.resolution**2

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """Metric bounds ``(x_min, x_max, y_min, y_max)`` of the grid's outer cell edges."""
        return grid_extent(self.shape, self.resolution, self.origin)

    def frame(self, t: int = 0) -> np.ndarray:
        """Return the H×W probabilities of timestep ``t``."""
        return self.probs[self.check_t(t)]

    def check_t(self, t) -> int:
        """Validate a timestep index, raising ``ValueError`` naming ``t``."""
        return index(t, "t", self.n_timesteps)

    # ----------------------------------------------------------------------------------------
    def row_x(self) -> np.ndarray:
        """x coordinate (metres) of each row's cell centres, shape (H,)."""
        return (self.origin[0] - np.arange(self.shape[0])) * self.resolution

    def col_y(self) -> np.ndarray:
        """y coordinate (metres) of each column's cell centres, shape (W,)."""
        return (self.origin[1] - np.arange(self.shape[1])) * self.resolution

    def to_cell(self, points) -> np.ndarray:
        """Map ego-frame points (..., 2) in metres to fractional (row, col) coordinates."""
        p = finite_array(points, "points")
        if p.ndim == 0 or p.shape[-1] != 2:
            raise ValueError(f"points must have a last axis of size 2, got shape {p.shape}")
        rc = np.empty_like(p)
        rc[..., 0] = self.origin[0] - p[..., 0] / self.resolution
        rc[..., 1] = self.origin[1] - p[..., 1] / self.resolution
        return rc

    def to_metric(self, cells) -> np.ndarray:
        """Map fractional (row, col) coordinates (..., 2) to ego-frame metres (x, y)."""
        c = finite_array(cells, "cells")
        if c.ndim == 0 or c.shape[-1] != 2:
            raise ValueError(f"cells must have a last axis of size 2, got shape {c.shape}")
        xy = np.empty_like(c)
        xy[..., 0] = (self.origin[0] - c[..., 0]) * self.resolution
        xy[..., 1] = (self.origin[1] - c[..., 1]) * self.resolution
        return xy

    def cell_index(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Integer (row, col) of the cells containing ``points`` and a mask of those on the grid.

        Returns
        -------
        cells : ndarray of int, shape (..., 2)
        inside : ndarray of bool, shape (...)
        """
        rc = np.floor(self.to_cell(points) + 0.5).astype(np.int64)
        h, w = self.shape
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
        return rc, inside

    def cov_to_metric(self, cov_cells) -> np.ndarray:
        """Convert covariances (..., 2, 2) from cell units to square metres.

        Both axes flip sign between cells and metres, so the cross term keeps its sign.
        """
        return np.asarray(cov_cells, dtype=float) * self.resolution**2

    def cov_to_cells(self, cov_metric) -> np.ndarray:
        """Convert covariances (..., 2, 2) from square metres to cell units."""
        return np.asarray(cov_metric, dtype=float) / self.resolution**2

    def __repr__(self) -> str:
        t, h, w = self.probs.shape
        return f"BEVGrid(T={t}, H={h}, W={w}, resolution={self.resolution}, origin={self.origin})"
