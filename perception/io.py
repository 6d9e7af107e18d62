"""Logged datasets: BEV probabilities with ground truth, one Zarr store chunked by frame.

A dataset is a directory holding a Zarr (v3) group::

    probs          (N, T, H, W) float32   segmentation probabilities, chunk = one frame
    centres        (N, T, H, W) float32   optional centre heatmap, chunk = one frame
    gt_occupancy   (N, T, H, W) bool      ground-truth occupancy rasters, chunk = one frame
    gt_offsets     (N * T + 1,) int64     row range of frame i, timestep t in the flat GT arrays:
                                          offsets[i * T + t] : offsets[i * T + t + 1]
    gt_centres     (M, 2) float64         ground-truth object centres, ego metres (frame t = 0)
    gt_radii       (M,) float64           their disc footprint radii, metres
    gt_ids         (M,) int64             their identities, stable across timesteps (-1: unknown)
    ego_speed      (N,) float64           ego speed at t = 0, m/s
    sequence       (N,) int32             index into the ``sequences`` attribute
    ego_poses      (N, T, 3) float64      optional ego (x, y, yaw) per timestep in the t = 0 frame

The group's attributes carry the format name and version, the grid geometry, ``dt``, the list of
sequence names, user metadata (e.g. simulator settings and seed) and a completion flag. Writing is
atomic: the store is built in a hidden sibling directory and renamed into place only once complete,
so an interrupted write never leaves a store that opens.

Reading is lazy: :func:`open_dataset` loads only the small per-frame arrays; ``ds[i]`` reads one
frame's chunks.
"""

from __future__ import annotations

import json
import numbers
import os
import shutil
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception.detection import PEDESTRIAN_RADIUS
from perception.grid import BEVGrid
from perception.validation import finite_array, positive, probability_array

#: Name written into every store, checked on reading.
FORMAT_NAME = "calperun-dataset"
#: Version of the on-disk layout described in this module's docstring.
FORMAT_VERSION = 1

_RESERVED = {"format", "format_version", "complete", "n_frames", "n_timesteps", "grid", "dt",
             "sequences", "has_centres", "has_ego_poses"}
_WRITE_BATCH = 16
# Write every chunk, even one equal to the fill value (an all-False occupancy frame), so that a
# missing chunk file always means a damaged store.
_ARRAY_CONFIG = {"write_empty_chunks": True}


