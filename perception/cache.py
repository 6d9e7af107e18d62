"""A small bounded cache for objects that are expensive to build and reused across calls.

Both packages keep such objects: the box sums of a vehicle query (``perception.boxes``), the
optimisers' compiled programs and swept corridors (``calperun_plan``). Each cache keeps at most
a fixed number of entries and drops the least recently used one.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable


class BoundedCache:
    """Least-recently-used cache of at most ``maxsize`` entries, safe to share between threads.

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
        self._lock = threading.Lock()

    def get(self, key: Hashable, build: Callable[[], object]):
        """The entry for ``key``, built by ``build()`` (and stored) when missing.

        ``build`` runs outside the lock; when two threads build the same key at once, the
        first stored value is kept and returned to both.
        """
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        value = build()
        with self._lock:
            value = self._items.setdefault(key, value)
            self._items.move_to_end(key)
            while len(self._items) > self.maxsize:
                self._items.popitem(last=False)
        return value

    def clear(self) -> None:
        """Drop every entry."""
        with self._lock:
            self._items.clear()

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key) -> bool:
        return key in self._items
