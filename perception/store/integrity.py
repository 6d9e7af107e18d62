"""Integrity checks of a dataset store: metadata fields, every array's layout, chunks, checksums.

Nothing damaged is read back as numbers: a missing chunk would read as the fill value (zeros)
and is caught by its missing file, a flipped or truncated chunk by its CRC-32C checksum, a
missing or mistyped attribute by its check here. Each failure raises :class:`StoreError` naming
the store, and the array, frame or metadata field.
"""

from __future__ import annotations

import itertools
import math
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from perception.classes import CLASSES
from perception.store.encoding import ENCODINGS, HYBRID, threshold_ok
from perception.store.errors import StoreError
from perception.store.layout import (
    FORMAT_NAME,
    FRAME_ARRAYS,
    HYBRID_VERSION,
    MULTI_CLASS_VERSION,
    READ_VERSIONS,
)
from perception.store.location import UrlPath


def where(path) -> str:
    """How messages name a store."""
    return f"dataset {str(path)!r}"


# ---- metadata -------------------------------------------------------------------------------
@dataclass(frozen=True)
class StoreMeta:
    """The library's attributes of a store, checked."""

    n_frames: int
    n_timesteps: int
    shape: tuple[int, int]
    resolution: float
    origin: tuple[float, float]
    dt: float
    sequences: list[str]
    has_centres: bool
    has_ego_poses: bool
    encoding: str
    version: int = 2
    classes: tuple[str, ...] = ("pedestrian",)
    box_classes: tuple[str, ...] = ()
    #: Whether the frame arrays have a class axis: version 3, and version 4 where its
    #: ``class_axis`` attribute says so.
    class_axis: bool = False
    #: The threshold of exact values of a hybrid encoding (version 4), else None.
    exact_threshold: float | None = None

    @property
    def multi_class(self) -> bool:
        """Whether the store has the class axis (format version 3, or 4 with ``class_axis``)."""
        return self.class_axis


def _field(path, attrs: dict, key: str, check, want: str, inside: dict | None = None,
           prefix: str = ""):
    source = attrs if inside is None else inside
    name = prefix + key
    if key not in source:
        raise StoreError(f"{where(path)}: metadata field {name!r} is missing", path=path,
                         field=name)
    value = source[key]
    if not check(value):
        raise StoreError(f"{where(path)}: metadata field {name!r} must be {want}, got "
                         f"{value!r}", path=path, field=name)
    return value


def _is_int(v, minimum):
    return isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= minimum


def _is_real(v):
    return (isinstance(v, numbers.Real) and not isinstance(v, bool)
            and math.isfinite(float(v)))


def _is_positive(v):
    return _is_real(v) and v > 0


def check_identity(path, attrs: dict) -> None:
    """Raise unless ``attrs`` are of a complete store of this library's format version."""
    fmt = attrs.get("format")
    if fmt != FORMAT_NAME:
        raise StoreError(f"{where(path)} is not a {FORMAT_NAME} store (format={fmt!r})",
                         path=path, field="format")
    version = attrs.get("format_version")
    if not _is_int(version, 1) or version not in READ_VERSIONS:
        known = ", ".join(map(str, READ_VERSIONS[:-1])) + f" and {READ_VERSIONS[-1]}"
        raise StoreError(f"{where(path)} has format version {version!r}; this library reads "
                         f"versions {known}. A newer release of calperun-plan wrote it: "
                         "upgrade to read it (a store that release writes with "
                         "encoding='float32' is version 1, which every release reads)",
                         path=path, field="format_version")
    if attrs.get("complete") is not True:
        raise StoreError(f"{where(path)} is incomplete (its write did not finish: metadata "
                         "field 'complete' is not true)", path=path, field="complete")


