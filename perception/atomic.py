"""Atomic file writes: a temporary file in the target's folder, flushed to disk, then renamed.

A reader sees the old file or the new one, never a half-written one (docs/design.md §3.6: saved
artefacts are written atomically). The rename is one step of the filesystem, atomic because the
temporary file lies in the same folder: a process killed at any point, even by SIGKILL, leaves the
old file or the new one at the path. A failed write removes its temporary file; one left by a
killed writer (``.NAME.<hex>.tmp`` beside the target) is removed by the next write to that path.
Each writer holds a lock on its own temporary file, so a live writer's file is never taken for a
leftover. An error of the operating system (a folder where the file belongs, a parent that is a
file, a read-only folder) raises :class:`WriteError` naming the path.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

from perception.store.errors import WriteError, write_error
from perception.store.locks import close, lock, open_dir, sync_dir, try_lock

__all__ = ["WriteError", "atomic_write", "atomic_write_bytes", "atomic_write_text",
           "remove_leftovers", "save_figure", "write_json"]

_LEFTOVER = re.compile(r"[0-9a-f]{12}\.tmp")


def _target(path) -> Path:
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"path must be a str or path-like, got {type(path).__name__}")
    path = Path(path)
    if not path.name or path.name in (".", ".."):
        raise ValueError(f"path {str(path)!r} does not name a file")
    return path


def _make_parent(path: Path) -> None:
    parent = path.parent
    if parent.is_dir():
        return
    for above in (parent, *parent.parents):
        if above.exists() and not above.is_dir():
            raise WriteError(20, f"writing the file failed ({str(above)!r} is not a folder)",
                             str(path))
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise write_error(exc, path, "creating the parent folder") from exc


def remove_leftovers(path) -> list[Path]:
    """Remove the temporary files that killed writers of ``path`` left beside it.

    A temporary file whose lock is held belongs to a live writer and is kept.

    Returns
    -------
    list of Path
        The files removed.
    """
    path = Path(path)
    prefix = f".{path.name}."
    removed = []
    try:
        names = os.listdir(path.parent)
    except OSError:
        return removed
    for name in names:
        if not (name.startswith(prefix) and _LEFTOVER.fullmatch(name[len(prefix):])):
            continue
        leftover = path.parent / name
        try:
            fd = os.open(leftover, os.O_RDONLY)
        except OSError:
            continue  # gone already, or not ours to read
        try:
            if try_lock(fd):
                leftover.unlink(missing_ok=True)
                removed.append(leftover)
        finally:
            os.close(fd)
    return removed


def atomic_write(path, write: Callable[[BinaryIO], None]) -> Path:
    """Write a file atomically through ``write``, which gets the open binary temporary file.

    The parent folder is created if needed. If ``write`` raises, the temporary file is removed,
    the target is left as it was, and the error propagates. Temporary files left beside the
    target by killed writers are removed.

    Parameters
    ----------
    path : str or path-like
    write : callable
        Called once with the temporary file, open for binary writing.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    TypeError
        If ``path`` is not a str or path-like, or ``write`` is not callable.
    WriteError
        If the operating system refuses the write (the path is a folder, a parent is a file,
        the folder is read-only, the disk is full, ...); the message names ``path``. Both an
        ``OSError`` and a ``ValueError``.
    """
    path = _target(path)
    if not callable(write):
        raise TypeError(f"write must be callable, got {type(write).__name__}")
    _make_parent(path)
    if path.is_dir():
        raise WriteError(21, "writing the file failed (a folder is in the way)", str(path))
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex[:12]}.tmp"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise write_error(exc, path, "creating the temporary file") from exc
    try:
        lock(fd)  # held until closed, after the rename: marks the file as a live writer's
        remove_leftovers(path)
        with os.fdopen(fd, "wb", closefd=False) as fh:
            write(fh)
            fh.flush()
            os.fsync(fd)
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise write_error(exc, path, "writing the file") from exc
        raise
    finally:
        os.close(fd)
    with contextlib.suppress(OSError):
        dfd = open_dir(path.parent)
        try:
            sync_dir(dfd)  # make the rename itself durable
        finally:
            close(dfd)
    return path


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"data must be bytes, got {type(data).__name__}")
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically, UTF-8 encoded (see :func:`atomic_write`)."""
    if not isinstance(text, str):
        raise TypeError(f"text must be a str, got {type(text).__name__}")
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
    fmt = _target(path).suffix.lstrip(".") or "png"
    return atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, dpi=dpi))
