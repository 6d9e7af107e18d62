"""The errors of stored output: damage read back, and output the operating system refused."""

from __future__ import annotations


class StoreError(ValueError):
    """A dataset store is damaged, incomplete or not a store of this library.

    A ``ValueError``, so code that catches bad input catches it too. The message names the
    store's path, and the array, frame or metadata field where they are known; the same are
    kept as attributes (``None`` where not known).

    Attributes
    ----------
    path : str
        The store.
    array : str or None
        The array whose data or metadata is damaged.
    frame : int or None
        The frame (position in the whole store) whose data is damaged.
    field : str or None
        The metadata attribute that is missing or invalid.
    """

    def __init__(self, message: str, *, path, array: str | None = None,
                 frame: int | None = None, field: str | None = None):
        super().__init__(message)
        self.path = str(path)
        self.array = array
        self.frame = frame
        self.field = field


class WriteError(OSError, ValueError):
    """Writing a store or file failed in the operating system (not a folder, read-only, ...).

    Both an ``OSError`` (with the original ``errno`` and the target ``filename``) and a
    ``ValueError``, so a command line that reports bad input as a message reports it too. The
    message names the path that was to be written and what was being done.
    """


def write_error(exc: OSError, path, doing: str) -> WriteError:
    """A :class:`WriteError` for ``exc``, raised while ``doing`` something to ``path``."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    err = WriteError(exc.errno, f"{doing} failed ({reason})")
    err.filename = str(path)  # shown by str(err): "[Errno 13] ... failed (...): 'path'"
    return err
