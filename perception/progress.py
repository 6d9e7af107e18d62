"""Progress bars for long loops: the one place tqdm is imported.

tqdm (with its notebook detection) is imported on the first bar, not with :mod:`perception`,
so that ``import perception`` and ``calperun --help`` stay fast. A disabled bar costs nothing
and draws nothing.
"""

from __future__ import annotations


def progress_bar(iterable=None, *, enabled: bool = True, **options):
    """A tqdm progress bar over ``iterable`` (or a manual one with ``total=``).

    Parameters
    ----------
    iterable : iterable, optional
        Items to iterate over; without it, update the bar by hand (``bar.update(n)``).
    enabled : bool, default=True
        False gives a bar that draws nothing (``disable=True``), so callers need no branch.
    **options
        Passed to ``tqdm`` (``desc``, ``total``, ``unit``, ``leave``, ...).

    Returns
    -------
    tqdm.tqdm
    """
    from tqdm.auto import tqdm  # deferred: see the module docstring

    return tqdm(iterable, disable=not enabled, **options)
