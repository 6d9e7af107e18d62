"""The on-disk layout of a dataset store: format name and versions, arrays, codecs, attributes.

A dataset is a directory holding a Zarr (v3) group. A store of one object class (written from
:class:`~perception.store.frame.Frame` records) has the arrays::

    probs          (N, T, H, W) float16   segmentation probabilities as logits, chunk = one frame
    centres        (N, T, H, W) float16   optional centre heatmap as logits, chunk = one frame
    gt_occupancy   (N, T, H, W) bool      ground-truth occupancy rasters, chunk = one frame
    gt_offsets     (N * T + 1,) int64     row range of frame i, timestep t in the flat GT arrays:
                                          offsets[i * T + t] : offsets[i * T + t + 1]
    gt_centres     (M, 2) float64         ground-truth object centres, ego metres (frame t = 0)
    gt_radii       (M,) float64           their disc footprint radii, metres
    gt_ids         (M,) int64             their identities, stable across timesteps (-1: unknown)
    gt_boxes       (M, 3) float64         optional oriented boxes (heading rad, length m, width m)
    ego_speed      (N,) float64           ego speed at t = 0, m/s
    sequence       (N,) int32             index into the ``sequences`` attribute
    ego_poses      (N, T, 3) float64      optional ego (x, y, yaw) per timestep in the t = 0 frame

This is format version 2 (which the default encoding, ``"logit16x"``, extends to version 4,
below), with the group attribute ``encoding = "logit16"``: probabilities are
kept as float16 logits, every array is compressed with zstd after a byte shuffle (see
:mod:`perception.store.encoding` for the precision kept). Format version 1, written with
``encoding="float32"`` and by earlier releases, has the same arrays with ``probs`` and
``centres`` as float32 probabilities, lz4 instead of zstd, and no ``encoding`` attribute; both
versions are read. Their class is pedestrian unless the attribute ``object_classes`` names
another (one name), and their objects carry boxes where ``box_classes`` names the class (then
``gt_boxes`` is present). Both attributes are written only where they differ from pedestrian
discs, so a pedestrian store is the same, file for file, as earlier releases wrote it.

A store of several classes (written from :class:`~perception.store.frame.MultiClassFrame`
records) is **format version 3**: the same arrays with a class axis C after the frame axis, in
the order of the ``object_classes`` attribute, one chunk per frame and class (so a view of one
class reads only that class's chunks)::

    probs, centres (N, C, T, H, W)        as above, chunk (1, 1, T, H, W)
    gt_occupancy   (N, C, T, H, W) bool   chunk (1, 1, T, H, W)
    gt_offsets     (N * C * T + 1,)       rows of frame i, class c, timestep t:
                                          offsets[(i * C + c) * T + t] : ... + 1]
    gt_class       (M,) int32             class of each ground-truth row (index into
                                          ``object_classes``), checked against the offsets
    gt_boxes       (M, 3) float64         present when ``box_classes`` is not empty; rows of
                                          the classes not in it (discs) are NaN

and ``gt_centres``, ``gt_radii``, ``gt_ids``, ``ego_speed``, ``sequence``, ``ego_poses`` as in
version 2. Its ``encoding`` attribute is ``"logit16"`` (zstd) or ``"float32"`` (lz4), always
written; ``object_classes`` (at least one distinct known class name) and ``box_classes`` (a
subset) are always written. Every layer of a version-3 store carries centres, or none does;
the same for boxes per class.

A store written with the ``"logit16x"`` encoding is **format version 4**, with
or without the class axis, as its attribute ``class_axis`` (true or false, always written)
says: the arrays of version 2 (``class_axis`` false) or of version 3 (true), plus, beside
each probability array, the exact float32 values of its cells at or above the attribute
``exact_threshold`` (zero elsewhere; see :mod:`perception.store.encoding`)::

    probs_exact    (N, T, H, W) float32   (N, C, T, H, W) with the class axis; chunk as probs
    centres_exact  (N, T, H, W) float32   present with centres

zstd after a byte shuffle like every array of the version. ``encoding``, ``exact_threshold``,
``class_axis``, ``object_classes`` and ``box_classes`` are always written. A release that
reads only versions 1 to 3 refuses a version-4 store with a message saying to upgrade; write
it with ``encoding="logit16"`` or ``"float32"`` for such a release.

Every chunk of every array is written (also one equal to the fill value) and carries a CRC-32C
checksum, so a missing chunk file and a damaged one are both detectable. The group's attributes
carry the format name and version (written first, so even a partial store is recognisable), the
grid geometry, ``dt``, the sequence names, user metadata and, written last, ``complete``.
"""

from __future__ import annotations

from zarr.codecs import BloscCodec, Crc32cCodec

from perception.store.encoding import (
    DEFAULT_ENCODING,
    DISK_DTYPE,
    ENCODINGS,
    EXACT,
    EXACT_DTYPE,
    HYBRID,
)

