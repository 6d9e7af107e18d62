"""Plain-text tables for terminal summaries."""

from __future__ import annotations


def format_table(headers, rows, floatfmt: str = ".4g") -> str:
    """Format rows as an aligned text table with a header rule.

    Parameters
    ----------
    headers : sequence of str
    rows : sequence of sequences
        Floats are formatted with ``floatfmt``; everything else with ``str``.
    """
    def cell(v):
        return format(v, floatfmt) if isinstance(v, float) else str(v)

    body = [[cell(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h)
              for i, h in enumerate(headers)]
    line = "  ".join(h.rjust(w) for h, w in zip(headers, widths))
    rule = "  ".join("-" * w for w in widths)
    out = [line, rule] + ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in body]
    return "\n".join(out)