def read_meta(path, attrs: dict) -> StoreMeta:
    """Check the library's attributes of a store (after :func:`check_identity`)."""
    n = _field(path, attrs, "n_frames", lambda v: _is_int(v, 1), "an integer >= 1")
    n_t = _field(path, attrs, "n_timesteps", lambda v: _is_int(v, 1), "an integer >= 1")
    grid = _field(path, attrs, "grid", lambda v: isinstance(v, dict), "an object")
    shape = _field(path, attrs, "shape", lambda v: isinstance(v, list) and len(v) == 2
                   and all(_is_int(x, 1) for x in v), "two integers >= 1", grid, "grid.")
    resolution = _field(path, attrs, "resolution", _is_positive, "a positive number", grid,
                        "grid.")
    origin = _field(path, attrs, "origin", lambda v: isinstance(v, list) and len(v) == 2
                    and all(_is_real(x) for x in v), "two finite numbers", grid, "grid.")
    dt = _field(path, attrs, "dt", _is_positive, "a positive number")
    names = _field(path, attrs, "sequences", lambda v: isinstance(v, list) and len(v) >= 1
                   and all(isinstance(s, str) and s for s in v) and len(set(v)) == len(v),
                   "a list of distinct non-empty names")
    has_c = _field(path, attrs, "has_centres", lambda v: isinstance(v, bool), "true or false")
    has_p = _field(path, attrs, "has_ego_poses", lambda v: isinstance(v, bool),
                   "true or false")
    version = attrs["format_version"]
    tau = None
    if version == HYBRID_VERSION:
        multi = _field(path, attrs, "class_axis", lambda v: isinstance(v, bool),
                       "true or false")
    else:
        multi = version == MULTI_CLASS_VERSION
    if version == 1:
        encoding = "float32"  # before the attribute existed (and was free for user metadata)
    else:
        # Version 3 keeps logit16 or float32; versions 1, 2 and 4 are each one encoding.
        allowed = [e for e, v in ENCODINGS.items()
                   if v == version or (version == MULTI_CLASS_VERSION and e not in HYBRID)]
        encoding = _field(path, attrs, "encoding", lambda v: isinstance(v, str)
                          and v in allowed, " or ".join(map(repr, allowed)))
    if encoding in HYBRID:
        tau = float(_field(path, attrs, "exact_threshold", threshold_ok,
                           "a number in (0, 1]"))
    # Versions 3 and 4 name their classes always.
    classes, boxes = _classes(path, attrs, multi, required=version >= MULTI_CLASS_VERSION)
    return StoreMeta(int(n), int(n_t), (int(shape[0]), int(shape[1])), float(resolution),
                     (float(origin[0]), float(origin[1])), float(dt), list(names), has_c, has_p,
                     encoding, int(version), classes, boxes, bool(multi), tau)


