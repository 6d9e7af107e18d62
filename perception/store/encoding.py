"""How a store keeps probabilities on disk: float16 logits (the default) or float32.

Two encodings of the probability arrays (``probs`` and ``centres``) exist:

``"logit16"`` (the default, format version 2)
    Each probability ``p`` is stored as the float16 nearest to ``logit(p) = log(p / (1 - p))``
    (computed in float64) and read back as ``sigmoid`` of it, rounded to float32. Compressed
    with zstd after a byte shuffle, a store is about 3× smaller than with float32.

    Precision: float16 keeps 11 significant bits of the logit ``x``, so ``|x̂ - x| <=
    2**-11 * |x|``, and since ``dp / p = (1 - p) dx`` and ``d(1 - p) / (1 - p) = -p dx``,
    **the relative error of p and of 1 - p is at most about** ``|logit p| / 2048`` (plus the
    float32 rounding of the value read back: 2**-23 relative for p, 3e-8 absolute for 1 - p,
    whose float32 spacing that is). That is at most 0.1 % for p in [0.018, 0.982], 0.2 %
    down to 3.4e-4 (and up to 1 - 3.4e-4), 0.4 % down to 1.2e-7, 0.8 % down to 1.3e-14.
    Unlike float16 of p itself (no value below 6e-8, 3 % error at 1e-6) the error stays
    relative over the whole range of float32: nothing is flushed to zero, and 0, 1/2 and 1
    come back exactly.
    See :func:`relative_error_bound`.

``"float32"`` (format version 1, the layout of earlier releases)
    float32 as given, lz4 after a byte shuffle; read back bit for bit. Earlier releases of the
    library read these stores too.

Ground truth, speeds, poses and the index arrays are lossless in both.

Effect on evaluation (``benchmarks/store_size.py``, 160 simulated frames): pixel ECE and every
number of the planning table and risk sweep agree with float32 storage within 1 % relative or
1e-4 absolute. Some object-level numbers do not: location-calibration areas and gaps,
presence ECE of the object calibration, and undetected-object scores with few positives move
by up to about 15 % relative (23 of the 396 numbers of ``calperun evaluate``). They hinge on
discrete steps (peaks, bins, iterative fits) and many move under far smaller perturbations too:
8 of those 23 leave the 1 % under a relative noise of 1e-4 (40× below this encoding's error)
of the float32 probabilities. Use ``"float32"`` where such numbers must be reproduced bit for
bit.
"""

from __future__ import annotations

import numpy as np
from scipy.special import expit

#: The encodings of the probability arrays and the format version each writes.
ENCODINGS = {"logit16": 2, "float32": 1}
#: The encoding of a store written without choosing one.
DEFAULT_ENCODING = "logit16"
#: The dtype on disk of the probability arrays, per encoding.
DISK_DTYPE = {"logit16": "float16", "float32": "float32"}


def check_encoding(encoding) -> str:
    """``encoding`` checked: a str naming one of :data:`ENCODINGS`."""
    if not isinstance(encoding, str):
        raise TypeError(f"encoding must be a str, one of {sorted(ENCODINGS)}, got "
                        f"{type(encoding).__name__}")
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {sorted(ENCODINGS)}, got {encoding!r}")
    return encoding


def encode(probs: np.ndarray, encoding: str) -> np.ndarray:
    """Probabilities in [0, 1] as they are stored on disk under ``encoding``."""
    if encoding == "float32":
        return np.asarray(probs, dtype=np.float32)
    p = np.asarray(probs, dtype=np.float64)
    with np.errstate(divide="ignore"):  # p = 0 and p = 1 give -inf and +inf, kept exactly
        x = np.log(p) - np.log1p(-p)
    return x.astype(np.float16)


def decode(stored: np.ndarray, encoding: str) -> np.ndarray:
    """Probabilities (float32) from the stored values; NaN (the fill value) stays NaN."""
    if encoding == "float32":
        return np.asarray(stored, dtype=np.float32)

    # In float64: float32 would flush probabilities below about 1e-38 to zero. expit is one
    # pass and exact at the ends (0 at -inf, 1 at +inf, NaN stays NaN).
    return expit(np.asarray(stored, dtype=np.float64)).astype(np.float32)


def relative_error_bound(probs) -> np.ndarray:
    """The documented bound on the relative error of ``p`` read back under ``"logit16"``.

    The same bound holds for ``1 - p`` once 2**-25 (half the float32 spacing below 1) is
    added to its absolute error.

    Parameters
    ----------
    probs : array_like
        Probabilities in [0, 1].

    Returns
    -------
    numpy.ndarray
        ``1.03 |logit p| / 2048 + 2**-23`` elementwise (infinite at p = 0 and p = 1, where
        the value is stored exactly).
    """
    p = np.asarray(probs, dtype=np.float64)
    with np.errstate(divide="ignore"):
        x = np.abs(np.log(p) - np.log1p(-p))
    # 2**-11 |x| for the float16 rounding (2**-25 absolute for subnormal logits, |x| < 6e-5),
    # times (e**d - 1) / d for d = 2**-11 |x| (at most 1.03 for the |x| <= 104 of float32
    # probabilities), plus the rounding of the decoded value to float32.
    return x / 2048 * 1.03 + 2.0 ** -23
