"""Writing the outputs of the user's own BEV model, with ground truth, as a logged dataset."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from perception.classes import object_class as as_object_class
from perception.grid import as_numpy
from perception.store.encoding import DEFAULT_ENCODING
from perception.store.frame import Frame
from perception.store.writer import check_path, write_dataset
from perception.validation import finite_array, integer

ORDER = "(N, T, H, W)"


def _to_numpy(value, name: str) -> np.ndarray:
    """An array from numpy, torch (:func:`perception.grid.as_numpy`), another tensor type
    with ``.detach().cpu().numpy()``, or anything with ``__array__``."""
    if value is None or isinstance(value, str | bytes | dict | set):
        raise TypeError(f"{name} must be an array, got {type(value).__name__}")
    # A torch tensor is detached and copied to the host once, float16/bfloat16 widened to
    # float32; other tensor types are handled by their detach/cpu/numpy methods if they have
    # them.
    value = as_numpy(value, name)
    if hasattr(value, "detach") and callable(value.detach):
        value = value.detach()
    if hasattr(value, "cpu") and callable(value.cpu):
        value = value.cpu()
    if hasattr(value, "numpy") and callable(value.numpy):
        value = value.numpy()
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be array-like, got {type(value).__name__}") from exc
    if arr.dtype == object:
        raise TypeError(f"{name} must be a numeric array, got {type(value).__name__} of "
                        "objects (ragged or holding None?)")
    return arr


def _read_as(shape) -> str:
    return f"{ORDER} = {tuple(shape)}"


def _per_frame(value, name: str, n: int, p_shape) -> Sequence | None:
    if value is None:
        return None
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        raise TypeError(f"{name} must be a sequence with one entry per frame, got "
                        f"{type(value).__name__}")
    if len(value) != n:
        raise ValueError(f"{name} has {len(value)} entries, but probs, read as "
                         f"{_read_as(p_shape)}, has N = {n} frames: one entry per frame is "
                         f"needed (are the axes of probs in the order {ORDER}?)")
    return value


def _timesteps(value, name: str, i: int, p_shape) -> list[np.ndarray] | None:
    """Frame i's entry of a per-frame, per-timestep argument as a list of T arrays."""
    if value is None:
        return None
    n_t = p_shape[1]
    v = value[i]
    if v is None or isinstance(v, str | bytes):
        raise TypeError(f"{name}[{i}] must be a list of {n_t} arrays, one per timestep, got "
                        f"{type(v).__name__}")
    if n_t == 1 and not isinstance(v, list | tuple):
        v = [v]  # with T = 1 a frame may be a single array
    if not isinstance(v, list | tuple | np.ndarray):
        raise TypeError(f"{name}[{i}] must be a list of {n_t} arrays, one per timestep, got "
                        f"{type(v).__name__}")
    if len(v) != n_t:
        raise ValueError(f"{name}[{i}] has {len(v)} timesteps, but probs, read as "
                         f"{_read_as(p_shape)}, has T = {n_t} (are the axes of probs in the "
                         f"order {ORDER}?)")
    return [_to_numpy(x, f"{name}[{i}][{t}]") for t, x in enumerate(v)]


def _sequence_names(sequences, n: int, p_shape) -> list[str]:
    seqs = _per_frame(sequences, "sequences", n, p_shape)
    if seqs is None:
        raise TypeError("sequences must be a sequence of N str or int, got NoneType")
    out = []
    for i, s in enumerate(seqs):
        if isinstance(s, np.generic):
            s = s.item()
        if isinstance(s, bool) or not isinstance(s, str | int):
            raise TypeError(f"sequences[{i}] must be a str or int, got {type(s).__name__}")
        out.append(str(s))
    return out