def _classes(path, attrs: dict, multi: bool, required: bool
             ) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The ``object_classes`` and ``box_classes`` of a store, checked.

    Versions 3 and 4 (``required``) must have both; versions 1 and 2 have them only where they
    are not pedestrian discs (one class), as the writer leaves them out otherwise. Without a
    class axis (not ``multi``) exactly one class is named.
    """
    def known_names(v, at_least):
        return (isinstance(v, list) and len(v) >= at_least and len(set(map(str, v))) == len(v)
                and all(isinstance(x, str) and x in CLASSES for x in v))

    if required or "object_classes" in attrs:
        want = ("a list of distinct known class names " + ("(at least one)" if multi
                else "(exactly one)") + f", known: {sorted(CLASSES)}")
        classes = _field(path, attrs, "object_classes", lambda v: known_names(v, 1)
                         and (multi or len(v) == 1), want)
    else:
        classes = ["pedestrian"]
    if required or "box_classes" in attrs:
        boxes = _field(path, attrs, "box_classes", lambda v: known_names(v, 0)
                       and set(v) <= set(classes), f"a list of distinct names of {classes}")
    else:
        boxes = []
    return tuple(classes), tuple(boxes)


# ---- arrays ---------------------------------------------------------------------------------
def open_array(path: Path, name: str):
    """Open one array of the store read-only, or raise naming it."""

    if not (path / name / "zarr.json").is_file():
        raise StoreError(f"{where(path)} lacks the array {name!r}", path=path, array=name)
    try:
        return zarr.open_array(zarr_target(path / name), mode="r")
    except Exception as exc:  # unreadable JSON, unknown codec, ...
        raise StoreError(f"{where(path)}: the metadata of array {name!r} could not be read "
                         f"({type(exc).__name__}: {exc})", path=path, array=name) from exc


def zarr_target(path):
    """What zarr opens for a store location: a local Path as it is, a URL as its string."""
    return str(path) if isinstance(path, UrlPath) else path


def chunk_file(path: Path, arr, name: str, coords) -> Path:
    """The file holding the chunk at chunk coordinates ``coords`` of array ``name``."""
    return path / name / arr.metadata.encode_chunk_key(tuple(coords))


def check_layout(path: Path, arr, name: str, shape: tuple, dtype: str) -> None:
    """Raise unless the array has the expected shape, dtype, chunking and checksum codec."""
    got = tuple(arr.shape)
    if got != tuple(shape):
        raise StoreError(f"{where(path)}: array {name!r} has shape {got}, expected "
                         f"{tuple(shape)} (truncated store?)", path=path, array=name)
    if arr.dtype != np.dtype(dtype):
        raise StoreError(f"{where(path)}: array {name!r} has dtype {arr.dtype}, expected "
                         f"{dtype}", path=path, array=name)
    # One frame per chunk (version 3: one frame of one class).
    chunks = (1,) * (len(shape) - 3) + tuple(shape[-3:])
    if name in FRAME_ARRAYS and tuple(arr.chunks) != chunks:
        raise StoreError(f"{where(path)}: array {name!r} has chunks {tuple(arr.chunks)}, "
                         f"expected one frame {chunks}", path=path, array=name)
    if not any(type(c).__name__ == "Crc32cCodec" for c in arr.metadata.codecs):
        raise StoreError(f"{where(path)}: array {name!r} has no checksum codec, so damage "
                         "could not be detected", path=path, array=name)


def _chunk_grid(arr):
    return [range(math.ceil(s / c)) for s, c in zip(arr.shape, arr.chunks)]


def check_chunks_present(path: Path, arr, name: str) -> None:
    """Raise if a chunk file of the array is missing (it would read as the fill value)."""
    grid = itertools.product(*_chunk_grid(arr))
    if isinstance(path, UrlPath):  # one listing instead of a request per chunk
        present = (path / name).files()
        missing = [c for c in grid if arr.metadata.encode_chunk_key(tuple(c)) not in present]
    else:
        missing = [c for c in grid if not chunk_file(path, arr, name, c).is_file()]
    if not missing:
        return
    first = missing[0][0]
    if name in FRAME_ARRAYS:
        frames = sorted({c[0] for c in missing})
        shown = ", ".join(map(str, frames[:10])) + (", ..." if len(frames) > 10 else "")
        raise StoreError(f"{where(path)}: array {name!r} is missing the chunks of "
                         f"{len(frames)} frame(s): {shown} (damaged or truncated store)",
                         path=path, array=name, frame=first)
    rows = arr.chunks[0]
    raise StoreError(f"{where(path)}: array {name!r} is missing {len(missing)} chunk(s), the "
                     f"first holding rows {first * rows}:{(first + 1) * rows} (damaged or "
                     "truncated store)", path=path, array=name)


def read_whole(path: Path, arr, name: str) -> np.ndarray:
    """Read an index array chunk by chunk, naming the rows of a chunk that fails its checksum."""
    n_rows = arr.shape[0]
    step = arr.chunks[0] if arr.chunks and arr.chunks[0] else max(n_rows, 1)
    out = np.empty(arr.shape, dtype=arr.dtype)
    for a in range(0, n_rows, step):
        b = min(a + step, n_rows)
        try:
            out[a:b] = arr[a:b]
        except Exception as exc:  # checksum mismatch, codec error of a damaged chunk
            raise StoreError(f"{where(path)}: array {name!r}, rows {a}:{b}, could not be read "
                             f"({type(exc).__name__}: {exc})", path=path,
                             array=name) from exc
    return out


def read_frame(path: Path, arr, name: str, i: int, layer: tuple[int, str] | None = None
               ) -> np.ndarray:
    """Read frame ``i`` of a frame array: its chunk must exist and pass its checksum.

    ``layer`` is ``(c, class name)`` for the class axis of a version-3 store: the chunk of
    frame ``i``, class ``c`` is read, and messages name the class.
    """
    key = (i,) if layer is None else (i, layer[0])
    of = f"frame {i}" if layer is None else f"frame {i}, class {layer[1]!r},"
    coords = key + (0,) * (arr.ndim - len(key))
    if not chunk_file(path, arr, name, coords).is_file():
        raise StoreError(f"{where(path)}: array {name!r} is missing the chunk of "
                         f"{of.rstrip(',')} (damaged store)", path=path, array=name, frame=i)
    try:
        return arr[key]
    except Exception as exc:  # checksum mismatch, codec error of a damaged chunk
        raise StoreError(f"{where(path)}: array {name!r}, {of} could not be read "
                         f"({type(exc).__name__}: {exc})", path=path, array=name,
                         frame=i) from exc
