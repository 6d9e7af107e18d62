"""Argument checks shared by both packages (``perception`` and ``calperun_plan``).

Every public function validates at its boundary and raises an error that names the offending
argument, so a user never meets an ``IndexError`` deep inside the numerics. As in scikit-learn,
a value of the wrong *type* raises ``TypeError`` and a wrong *value* raises ``ValueError``; an
estimator used before ``fit`` raises :class:`NotFittedError` (both a ``ValueError`` and an
``AttributeError``).
"""

from __future__ import annotations

import numbers

import numpy as np


def finite_array(value, name: str, *, ndim: int | tuple[int, ...] | None = None,
                 shape: tuple[int | None, ...] | None = None, dtype=float) -> np.ndarray:
    """Return ``value`` as a finite numpy array, checking its dimensionality and shape."""
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a numeric array, got {type(value).__name__}") from exc
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else ndim
        if arr.ndim not in allowed:
            raise ValueError(f"{name} must have ndim in {allowed}, got ndim={arr.ndim}")
    if shape is not None:
        mismatch = any(s is not None and s != a for s, a in zip(shape, arr.shape))
        if arr.ndim != len(shape) or mismatch:
            want = "x".join("N" if s is None else str(s) for s in shape)
            raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def probability_array(value, name: str, *, ndim=None) -> np.ndarray:
    """Return ``value`` as an array of probabilities, all finite and within [0, 1]."""
    arr = np.asarray(value)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name} must hold floating-point probabilities, got dtype {arr.dtype}")
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else ndim
        if arr.ndim not in allowed:
            raise ValueError(f"{name} must have ndim in {allowed}, got ndim={arr.ndim}")
    if arr.size:
        # min/max propagate NaN and expose inf, so two reductions check everything.
        lo, hi = float(arr.min()), float(arr.max())
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise ValueError(f"{name} contains NaN or infinite values")
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"{name} must lie in [0, 1], got values in [{lo:.4g}, {hi:.4g}]")
    return arr


def probability(value, name: str) -> float:
    """Return ``value`` as a float probability in [0, 1]."""
    p = real_number(value, name)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"{name} must lie in [0, 1], got {p}")
    return p


def real_number(value, name: str) -> float:
    """Return ``value`` as a finite float."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        if not (isinstance(value, np.ndarray) and value.ndim == 0):
            raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    x = float(value)
    if not np.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x}")
    return x


def positive(value, name: str, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a finite float that is > 0 (or >= 0 with ``allow_zero``)."""
    x = real_number(value, name)
    if x < 0 or (x == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be {bound}, got {x}")
    return x


def integer(value, name: str, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """Return ``value`` as a Python int within ``[minimum, maximum]`` (either bound optional).

    ``bool`` is refused (it is an ``int`` subclass, but ``True`` frames or steps are a mistake).
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    i = int(value)
    if minimum is not None and i < minimum:
        kind = {0: "a non-negative integer", 1: "a positive integer"}.get(
            minimum, f"an integer >= {minimum}")
        raise ValueError(f"{name} must be {kind}, got {i}")
    if maximum is not None and i > maximum:
        raise ValueError(f"{name} must be an integer <= {maximum}, got {i}")
    return i


def index(value, name: str, size: int) -> int:
    """Return ``value`` as an integer index in ``range(size)``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    i = int(value)
    if not 0 <= i < size:
        raise ValueError(f"{name} must be in [0, {size - 1}], got {i}")
    return i


def frame_indices(frames, n_frames: int, name: str = "frames") -> np.ndarray:
    """Return ``frames`` (``None`` meaning all) as a 1-D int64 array of indices into a dataset.

    Raises ``ValueError`` for indices outside ``range(n_frames)`` and ``TypeError`` for
    non-integer entries, so a wrong frame list never surfaces as an ``IndexError`` in a store.
    """
    if frames is None:
        return np.arange(n_frames, dtype=np.int64)
    arr = np.asarray(frames)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D sequence of frame indices, got shape {arr.shape}")
    if arr.size and (arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name} must hold integer frame indices, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    if arr.size and (arr.min() < 0 or arr.max() >= n_frames):
        raise ValueError(f"{name} must lie in [0, {n_frames - 1}], got values in "
                         f"[{arr.min()}, {arr.max()}]")
    return arr


class NotFittedError(ValueError, AttributeError):
    """An estimator was used before ``fit`` (or ``load``), like scikit-learn's error."""


def check_fitted(estimator, attribute: str) -> None:
    """Raise :class:`NotFittedError` unless ``estimator`` has the fitted ``attribute``."""
    if not hasattr(estimator, attribute):
        name = type(estimator).__name__
        raise NotFittedError(f"this {name} is not fitted yet; call fit first")
