"""Reading a dataset store: checked on opening, frames read lazily, each chunk checked."""

from __future__ import annotations

import json
import numbers
from pathlib import Path

import numpy as np
import zarr

from perception.classes import ObjectClass
from perception.store import integrity as ig
from perception.store.encoding import HYBRID, consistent, decode
from perception.store.errors import StoreError
from perception.store.frame import Frame, MultiClassFrame
from perception.store.layout import (
    EXACT_ARRAYS,
    FRAME_ARRAYS,
    INDEX_ARRAYS,
    PROBABILITY_ARRAYS,
    expected_arrays,
)
from perception.store.location import store_location
from perception.store.replace import recover


class Dataset:
    """A logged dataset opened with :func:`open_dataset`, or a view of some of its frames.

    ``len(ds)`` counts frames, ``ds[i]`` reads frame i, ``ds[a:b]`` and ``ds[[i, j, ...]]``
    return views (nothing is read until a frame is indexed), and iterating yields frames in
    order. A frame is a :class:`Frame` for a single-class store and a
    :class:`MultiClassFrame` for a store of several classes (format version 3, or 4 with a
    class axis);
    :meth:`for_class` gives the view whose frames are one class's :class:`Frame`. Reading a
    frame whose chunks are missing or fail their checksum raises :class:`StoreError` naming
    the store, the array and the frame.

    A dataset pickles as its path, class and frame positions, and is opened again (with every
    check) where it is unpickled.
    """

    def __init__(self, path: Path, arrays: dict, attrs: dict, meta: ig.StoreMeta,
                 small: dict, indices: np.ndarray, layer: str | None = None):
        self._path = path
        self._arrays = arrays
        self._attrs = attrs
        self._meta = meta
        self._small = small
        self._indices = indices
        # The class this view is restricted to (version 3 only; None: every class).
        self._layer = layer

    def __reduce__(self):
        return _reopen, (str(self._path), self._layer, self._indices.copy())

    @property
    def path(self):
        """Where the store lives: a ``pathlib.Path``, or for a store opened by URL a
        :class:`perception.store.location.UrlPath` (``str()`` gives the URL)."""
        return self._path

    @property
    def metadata(self) -> dict:
        """Format version, grid geometry, dt, timesteps and the metadata given when writing."""
        out = {k: v for k, v in self._attrs.items() if k not in ("complete", "sequences")}
        return json.loads(json.dumps(out))

    @property
    def encoding(self) -> str:
        """How the store keeps probabilities: ``"logit16x"``, ``"logit16"`` or ``"float32"``.

        See :mod:`perception.store.encoding` for the precision of each.
        """
        return self._meta.encoding

    @property
    def exact_threshold(self) -> float | None:
        """From which probability on ``"logit16x"`` keeps values exactly; None for the others."""
        return self._meta.exact_threshold

    @property
    def classes(self) -> tuple[str, ...]:
        """Names of the object classes of this view's frames, in the store's order.

        ``("pedestrian",)`` for stores written before classes were recorded; one name for a
        single-class store and for a view of :meth:`for_class`.
        """
        return self._meta.classes if self._layer is None else (self._layer,)

    @property
    def object_class(self) -> str | None:
        """The class of this view's frames when each is one :class:`Frame`, else None.

        The store's class for a single-class store, the chosen class for a view of
        :meth:`for_class`; None for a store of several classes (a class axis) viewed whole,
        whose frames are :class:`MultiClassFrame`. ``ds.for_class(ds.object_class)`` is
        ``ds`` again wherever it is not None.
        """
        if self._layer is not None:
            return self._layer
        return None if self._meta.multi_class else self._meta.classes[0]

    @property
    def n_timesteps(self) -> int:
        """Timesteps per frame."""
        return self._meta.n_timesteps

    @property
    def sequences(self) -> list[str]:
        """Sequence name of each frame of this view, in order."""
        names = self._meta.sequences
        return [names[c] for c in self._small["sequence"][self._indices]]

    @property
    def ego_speeds(self) -> np.ndarray:
        """Ego speed of each frame of this view, m/s."""
        return self._small["ego_speed"][self._indices].copy()

    @property
    def indices(self) -> np.ndarray:
        """Positions of this view's frames in the whole store."""
        return self._indices.copy()

    def for_class(self, name) -> Dataset:
        """The view of one class: the same frames, each read as that class's :class:`Frame`.

        Everything written for single-class datasets works on it unchanged (indexing,
        slicing, ``sequences``, ``ego_speeds``, :meth:`verify`, pickling, opening again by
        path in :func:`perception.parallel.map_frames`); only that class's chunks are read.

        Parameters
        ----------
        name : str or perception.ObjectClass
            A class of this view (:attr:`classes`).

        Returns
        -------
        Dataset

        Raises
        ------
        TypeError
            If ``name`` is neither a str nor an ObjectClass.
        ValueError
            Naming ``name`` and the classes of the store, if it holds no such class.
        """

        if isinstance(name, ObjectClass):
            name = name.name
        if not isinstance(name, str):
            raise TypeError(f"name must be a class name (str) or an ObjectClass, got "
                            f"{type(name).__name__}")
        if name not in self.classes:
            raise ValueError(f"name {name!r} is not a class of {ig.where(self._path)}; it "
                             f"holds {list(self.classes)}")
        layer = name if self._meta.multi_class else None
        return Dataset(self._path, self._arrays, self._attrs, self._meta, self._small,
                       self._indices, layer)

    def __len__(self) -> int:
        return len(self._indices)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, key):
        if isinstance(key, slice):
            return self._view(self._indices[key])
        if isinstance(key, numbers.Integral) and not isinstance(key, bool):
            n = len(self)
            i = int(key)
            if not -n <= i < n:
                raise IndexError(f"frame index {i} out of range for a dataset of {n} frames")
            return self._read(int(self._indices[i]))
        if isinstance(key, str | bytes | bool | float | dict | set) or key is None:
            raise TypeError("key must be an integer, a slice or a 1-D sequence of integers, "
                            f"got {type(key).__name__}")
        try:
            idx = np.asarray(key)
        except (TypeError, ValueError):
            idx = None
        if idx is None or idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype,
                                                                           np.integer)):
            raise TypeError("key must be an integer, a slice or a 1-D sequence of integers, "
                            f"got {key!r}")
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"key holds indices outside [-{n}, {n - 1}]")
        return self._view(self._indices[idx.astype(np.int64)])

    def _view(self, indices) -> Dataset:
        return Dataset(self._path, self._arrays, self._attrs, self._meta, self._small,
                       np.asarray(indices, dtype=np.int64), self._layer)

    def _read(self, i: int) -> Frame | MultiClassFrame:
        meta = self._meta
        if not meta.multi_class:
            return self._read_layer(i, None)
        if self._layer is not None:
            return self._read_layer(i, meta.classes.index(self._layer))
        layers = [self._read_layer(i, c) for c in range(len(meta.classes))]
        try:
            return MultiClassFrame(layers)
        except (TypeError, ValueError) as exc:
            raise StoreError(f"{ig.where(self._path)}: frame {i} is invalid ({exc})",
                             path=self._path, frame=i) from exc

    def _read_layer(self, i: int, c: int | None) -> Frame:
        """Frame ``i`` of a single-class store (``c`` None) or its class ``c`` (version 3)."""
        meta, s = self._meta, self._small
        name = meta.classes[0 if c is None else c]
        layer = None if c is None else (c, name)
        arrays = {key: ig.read_frame(self._path, arr, key, i, layer)
                  for key, arr in self._arrays.items() if key in FRAME_ARRAYS}
        of = "" if c is None else f", class {name!r}"
        for key in PROBABILITY_ARRAYS:
            if key not in arrays:
                continue
            if meta.encoding in HYBRID:
                logits, exact = arrays[key], arrays.pop(EXACT_ARRAYS[key])
                arrays[key] = decode((logits, exact), meta.encoding)
                why = consistent(logits, exact, meta.exact_threshold, arrays[key])
                if why is not None:
                    raise StoreError(f"{ig.where(self._path)}: arrays {key!r} and "
                                     f"{EXACT_ARRAYS[key]!r}, frame {i}{of}, disagree: {why} "
                                     "(damaged store)", path=self._path,
                                     array=EXACT_ARRAYS[key], frame=i)
            else:
                arrays[key] = decode(arrays[key], meta.encoding)
            if np.isnan(arrays[key]).any():
                raise StoreError(f"{ig.where(self._path)}: array {key!r}, frame {i}{of}, "
                                 "holds NaN (missing data)", path=self._path, array=key,
                                 frame=i)
        n_t = meta.n_timesteps
        block = i if c is None else i * len(meta.classes) + c
        off = s["gt_offsets"][block * n_t: (block + 1) * n_t + 1]
        rows = [slice(int(off[t]), int(off[t + 1])) for t in range(n_t)]
        boxes = ([s["gt_boxes"][r].copy() for r in rows] if name in meta.box_classes
                 else None)
        poses = s["ego_poses"][i].copy() if meta.has_ego_poses else None
        try:
            return Frame(
                probs=arrays["probs"], gt_occupancy=arrays["gt_occupancy"],
                gt_objects=[s["gt_centres"][r].copy() for r in rows],
                sequence=meta.sequences[int(s["sequence"][i])],
                ego_speed=float(s["ego_speed"][i]),
                centres=arrays.get("centres"),
                gt_radii=[s["gt_radii"][r].copy() for r in rows],
                gt_ids=[s["gt_ids"][r].copy() for r in rows],
                ego_poses=poses, resolution=meta.resolution, origin=meta.origin, dt=meta.dt,
                object_class=name, gt_boxes=boxes,
            )
        except (TypeError, ValueError) as exc:
            raise StoreError(f"{ig.where(self._path)}: frame {i}{of} is invalid ({exc})",
                             path=self._path, frame=i) from exc

    def verify(self) -> int:
        """Read every frame of this view, checking each chunk's presence and checksum.

        A view of :meth:`for_class` reads (and checks) that class's chunks only.

        Returns
        -------
        int
            The number of frames checked.

        Raises
        ------
        StoreError
            At the first damaged frame, naming the array and frame.
        """
        for i in self._indices:
            self._read(int(i))
        return len(self._indices)

    def __repr__(self) -> str:
        classes = "" if self.classes == ("pedestrian",) else f", classes={list(self.classes)}"
        return (f"Dataset({str(self._path)!r}, frames={len(self)}, "
                f"sequences={len(set(self.sequences))}, T={self.n_timesteps}{classes})")