# ------------------------------------------------------------------------------------------------
@dataclass(eq=False)
class Frame:
    """One logged frame: predicted probabilities and the ground truth they are judged against.

    Parameters
    ----------
    probs : array_like of shape (T, H, W)
        Segmentation probabilities for the current frame (t = 0) and T - 1 future timesteps,
        in [0, 1]. Stored as float32.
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
        Centre heatmap (e.g. FIERY's centerness) in [0, 1]. Stored as float32.
    gt_radii : sequence of array_like of shape (n_t,), optional
        Footprint disc radius of each ground-truth object, metres. Default: the pedestrian
        radius of :data:`perception.PEDESTRIAN_RADIUS` for every object.
    gt_ids : sequence of array_like of int, shape (n_t,), optional
        Identity of each ground-truth object, the same for one object at every timestep (and
        across the frames of a sequence). Default: -1 (unknown).
    ego_poses : array_like of shape (T, 3), optional
        Ego (x, y, yaw) at each timestep in the ego frame of t = 0 (row 0 is (0, 0, 0)).
    resolution : float, default=0.5
        Cell side in metres.
    origin : tuple of float, default=(99.5, 99.5)
        Fractional (row, col) of the ego in the grid (see :class:`perception.BEVGrid`).
    dt : float, default=0.5
        Seconds between timesteps.

    Raises
    ------
    ValueError
        If an array has the wrong shape, holds NaN/inf, or probabilities lie outside [0, 1].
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

    def __post_init__(self):
        probs = probability_array(self.probs, "probs", ndim=3)
        if 0 in probs.shape:
            raise ValueError(f"probs must not be empty, got shape {probs.shape}")
        self.probs = probs.astype(np.float32, copy=False)
        shape = self.probs.shape
        occ = np.asarray(self.gt_occupancy)
        if occ.dtype != bool:
            raise ValueError(f"gt_occupancy must be a bool array, got dtype {occ.dtype}")
        if occ.shape != shape:
            raise ValueError(f"gt_occupancy must have shape {shape} like probs, got {occ.shape}")
        self.gt_occupancy = occ
        n_t = shape[0]
        if isinstance(self.gt_objects, np.ndarray) and self.gt_objects.dtype != object:
            objects = list(self.gt_objects) if self.gt_objects.ndim == 3 else None
        else:
            objects = list(self.gt_objects) if isinstance(self.gt_objects, Sequence) else None
        if objects is None or len(objects) != n_t:
            raise ValueError(f"gt_objects must be a list of {n_t} arrays of shape (n, 2), "
                             "one per timestep")
        self.gt_objects = [
            finite_array(o, f"gt_objects[{t}]").reshape(-1, 2) if np.size(o) == 0
            else finite_array(o, f"gt_objects[{t}]", shape=(None, 2))
            for t, o in enumerate(objects)
        ]
        counts = [len(o) for o in self.gt_objects]
        self.gt_radii = _per_timestep(self.gt_radii, "gt_radii", counts, float,
                                      PEDESTRIAN_RADIUS)
        for t, r in enumerate(self.gt_radii):
            if np.any(r <= 0):
                raise ValueError(f"gt_radii[{t}] must be > 0")
        self.gt_ids = _per_timestep(self.gt_ids, "gt_ids", counts, np.int64, -1)
        if not isinstance(self.sequence, str) or not self.sequence:
            raise ValueError(f"sequence must be a non-empty string, got {self.sequence!r}")
        self.ego_speed = positive(self.ego_speed, "ego_speed", allow_zero=True)
        if self.centres is not None:
            centres = probability_array(self.centres, "centres", ndim=3)
            if centres.shape != shape:
                raise ValueError(f"centres must have shape {shape} like probs, "
                                 f"got {centres.shape}")
            self.centres = centres.astype(np.float32, copy=False)
        if self.ego_poses is not None:
            self.ego_poses = finite_array(self.ego_poses, "ego_poses", shape=(n_t, 3))
        self.resolution = positive(self.resolution, "resolution")
        self.origin = tuple(finite_array(self.origin, "origin", shape=(2,)).tolist())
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
        return (f"Frame(sequence={self.sequence!r}, T={t}, H={h}, W={w}, "
                f"ego_speed={self.ego_speed:.2f}, gt objects per timestep={counts})")


def _per_timestep(values, name, counts, dtype, default) -> list[np.ndarray]:
    if values is None:
        return [np.full(n, default, dtype=dtype) for n in counts]
    if not isinstance(values, Sequence | np.ndarray) or len(values) != len(counts):
        raise ValueError(f"{name} must be a list of {len(counts)} arrays, one per timestep")
    out = []
    for t, (v, n) in enumerate(zip(values, counts)):
        if dtype is float:
            arr = finite_array(v, f"{name}[{t}]").reshape(-1)
        else:
            raw = np.asarray(v)
            if raw.size and not np.issubdtype(raw.dtype, np.integer):
                raise ValueError(f"{name}[{t}] must hold integers, got dtype {raw.dtype}")
            arr = raw.astype(np.int64).reshape(-1)
        if arr.shape != (n,):
            raise ValueError(f"{name}[{t}] must have {n} entries like gt_objects[{t}], "
                             f"got {arr.shape[0]}")
        out.append(arr)
    return out


# ------------------------------------------------------------------------------------------------
def _compressor():
    from zarr.codecs import BloscCodec, Crc32cCodec

    # lz4 with byte shuffle: fastest of the lossless options at a similar ratio to zstd. The
    # checksum turns a damaged chunk into a read error instead of garbage numbers.
    return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"), Crc32cCodec()]


def _check_metadata(metadata) -> dict:
    if metadata is None:
        return {}
    if not isinstance(metadata, dict):
        raise ValueError(f"metadata must be a dict, got {type(metadata).__name__}")
    clash = sorted(_RESERVED & set(metadata))
    if clash:
        raise ValueError(f"metadata must not use the reserved keys {clash}")
    try:
        return json.loads(json.dumps(metadata, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"metadata must be JSON-serialisable (no NaN): {exc}") from exc


def write_dataset(path, frames: Iterable[Frame], metadata: dict | None = None, *,
                  overwrite: bool = False, progress: bool = False, total: int | None = None
                  ) -> Path:
    """Write frames to a Zarr store at ``path``, atomically.

    Parameters
    ----------
    path : str or path-like
        Directory of the store to create (conventionally ending in ``.zarr``).
    frames : iterable of Frame
        The frames, consumed once (a generator is fine). All must share timesteps, grid shape,
        geometry, ``dt`` and which optional arrays (``centres``, ``ego_poses``) they carry.
    metadata : dict, optional
        JSON-serialisable extra metadata (e.g. ``{"simulator": settings.to_dict(),
        "seed": 0}``), returned by ``Dataset.metadata``.
    overwrite : bool, default=False
        Replace an existing store at ``path``. Without it an existing path is an error.
    progress : bool, default=False
        Show a progress bar.
    total : int, optional
        Expected number of frames, for the progress bar only.

    Returns
    -------
    pathlib.Path
        The store's path.

    Raises
    ------
    ValueError
        If ``path`` exists (without ``overwrite``), there are no frames, a frame is not a
        :class:`Frame` or does not match the first, or ``metadata`` is not JSON-serialisable.
        Any error while consuming ``frames`` removes the partial store and propagates.
    """
    import zarr
    from tqdm.auto import tqdm

    path = Path(path)
    user_meta = _check_metadata(metadata)
    if path.exists() and not overwrite:
        raise ValueError(f"path {str(path)!r} already exists (replace it with overwrite=True, "
                         "or --overwrite on the command line)")
    if not path.parent.is_dir():
        raise ValueError(f"path {str(path)!r}: parent directory does not exist")
    tmp = path.parent / f".{path.name}.partial-{uuid.uuid4().hex[:12]}"
    bar = tqdm(total=total, desc="writing frames", unit="frame", disable=not progress)
    try:
        root = zarr.open_group(tmp, mode="w-")
        writer = _Writer(root)
        for i, frame in enumerate(frames):
            writer.add(frame, i)
            bar.update(1)
        writer.finish(user_meta)
        _replace(tmp, path, overwrite)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        bar.close()
    return path


def _replace(tmp: Path, path: Path, overwrite: bool) -> None:
    """Rename the finished store into place (a directory rename is atomic on one filesystem)."""
    if path.exists():
        if not overwrite:
            raise ValueError(f"path {str(path)!r} appeared while writing; not replaced")
        old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:12]}"
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, path)


class _Writer:
    """Streams frames into the arrays of an open group in batches of ``_WRITE_BATCH``."""

    def __init__(self, root):
        self.root = root
        self.first: Frame | None = None
        self.n = 0
        self.batch: list[Frame] = []
        self.centres_rows: list[np.ndarray] = []
        self.radii_rows: list[np.ndarray] = []
        self.ids_rows: list[np.ndarray] = []
        self.counts: list[int] = []
        self.speeds: list[float] = []
        self.sequence_codes: list[int] = []
        self.sequence_names: dict[str, int] = {}
        self.poses: list[np.ndarray] = []

    def _create(self, frame: Frame) -> None:
        t, h, w = frame.probs.shape
        kw = dict(shape=(0, t, h, w), chunks=(1, t, h, w), compressors=_compressor(),
                  config=_ARRAY_CONFIG)
        # NaN as fill value: a chunk that never got written reads as NaN and fails validation.
        # Keep the array objects: their write_empty_chunks setting is not stored on disk.
        self.arrays = {
            "probs": self.root.create_array("probs", dtype="float32", fill_value=np.nan, **kw),
            "gt_occupancy": self.root.create_array("gt_occupancy", dtype="bool",
                                                   fill_value=False, **kw),
        }
        if frame.centres is not None:
            self.arrays["centres"] = self.root.create_array("centres", dtype="float32",
                                                            fill_value=np.nan, **kw)

    def add(self, frame: Frame, i: int) -> None:
        if not isinstance(frame, Frame):
            raise ValueError(f"frames[{i}] must be a Frame, got {type(frame).__name__}")
        if self.first is None:
            self.first = frame
            self._create(frame)
        else:
            _check_same_layout(self.first, frame, i)
        self.batch.append(frame)
        for t in range(frame.n_timesteps):
            self.centres_rows.append(frame.gt_objects[t])
            self.radii_rows.append(frame.gt_radii[t])
            self.ids_rows.append(frame.gt_ids[t])
            self.counts.append(len(frame.gt_objects[t]))
        self.speeds.append(frame.ego_speed)
        code = self.sequence_names.setdefault(frame.sequence, len(self.sequence_names))
        self.sequence_codes.append(code)
        if frame.ego_poses is not None:
            self.poses.append(frame.ego_poses)
        if len(self.batch) >= _WRITE_BATCH:
            self._flush()

    def _flush(self) -> None:
        if not self.batch:
            return
        a, b = self.n, self.n + len(self.batch)
        for name, arr in self.arrays.items():
            arr.resize((b, *arr.shape[1:]))
            arr[a:b] = np.stack([getattr(f, name) for f in self.batch])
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
            "ego_speed": np.asarray(self.speeds, dtype=np.float64),
            "sequence": np.asarray(self.sequence_codes, dtype=np.int32),
        }
        if first.ego_poses is not None:
            small["ego_poses"] = np.stack(self.poses)
        for name, data in small.items():
            chunks = (max(min(len(data), 1 << 16), 1), *data.shape[1:])
            arr = self.root.create_array(name, shape=data.shape, chunks=chunks,
                                         dtype=data.dtype, compressors=_compressor(),
                                         config=_ARRAY_CONFIG)
            if data.size:
                arr[...] = data
        attrs = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "n_frames": n,
            "n_timesteps": first.n_timesteps,
            "grid": {"shape": list(first.shape), "resolution": first.resolution,
                     "origin": list(first.origin)},
            "dt": first.dt,
            "sequences": list(self.sequence_names),
            "has_centres": first.centres is not None,
            "has_ego_poses": first.ego_poses is not None,
            **user_meta,
        }
        self.root.attrs.update(attrs)
        # Written last: only a store whose every array is in place says it is complete.
        self.root.attrs["complete"] = True


def _check_same_layout(first: Frame, frame: Frame, i: int) -> None:
    checks = [
        ("probs shape", first.probs.shape, frame.probs.shape),
        ("resolution", first.resolution, frame.resolution),
        ("origin", first.origin, frame.origin),
        ("dt", first.dt, frame.dt),
        ("centres (present)", first.centres is not None, frame.centres is not None),
        ("ego_poses (present)", first.ego_poses is not None, frame.ego_poses is not None),
    ]
    for what, want, got in checks:
        if want != got:
            raise ValueError(f"frames[{i}] differs from frames[0] in {what}: {got} vs {want}")


# ------------------------------------------------------------------------------------------------
class Dataset:
    """A logged dataset opened with :func:`open_dataset`, or a view of some of its frames.

    ``len(ds)`` counts frames, ``ds[i]`` reads frame i as a :class:`Frame`, ``ds[a:b]`` and
    ``ds[[i, j, ...]]`` return views (nothing is read until a frame is indexed), and iterating
    yields frames in order.
    """

    def __init__(self, path: Path, root, attrs: dict, small: dict, indices: np.ndarray):
        self._path = path
        self._root = root
        self._attrs = attrs
        self._small = small
        self._indices = indices

    @property
    def path(self) -> Path:
        """Where the store lives."""
        return self._path

    @property
    def metadata(self) -> dict:
        """Format version, grid geometry, dt, timesteps and the metadata given when writing."""
        out = {k: v for k, v in self._attrs.items() if k not in ("complete", "sequences")}
        return json.loads(json.dumps(out))

    @property
    def n_timesteps(self) -> int:
        """Timesteps per frame."""
        return int(self._attrs["n_timesteps"])

    @property
    def sequences(self) -> list[str]:
        """Sequence name of each frame of this view, in order."""
        names = self._attrs["sequences"]
        return [names[c] for c in self._small["sequence"][self._indices]]

    @property
    def ego_speeds(self) -> np.ndarray:
        """Ego speed of each frame of this view, m/s."""
        return self._small["ego_speed"][self._indices].copy()

    @property
    def indices(self) -> np.ndarray:
        """Positions of this view's frames in the whole store."""
        return self._indices.copy()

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
        try:
            idx = np.asarray(key)
        except (TypeError, ValueError):
            idx = None
        if idx is None or idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype,
                                                                           np.integer)):
            raise ValueError("key must be an integer, a slice or a 1-D sequence of integers, "
                             f"got {key!r}")
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise ValueError(f"key holds indices outside [-{n}, {n - 1}]")
        return self._view(self._indices[idx.astype(np.int64)])

    def _view(self, indices) -> Dataset:
        return Dataset(self._path, self._root, self._attrs, self._small,
                       np.asarray(indices, dtype=np.int64))

    def _read(self, i: int) -> Frame:
        a = self._attrs
        n_t = int(a["n_timesteps"])
        try:
            probs = self._root["probs"][i]
            occ = self._root["gt_occupancy"][i]
            centres = self._root["centres"][i] if a["has_centres"] else None
        except Exception as exc:  # codec errors of a damaged chunk
            raise ValueError(f"dataset {str(self._path)!r}: frame {i} could not be read "
                             f"({type(exc).__name__}: {exc})") from exc
        if np.isnan(probs).any() or (centres is not None and np.isnan(centres).any()):
            raise ValueError(f"dataset {str(self._path)!r}: frame {i} is missing data "
                             "(truncated store)")
        off = self._small["gt_offsets"][i * n_t: (i + 1) * n_t + 1]
        rows = [slice(int(off[t]), int(off[t + 1])) for t in range(n_t)]
        poses = self._small["ego_poses"][i] if a["has_ego_poses"] else None
        try:
            return self._frame(probs, occ, centres, rows, poses, i)
        except ValueError as exc:
            raise ValueError(f"dataset {str(self._path)!r}: frame {i} is invalid ({exc})") from exc

    def _frame(self, probs, occ, centres, rows, poses, i) -> Frame:
        a, s = self._attrs, self._small
        grid = a["grid"]
        return Frame(
            probs=probs, gt_occupancy=occ,
            gt_objects=[s["gt_centres"][r].copy() for r in rows],
            sequence=a["sequences"][int(s["sequence"][i])],
            ego_speed=float(s["ego_speed"][i]),
            centres=centres,
            gt_radii=[s["gt_radii"][r].copy() for r in rows],
            gt_ids=[s["gt_ids"][r].copy() for r in rows],
            ego_poses=None if poses is None else poses.copy(),
            resolution=grid["resolution"], origin=tuple(grid["origin"]), dt=a["dt"],
        )

    def __repr__(self) -> str:
        return (f"Dataset({str(self._path)!r}, frames={len(self)}, "
                f"sequences={len(set(self.sequences))}, T={self.n_timesteps})")


