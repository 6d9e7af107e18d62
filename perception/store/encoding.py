"""How a store keeps probabilities: float16 logits, with or without exact values, or float32.

Three encodings of the probability arrays (``probs`` and ``centres``) exist:

``"logit16"`` (format version 2, version 3 with a class axis; the default of earlier releases)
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

    Effect on evaluation (``benchmarks/store_size.py``, 200 simulated frames): pixel ECE and
    every number of the planning table and risk sweep agree with float32 storage within 1 %
    relative or 1e-4 absolute; 23 of the 396 numbers of ``calperun evaluate`` do not
    (location-calibration areas and gaps, presence ECE, undetected-object scores with few
    positives, by up to about 15 % relative). They hinge on discrete steps downstream of a
    tiny change of a cell (a detection there or not, a blob that splits), and some move under
    a relative noise of 1e-4 of the float32 probabilities too.

``"logit16x"`` (the default; format version 4, with or without a class axis)
    ``"logit16"`` for every cell below a threshold ``tau`` (:data:`EXACT_THRESHOLD`,
    recorded in the store as ``exact_threshold``), **and the exact float32 value of every
    cell at or above it**, kept in a second array of the same shape (``probs_exact``,
    ``centres_exact``) that is zero elsewhere: byte shuffle and zstd make the zeros nearly
    free. The logit of a cell with an exact value is a placeholder, +inf (the same for every
    such cell, so it costs next to nothing; no cell below ``tau`` has it). Read back: the
    exact value where one is stored, ``sigmoid`` of the logit elsewhere. So every cell at or
    above ``tau`` comes back bit for bit, and only the background below it carries the
    logit16 error above.

    Why that threshold: detection (:func:`perception.detect.detect_objects`) draws its samples
    from the cells with ``round(100 p) >= 1`` (p above 0.005), finds centres among cells of at
    least 0.1, and compares a centre with its neighbours only where the centre is at least 0.1;
    with every such cell exact, peaks, the sampled cells and their counts, hence the fitted
    mixtures and masks, are those of float32 storage (``benchmarks/store_size.py``: every
    detection of 100 frame-timesteps bit for bit, against 11 of 100 frame-timesteps under
    ``"logit16"``). What still carries the encoding's error is what sums or bins the
    background: the mass of a mask (its cells below ``tau``; presences moved by at most
    5e-6 relative), pixel calibration statistics, undetected probability, and a class whose
    peaks are found on a smoothed segmentation (vehicles: the smoothing mixes background into
    every cell).

    The limit: detections on *calibrated* probabilities. The pixel calibration ("pw-cal")
    fits its isotonic map on every cell, background included, and the detector then samples
    the cells whose calibrated value is above 0.005. On the simulator's underconfident model
    that map sends raw probabilities of about 0.0008 (t = 0) to 0.0016 (t = 4) to 0.005, so
    detections after pw-cal are those of float32 storage only with ``tau`` about that low,
    which the default 0.0009 is. Measured with
    ``benchmarks/store_size.py`` (numbers outside 1 % relative and 1e-4 absolute of float32
    storage; of 390-396 numbers of ``calperun evaluate`` and 1006 of the demo's tables; each
    one listed was a pw-cal number, the rows of the threshold curve only count them)::

        frames  tau     float32 / size  calperun evaluate  demo tables
        200     0.002   2.65            10                 6
        200     0.0009  2.57            0                  0
        200     0.0007  2.48            1
        60      0.004   2.68            8                  5
        60      0.002   2.64            0                  2
        60      0.001   2.59            0                  2
        60      0.0009  2.56            0                  0
        60      0.0007  2.47            0                  0
        60      0.0005  2.34            0                  0
        ("logit16": 2.95×, 23 and 34 on 200 frames; 26 and 52 on 60)

    The steps are discrete (0.0007 moved one number on 200 frames, 0.0009 none): the default
    is a measurement on simulated frames, not a guarantee. So is the size: 2.56× and 2.57×
    smaller than float32 on the benchmark's 60 and 200 frames, 2.42× to 2.48× on the first 8
    to 20 of them alone (busier scenes keep more cells exact). For another model choose
    ``exact_threshold`` below the raw probability its pixel calibration maps to 0.005 where
    pw-cal numbers must be those of float32 storage, or use ``"float32"``.

``"float32"`` (format version 1, the layout of earlier releases; version 3 with a class axis)
    float32 as given, lz4 after a byte shuffle; read back bit for bit. Earlier releases of the
    library read these stores too.

Ground truth, speeds, poses and the index arrays are lossless in all three.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import expit

from perception.validation import probability

#: The encodings of the probability arrays and the format version each writes for frames of
#: one class (a store of several classes: 3 for "logit16" and "float32", 4 for "logit16x").
ENCODINGS = {"logit16": 2, "float32": 1, "logit16x": 4}
#: The encoding of a store written without choosing one.
DEFAULT_ENCODING = "logit16x"
#: The dtype on disk of the probability arrays, per encoding.
DISK_DTYPE = {"logit16": "float16", "float32": "float32", "logit16x": "float16"}
#: Encodings that keep exact values beside the logits, in the array named ``name + EXACT``.
HYBRID = frozenset({"logit16x"})
#: Suffix of the array of exact values of a probability array (``probs_exact``).
EXACT = "_exact"
#: dtype of the arrays of exact values.
EXACT_DTYPE = "float32"
#: Probabilities at or above this are kept exactly by ``"logit16x"`` (written when none is
#: given): below the 0.005 from which a cell gives detection samples, and below the raw
#: probability the simulator's pixel calibration maps to 0.005 (see above).
EXACT_THRESHOLD = 0.0009
#: The logit stored for a cell whose exact value is stored (no cell below a threshold has it).
PLACEHOLDER = np.float16(np.inf)


def check_encoding(encoding) -> str:
    """``encoding`` checked: a str naming one of :data:`ENCODINGS`."""
    if not isinstance(encoding, str):
        raise TypeError(f"encoding must be a str, one of {sorted(ENCODINGS)}, got "
                        f"{type(encoding).__name__}")
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {sorted(ENCODINGS)}, got {encoding!r}")
    return encoding


def check_threshold(exact_threshold, encoding: str) -> float | None:
    """The threshold of exact values for ``encoding``: None unless it keeps them.

    ``exact_threshold`` None gives :data:`EXACT_THRESHOLD` for a hybrid encoding. Otherwise
    it must be a real number in (0, 1], and only a hybrid encoding takes one.
    """
    if exact_threshold is None:
        return EXACT_THRESHOLD if encoding in HYBRID else None
    tau = probability(exact_threshold, "exact_threshold")
    if not tau > 0:
        raise ValueError(f"exact_threshold must lie in (0, 1], got {tau!r}")
    if encoding not in HYBRID:
        raise ValueError(f"exact_threshold is for the encodings {sorted(HYBRID)}; encoding "
                         f"{encoding!r} keeps no exact values (leave exact_threshold None)")
    return tau


def _logits(probs) -> np.ndarray:
    p = np.asarray(probs, dtype=np.float64)
    with np.errstate(divide="ignore"):  # p = 0 and p = 1 give -inf and +inf, kept exactly
        x = np.log(p) - np.log1p(-p)
    return x.astype(np.float16)


def encode(probs: np.ndarray, encoding: str, exact_threshold: float | None = None):
    """Probabilities in [0, 1] as they are stored on disk under ``encoding``.

    Parameters
    ----------
    probs : ndarray
        Probabilities in [0, 1] (float32 values; float64 are rounded to float32 first).
    encoding : str
        One of :data:`ENCODINGS`.
    exact_threshold : float, optional
        The threshold of a hybrid encoding (default :data:`EXACT_THRESHOLD`).

    Returns
    -------
    ndarray, or tuple of two ndarrays
        The stored array; for ``"logit16x"`` the pair (float16 logits, :data:`PLACEHOLDER`
        where ``p >= exact_threshold``; float32 exact values there, zero elsewhere).
    """
    if encoding == "float32":
        return np.asarray(probs, dtype=np.float32)
    if encoding not in HYBRID:
        return _logits(probs)
    tau = check_threshold(exact_threshold, encoding)
    p = np.asarray(probs, dtype=np.float32)
    high = p >= np.float32(tau)  # compared in float32, as every check of the threshold is
    logits = _logits(p)
    logits[high] = PLACEHOLDER
    return logits, np.where(high, p, np.float32(0))


def decode(stored, encoding: str) -> np.ndarray:
    """Probabilities (float32) from the stored values; NaN (the fill value) stays NaN.

    ``stored`` is what :func:`encode` returns: for a hybrid encoding the pair (logits, exact
    values), the exact value taken wherever it is not zero.
    """
    if encoding == "float32":
        return np.asarray(stored, dtype=np.float32)
    exact = None
    if encoding in HYBRID:
        stored, exact = stored
    # In float64: float32 would flush probabilities below about 1e-38 to zero. expit is one
    # pass and exact at the ends (0 at -inf, 1 at +inf, NaN stays NaN).
    p = expit(np.asarray(stored, dtype=np.float64)).astype(np.float32)
    if exact is not None:
        exact = np.asarray(exact, dtype=np.float32)
        np.copyto(p, exact, where=exact != 0)
    return p


def relative_error_bound(probs, encoding: str = "logit16",
                         exact_threshold: float | None = None) -> np.ndarray:
    """The documented bound on the relative error of ``p`` read back under ``encoding``.

    The same bound holds for ``1 - p`` once 2**-25 (half the float32 spacing below 1) is
    added to its absolute error.

    Parameters
    ----------
    probs : array_like
        Probabilities in [0, 1] (as float32 values).
    encoding : {"logit16", "logit16x", "float32"}, default="logit16"
        The encoding.
    exact_threshold : float, optional
        The threshold of ``"logit16x"`` (default :data:`EXACT_THRESHOLD`).

    Returns
    -------
    numpy.ndarray
        ``"logit16"``: ``1.03 |logit p| / 2048 + 2**-23`` elementwise (infinite at p = 0 and
        p = 1, where the value is stored exactly). ``"logit16x"``: the same below
        ``exact_threshold`` and 0 from it on. ``"float32"``: 0.
    """
    encoding = check_encoding(encoding)
    tau = check_threshold(exact_threshold, encoding)
    p = np.asarray(probs, dtype=np.float64)
    if encoding == "float32":
        return np.zeros(p.shape)
    with np.errstate(divide="ignore"):
        x = np.abs(np.log(p) - np.log1p(-p))
    # 2**-11 |x| for the float16 rounding (2**-25 absolute for subnormal logits, |x| < 6e-5),
    # times (e**d - 1) / d for d = 2**-11 |x| (at most 1.03 for the |x| <= 104 of float32
    # probabilities), plus the rounding of the decoded value to float32.
    bound = x / 2048 * 1.03 + 2.0 ** -23
    if encoding in HYBRID:
        bound = np.where(np.asarray(probs, dtype=np.float32) >= np.float32(tau), 0.0, bound)
    return bound


def consistent(logits: np.ndarray, exact: np.ndarray, tau: float,
               decoded: np.ndarray | None = None) -> str | None:
    """Why a hybrid pair read from a store cannot be what :func:`encode` wrote, or None.

    The exact values must be 0 or lie in [``tau``, 1]; where one is stored, the logit must be
    the :data:`PLACEHOLDER`; where none is, the logit must decode below ``tau`` (within the
    bound: the placeholder, or a chunk of the exact values zeroed, decodes to 1). A chunk of
    one array swapped, zeroed or taken from another frame passes its checksum but fails here.
    ``decoded``: :func:`decode` of the pair, if at hand (it saves decoding again).
    """
    exact = np.asarray(exact, dtype=np.float32)
    stored = exact != 0  # NaN too: it is not 0
    e = exact[stored]
    bad = ~((e >= np.float32(tau)) & (e <= 1))
    if bad.any():
        return (f"{int(bad.sum())} exact value(s) outside 0 and [{tau:g}, 1], e.g. "
                f"{e[bad][0]!r}")
    if e.size:
        got = np.asarray(logits)[stored]
        ok = got == PLACEHOLDER
        if not ok.all():
            return (f"{int((~ok).sum())} cell(s) with an exact value whose logit is "
                    f"{got[~ok][0]!r}, not the placeholder {PLACEHOLDER!r}")
    # Below tau, the decoded value is below tau times (1 + its bound); a 1 % margin on that.
    limit = tau * (1 + 1.01 * float(relative_error_bound(tau)))
    p = decode((logits, exact), "logit16x") if decoded is None else decoded
    high = (p > limit) & ~stored  # NaN (missing data) is left to the caller
    if high.any():
        return (f"{int(high.sum())} cell(s) at or above exact_threshold {tau:g} without an "
                f"exact value, e.g. {p[high][0]:.6g}")
    return None


def threshold_ok(value) -> bool:
    """Whether a store's ``exact_threshold`` attribute is valid: a real number in (0, 1]."""
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value) and 0 < value <= 1)
