"""Crash-safe creation and replacement of a store directory, with recovery and clean-up.

A store is written in a hidden sibling ``.NAME.partial-<hex>`` and renamed into place once
complete. Replacing an existing store takes two renames (a directory cannot be renamed over a
non-empty one): the old store to ``.NAME.old-<hex>``, then the new one to the path; the old one
is then renamed to ``.NAME.trash-<hex>`` and deleted. A process killed between the two renames
leaves the path empty with the old store beside it; the next open or write of the path renames
it back (:func:`recover`), so the path holds the old store or the new one, never nothing.

The steps that look at or rename entries run under a lock of the parent folder (held for
milliseconds, never while data is written), and each writer holds a lock of its partial folder
while it lives, so a live writer's folder is never taken for a leftover. The next write to a
path deletes the leftovers of killed writers: partials whose lock is free, old stores that a
finished replacement superseded, and trash.

Only a directory that is a store of this library (its ``zarr.json`` names the format, and it
holds nothing but Zarr metadata and arrays) is ever replaced.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import uuid
from pathlib import Path

from perception.store.errors import WriteError, write_error
from perception.store.layout import FORMAT_NAME
from perception.store.locks import close, locked_dir, open_dir, sync_dir, try_lock

_HIDDEN = re.compile(r"(partial|old|trash)-[0-9a-f]{12}")


def _checkpoint(step: str) -> None:
    """Called after each step of a write; does nothing (kill tests stop a process here)."""


def hidden(path: Path, kind: str) -> Path:
    """A fresh hidden sibling of ``path`` of the given kind (``partial``, ``old``, ``trash``)."""
    return path.parent / f".{path.name}.{kind}-{uuid.uuid4().hex[:12]}"


def siblings(path: Path, kind: str) -> list[Path]:
    """The hidden siblings of ``path`` of one kind that exist now."""
    prefix = f".{path.name}."
    try:
        names = os.listdir(path.parent)
    except OSError:
        return []
    out = []
    for name in names:
        rest = name[len(prefix):] if name.startswith(prefix) else ""
        match = _HIDDEN.fullmatch(rest)
        if match and match.group(1) == kind:
            out.append(path.parent / name)
    return sorted(out)


# ---- recognising our own stores ---------------------------------------------------------------
def not_our_store(path: Path) -> str | None:
    """Why the existing ``path`` is not a store of this library, or None if it is one."""
    if path.is_symlink():
        return "it is a symbolic link"
    if not path.is_dir():
        return "it is not a directory"
    meta = path / "zarr.json"
    try:
        attrs = json.loads(meta.read_text(encoding="utf-8")).get("attributes", {})
    except (OSError, ValueError, AttributeError):
        return "it has no readable zarr.json"
    if not isinstance(attrs, dict) or attrs.get("format") != FORMAT_NAME:
        return f"its zarr.json does not name the format {FORMAT_NAME!r}"
    for entry in path.iterdir():
        if entry.name == "zarr.json":
            continue
        if entry.is_symlink() or not entry.is_dir() or not (entry / "zarr.json").is_file():
            return f"it holds {entry.name!r}, which is not a Zarr array"
        for inner in entry.iterdir():
            if inner.name not in ("zarr.json", "c") or inner.is_symlink():
                return f"it holds {entry.name}/{inner.name!r}, which is not Zarr data"
    return None


def check_replaceable(path: Path) -> None:
    """Raise ``ValueError`` unless the existing ``path`` is a store this library may replace."""
    why = not_our_store(path)
    if why is not None:
        raise ValueError(f"path {str(path)!r} is not a {FORMAT_NAME} store ({why}); "
                         "overwrite replaces only stores written by this library, so it was "
                         "left untouched: remove it yourself or choose another path")


# ---- recovery and clean-up --------------------------------------------------------------------
def _restore(path: Path, dfd: int) -> Path | None:
    """Under the folder lock: if ``path`` is missing, rename the old store beside it back."""
    if path.exists() or path.is_symlink():
        return None
    olds = siblings(path, "old")
    if not olds:
        return None
    # One at most, by the lock protocol; if several, the one renamed last (ctime) was at the
    # path last.
    newest = max(olds, key=lambda p: p.stat().st_ctime_ns)
    os.replace(newest, path)
    sync_dir(dfd)
    _checkpoint("recovered")
    return newest


def recover(path) -> bool:
    """Put back the old store that a replacement killed between its renames left beside ``path``.

    Does nothing (and takes no lock) where ``path`` exists or nothing is beside it.

    Returns
    -------
    bool
        Whether a store was put back.

    Raises
    ------
    WriteError
        If the old store is there but could not be renamed back.
    """
    path = Path(path)
    if path.exists() or path.is_symlink() or not siblings(path, "old"):
        return False
    try:
        with locked_dir(path.parent) as dfd:
            return _restore(path, dfd) is not None
    except OSError as exc:
        raise write_error(exc, path, "putting back the store left by an interrupted "
                          "overwrite") from exc


def _remove_tree(folder: Path) -> None:
    shutil.rmtree(folder, ignore_errors=True)


def _cleanup(path: Path, keep: Path | None = None) -> list[Path]:
    """Under the folder lock: delete the leftovers of killed writers of ``path``.

    ``keep`` is this writer's own trash, deleted after the lock is released.
    """
    removed = []
    for partial in siblings(path, "partial"):
        try:
            fd = open_dir(partial)
        except OSError:
            continue
        try:
            if try_lock(fd):  # free: its writer is dead (never taken without locks)
                _remove_tree(partial)
                removed.append(partial)
        finally:
            close(fd)
    # With the path in place an old store beside it was superseded by a finished replacement.
    olds = siblings(path, "old") if path.exists() else []
    for leftover in olds + siblings(path, "trash"):
        if leftover == keep:
            continue
        _remove_tree(leftover)
        removed.append(leftover)
    return removed


# ---- the write protocol -----------------------------------------------------------------------
class Partial:
    """A hidden folder being written for ``path``, locked while its writer lives."""

    def __init__(self, path: Path, overwrite: bool):
        self.path = path
        self.overwrite = overwrite
        self.folder = hidden(path, "partial")
        self._fd: int | None = None

    def begin(self) -> Path:
        """Recover, clean up, check the target, then create and lock the partial folder."""
        path = self.path
        try:
            with locked_dir(path.parent) as dfd:
                _restore(path, dfd)
                _cleanup(path)
                self._check_target()
                os.mkdir(self.folder)
                self._fd = open_dir(self.folder)
                try_lock(self._fd)  # just made: nobody else can hold it
        except OSError as exc:
            self.abort()
            raise write_error(exc, path, "creating the store") from exc
        _checkpoint("partial-created")
        return self.folder

    def _check_target(self) -> None:
        path = self.path
        if path.exists() or path.is_symlink():
            if not self.overwrite:
                raise ValueError(f"path {str(path)!r} already exists (replace it with "
                                 "overwrite=True, or --overwrite on the command line)")
            check_replaceable(path)

    def commit(self) -> None:
        """Rename the finished partial into place, replacing a store there."""
        path, trash = self.path, None
        try:
            with locked_dir(path.parent) as dfd:
                _restore(path, dfd)
                if path.exists() or path.is_symlink():
                    if not self.overwrite:
                        raise ValueError(f"path {str(path)!r} appeared while writing; not "
                                         "replaced")
                    check_replaceable(path)
                    trash = self._swap(dfd)
                else:
                    os.replace(self.folder, path)
                    sync_dir(dfd)
                    _checkpoint("new-moved")
                _cleanup(path, keep=trash)
        except OSError as exc:
            self.abort()
            raise write_error(exc, path, "moving the finished store into place") from exc
        except BaseException:
            self.abort()
            raise
        self._release()
        if trash is not None:
            _remove_tree(trash)
        _checkpoint("done")

    def _swap(self, dfd: int) -> Path:
        path = self.path
        old = hidden(path, "old")
        os.replace(path, old)
        sync_dir(dfd)
        _checkpoint("old-moved")
        try:
            os.replace(self.folder, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.replace(old, path)  # put the old store back before reporting
            raise
        sync_dir(dfd)
        _checkpoint("new-moved")
        trash = hidden(path, "trash")
        os.replace(old, trash)  # never again a candidate for recovery
        sync_dir(dfd)
        _checkpoint("old-trashed")
        return trash

    def _release(self) -> None:
        close(self._fd)
        self._fd = None

    def abort(self) -> None:
        """Delete the partial folder (if still there) and release its lock."""
        if self.folder.exists() and not self.folder.is_symlink():
            _remove_tree(self.folder)
        self._release()


__all__ = ["Partial", "WriteError", "check_replaceable", "not_our_store", "recover"]
