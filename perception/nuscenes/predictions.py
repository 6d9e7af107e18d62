"""Model-output files: one per sample token, FIERY-style segmentation (and centre) arrays.

A predictions folder holds ``<sample_token>.npz`` (numpy, no pickle) or ``<sample_token>.pt``
(a dict of tensors saved with ``torch.save``, read with ``weights_only=True``) with:

``segmentation``
    either logits of shape (S, 2, H, W) (FIERY: channel 1 is the object, so the probability is
    softmax channel 1 = sigmoid(l1 - l0)) or probabilities of shape (S, H, W) in [0, 1];
    S = 1 + number of future steps.
``instance_center`` (optional)
    centre heatmap of shape (S, 1, H, W) or (S, H, W), in [0, 1] (FIERY applies a sigmoid).

Layouts. ``"fiery"``: FIERY's arrays index ``[..., i, j]`` as the cell centred at
x = (i - (H - 1) / 2) * res, y = (j - (W - 1) / 2) * res (row grows with forward x, column with
y). This library's grid has x = (origin_row - i) * res, y = (origin_col - j) * res (row and column
decrease with x and y). With the ego at the grid's centre, converting is a flip of both spatial
axes, ``a[..., ::-1, ::-1]``, which is its own inverse. ``"calperun"``: already this library's
layout, used as is.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.special import expit

LAYOUTS = ("fiery", "calperun")
SUFFIXES = (".npz", ".pt")


def convert_layout(array, layout: str = "fiery") -> np.ndarray:
    """An (..., H, W) array from ``layout`` into this library's grid layout.

    Parameters
    ----------
    array : array_like of shape (..., H, W)
    layout : {"fiery", "calperun"}
        ``"fiery"`` flips both spatial axes (FIERY's row grows with x, ours decreases);
        ``"calperun"`` returns the array unchanged.

    Returns
    -------
    ndarray
        A contiguous copy (a view would keep negative strides).

    Examples
    --------
    >>> a = np.arange(4).reshape(2, 2)
    >>> convert_layout(a, "fiery")
    array([[3, 2],
           [1, 0]])
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    arr = np.asarray(array)
    if arr.ndim < 2:
        raise ValueError(f"array must have at least 2 dimensions (..., H, W), got {arr.shape}")
    if layout == "fiery":
        return np.ascontiguousarray(arr[..., ::-1, ::-1])
    return np.ascontiguousarray(arr)


def to_fiery_layout(array) -> np.ndarray:
    """This library's (..., H, W) layout into FIERY's (the same flip of both axes)."""
    return convert_layout(array, "fiery")


def prediction_path(folder, token: str) -> Path:
    """The model-output file of sample ``token`` in ``folder`` (``.npz`` or ``.pt``).

    Raises
    ------
    FileNotFoundError
        If neither file exists.
    ValueError
        If both exist (ambiguous).
    """
    folder = Path(folder)
    found = [folder / f"{token}{suffix}" for suffix in SUFFIXES
             if (folder / f"{token}{suffix}").is_file()]
    if not found:
        raise FileNotFoundError(f"no prediction file for sample {token!r}: expected "
                                f"{token}.npz or {token}.pt in {str(folder)!r}")
    if len(found) > 1:
        raise ValueError(f"sample {token!r} has both {token}.npz and {token}.pt in "
                         f"{str(folder)!r}; keep one")
    return found[0]


def _read(path: Path) -> dict:
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                return {k: np.asarray(data[k]) for k in data.files}
        except Exception as exc:  # zip, header or pickle errors all mean a malformed file
            raise ValueError(f"could not read {str(path)!r} as .npz "
                             f"({type(exc).__name__}: {exc})") from exc
    import torch  # only when a .pt file is met: torch is an optional dependency

    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"could not read {str(path)!r} with torch.load(weights_only=True) "
                         f"({type(exc).__name__}: {exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{str(path)!r} must hold a dict of tensors, got "
                         f"{type(data).__name__}")
    out = {}
    for k, v in data.items():
        if isinstance(v, torch.Tensor):
            v = v.detach().cpu()
            if v.dtype in (torch.bfloat16, torch.float16):
                v = v.float()
            v = v.numpy()
        out[str(k)] = np.asarray(v)
    return out


