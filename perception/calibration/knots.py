"""``np.interp`` on a fixed set of knots, for float32 inputs, without a search per value.

The pixel map is applied to every cell of every grid (200k values a frame), always with the
same knots. ``np.interp`` binary-searches the knots for each value; here the search is replaced
by a table indexed by the high bits of the float32 value: non-negative floats order as their bit
patterns, so the top bits split [0, 1] into buckets, and a bucket that holds no knot (most of
them) fixes the interval of every value in it. A bucket that holds one knot decides by one
comparison with it; values in a bucket of several knots (rare) are searched as before.

The result is then ``slope[j] * (x - xp[j]) + fp[j]`` with the slopes ``np.interp`` itself
computes, so every output equals ``np.interp``'s bit for bit (the tests compare them).
"""

from __future__ import annotations

import numpy as np

#: Low bits of a float32 dropped to form the bucket key: buckets 2**-10 wide relative to
#: their values (130k buckets over [0, 1]).
_SHIFT = 13
#: Keys of [0, 1]: the bit pattern of 1.0 shifted, plus one.
_N_KEYS = (0x3F800000 >> _SHIFT) + 1


class KnotTable:
    """``np.interp(x, xp, fp)`` for float32 ``x`` in [0, 1] with fixed knots.

    Parameters
    ----------
    xp : ndarray of float64, shape (n,)
        Strictly increasing knots, n >= 1.
    fp : ndarray of float64, shape (n,)
        Finite values at the knots.
    """

    def __init__(self, xp: np.ndarray, fp: np.ndarray):
        self.xp, self.fp = xp, fp
        n = xp.size
        # The slopes np.interp computes (arr_interp), one per interval; the pieces beyond the
        # ends are flat (np.interp's default left/right are fp[0] and fp[-1]).
        slopes = (fp[1:] - fp[:-1]) / (xp[1:] - xp[:-1])
        # Indexed by j + 1, j = -1 (left of xp[0]) .. n - 1 (at or right of xp[-1]).
        self._slope = np.concatenate([[0.0], slopes, [0.0]])
        self._x0 = np.concatenate([[xp[0]], xp])
        self._y0 = np.concatenate([[fp[0]], fp])
        # Every bucket's lowest and highest float32 value, and the interval of each.
        keys = np.arange(_N_KEYS, dtype=np.uint32)
        lo = (keys << _SHIFT).view(np.float32).astype(np.float64)
        hi = ((keys << _SHIFT) | ((1 << _SHIFT) - 1)).view(np.float32).astype(np.float64)
        j_lo = np.searchsorted(xp, lo, side="right")  # j + 1 of the bucket's lowest value
        j_hi = np.searchsorted(xp, hi, side="right")
        self._j = j_lo.astype(np.intp)  # intp: take converts any other index type per call
        # One knot inside the bucket: values at or above it take the next interval.
        self._split = np.full(_N_KEYS, np.inf)
        one = j_hi - j_lo == 1
        self._split[one] = xp[j_lo[one]]
        # Several knots inside: searched per value, marked by j + 1 = -1 (j + 1 >= 0 else).
        several = j_hi - j_lo > 1
        self._j[several] = -1
        self._split[several] = np.inf
        self._any_several = bool(several.any())
        self.finite = bool(np.all(np.isfinite(self._slope))) and n >= 2

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """``np.interp(x, xp, fp)`` of float32 ``x`` in [0, 1] (any shape), float64."""
        keys = x.view(np.uint32) >> _SHIFT
        if keys.size and int(keys.max()) >= _N_KEYS:  # -0.0: the sign bit
            return np.interp(x.astype(np.float64), self.xp, self.fp)
        # Few, reused buffers (fresh large arrays cost page faults), one type per operation
        # (mixed float32/float64 operands are cast through a slow buffered loop), and take
        # with intp indices and mode="clip" (the indices are valid: no check, no buffering).
        out = x.astype(np.float64)
        j = keys.astype(np.intp)
        tmp = self._split.take(j, mode="clip")
        self._j.take(j, mode="clip", out=j)
        j += out >= tmp
        if self._any_several and j.min() < 0:
            several = j < 0
            j[several] = np.searchsorted(self.xp, out[several], side="right")
        out -= self._x0.take(j, mode="clip", out=tmp)
        out *= self._slope.take(j, mode="clip", out=tmp)
        out += self._y0.take(j, mode="clip", out=tmp)
        return out
