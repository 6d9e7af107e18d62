"""Whether the optional compiled kernels run (numba, when installed).

The mixture fit of the detector (:func:`perception.detect.fit_weighted_gmm`) has a compiled
kernel in :mod:`perception.detect_numba`; it runs when numba is importable, unless switched
off by the environment variable ``CALPERUN_NUMBA=0`` (read at the first fit) or by
:func:`use_compiled_fit`. Without numba everything runs in numpy, with the same results to
rounding.
"""

from __future__ import annotations

import os

_STATE: dict = {}


def use_compiled_fit(enabled: bool | None = None) -> bool:
    """Whether detection fits its mixtures with the compiled kernel.

    Parameters
    ----------
    enabled : bool, optional
        True: use it when numba is installed; False: always the numpy path; None: leave the
        setting (default: on, unless the environment variable ``CALPERUN_NUMBA`` is "0").

    Returns
    -------
    bool
        Whether the compiled kernel is used from now on (False without numba).

    Raises
    ------
    TypeError
        If ``enabled`` is neither a bool nor None.
    """
    if enabled is not None:
        if not isinstance(enabled, bool):
            raise TypeError(f"enabled must be a bool or None, got {type(enabled).__name__}")
        _STATE["enabled"] = enabled
    return compiled_kernel() is not None


def compiled_kernel():
    """The kernel module :mod:`perception.detect_numba`, or None (numba absent, or switched
    off); imported on first use, so importing perception does not import numba."""
    enabled = _STATE.get("enabled")
    if enabled is None:
        enabled = _STATE["enabled"] = os.environ.get("CALPERUN_NUMBA", "1") != "0"
    if not enabled:
        return None
    if "module" not in _STATE:
        try:
            from perception import detect_numba
        except ImportError:  # numba is an optional extra
            detect_numba = None
        _STATE["module"] = detect_numba
    return _STATE["module"]
