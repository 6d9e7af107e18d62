"""Reading and writing calibration documents: versioned JSON files, checked on both ends.

Shared by :class:`~perception.calibration.PerceptionCalibrator` and
:class:`~perception.calibration.MultiClassCalibrator`: a document is written atomically
(temporary file + rename) after the writer has checked it would load it back, and a path that
is a folder, a special file (a device, a FIFO: a read could block), or lies under a regular
file is refused by name.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import shapely
from shapely.geometry import shape

from perception.atomic import write_json
from perception.regions import as_region


def as_path(path) -> Path:
    """``path`` as a Path (TypeError naming ``path`` for anything but a str or PathLike)."""
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    return Path(path)


def check_target(path: Path) -> None:
    """Refuse to write over a folder or a special file, or under a regular file."""
    if path.is_dir():
        raise ValueError(f"path {str(path)!r} is a folder, not a file")
    if path.exists() and not path.is_file():
        raise ValueError(f"path {str(path)!r} is a special file (device, FIFO or socket); "
                         "refusing to replace it")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"path {str(path)!r} lies under {str(parent)!r}, "
                                 "which is not a folder")
            break


def write_document(path, state: dict) -> Path:
    """Write ``state`` as JSON at ``path``, atomically; ValueError naming the path on failure.

    Raises
    ------
    TypeError
        When ``path`` is not a str or PathLike.
    ValueError
        Naming ``path`` when it is a folder, a special file, lies under a regular file, or
        cannot be written (the ``OSError`` chained as the cause).
    """
    path = as_path(path)
    check_target(path)
    try:
        return write_json(path, state, indent=1)
    except OSError as exc:
        raise ValueError(f"cannot write the calibration to path {str(path)!r}: "
                         f"{exc.strerror or exc}") from exc


def read_document(path):
    """The JSON document at ``path`` (any JSON value; the caller checks its content).

    Raises
    ------
    TypeError
        When ``path`` is not a str or PathLike.
    ValueError
        Naming ``path`` when it does not exist, is not a regular file, cannot be read, is not
        UTF-8, not JSON, or nested too deeply.
    """
    path = as_path(path)
    try:
        if not path.exists():
            raise ValueError(f"path {str(path)!r} does not exist")
        if not path.is_file():  # never open a FIFO or a device: a read could block
            raise ValueError(f"path {str(path)!r} is not a regular file")
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read the calibration at path {str(path)!r}: "
                         f"{exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ValueError(f"path {str(path)!r} is not UTF-8 text: {exc}") from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"path {str(path)!r} is not valid JSON: {exc}") from exc
    except RecursionError as exc:
        raise ValueError(f"path {str(path)!r} is nested too deeply to be a "
                         "calibration") from exc


def geometry(value, name: str):
    """A region read back from GeoJSON, checked as :func:`perception.regions.as_region` does."""
    try:
        geom = shape(value)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError,
            shapely.errors.GeometryTypeError, shapely.errors.ShapelyError) as exc:
        raise ValueError(f"{name} is not a GeoJSON polygon: {exc!r}") from exc
    return as_region(geom, name)