def _reopen(path: str, layer: str | None, indices) -> Dataset:
    """A dataset unpickled: the store opened again by its path, then the same view."""
    ds = open_dataset(path)._view(indices)
    return ds if layer is None else ds.for_class(layer)


def open_dataset(path) -> Dataset:
    """Open a dataset written by :func:`write_dataset` (lazily: frames are read on indexing).

    Every format version is read: 4 (``"logit16x"``: float16 logits plus the exact values of
    the cells at or above a threshold, one class or several), 2 (float16 logits, the
    default) and 1 (float32, as written by earlier releases and with ``encoding="float32"``)
    of one class, and 3, several classes (written from :class:`MultiClassFrame` records)
    with either of these two. To convert a store to the default encoding:
    ``write_dataset(new_path, open_dataset(old_path))``.

    Opening checks the metadata, the layout and checksum codec of every array, that every
    chunk of every array is present, and reads (with checksums) the small index arrays. A
    frame's own chunks are checked when it is read (:meth:`Dataset.verify` reads them all).
    If an overwrite was killed between its two renames, the old store beside the path is
    first put back (see :mod:`perception.store.replace`).

    Parameters
    ----------
    path : str, path-like or URL
        The store's folder, a ``file://`` URL of it, or the URL of a copy on any file system
        fsspec knows (``s3://``, ``gs://``, ``memory://``, ...), read with the same checks;
        see :mod:`perception.store.location`.

    Returns
    -------
    Dataset

    Raises
    ------
    TypeError
        If ``path`` is not a str or path-like.
    ValueError
        If ``path`` is a URL whose protocol fsspec cannot open (unknown, or its package
        missing).
    StoreError
        A ``ValueError``: if ``path`` is not a dataset store, has a format version other than
        1 to 4 (the message says to upgrade the library), was not completely written, has a
        metadata field missing or invalid, or an array missing, of the wrong shape, dtype or
        chunks, with chunks missing or failing their checksum. The message names the store
        and the array or field. (Reading a frame checks its chunks, and that the exact
        values of a version-4 store agree with its logits.)
    """

    path = store_location(path)
    if isinstance(path, Path):  # an object store has no interrupted renames to undo
        recover(path)
    where = ig.where(path)
    if not (path / "zarr.json").is_file():
        raise StoreError(f"{where} is not a Zarr store (no zarr.json)", path=path)
    try:
        root = zarr.open_group(ig.zarr_target(path), mode="r")
        attrs = dict(root.attrs)
    except Exception as exc:
        raise StoreError(f"{where} could not be opened ({type(exc).__name__}: {exc})",
                         path=path) from exc
    ig.check_identity(path, attrs)
    meta = ig.read_meta(path, attrs)
    rows = ig.open_array(path, "gt_centres")
    n_rows = int(rows.shape[0]) if rows.ndim else -1
    arrays, small = {}, {}
    for name, (shape, dtype) in expected_arrays(meta, n_rows).items():
        arr = rows if name == "gt_centres" else ig.open_array(path, name)
        ig.check_layout(path, arr, name, shape, dtype)
        ig.check_chunks_present(path, arr, name)
        arrays[name] = arr
        if name in INDEX_ARRAYS:
            small[name] = ig.read_whole(path, arr, name)
    _check_index(path, meta, small)
    return Dataset(path, arrays, attrs, meta, small, np.arange(meta.n_frames, dtype=np.int64))