def load_prediction(path, n_timesteps: int, shape=(200, 200), layout: str = "fiery"
                    ) -> tuple[np.ndarray, np.ndarray | None]:
    """Read one model-output file as probabilities (and centres) in this library's layout.

    Parameters
    ----------
    path : str or path-like
        A ``.npz`` or ``.pt`` file (see the module docstring for its arrays).
    n_timesteps : int
        Expected S (1 + future steps).
    shape : tuple of int, default=(200, 200)
        Expected grid shape (H, W).
    layout : {"fiery", "calperun"}, default="fiery"
        Layout of the file's arrays (see :func:`convert_layout`).

    Returns
    -------
    probs : ndarray of float32, shape (S, H, W)
    centres : ndarray of float32, shape (S, H, W), or None
        From ``instance_center`` when the file has it.

    Raises
    ------
    ValueError
        If the file cannot be read, lacks ``segmentation``, an array has another shape than the
        expected ones (named in the message), holds NaN/inf, or probabilities / centres lie
        outside [0, 1] (they are never clipped).
    """
    path = Path(path)
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if path.suffix not in SUFFIXES:
        raise ValueError(f"prediction file {str(path)!r} must end in .npz or .pt")
    s, (h, w) = int(n_timesteps), (int(shape[0]), int(shape[1]))
    data = _read(path)
    where = f"prediction file {str(path)!r}"
    if "segmentation" not in data:
        raise ValueError(f"{where} has no 'segmentation' array (keys: {sorted(data)}); "
                         f"expected logits ({s}, 2, {h}, {w}) or probabilities ({s}, {h}, {w})")
    seg = np.asarray(data["segmentation"])
    if not np.issubdtype(seg.dtype, np.floating):
        raise ValueError(f"{where}: segmentation must be floating point, got {seg.dtype}")
    if not np.isfinite(seg).all():
        raise ValueError(f"{where}: segmentation holds NaN or inf")
    if seg.shape == (s, 2, h, w):
        seg64 = seg.astype(np.float64)
        probs = expit(seg64[:, 1] - seg64[:, 0])  # softmax over two channels, channel 1
    elif seg.shape == (s, h, w):
        lo, hi = float(seg.min()), float(seg.max())
        if lo < 0 or hi > 1:
            raise ValueError(f"{where}: segmentation of shape {seg.shape} is read as "
                             f"probabilities but has values in [{lo:.4g}, {hi:.4g}], outside "
                             f"[0, 1] (logits must have shape ({s}, 2, {h}, {w}))")
        probs = seg
    else:
        raise ValueError(f"{where}: segmentation has shape {seg.shape}; expected logits "
                         f"({s}, 2, {h}, {w}) or probabilities ({s}, {h}, {w})")
    centres = None
    if "instance_center" in data:
        cen = np.asarray(data["instance_center"])
        if cen.shape == (s, 1, h, w):
            cen = cen[:, 0]
        if cen.shape != (s, h, w):
            raise ValueError(f"{where}: instance_center has shape "
                             f"{np.asarray(data['instance_center']).shape}; expected "
                             f"({s}, 1, {h}, {w}) or ({s}, {h}, {w})")
        if not np.issubdtype(cen.dtype, np.floating) or not np.isfinite(cen).all():
            raise ValueError(f"{where}: instance_center must be finite floating point")
        if cen.min() < 0 or cen.max() > 1:
            raise ValueError(f"{where}: instance_center has values in [{float(cen.min()):.4g},"
                             f" {float(cen.max()):.4g}], outside [0, 1]")
        centres = convert_layout(cen, layout).astype(np.float32)
    return convert_layout(probs, layout).astype(np.float32), centres
