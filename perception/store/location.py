"""Where a store lives: a local folder (a path or a ``file://`` URL), or an fsspec URL to read.

Stores are written to local folders only: the crash-safe replacement of
:mod:`perception.store.replace` needs renames and locks that object stores lack. A finished
store is a plain folder of files, so it can be copied as it is to object storage (``aws s3 sync
data.zarr s3://bucket/data.zarr``, ``fsspec``'s ``put(..., recursive=True)``) and opened there
by URL, e.g. ``open_dataset("s3://bucket/data.zarr")`` or ``"memory://data.zarr"``: any
protocol fsspec knows (``s3://`` needs ``s3fs``, ``gs://`` ``gcsfs``), read through zarr's
fsspec store, with every integrity check of a local store (chunk presence by one listing per
array, checksums, metadata). fsspec is imported only for such URLs.
"""

from __future__ import annotations

import os
from pathlib import Path
from urllib.parse import unquote, urlsplit


class UrlPath:
    """A file or folder of a store opened by URL: joins with ``/`` and tests like a Path.

    ``str()`` gives the URL, which zarr opens through its fsspec store.
    """

    def __init__(self, fs, url: str, key: str):
        self.fs = fs
        self.url = url.rstrip("/")
        self.key = key.rstrip("/")

    def __truediv__(self, part: str) -> UrlPath:
        return UrlPath(self.fs, f"{self.url}/{part}", f"{self.key}/{part}")

    @property
    def name(self) -> str:
        """The last part of the URL, like ``Path.name``."""
        return self.url.rsplit("/", 1)[-1]

    def is_file(self) -> bool:
        """Whether the URL names an existing file."""
        try:
            return bool(self.fs.isfile(self.key))
        except OSError:
            return False

    def files(self) -> set[str]:
        """Keys of every file under this folder, relative to it (one listing)."""
        try:
            found = self.fs.find(self.key)
        except (OSError, FileNotFoundError):
            return set()
        prefix = self.key.lstrip("/") + "/"
        return {f.lstrip("/")[len(prefix):] for f in found
                if f.lstrip("/").startswith(prefix)}

    def __str__(self) -> str:
        return self.url

    def __repr__(self) -> str:
        return f"UrlPath({self.url!r})"

    def __eq__(self, other) -> bool:
        return isinstance(other, UrlPath) and other.url == self.url

    def __hash__(self) -> int:
        return hash(self.url)


def _scheme(text: str) -> str | None:
    """The URL scheme of ``text`` (``"s3"`` of ``"s3://b/k"``), or None for a plain path."""
    head, sep, _ = text.partition("://")
    if sep and head and head.replace("+", "").replace("-", "").replace(".", "").isalnum() \
            and len(head) > 1:  # "C://x" stays a Windows path
        return head.lower()
    return None


def _local(path, name: str) -> Path | None:
    """``path`` as a local Path (``file://`` URLs too), or None if it is another URL."""
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"{name} must be a str or path-like, got {type(path).__name__}")
    if isinstance(path, str):
        scheme = _scheme(path)
        if scheme == "file":
            parts = urlsplit(path)
            if parts.netloc not in ("", "localhost"):
                raise ValueError(f"{name} {path!r}: a file:// URL must name a local path "
                                 "(file:///folder/data.zarr)")
            path = unquote(parts.path)
        elif scheme is not None:
            return None
    path = Path(path)
    if not path.name or path.name in (".", ".."):
        raise ValueError(f"{name} {str(path)!r} does not name a store directory")
    return path


def local_path(path, name: str = "path") -> Path:
    """A store path to write: a str, path-like or ``file://`` URL, as a local Path.

    Raises
    ------
    TypeError
        If ``path`` is not a str or path-like.
    ValueError
        If it is another URL (stores are written locally, then copied), or names no folder.
    """
    local = _local(path, name)
    if local is None:
        raise ValueError(f"{name} {path!r}: stores are written to local folders (a path or a "
                         "file:// URL); write it locally and copy the folder to object "
                         "storage, then open it there by URL")
    return local


def store_location(path, name: str = "path") -> Path | UrlPath:
    """A store to read: a local Path, or a :class:`UrlPath` for an fsspec URL.

    Raises
    ------
    TypeError
        If ``path`` is not a str or path-like.
    ValueError
        If the URL's protocol is unknown to fsspec or needs a package that is missing, or
        fsspec itself is missing.
    """
    if isinstance(path, UrlPath):
        return path
    local = _local(path, name)
    if local is not None:
        return local
    try:
        import fsspec
    except ImportError as exc:  # pragma: no cover - fsspec comes with zarr's remote extra
        raise ValueError(f"{name} {path!r}: opening a store by URL needs fsspec (pip install "
                         "fsspec, and s3fs or gcsfs for s3:// or gs://)") from exc
    try:
        fs, key = fsspec.core.url_to_fs(path)
    except (ImportError, ValueError) as exc:
        raise ValueError(f"{name} {path!r}: its protocol cannot be opened ({exc})") from exc
    return UrlPath(fs, path, key)