#: Name written into every store, checked on reading.
FORMAT_NAME = "calperun-dataset"
#: Version of the on-disk layout of a single-class store written by default.
FORMAT_VERSION = ENCODINGS[DEFAULT_ENCODING]
#: Version of the layout of a store of several classes (written from MultiClassFrame).
MULTI_CLASS_VERSION = 3
#: Version of the layout of a store written with exact values (``"logit16x"``), either layout.
HYBRID_VERSION = 4
#: The versions this library reads (1: float32 probabilities, as written by earlier releases).
READ_VERSIONS = (1, 2, 3, 4)

#: Attributes of the library; user metadata must not use these keys.
RESERVED = frozenset({"format", "format_version", "complete", "n_frames", "n_timesteps", "grid",
                      "dt", "sequences", "has_centres", "has_ego_poses", "encoding",
                      "object_classes", "box_classes", "exact_threshold", "class_axis"})

#: Arrays chunked by frame: shape (N, T, H, W), chunk (1, T, H, W) (version 3: a class axis
#: after N, chunk (1, 1, T, H, W)). name -> dtype (that of the probability arrays depends on
#: the encoding: :data:`perception.store.encoding.DISK_DTYPE`).
FRAME_ARRAYS = {"probs": "float32", "gt_occupancy": "bool", "centres": "float32",
                "probs_exact": EXACT_DTYPE, "centres_exact": EXACT_DTYPE}
#: The frame arrays holding probabilities, encoded as the store's ``encoding`` says.
PROBABILITY_ARRAYS = ("probs", "centres")
#: The arrays of exact values of a version-4 store, per probability array.
EXACT_ARRAYS = {name: name + EXACT for name in PROBABILITY_ARRAYS}
#: Arrays read whole when a store is opened. name -> dtype.
INDEX_ARRAYS = {"gt_offsets": "int64", "gt_centres": "float64", "gt_radii": "float64",
                "gt_ids": "int64", "gt_boxes": "float64", "gt_class": "int32",
                "ego_speed": "float64", "sequence": "int32", "ego_poses": "float64"}

#: Frames written per batch (one resize and one write per array per batch).
WRITE_BATCH = 16
#: Write every chunk, even one equal to the fill value (an all-False occupancy frame), so that a
#: missing chunk file always means a damaged store.
ARRAY_CONFIG = {"write_empty_chunks": True}


def compressors(encoding: str = "logit16"):
    """The codecs of every array: zstd (logit16, logit16x) or lz4 (float32) with byte shuffle,
    then CRC."""
    # Version 2: zstd level 5 is about 20 % smaller than lz4 on float16 logits (and 3x on the
    # occupancy rasters) and still decodes a 200x200x5 frame in about a millisecond. Version 1
    # keeps its lz4 so that what it writes is what earlier releases wrote. The checksum turns
    # a damaged chunk into a read error instead of garbage numbers.
    cname = "lz4" if encoding == "float32" else "zstd"
    return [BloscCodec(cname=cname, clevel=5, shuffle="shuffle"), Crc32cCodec()]


def frame_chunks(meta) -> tuple[int, ...]:
    """The chunk shape of the frame arrays: one frame (version 3: one frame of one class)."""
    t, (h, w) = meta.n_timesteps, meta.shape
    return (1, 1, t, h, w) if meta.multi_class else (1, t, h, w)


def expected_arrays(meta, n_rows: int) -> dict[str, tuple[tuple[int, ...], str]]:
    """The arrays a store with metadata ``meta`` must hold: name -> (shape, dtype).

    ``n_rows`` is M, the number of ground-truth rows (the length of ``gt_centres``).
    """
    n, t, (h, w) = meta.n_frames, meta.n_timesteps, meta.shape
    c = len(meta.classes) if meta.multi_class else 1
    frame = (n, c, t, h, w) if meta.multi_class else (n, t, h, w)
    shapes = {"probs": frame, "gt_occupancy": frame, "centres": frame,
              "probs_exact": frame, "centres_exact": frame,
              "gt_offsets": (n * c * t + 1,), "gt_centres": (n_rows, 2), "gt_radii": (n_rows,),
              "gt_ids": (n_rows,), "gt_boxes": (n_rows, 3), "gt_class": (n_rows,),
              "ego_speed": (n,), "sequence": (n,), "ego_poses": (n, t, 3)}
    hybrid = meta.encoding in HYBRID
    present = {"centres": meta.has_centres, "ego_poses": meta.has_ego_poses,
               "probs_exact": hybrid, "centres_exact": hybrid and meta.has_centres,
               "gt_boxes": bool(meta.box_classes), "gt_class": meta.multi_class}
    dtypes = {**FRAME_ARRAYS, **INDEX_ARRAYS}
    for name in PROBABILITY_ARRAYS:
        dtypes[name] = DISK_DTYPE[meta.encoding]
    return {name: (shape, dtypes[name]) for name, shape in shapes.items()
            if present.get(name, True)}
