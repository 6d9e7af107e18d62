"""A small bounded cache for objects that are expensive to build and reused across frames.

The optimisers keep compiled programs (cvxpy, casadi) and swept corridors between calls; each
keeps at most a fixed number of entries and drops the least recently used one.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable


class BoundedCache:
    """Least-recently-used cache of at most ``maxsize`` entries.

    Parameters
    ----------
    maxsize : int
        Largest number of entries kept.
    """

    def __init__(self, maxsize: int):
        if isinstance(maxsize, bool) or not isinstance(maxsize, int) or maxsize < 1:
            raise ValueError(f"maxsize must be a positive integer, got {maxsize!r}")
        self.maxsize = maxsize
        self._items: OrderedDict = OrderedDict()

    def get(self, key: Hashable, build: Callable[[], object]):
        """The entry for ``key``, built by ``build()`` (and stored) when missing."""
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        value = build()
        self._items[key] = value
        if len(self._items) > self.maxsize:
            self._items.popitem(last=False)
        return value

    def clear(self) -> None:
        """Drop every entry."""
        self._items.clear()

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key) -> bool:
        return key in self._items