def write_model_outputs(path, probs, gt_occupancy, gt_objects, sequences, ego_speeds,
                        centres=None, *, gt_radii=None, gt_ids=None, gt_boxes=None,
                        ego_poses=None, object_class: str = "pedestrian",
                        resolution: float = 0.5, origin=(99.5, 99.5), dt: float = 0.5,
                        n_timesteps: int | None = None, grid_shape=None,
                        metadata: dict | None = None, overwrite: bool = False,
                        progress: bool = False, encoding: str = DEFAULT_ENCODING,
                        exact_threshold: float | None = None) -> Path:
    """Write the outputs of your own BEV model, with ground truth, as a logged dataset.

    Arrays may be numpy arrays, torch tensors (on any device, any float dtype, with or without
    grad: each is detached and copied to the host once, float16 and bfloat16 widened to
    float32; torch itself is not needed by this library) or anything with ``__array__``. Axes
    are never reordered or reshaped: each array must have its axes in the documented order,
    and every length is checked against the others (N against ``sequences``, ``ego_speeds``
    and ``gt_objects``; T against each frame's ``gt_objects`` and ``ego_poses``; T, H, W
    against ``n_timesteps`` and ``grid_shape`` when given).

    Parameters
    ----------
    path : str or path-like
        Store to create.
    probs : array_like of shape (N, T, H, W) or (N, H, W)
        Per-cell object probabilities (after the sigmoid/softmax), in [0, 1], for N frames and
        T timesteps (t = 0 now, t > 0 predicted).
    gt_occupancy : array_like of bool, same shape as ``probs``
        Ground-truth occupancy rasters.
    gt_objects : sequence of N sequences of T arrays (n, 2)
        Ground-truth object centres per frame and timestep, metres in the t = 0 ego frame
        (x forward, y left). With T = 1 each frame may be a single (n, 2) array.
    sequences : sequence of N str or int
        Drive (scene) each frame belongs to.
    ego_speeds : array_like of shape (N,)
        Ego speed of each frame, m/s.
    centres : array_like of the shape of ``probs``, optional
        Centre heatmap.
    gt_radii, gt_ids : sequence of N sequences of T arrays (n,), optional
        Footprint radii and stable identities of the ground-truth objects. Ids are kept as
        int64: an unsigned id above the int64 range is refused, not wrapped.
    gt_boxes : sequence of N sequences of T arrays (n, 3), optional
        Oriented boxes of the ground-truth objects, rows (heading rad, length m, width m) in
        the t = 0 ego frame (vehicles). None: discs of ``gt_radii``.
    ego_poses : array_like of shape (N, T, 3), optional
        Ego (x, y, yaw) per timestep in the t = 0 frame.
    resolution, origin : float, tuple
        Grid geometry (see :class:`perception.BEVGrid`).
    dt : float, default=0.5
        Seconds between timesteps.
    object_class : str, default="pedestrian"
        The class your model's probabilities are of (one of
        :data:`perception.classes.CLASSES`), recorded in the store.
    n_timesteps : int, optional
        The number of timesteps T your model predicts; checked against ``probs``.
    grid_shape : tuple of int, optional
        The grid (H, W) of your model; checked against ``probs``.
    metadata : dict, optional
        JSON-serialisable metadata to store (e.g. the model's name and checkpoint).
    overwrite, progress : bool
        As in :func:`write_dataset`.
    encoding : {"logit16x", "logit16", "float32"}, default="logit16x"
        How probabilities are kept, as in :func:`write_dataset`.
    exact_threshold : float, optional
        For ``"logit16x"``: from which probability on values are kept exactly, as in
        :func:`write_dataset`.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    TypeError
        If an argument has the wrong type (``None`` or a list of numbers where arrays or
        per-frame lists belong, a sequence name that is neither str nor int).
    ValueError
        If an axis length disagrees with the others or with ``n_timesteps`` / ``grid_shape``
        (the message names the expected order (N, T, H, W)), or a value is invalid.

    Examples
    --------
    >>> import numpy as np
    >>> import tempfile, pathlib
    >>> probs = np.zeros((2, 1, 4, 4), dtype=np.float32)
    >>> occ = np.zeros((2, 1, 4, 4), dtype=bool)
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "mine.zarr"
    >>> _ = write_model_outputs(out, probs, occ, [[np.zeros((0, 2))]] * 2, ["a", "b"],
    ...                         [5.0, 6.0], origin=(1.5, 1.5))
    >>> from perception.io import open_dataset
    >>> len(open_dataset(out))
    2
    """
    path = check_path(path)
    p = _to_numpy(probs, "probs")
    if p.ndim not in (3, 4):
        raise ValueError(f"probs must have shape {ORDER} or (N, H, W), got {p.shape}")
    given = p.shape
    if p.ndim == 3:
        p = p[:, None]
    n, n_t = p.shape[0], p.shape[1]
    if n_timesteps is not None:
        want = integer(n_timesteps, "n_timesteps", minimum=1)
        if want != n_t:
            raise ValueError(f"probs has shape {given}, read as {_read_as(p.shape)}: T = {n_t}, "
                             f"but n_timesteps = {want}; put its axes in the order {ORDER} "
                             "(e.g. with np.moveaxis)")
    if grid_shape is not None:
        if not isinstance(grid_shape, Sequence) or len(grid_shape) != 2:
            raise TypeError(f"grid_shape must be a pair (H, W), got {grid_shape!r}")
        want = tuple(integer(v, "grid_shape", minimum=1) for v in grid_shape)
        if want != p.shape[2:]:
            raise ValueError(f"probs has shape {given}, read as {_read_as(p.shape)}: (H, W) = "
                             f"{p.shape[2:]}, but grid_shape = {want}; put its axes in the "
                             f"order {ORDER} (e.g. with np.moveaxis)")
    arrays = {}
    for name, value in (("gt_occupancy", gt_occupancy), ("centres", centres)):
        if value is None and name == "centres":
            continue
        a = _to_numpy(value, name)
        if a.shape != given:
            raise ValueError(f"{name} has shape {a.shape}, expected {given} like probs "
                             f"(axes in the order {ORDER if len(given) == 4 else '(N, H, W)'})")
        arrays[name] = a.reshape(p.shape)  # adds only the T = 1 axis of (N, H, W)
    occ, c = arrays["gt_occupancy"], arrays.get("centres")
    speeds = finite_array(_to_numpy(ego_speeds, "ego_speeds"), "ego_speeds")
    if speeds.shape != (n,):
        raise ValueError(f"ego_speeds has shape {speeds.shape}, but probs, read as "
                         f"{_read_as(p.shape)}, has N = {n} frames (are the axes of probs in "
                         f"the order {ORDER}?)")
    poses = None
    if ego_poses is not None:
        poses = finite_array(_to_numpy(ego_poses, "ego_poses"), "ego_poses")
        if poses.shape != (n, n_t, 3):
            raise ValueError(f"ego_poses has shape {poses.shape}, expected (N, T, 3) = "
                             f"{(n, n_t, 3)} from probs read as {_read_as(p.shape)}")
    if gt_objects is None:
        raise TypeError("gt_objects must be a sequence of N per-frame lists, got NoneType")
    objects = _per_frame(gt_objects, "gt_objects", n, p.shape)
    radii = _per_frame(gt_radii, "gt_radii", n, p.shape)
    ids = _per_frame(gt_ids, "gt_ids", n, p.shape)
    boxes = _per_frame(gt_boxes, "gt_boxes", n, p.shape)
    names = _sequence_names(sequences, n, p.shape)
    per_frame = [[_timesteps(v, name, i, p.shape) for name, v in
                  (("gt_objects", objects), ("gt_radii", radii), ("gt_ids", ids),
                   ("gt_boxes", boxes))]
                 for i in range(n)]  # checked before the store is begun
    object_class = as_object_class(object_class).name

    def frames():
        for i in range(n):
            obj, rad, idx, box = per_frame[i]
            yield Frame(probs=p[i], gt_occupancy=occ[i], gt_objects=obj, sequence=names[i],
                        ego_speed=float(speeds[i]), centres=None if c is None else c[i],
                        gt_radii=rad, gt_ids=idx, gt_boxes=box,
                        ego_poses=None if poses is None else poses[i],
                        resolution=resolution, origin=origin, dt=dt,
                        object_class=object_class)

    return write_dataset(path, frames(), metadata, overwrite=overwrite, progress=progress,
                         total=n, encoding=encoding, exact_threshold=exact_threshold)
