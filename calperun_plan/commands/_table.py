"""Plain-text tables for terminal summaries: :func:`perception.tables.format_table`."""

from __future__ import annotations

from perception.tables import format_table

__all__ = ["format_table"]
