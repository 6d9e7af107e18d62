"""Tables of results as text: aligned columns for a terminal, or Markdown for a report."""

from __future__ import annotations

import math

#: How a missing value (a float NaN) is shown.
MISSING = "–"


def format_table(headers, rows, floatfmt: str = ".4g", *, markdown: bool = False) -> str:
    """Format rows as a table with a header rule.

    Parameters
    ----------
    headers : sequence of str
    rows : sequence of sequences
        Floats are formatted with ``floatfmt`` (NaN as :data:`MISSING`); everything else with
        ``str``.
    floatfmt : str, default=".4g"
    markdown : bool, default=False
        A Markdown (pipe) table instead of right-aligned columns separated by two spaces.

    Returns
    -------
    str
        The lines of the table, without a trailing newline.
    """
    body = [[_cell(v, floatfmt) for v in row] for row in rows]
    if markdown:
        lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in body]
        return "\n".join(lines)
    widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h)
              for i, h in enumerate(headers)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(headers, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in body]
    return "\n".join(lines)


def _cell(value, floatfmt: str) -> str:
    if isinstance(value, float):
        return MISSING if math.isnan(value) else format(value, floatfmt)
    return str(value)
