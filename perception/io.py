"""Logged datasets: BEV probabilities with ground truth, one Zarr store chunked by frame.

The public face of :mod:`perception.store`; every name is importable from here:

- :class:`Frame`: one logged frame of one object class, :class:`MultiClassFrame` one with
  several (``perception.store.frame``);
- :func:`write_dataset`, :func:`write_model_outputs`: write a store, atomically and crash-safe
  (``perception.store.writer``, ``.model_outputs``, ``.replace``);
- :func:`open_dataset`, :class:`Dataset`: read one lazily, every array checked
  (``perception.store.reader``, ``.integrity``); ``Dataset.classes`` names its object classes
  and ``Dataset.for_class(name)`` is the view whose frames are one class's :class:`Frame`;
- :func:`split_by_sequence`: parts that never separate a drive (``perception.store.splits``);
- :class:`StoreError` (a ``ValueError``) for damaged stores, :class:`WriteError` (an ``OSError``
  and a ``ValueError``) for output the operating system refused.

Probabilities are kept by default as float16 logits plus the exact float32 value of every cell
at or above a threshold (``encoding="logit16x"``, format version 4, 0.0009 by default: about
2.6× smaller than float32; detections on the raw probabilities are those of float32 storage,
and the background below the threshold has a relative error of p at most ``|logit p| / 2048``,
e.g. 0.2 % down to 3.4e-4), as float16 logits only (``encoding="logit16"``, format version 2:
about 3× smaller), or exactly as float32 (``encoding="float32"``, format version 1, the layout
of earlier releases); every version is read. See :mod:`perception.store.encoding`.

Several object classes: :class:`MultiClassFrame` records give a store of format version 3
(either encoding), with a class axis on the probability, centre and occupancy arrays (one chunk
per frame and class) and the class, centre, radius, id and oriented box (heading, length,
width; NaN for disc classes) of every ground-truth object; reading it gives
:class:`MultiClassFrame` records. Single-class :class:`Frame` records keep versions 1 and 2,
written exactly as before for pedestrians; another class and ground-truth boxes are recorded in
the metadata (``object_classes``, ``box_classes``) and an optional ``gt_boxes`` array.

Stores are written to local folders (a path or a ``file://`` URL) and read from there or, once
copied as they are to object storage, by any fsspec URL (``open_dataset("s3://bucket/d.zarr")``,
``"memory://d.zarr"``) with the same checks: :mod:`perception.store.location`.

The layout on disk is described in :mod:`perception.store.layout`. Every array of a store is
covered by the integrity checks: a missing chunk (which Zarr would read as zeros), a flipped or
truncated one (caught by its CRC-32C checksum) and a missing or invalid metadata field each
raise :class:`StoreError` naming the store, the array or field, and the frame where known.
Writing is atomic: the store is built in a hidden sibling directory and renamed into place only
once complete; a replacement killed between its two renames is undone by the next open or write
of the path, and ``overwrite=True`` replaces only a store of this library.
"""

from perception.store.errors import StoreError, WriteError
from perception.store.frame import Frame, MultiClassFrame
from perception.store.layout import FORMAT_NAME, FORMAT_VERSION, MULTI_CLASS_VERSION
from perception.store.model_outputs import write_model_outputs
from perception.store.reader import Dataset, open_dataset
from perception.store.splits import split_by_sequence
from perception.store.writer import write_dataset

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "MULTI_CLASS_VERSION", "Dataset", "Frame",
           "MultiClassFrame", "StoreError", "WriteError", "open_dataset", "split_by_sequence",
           "write_dataset", "write_model_outputs"]
