"""Advisory locks and directory syncs for crash-safe replacement of files and stores.

``flock`` locks belong to an open file and are released by the kernel when the process dies,
even by SIGKILL, so a lock held on a temporary file or folder says that its writer is alive and
a leftover whose lock can be taken is garbage. Where ``fcntl`` is missing (Windows) locking is
skipped: replacement stays atomic for one writer, only the clean-up cannot tell live writers
from dead ones there and leaves every leftover alone.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

try:
    import fcntl
except ImportError:  # pragma: no cover - not on POSIX
    fcntl = None

#: Whether advisory locks (and so the clean-up of leftovers) are available here.
AVAILABLE = fcntl is not None


def lock(fd: int | None) -> None:
    """Take an exclusive lock on the open file ``fd``, waiting for it."""
    if fcntl is not None and fd is not None:
        fcntl.flock(fd, fcntl.LOCK_EX)


def try_lock(fd: int | None) -> bool:
    """Take an exclusive lock on ``fd`` if free; False if another open file holds one."""
    if fcntl is None or fd is None:  # pragma: no cover - not on POSIX
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def open_dir(path) -> int | None:
    """A read-only descriptor of the folder ``path`` (to lock it, or to sync its entries).

    None where folders cannot be opened or locked (Windows).
    """
    if not AVAILABLE:  # pragma: no cover - not on POSIX
        return None
    return os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))


def close(fd: int | None) -> None:
    """Close a descriptor from :func:`open_dir` (releasing its lock)."""
    if fd is not None:
        os.close(fd)


@contextlib.contextmanager
def locked_dir(path) -> Iterator[int | None]:
    """Hold an exclusive lock on the folder ``path``; yields its descriptor.

    Writers hold it only for the short steps that look at or rename entries of the folder
    (recovery, clean-up, the renames of a replacement), never while data is written.
    """
    fd = open_dir(path)
    try:
        lock(fd)
        yield fd
    finally:
        close(fd)  # closing releases the lock


def sync_dir(fd: int | None) -> None:
    """Flush a folder's entries (renames, new names) to disk, where the platform can."""
    if fd is not None:
        with contextlib.suppress(OSError):
            os.fsync(fd)
