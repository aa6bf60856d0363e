"""Plain-text tables for the commissioning commands (fixed-width columns, one header line)."""
from __future__ import annotations

from collections.abc import Sequence


def format_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """Left-aligned columns sized to their widest cell, two spaces apart; header underlined."""
    cells = [[str(c) for c in header]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths).rstrip())
    return "\n".join(lines)


def format_row(cells: Sequence[object], widths: Sequence[int]) -> str:
    """One line of cells padded to `widths` (for tables appended row by row)."""
    return "  ".join(str(c).ljust(w) for c, w in zip(cells, widths)).rstrip()


def hex32(v: int | None) -> str:
    """0x0000ABCD, or '-' when unknown."""
    return "-" if v is None else f"0x{v & 0xFFFFFFFF:08X}"
