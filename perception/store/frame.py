"""One logged frame: predicted BEV probabilities and the ground truth they are judged against."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from perception.classes import object_class as as_object_class
from perception.detection import PEDESTRIAN_RADIUS
from perception.grid import BEVGrid, as_numpy, grid_geometry
from perception.validation import finite_array, positive, probability_array

_INT64_MAX = np.iinfo(np.int64).max


@dataclass(eq=False)
class Frame:
    """One logged frame: predicted probabilities and the ground truth they are judged against.

    Parameters
    ----------
    probs : array_like of shape (T, H, W)
        Segmentation probabilities for the current frame (t = 0) and T - 1 future timesteps,
        in [0, 1]; a numpy array or a torch tensor (any device and float dtype, with or
        without grad: copied to the host once). Kept as float32 (a store keeps them as its
        encoding says: :mod:`perception.store.encoding`).
    gt_occupancy : array_like of bool, shape (T, H, W)
        Cells overlapped by a ground-truth object at each timestep.
    gt_objects : sequence of array_like of shape (n_t, 2)
        Ground-truth object centres (x, y) in metres, in the ego frame of t = 0, one array per
        timestep (n_t may differ between timesteps).
    sequence : str
        Identity of the drive the frame belongs to (splits never separate a sequence).
    ego_speed : float
        Ego speed at t = 0 in m/s (>= 0).
    centres : array_like of shape (T, H, W), optional
        Centre heatmap (e.g. FIERY's centerness) in [0, 1], numpy or torch like ``probs``.
        Kept as float32.
    gt_radii : sequence of array_like of shape (n_t,), optional
        Footprint disc radius of each ground-truth object, metres. Default: the pedestrian
        radius of :data:`perception.PEDESTRIAN_RADIUS` for every object.
    gt_ids : sequence of array_like of int, shape (n_t,), optional
        Identity of each ground-truth object, the same for one object at every timestep (and
        across the frames of a sequence), kept as int64. Default: -1 (unknown).
    ego_poses : array_like of shape (T, 3), optional
        Ego (x, y, yaw) at each timestep in the ego frame of t = 0 (row 0 is (0, 0, 0)).
    resolution : float, default=0.5
        Cell side in metres.
    origin : tuple of float, default=(99.5, 99.5)
        Fractional (row, col) of the ego in the grid (see :class:`perception.BEVGrid`).
    dt : float, default=0.5
        Seconds between timesteps.
    object_class : str, default="pedestrian"
        Name of the object class these probabilities and ground truth are of (one of
        :data:`perception.classes.CLASSES`). Several classes of one frame are held by a
        :class:`MultiClassFrame`.
    gt_boxes : sequence of array_like of shape (n_t, 3), optional
        Oriented-box shape of each ground-truth object, rows (heading rad, length m, width m)
        in the ego frame of t = 0, one array per timestep like ``gt_objects``. None: the
        objects are discs of ``gt_radii`` (pedestrians). Given, ``gt_radii`` defaults to each
        box's circumscribed radius (half its diagonal).

    Raises
    ------
    TypeError
        If ``gt_objects``, ``gt_radii``, ``gt_ids`` is not a list or ``sequence`` not a str.
    ValueError
        If an array has the wrong shape, holds NaN/inf, probabilities lie outside [0, 1], or an
        id does not fit int64.
    """

    probs: np.ndarray
    gt_occupancy: np.ndarray
    gt_objects: list[np.ndarray]
    sequence: str
    ego_speed: float
    centres: np.ndarray | None = None
    gt_radii: list[np.ndarray] | None = None
    gt_ids: list[np.ndarray] | None = None
    ego_poses: np.ndarray | None = None
    resolution: float = 0.5
    origin: tuple[float, float] = field(default=(99.5, 99.5))
    dt: float = 0.5
    object_class: str = "pedestrian"
    gt_boxes: list[np.ndarray] | None = None

    def __post_init__(self):
        probs = probability_array(as_numpy(self.probs, "probs"), "probs", ndim=3)
        if 0 in probs.shape:
            raise ValueError(f"probs must not be empty, got shape {probs.shape}")
        self.probs = probs.astype(np.float32, copy=False)
        shape = self.probs.shape
        occ = np.asarray(as_numpy(self.gt_occupancy, "gt_occupancy"))
        if occ.dtype != bool:
            raise ValueError(f"gt_occupancy must be a bool array, got dtype {occ.dtype}")
        if occ.shape != shape:
            raise ValueError(f"gt_occupancy must have shape {shape} like probs, got {occ.shape}")
        self.gt_occupancy = occ
        n_t = shape[0]
        if isinstance(self.gt_objects, np.ndarray) and self.gt_objects.dtype != object:
            objects = list(self.gt_objects) if self.gt_objects.ndim == 3 else None
        elif isinstance(self.gt_objects, Sequence) and not isinstance(self.gt_objects, str):
            objects = list(self.gt_objects)
        else:
            raise TypeError(f"gt_objects must be a list of {n_t} arrays of shape (n, 2), one "
                            f"per timestep, got {type(self.gt_objects).__name__}")
        if objects is None or len(objects) != n_t:
            raise ValueError(f"gt_objects must be a list of {n_t} arrays of shape (n, 2), "
                             "one per timestep")
        self.gt_objects = [
            finite_array(o, f"gt_objects[{t}]").reshape(-1, 2) if np.size(o) == 0
            else finite_array(o, f"gt_objects[{t}]", shape=(None, 2))
            for t, o in enumerate(objects)
        ]
        counts = [len(o) for o in self.gt_objects]
        self.object_class = as_object_class(self.object_class).name
        if self.gt_boxes is not None:
            self.gt_boxes = _boxes_per_timestep(self.gt_boxes, counts)
            if self.gt_radii is None:
                self.gt_radii = [0.5 * np.hypot(b[:, 1], b[:, 2]) for b in self.gt_boxes]
        self.gt_radii = _per_timestep(self.gt_radii, "gt_radii", counts, float,
                                      PEDESTRIAN_RADIUS)
        for t, r in enumerate(self.gt_radii):
            if np.any(r <= 0):
                raise ValueError(f"gt_radii[{t}] must be > 0")
        self.gt_ids = _per_timestep(self.gt_ids, "gt_ids", counts, np.int64, -1)
        if not isinstance(self.sequence, str):
            raise TypeError(f"sequence must be a str, got {type(self.sequence).__name__}")
        if not self.sequence:
            raise ValueError("sequence must be a non-empty string, got ''")
        self.ego_speed = positive(self.ego_speed, "ego_speed", allow_zero=True)
        if self.centres is not None:
            centres = probability_array(as_numpy(self.centres, "centres"), "centres", ndim=3)
            if centres.shape != shape:
                raise ValueError(f"centres must have shape {shape} like probs, "
                                 f"got {centres.shape}")
            self.centres = centres.astype(np.float32, copy=False)
        if self.ego_poses is not None:
            self.ego_poses = finite_array(self.ego_poses, "ego_poses", shape=(n_t, 3))
        # The grid's own checks, so that frame.grid() never refuses a frame's geometry.
        self.resolution, self.origin = grid_geometry(self.resolution, self.origin, shape[1:])
        self.dt = positive(self.dt, "dt")

    @property
    def n_timesteps(self) -> int:
        """Number of timesteps T (current frame plus predictions)."""
        return self.probs.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        """Spatial grid shape (H, W)."""
        return self.probs.shape[1], self.probs.shape[2]

    def grid(self) -> BEVGrid:
        """The probabilities as a :class:`perception.BEVGrid` with this frame's geometry."""
        return BEVGrid(self.probs, self.resolution, self.origin)

    def centre_grid(self) -> BEVGrid | None:
        """The centre heatmap as a :class:`perception.BEVGrid`, or None without one."""
        if self.centres is None:
            return None
        return BEVGrid(self.centres, self.resolution, self.origin)

    def __repr__(self) -> str:
        t, h, w = self.probs.shape
        counts = [len(o) for o in self.gt_objects]
        cls = "" if self.object_class == "pedestrian" else f", class={self.object_class}"
        return (f"Frame(sequence={self.sequence!r}, T={t}, H={h}, W={w}, "
                f"ego_speed={self.ego_speed:.2f}, gt objects per timestep={counts}{cls})")


#: Fields every class layer of a :class:`MultiClassFrame` must share.
_SHARED = ("sequence", "ego_speed", "resolution", "origin", "dt")


class MultiClassFrame:
    """One logged frame with several object classes: one :class:`Frame` per class.

    Each layer holds one class's probabilities (and centre heatmap) and that class's ground
    truth; the layers share the drive, the ego state and the grid geometry. Code written for one
    class keeps working on ``frame.for_class(name)``; nothing here combines the classes (that is
    :meth:`perception.Perception.merge`'s job, with classes independent).

    Parameters
    ----------
    layers : sequence of Frame
        One frame per class, distinct ``object_class`` names, at least one; the same
        ``sequence``, ``ego_speed``, ``resolution``, ``origin``, ``dt``, probability shape and
        ``ego_poses``.

    Raises
    ------
    TypeError
        If ``layers`` is not a sequence of :class:`Frame`.
    ValueError
        If it is empty, names a class twice, or its layers disagree on what they share.
    """

    def __init__(self, layers):
        if not isinstance(layers, Sequence) or isinstance(layers, str) or isinstance(layers, Frame):
            raise TypeError(f"layers must be a sequence of Frame, got {type(layers).__name__}")
        layers = list(layers)
        if not layers:
            raise ValueError("layers must hold at least one Frame")
        for k, layer in enumerate(layers):
            if not isinstance(layer, Frame):
                raise TypeError(f"layers[{k}] must be a Frame, got {type(layer).__name__}")
        names = [layer.object_class for layer in layers]
        if len(set(names)) != len(names):
            raise ValueError(f"layers must name each object class once, got {names}")
        first = layers[0]
        for k, layer in enumerate(layers[1:], start=1):
            for name in _SHARED:
                if getattr(layer, name) != getattr(first, name):
                    raise ValueError(f"layers[{k}].{name} = {getattr(layer, name)!r} differs "
                                     f"from layers[0].{name} = {getattr(first, name)!r}")
            if layer.probs.shape != first.probs.shape:
                raise ValueError(f"layers[{k}].probs has shape {layer.probs.shape}, "
                                 f"layers[0].probs {first.probs.shape}")
            if (layer.ego_poses is None) != (first.ego_poses is None) or (
                    layer.ego_poses is not None
                    and not np.array_equal(layer.ego_poses, first.ego_poses)):
                raise ValueError(f"layers[{k}].ego_poses differs from layers[0].ego_poses")
        self._layers = {layer.object_class: layer for layer in layers}

    @property
    def classes(self) -> tuple[str, ...]:
        """Class names, in the order the layers were given."""
        return tuple(self._layers)

    @property
    def layers(self) -> tuple[Frame, ...]:
        """The per-class frames, in the order of :attr:`classes`."""
        return tuple(self._layers.values())

    def for_class(self, name) -> Frame:
        """The frame of one class (a :class:`Frame`: everything single-class code reads).

        Raises
        ------
        ValueError
            Naming ``name`` and the classes this frame holds, if it holds no such class.
        """
        key = as_object_class(name).name
        if key not in self._layers:
            raise ValueError(f"name {key!r} is not a class of this frame; it holds "
                             f"{list(self._layers)}")
        return self._layers[key]

    def _first(self) -> Frame:
        return next(iter(self._layers.values()))

    @property
    def sequence(self) -> str:
        """Drive identity (the same in every layer; setting it renames every layer's)."""
        return self._first().sequence

    @sequence.setter
    def sequence(self, name: str) -> None:
        if not isinstance(name, str):
            raise TypeError(f"sequence must be a str, got {type(name).__name__}")
        if not name:
            raise ValueError("sequence must be a non-empty string, got ''")
        for layer in self._layers.values():
            layer.sequence = name

    ego_speed = property(lambda self: self._first().ego_speed, doc="Ego speed at t = 0, m/s.")
    ego_poses = property(lambda self: self._first().ego_poses, doc="Ego poses (T, 3) or None.")
    resolution = property(lambda self: self._first().resolution, doc="Cell side, metres.")
    origin = property(lambda self: self._first().origin, doc="Fractional (row, col) of the ego.")
    dt = property(lambda self: self._first().dt, doc="Seconds between timesteps.")
    n_timesteps = property(lambda self: self._first().n_timesteps, doc="Timesteps T.")
    shape = property(lambda self: self._first().shape, doc="Spatial grid shape (H, W).")

    def __len__(self) -> int:
        return len(self._layers)

    def __repr__(self) -> str:
        first = self._first()
        t, h, w = first.probs.shape
        return (f"MultiClassFrame(sequence={first.sequence!r}, classes={list(self._layers)}, "
                f"T={t}, H={h}, W={w}, ego_speed={first.ego_speed:.2f})")


def _boxes_per_timestep(values, counts) -> list[np.ndarray]:
    if not isinstance(values, Sequence | np.ndarray) or isinstance(values, str):
        raise TypeError(f"gt_boxes must be a list of {len(counts)} arrays of shape (n, 3), one "
                        f"per timestep, got {type(values).__name__}")
    if len(values) != len(counts):
        raise ValueError(f"gt_boxes must be a list of {len(counts)} arrays, one per timestep")
    out = []
    for t, (v, n) in enumerate(zip(values, counts)):
        arr = (finite_array(v, f"gt_boxes[{t}]").reshape(-1, 3) if np.size(v) == 0
               else finite_array(v, f"gt_boxes[{t}]", shape=(None, 3)))
        if arr.shape[0] != n:
            raise ValueError(f"gt_boxes[{t}] must have {n} rows like gt_objects[{t}], "
                             f"got {arr.shape[0]}")
        if np.any(arr[:, 1:] <= 0):
            raise ValueError(f"gt_boxes[{t}] lengths and widths must be > 0")
        out.append(arr)
    return out


def _per_timestep(values, name, counts, dtype, default) -> list[np.ndarray]:
    if values is None:
        return [np.full(n, default, dtype=dtype) for n in counts]
    if not isinstance(values, Sequence | np.ndarray) or isinstance(values, str):
        raise TypeError(f"{name} must be a list of {len(counts)} arrays, one per timestep, "
                        f"got {type(values).__name__}")
    if len(values) != len(counts):
        raise ValueError(f"{name} must be a list of {len(counts)} arrays, one per timestep")
    out = []
    for t, (v, n) in enumerate(zip(values, counts)):
        if dtype is float:
            arr = finite_array(v, f"{name}[{t}]").reshape(-1)
        else:
            raw = np.asarray(v)
            if raw.size and not np.issubdtype(raw.dtype, np.integer):
                raise ValueError(f"{name}[{t}] must hold integers, got dtype {raw.dtype}")
            # Stored as int64 (-1: unknown): an unsigned id above its range would come back
            # negative, so it is refused rather than wrapped.
            if raw.size and raw.dtype.kind == "u" and raw.max() > _INT64_MAX:
                raise ValueError(f"{name}[{t}] holds the id {int(raw.max())}, above the int64 "
                                 f"maximum {_INT64_MAX} that a store keeps exactly; map ids to "
                                 "smaller integers (e.g. np.unique(ids, return_inverse=True))")
            arr = raw.astype(np.int64).reshape(-1)
        if arr.shape != (n,):
            raise ValueError(f"{name}[{t}] must have {n} entries like gt_objects[{t}], "
                             f"got {arr.shape[0]}")
        out.append(arr)
    return out
