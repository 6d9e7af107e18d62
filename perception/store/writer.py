"""Writing frames to a dataset store: streamed in batches, then moved into place atomically."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import zarr

from perception.progress import progress_bar
from perception.store import replace
from perception.store.encoding import (
    DEFAULT_ENCODING,
    DISK_DTYPE,
    ENCODINGS,
    EXACT_DTYPE,
    HYBRID,
    check_encoding,
    check_threshold,
    encode,
)
from perception.store.errors import write_error
from perception.store.frame import Frame, MultiClassFrame
from perception.store.layout import (
    ARRAY_CONFIG,
    EXACT_ARRAYS,
    FORMAT_NAME,
    HYBRID_VERSION,
    MULTI_CLASS_VERSION,
    PROBABILITY_ARRAYS,
    RESERVED,
    WRITE_BATCH,
    compressors,
)
from perception.store.location import local_path
from perception.store.replace import Partial


def check_path(path, name: str = "path") -> Path:
    """``path`` as a local Path (a ``file://`` URL too); TypeError unless a str or path-like.

    Other URLs are refused with ``ValueError``: see :mod:`perception.store.location`.
    """
    return local_path(path, name)


def _check_metadata(metadata) -> dict:
    if metadata is None:
        return {}
    if not isinstance(metadata, dict):
        raise TypeError(f"metadata must be a dict, got {type(metadata).__name__}")
    clash = sorted(RESERVED & set(metadata))
    if clash:
        raise ValueError(f"metadata must not use the reserved keys {clash}")
    try:
        return json.loads(json.dumps(metadata, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"metadata must be JSON-serialisable (no NaN): {exc}") from exc


def _os_errors(path: Path, fn, *args, **kwargs):
    """Call ``fn``; an OSError of the store's files becomes a WriteError naming ``path``."""
    try:
        return fn(*args, **kwargs)
    except OSError as exc:
        raise write_error(exc, path, "writing the store") from exc


def _check_parent(path: Path) -> None:
    parent = path.parent
    if parent.is_dir():
        return
    for above in (parent, *parent.parents):
        if above.exists() and not above.is_dir():
            raise ValueError(f"path {str(path)!r}: {str(above)!r} is a file, not a folder")
    raise ValueError(f"path {str(path)!r}: parent directory does not exist")


def write_dataset(path, frames: Iterable[Frame | MultiClassFrame], metadata: dict | None = None, *,
                  overwrite: bool = False, progress: bool = False, total: int | None = None,
                  encoding: str = DEFAULT_ENCODING,
                  exact_threshold: float | None = None) -> Path:
    """Write frames to a Zarr store at ``path``, atomically.

    The store is written in a hidden sibling folder and renamed into place once complete, so
    the path holds the old store (or nothing) or the complete new one, even if the process is
    killed at any point; see :mod:`perception.store.replace`.

    Parameters
    ----------
    path : str or path-like
        Directory of the store to create (conventionally ending in ``.zarr``).
    frames : iterable of Frame, or iterable of MultiClassFrame
        The frames, consumed once (a generator is fine). All must share timesteps, grid shape,
        geometry, ``dt`` and which optional arrays (``centres``, ``ego_poses``, ``gt_boxes``)
        they carry. :class:`Frame` records of one class give a single-class store (a class
        other than pedestrian, and boxes, are recorded in its metadata).
        :class:`MultiClassFrame` records, all of the same classes in the same order, give a
        store of several classes (a class axis on the probability and occupancy arrays, the
        class of each ground-truth object; every layer with centres or none). The format
        version: 4 for ``"logit16x"`` (either layout), else 2 (``"logit16"``) or 1
        (``"float32"``) for one class and 3 for several. See
        :mod:`perception.store.layout`.
    metadata : dict, optional
        JSON-serialisable extra metadata (e.g. ``{"simulator": settings.to_dict(),
        "seed": 0}``), returned by ``Dataset.metadata``.
    overwrite : bool, default=False
        Replace an existing store at ``path``. Without it an existing path is an error. Only a
        store of this library is ever replaced: any other file or folder is left untouched and
        is an error.
    progress : bool, default=False
        Show a progress bar.
    total : int, optional
        Expected number of frames, for the progress bar only.
    encoding : {"logit16x", "logit16", "float32"}, default="logit16x"
        How probabilities (``probs``, ``centres``) are kept. ``"logit16"``: float16 logits,
        about 3× smaller, relative error of p and of 1 - p at most ``|logit p| / 2048``
        (0.2 % for p in [3.4e-4, 1 - 3.4e-4], 0.4 % down to 1.2e-7). ``"logit16x"``: the
        same, plus the exact float32 value of every cell at or above ``exact_threshold``
        (read back bit for bit, so detections on the raw probabilities are those of float32
        storage), about 2.55× smaller than float32 on simulated frames; format version 4,
        which only this release on reads. ``"float32"``: exact, written as format version 1
        (which earlier releases read) for single-class frames. See
        :mod:`perception.store.encoding`.
    exact_threshold : float, optional
        For ``"logit16x"`` only: probabilities at or above it are kept exactly (default
        :data:`perception.store.encoding.EXACT_THRESHOLD`, 0.0009); a number in (0, 1],
        recorded in the store.

    Returns
    -------
    pathlib.Path
        The store's path.

    Raises
    ------
    TypeError
        If ``path`` is not a str or path-like, ``frames`` is not an iterable, a frame is
        neither a :class:`Frame` nor a :class:`MultiClassFrame`, ``metadata`` is not a dict
        ``encoding`` not a str, or ``exact_threshold`` not a real number.
    ValueError
        If ``path`` exists (without ``overwrite``) or is not a store of this library (with
        it), its parent folder is missing, there are no frames, a frame does not match the
        first (``frames[i]`` named: a Frame among MultiClassFrames or the reverse, other
        classes or class order, another class of single-class frames, other optional
        arrays), ``metadata`` is not JSON-serialisable, ``encoding`` is unknown, or
        ``exact_threshold`` is outside (0, 1] or given for an encoding that keeps no exact
        values. Any error
        while consuming ``frames`` removes the partial store and propagates.
    WriteError
        If the operating system refuses the write (read-only folder, disk full, ...); the
        message names ``path``.
    """
    path = check_path(path)
    if frames is None or isinstance(frames, str | bytes | Frame | MultiClassFrame) \
            or not isinstance(frames, Iterable):
        raise TypeError("frames must be an iterable of Frame or of MultiClassFrame, got "
                        f"{type(frames).__name__}")
    user_meta = _check_metadata(metadata)
    encoding = check_encoding(encoding)
    tau = check_threshold(exact_threshold, encoding)
    _check_parent(path)
    partial = Partial(path, bool(overwrite))
    bar = progress_bar(total=total, desc="writing frames", unit="frame", enabled=progress)
    try:
        tmp = partial.begin()
        root = _os_errors(path, zarr.open_group, tmp, mode="w")
        writer = _Writer(root, encoding, tau)
        for i, frame in enumerate(frames):  # errors of the frames' source propagate as they are
            _os_errors(path, writer.add, frame, i)
            bar.update(1)
        _os_errors(path, writer.finish, user_meta)
        replace._checkpoint("frames-written")
    except BaseException:
        partial.abort()
        raise
    finally:
        bar.close()
    partial.commit()
    return path


#: The fields of a frame written to the frame arrays of the same names.
FRAME_FIELDS = ("probs", "gt_occupancy", "centres")


def _layers(frame) -> tuple[Frame, ...]:
    return frame.layers if isinstance(frame, MultiClassFrame) else (frame,)


class _Writer:
    """Streams frames into the arrays of an open group in batches of ``WRITE_BATCH``.

    The first frame decides the layout: a :class:`Frame` gives a single-class store (format
    version 1, 2 or 4, as the encoding says), a :class:`MultiClassFrame` one with a class axis
    (version 3, or 4 for ``"logit16x"``); see :mod:`perception.store.layout`.
    """

    def __init__(self, root, encoding: str, exact_threshold: float | None = None):
        self.root = root
        self.encoding = encoding
        self.tau = exact_threshold
        self.first: Frame | MultiClassFrame | None = None
        self.multi = False
        self.classes: tuple[str, ...] = ()
        self.box_classes: tuple[str, ...] = ()
        self.n = 0
        self.batch: list = []
        self.centres_rows: list[np.ndarray] = []
        self.radii_rows: list[np.ndarray] = []
        self.ids_rows: list[np.ndarray] = []
        self.boxes_rows: list[np.ndarray] = []
        self.class_rows: list[np.ndarray] = []
        self.counts: list[int] = []
        self.speeds: list[float] = []
        self.sequence_codes: list[int] = []
        self.sequence_names: dict[str, int] = {}
        self.poses: list[np.ndarray] = []

    def _create(self, frame) -> None:
        self.multi = isinstance(frame, MultiClassFrame)
        layers = _layers(frame)
        self.classes = tuple(layer.object_class for layer in layers)
        self.box_classes = tuple(layer.object_class for layer in layers
                                 if layer.gt_boxes is not None)
        if self.multi and len({layer.centres is None for layer in layers}) > 1:
            raise ValueError("frames[0] has centres for some classes but not for all; a store "
                             "keeps centres for every class or for none")
        # The format first: even a partial store says whose it is.
        version = ENCODINGS[self.encoding]
        if self.multi and version != HYBRID_VERSION:
            version = MULTI_CLASS_VERSION
        identity = {"format": FORMAT_NAME, "format_version": version}
        if version >= 2:  # version 1 (float32) has no such attribute
            identity["encoding"] = self.encoding
        if version == HYBRID_VERSION:
            identity.update(exact_threshold=self.tau, class_axis=self.multi)
        self.root.attrs.update(identity)
        t, h, w = frame.n_timesteps, *frame.shape
        # Version 3: a class axis after the frame axis, one chunk per frame and class.
        axis, chunk = ((len(layers),), (1,)) if self.multi else ((), ())
        kw = dict(shape=(0, *axis, t, h, w), chunks=(1, *chunk, t, h, w),
                  compressors=compressors(self.encoding), config=ARRAY_CONFIG)
        disk = DISK_DTYPE[self.encoding]
        # Keep the array objects: their write_empty_chunks setting is not stored on disk.
        self.arrays = {
            "probs": self.root.create_array("probs", dtype=disk, fill_value=np.nan, **kw),
            "gt_occupancy": self.root.create_array("gt_occupancy", dtype="bool",
                                                   fill_value=False, **kw),
        }
        if layers[0].centres is not None:
            self.arrays["centres"] = self.root.create_array("centres", dtype=disk,
                                                            fill_value=np.nan, **kw)
        if self.encoding in HYBRID:
            # Zero (no exact value) is the fill: a missing chunk is still caught by its file.
            for name in PROBABILITY_ARRAYS:
                if name in self.arrays:
                    self.arrays[EXACT_ARRAYS[name]] = self.root.create_array(
                        EXACT_ARRAYS[name], dtype=EXACT_DTYPE, fill_value=0.0, **kw)

    def add(self, frame, i: int) -> None:
        if not isinstance(frame, Frame | MultiClassFrame):
            raise TypeError(f"frames[{i}] must be a Frame or a MultiClassFrame, got "
                            f"{type(frame).__name__}")
        if self.first is None:
            self._create(frame)
            self.first = frame
        else:
            _check_same_layout(self.first, frame, i)
        self.batch.append(frame)
        for c, layer in enumerate(_layers(frame)):
            for t in range(layer.n_timesteps):
                n = len(layer.gt_objects[t])
                self.centres_rows.append(layer.gt_objects[t])
                self.radii_rows.append(layer.gt_radii[t])
                self.ids_rows.append(layer.gt_ids[t])
                self.class_rows.append(np.full(n, c, dtype=np.int32))
                if self.box_classes:  # NaN rows: objects of a class without boxes (discs)
                    self.boxes_rows.append(np.full((n, 3), np.nan) if layer.gt_boxes is None
                                           else layer.gt_boxes[t])
                self.counts.append(n)
        self.speeds.append(frame.ego_speed)
        code = self.sequence_names.setdefault(frame.sequence, len(self.sequence_names))
        self.sequence_codes.append(code)
        if frame.ego_poses is not None:
            self.poses.append(frame.ego_poses)
        if len(self.batch) >= WRITE_BATCH:
            self._flush()

    def _flush(self) -> None:
        if not self.batch:
            return
        a, b = self.n, self.n + len(self.batch)
        for arr in self.arrays.values():
            arr.resize((b, *arr.shape[1:]))
        for name in FRAME_FIELDS:
            if name not in self.arrays:
                continue
            if self.multi:
                data = np.stack([np.stack([getattr(layer, name) for layer in f.layers])
                                 for f in self.batch])
            else:
                data = np.stack([getattr(f, name) for f in self.batch])
            if name not in PROBABILITY_ARRAYS:
                self.arrays[name][a:b] = data
            elif self.encoding in HYBRID:
                logits, exact = encode(data, self.encoding, self.tau)
                self.arrays[name][a:b] = logits
                self.arrays[EXACT_ARRAYS[name]][a:b] = exact
            else:
                self.arrays[name][a:b] = encode(data, self.encoding)
        self.n = b
        self.batch = []

    def finish(self, user_meta: dict) -> None:
        self._flush()
        if self.first is None:
            raise ValueError("frames must hold at least one Frame")
        first, n = self.first, self.n
        offsets = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)
        m = int(offsets[-1])
        small = {
            "gt_offsets": offsets,
            "gt_centres": np.concatenate(self.centres_rows).reshape(m, 2),
            "gt_radii": np.concatenate(self.radii_rows).astype(np.float64),
            "gt_ids": np.concatenate(self.ids_rows).astype(np.int64),
        }
        if self.box_classes:
            small["gt_boxes"] = np.concatenate(self.boxes_rows).reshape(m, 3).astype(np.float64)
        if self.multi:
            small["gt_class"] = np.concatenate(self.class_rows).astype(np.int32)
        small["ego_speed"] = np.asarray(self.speeds, dtype=np.float64)
        small["sequence"] = np.asarray(self.sequence_codes, dtype=np.int32)
        if first.ego_poses is not None:
            small["ego_poses"] = np.stack(self.poses)
        for name, data in small.items():
            chunks = (max(min(len(data), 1 << 16), 1), *data.shape[1:])
            arr = self.root.create_array(name, shape=data.shape, chunks=chunks,
                                         dtype=data.dtype,
                                         compressors=compressors(self.encoding),
                                         config=ARRAY_CONFIG)
            if data.size:
                arr[...] = data
        attrs = {
            "n_frames": n,
            "n_timesteps": first.n_timesteps,
            "grid": {"shape": list(first.shape), "resolution": first.resolution,
                     "origin": list(first.origin)},
            "dt": first.dt,
            "sequences": list(self.sequence_names),
            "has_centres": "centres" in self.arrays,
            "has_ego_poses": first.ego_poses is not None,
        }
        # A single-class store of versions 1 and 2 names its class and boxes only where they
        # are not pedestrian discs, so that such a store is, file for file, what earlier
        # releases wrote; versions 3 and 4 name them always.
        always = self.multi or self.encoding in HYBRID
        if always or self.classes != ("pedestrian",):
            attrs["object_classes"] = list(self.classes)
        if always or self.box_classes:
            attrs["box_classes"] = list(self.box_classes)
        self.root.attrs.update({**attrs, **user_meta})
        # Written last: only a store whose every array is in place says it is complete.
        self.root.attrs["complete"] = True