def _check_index(path: Path, meta: ig.StoreMeta, small: dict) -> None:
    where = ig.where(path)
    off = small["gt_offsets"]
    m = len(small["gt_centres"])
    if off[0] != 0 or off[-1] != m or np.any(np.diff(off) < 0):
        raise StoreError(f"{where}: array 'gt_offsets' is inconsistent with the {m} "
                         "ground-truth rows", path=path, array="gt_offsets")
    codes = small["sequence"]
    if codes.min() < 0 or codes.max() >= len(meta.sequences):
        raise StoreError(f"{where}: array 'sequence' holds codes outside the "
                         f"{len(meta.sequences)} sequence names", path=path, array="sequence")
    n_classes = len(meta.classes)
    if meta.multi_class:
        # Each row's class is the class of its block (frame, class, timestep) of the offsets.
        blocks = np.arange(len(off) - 1)
        want = np.repeat((blocks // meta.n_timesteps) % n_classes, np.diff(off))
        if not np.array_equal(small["gt_class"], want):
            raise StoreError(f"{where}: array 'gt_class' disagrees with the classes of the "
                             "rows given by 'gt_offsets'", path=path, array="gt_class")
        classes = want
    else:
        classes = np.zeros(m, dtype=np.int64)
    if meta.box_classes:
        # Rows of classes without boxes (discs) are NaN; the boxes themselves are checked
        # (finite, positive sizes) when their frame is read.
        disc = ~np.isin(classes, [meta.classes.index(c) for c in meta.box_classes])
        if not np.isnan(small["gt_boxes"][disc]).all():
            raise StoreError(f"{where}: array 'gt_boxes' holds values for objects of classes "
                             f"without boxes (rows must be NaN outside {list(meta.box_classes)})",
                             path=path, array="gt_boxes")
