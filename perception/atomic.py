"""Atomic file writes: a temporary file in the target's folder, flushed to disk, then renamed.

A reader sees the old file or the new one, never a half-written one, and a failed write leaves
no temporary file behind (DESIGN §3: saved artefacts are written atomically). The rename is
atomic because the temporary file lies in the same folder, on the same filesystem.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def atomic_write(path, write: Callable[[BinaryIO], None]) -> Path:
    """Write a file atomically through ``write``, which gets the open binary temporary file.

    The parent folder is created if needed. If ``write`` raises, the temporary file is removed,
    the target is left as it was, and the error propagates.

    Parameters
    ----------
    path : str or Path
    write : callable
        Called once with the temporary file, open for binary writing.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically, UTF-8 encoded."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path, obj, *, indent: int = 2, allow_nan: bool = False) -> Path:
    """Write ``obj`` as JSON (UTF-8, newline-terminated) atomically.

    Parameters
    ----------
    path : str or Path
    obj : JSON-serialisable object
    indent : int, default=2
    allow_nan : bool, default=False
        Whether NaN and infinities may be written as the non-standard literals ``NaN`` and
        ``Infinity`` (Python's ``json`` reads them back); by default they raise ``ValueError``,
        so the file stays strict JSON.
    """
    text = json.dumps(obj, indent=indent, allow_nan=allow_nan) + "\n"
    return atomic_write_text(path, text)


def save_figure(fig, path, *, dpi: int = 130) -> Path:
    """Save a matplotlib figure atomically; the format follows the suffix (``.png`` if none)."""
    fmt = Path(path).suffix.lstrip(".") or "png"
    return atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, dpi=dpi))