def _kind(frame) -> str:
    return type(frame).__name__


def _check_same_layout(first, frame, i: int) -> None:
    if type(frame) is not type(first):
        raise ValueError(f"frames[{i}] is a {_kind(frame)} but frames[0] a {_kind(first)}: a "
                         "store holds single-class Frames or MultiClassFrames, not both")
    want = [layer.object_class for layer in _layers(first)]
    got = [layer.object_class for layer in _layers(frame)]
    if got != want:
        if isinstance(first, Frame):
            raise ValueError(f"frames[{i}] is of class {got[0]!r} but frames[0] of "
                             f"{want[0]!r}; write frames of several classes as "
                             "MultiClassFrame")
        raise ValueError(f"frames[{i}] holds the classes {got} but frames[0] {want}: every "
                         "frame of a store holds the same classes in the same order")
    for a, b in zip(_layers(first), _layers(frame)):
        of = f" of class {a.object_class!r}" if isinstance(first, MultiClassFrame) else ""
        checks = [
            ("probs shape", a.probs.shape, b.probs.shape),
            ("resolution", a.resolution, b.resolution),
            ("origin", a.origin, b.origin),
            ("dt", a.dt, b.dt),
            ("centres (present)", a.centres is not None, b.centres is not None),
            ("ego_poses (present)", a.ego_poses is not None, b.ego_poses is not None),
            ("gt_boxes (present)", a.gt_boxes is not None, b.gt_boxes is not None),
        ]
        for what, want_v, got_v in checks:
            if want_v != got_v:
                raise ValueError(f"frames[{i}] differs from frames[0] in {what}{of}: "
                                 f"{got_v} vs {want_v}")
