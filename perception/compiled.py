"""Whether the optional compiled kernels run (numba, when installed).

The mixture fit of the detector (:func:`perception.detect.fit_weighted_gmm`) has a compiled
kernel in :mod:`perception.detect_numba`. It is opt-in: it runs only when numba is installed
(``pip install calperun-plan[fast]``) and switched on, by the environment variable
``CALPERUN_NUMBA=1`` (read at the first fit) or by :func:`use_compiled_fit`. The default is the
numpy path: the compiled fit agrees with it to rounding, but k-means ties between equidistant
centres (common on a grid) follow the last bit of a distance, which the kernel matches to
OpenBLAS's product order; another BLAS build could split such a tie differently, so the
reference results stay numpy's unless a user asks for speed.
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
        setting (default: off, unless the environment variable ``CALPERUN_NUMBA`` is "1").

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
    """The kernel module :mod:`perception.detect_numba`, or None (numba absent, or not switched
    on); imported on first use, so importing perception does not import numba."""
    enabled = _STATE.get("enabled")
    if enabled is None:
        enabled = _STATE["enabled"] = os.environ.get("CALPERUN_NUMBA", "0") == "1"
    if not enabled:
        return None
    if "module" not in _STATE:
        try:
            from perception import detect_numba
        except ImportError:  # numba is an optional extra
            detect_numba = None
        _STATE["module"] = detect_numba
    return _STATE["module"]