def open_dataset(path) -> Dataset:
    """Open a dataset written by :func:`write_dataset` (lazily: frames are read on indexing).

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    Dataset

    Raises
    ------
    ValueError
        If ``path`` is not a dataset store, has another format version, was not completely
        written, or has arrays missing, of the wrong shape or with chunks missing.
    """
    import zarr

    path = Path(path)
    where = f"dataset {str(path)!r}"
    if not (path / "zarr.json").is_file():
        raise ValueError(f"{where} is not a Zarr store (no zarr.json)")
    try:
        root = zarr.open_group(path, mode="r")
        attrs = dict(root.attrs)
    except Exception as exc:
        raise ValueError(f"{where} could not be opened ({type(exc).__name__}: {exc})") from exc
    if attrs.get("format") != FORMAT_NAME:
        raise ValueError(f"{where} is not a {FORMAT_NAME} store (format={attrs.get('format')!r})")
    version = attrs.get("format_version")
    if version != FORMAT_VERSION:
        raise ValueError(f"{where} has format version {version!r}; this library reads version "
                         f"{FORMAT_VERSION}")
    if attrs.get("complete") is not True:
        raise ValueError(f"{where} is incomplete (its write did not finish)")
    try:
        n, n_t = int(attrs["n_frames"]), int(attrs["n_timesteps"])
        h, w = (int(v) for v in attrs["grid"]["shape"])
        has_centres, has_poses = bool(attrs["has_centres"]), bool(attrs["has_ego_poses"])
        names = list(attrs["sequences"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{where} has incomplete metadata ({exc!r})") from exc
    expected = {"probs": (n, n_t, h, w), "gt_occupancy": (n, n_t, h, w),
                "gt_offsets": (n * n_t + 1,), "ego_speed": (n,), "sequence": (n,)}
    if has_centres:
        expected["centres"] = (n, n_t, h, w)
    if has_poses:
        expected["ego_poses"] = (n, n_t, 3)
    present = set(root.array_keys())
    for name, shape in expected.items():
        if name not in present:
            raise ValueError(f"{where} lacks the array {name!r}")
        arr = root[name]
        if tuple(arr.shape) != shape:
            raise ValueError(f"{where}: array {name!r} has shape {tuple(arr.shape)}, "
                             f"expected {shape} (truncated store?)")
        if arr.nchunks_initialized != arr.nchunks:
            raise ValueError(f"{where}: array {name!r} has {arr.nchunks_initialized} of "
                             f"{arr.nchunks} chunks (truncated store)")
    small = {}
    try:
        for name in ("gt_offsets", "ego_speed", "sequence", "gt_centres", "gt_radii", "gt_ids"):
            if name not in present:
                raise ValueError(f"{where} lacks the array {name!r}")
            small[name] = root[name][...]
        if has_poses:
            small["ego_poses"] = root["ego_poses"][...]
    except ValueError:
        raise
    except Exception as exc:
        raise ValueError(f"{where}: could not read its index arrays "
                         f"({type(exc).__name__}: {exc})") from exc
    off = small["gt_offsets"]
    m = len(small["gt_centres"])
    if off[0] != 0 or off[-1] != m or np.any(np.diff(off) < 0):
        raise ValueError(f"{where}: gt_offsets are inconsistent with {m} ground-truth rows")
    if small["gt_centres"].shape != (m, 2) or small["gt_radii"].shape != (m,) \
            or small["gt_ids"].shape != (m,):
        raise ValueError(f"{where}: ground-truth arrays have inconsistent lengths")
    codes = small["sequence"]
    if n and (codes.min() < 0 or codes.max() >= len(names)):
        raise ValueError(f"{where}: sequence codes outside the {len(names)} sequence names")
    return Dataset(path, root, attrs, small, np.arange(n, dtype=np.int64))


# ------------------------------------------------------------------------------------------------
def split_by_sequence(dataset, fractions=(0.2, 0.8), seed: int = 0) -> list[np.ndarray]:
    """Split frames into parts of about the given sizes without separating any sequence.

    Sequences are shuffled (with ``seed``) and each is given whole to the part furthest below
    its target number of frames, after every part has received one sequence. So validation and
    test frames never share a drive, as in the method paper's evaluation.

    Parameters
    ----------
    dataset : Dataset or sequence of str
        A dataset (or view) or the sequence name of each frame.
    fractions : sequence of float, default=(0.2, 0.8)
        Target share of frames of each part; positive, summing to 1.
    seed : int, default=0
        Seed of the shuffle.

    Returns
    -------
    list of ndarray of int
        For each part, the sorted positions of its frames in ``dataset`` (use ``dataset[idx]``
        for a view).

    Raises
    ------
    ValueError
        If ``fractions`` are invalid or there are fewer sequences than parts.
    """
    seqs = dataset.sequences if isinstance(dataset, Dataset) else list(dataset)
    frac = finite_array(fractions, "fractions", ndim=1)
    if frac.size < 1 or np.any(frac <= 0) or abs(frac.sum() - 1.0) > 1e-9:
        raise ValueError(f"fractions must be positive and sum to 1, got {frac.tolist()}")
    names, codes = np.unique(np.asarray(seqs, dtype=object).astype(str), return_inverse=True)
    if len(names) < len(frac):
        raise ValueError(f"dataset has {len(names)} sequences, fewer than the {len(frac)} parts "
                         "requested")
    sizes = np.bincount(codes, minlength=len(names))
    order = np.random.default_rng(seed).permutation(len(names))
    target = frac * len(seqs)
    filled = np.zeros(len(frac))
    part_of = np.empty(len(names), dtype=np.int64)
    for rank, s in enumerate(order):
        p = rank if rank < len(frac) else int(np.argmax(target - filled))
        part_of[s] = p
        filled[p] += sizes[s]
    return [np.flatnonzero(part_of[codes] == p) for p in range(len(frac))]


# ------------------------------------------------------------------------------------------------
def _to_numpy(value, name: str) -> np.ndarray:
    """An array from numpy, torch (``.detach().cpu().numpy()``) or anything with ``__array__``."""
    if hasattr(value, "detach") and callable(value.detach):
        value = value.detach()
    if hasattr(value, "cpu") and callable(value.cpu):
        value = value.cpu()
    if hasattr(value, "numpy") and callable(value.numpy):
        value = value.numpy()
    try:
        return np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be array-like, got {type(value).__name__}") from exc


def write_model_outputs(path, probs, gt_occupancy, gt_objects, sequences, ego_speeds,
                        centres=None, *, gt_radii=None, gt_ids=None, ego_poses=None,
                        resolution: float = 0.5, origin=(99.5, 99.5), dt: float = 0.5,
                        metadata: dict | None = None, overwrite: bool = False,
                        progress: bool = False) -> Path:
    """Write the outputs of your own BEV model, with ground truth, as a logged dataset.

    Arrays may be numpy arrays, torch tensors (on any device; they are detached and copied to
    the CPU, torch itself is not needed by this library) or anything with ``__array__``.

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
    centres : array_like like ``probs``, optional
        Centre heatmap.
    gt_radii, gt_ids : sequence of N sequences of T arrays (n,), optional
        Footprint radii and stable identities of the ground-truth objects.
    ego_poses : array_like of shape (N, T, 3), optional
        Ego (x, y, yaw) per timestep in the t = 0 frame.
    resolution, origin : float, tuple
        Grid geometry (see :class:`perception.BEVGrid`).
    dt : float, default=0.5
        Seconds between timesteps.
    metadata : dict, optional
        JSON-serialisable metadata to store (e.g. the model's name and checkpoint).
    overwrite, progress : bool
        As in :func:`write_dataset`.

    Returns
    -------
    pathlib.Path

    Examples
    --------
    >>> import numpy as np
    >>> import tempfile, pathlib
    >>> probs = np.zeros((2, 1, 4, 4), dtype=np.float32)
    >>> occ = np.zeros((2, 1, 4, 4), dtype=bool)
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "mine.zarr"
    >>> _ = write_model_outputs(out, probs, occ, [[np.zeros((0, 2))]] * 2, ["a", "b"],
    ...                         [5.0, 6.0], origin=(1.5, 1.5))
    >>> len(open_dataset(out))
    2
    """
    p = _to_numpy(probs, "probs")
    occ = _to_numpy(gt_occupancy, "gt_occupancy")
    if p.ndim == 3:
        p, occ = p[:, None], occ.reshape(occ.shape[0], 1, *occ.shape[1:])
    if p.ndim != 4:
        raise ValueError(f"probs must have shape (N, T, H, W) or (N, H, W), got {p.shape}")
    n = p.shape[0]
    if occ.shape != p.shape:
        raise ValueError(f"gt_occupancy must have shape {p.shape} like probs, got {occ.shape}")
    c = None
    if centres is not None:
        c = _to_numpy(centres, "centres")
        if c.size != p.size:
            raise ValueError(f"centres must have the shape of probs {p.shape}, got {c.shape}")
        c = c.reshape(p.shape)
    speeds = finite_array(_to_numpy(ego_speeds, "ego_speeds"), "ego_speeds", shape=(n,))
    poses = None
    if ego_poses is not None:
        poses = finite_array(_to_numpy(ego_poses, "ego_poses"), "ego_poses",
                             shape=(n, p.shape[1], 3))
    for name, seq in (("gt_objects", gt_objects), ("sequences", sequences),
                      ("gt_radii", gt_radii), ("gt_ids", gt_ids)):
        if seq is not None and len(seq) != n:
            raise ValueError(f"{name} must have one entry per frame ({n}), got {len(seq)}")

    def per_t(value, i, name):
        if value is None:
            return None
        v = value[i]
        if p.shape[1] == 1 and not isinstance(v, list | tuple):
            v = [v]
        return [_to_numpy(x, f"{name}[{i}]") for x in v]

    def frames():
        for i in range(n):
            yield Frame(probs=p[i], gt_occupancy=occ[i],
                        gt_objects=per_t(gt_objects, i, "gt_objects"),
                        sequence=str(sequences[i]), ego_speed=float(speeds[i]),
                        centres=None if c is None else c[i],
                        gt_radii=per_t(gt_radii, i, "gt_radii"),
                        gt_ids=per_t(gt_ids, i, "gt_ids"),
                        ego_poses=None if poses is None else poses[i],
                        resolution=resolution, origin=origin, dt=dt)

    return write_dataset(path, frames(), metadata, overwrite=overwrite, progress=progress,
                         total=n)
