"""The commissioning commands' output: plain-text tables (fixed-width columns, one header line), and
under `--json` one JSON document of the same tables and lines (`run_reported`)."""
from __future__ import annotations

import contextlib
import io
import json
import math
import re
import sys
from collections.abc import Callable, Sequence
from contextvars import ContextVar
from dataclasses import dataclass, field
from typing import Any, TextIO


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


@dataclass
class Report:
    """A commissioning command's result under `--json`: its tables (each row a dict by column), the
    lines it printed, and any structured result (`values`), written as one JSON document on stdout when
    the command has ended. While it runs, everything the command prints goes to stderr (and into
    `lines`), so that stdout holds nothing but the document."""

    command: str
    tables: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    lines: list[str] = field(default_factory=list)
    values: dict[str, Any] = field(default_factory=dict)

    def add_rows(self, name: str, header: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
        """Append `rows` to table `name` (a table given in parts, e.g. the monitor's refreshes)."""
        self.tables.setdefault(name, []).extend({str(h): _cell(c) for h, c in zip(header, r)} for r in rows)

    def document(self, exit_code: int) -> dict[str, Any]:
        """The JSON document: command, result (`ok` / `failed`), exit code, values, tables, lines."""
        return {"command": self.command, "result": "ok" if exit_code == 0 else "failed", "exit_code": exit_code,
                **self.values, "tables": self.tables, "lines": self.lines}


_REPORT: ContextVar[Report | None] = ContextVar("commission_report", default=None)


def current_report() -> Report | None:
    """The report of the command running under `--json`, or None (text on stdout)."""
    return _REPORT.get()


def show_table(name: str, header: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
    """Print a result table; under `--json` it also becomes the document's table `name`."""
    rep = _REPORT.get()
    if rep is not None:
        rep.add_rows(name, header, rows)
    print(format_table(header, rows))


def run_reported(command: str, as_json: bool, fn: Callable[[], int]) -> int:
    """Run a commissioning command; with `as_json`, its printed lines go to stderr and its report to
    stdout as one JSON document when it returns (not when it raises: the error line says why)."""
    if not as_json:
        return fn()
    rep, out = Report(command), sys.stdout
    token = _REPORT.set(rep)
    try:
        with contextlib.redirect_stdout(_Lines(sys.stderr, rep.lines)):
            code = int(fn())
    finally:
        _REPORT.reset(token)
    print(json.dumps(rep.document(code), indent=2, allow_nan=False), file=out, flush=True)
    return code


class _Lines(io.TextIOBase):
    """A text stream that writes through to `stream` and keeps each whole line in `lines`."""

    def __init__(self, stream: TextIO, lines: list[str]) -> None:
        super().__init__()
        self._stream, self._lines, self._part = stream, lines, ""

    def write(self, text: str) -> int:
        self._stream.write(text)
        *whole, self._part = (self._part + text).split("\n")
        self._lines.extend(line for line in whole if line.strip())
        return len(text)

    def flush(self) -> None:
        self._stream.flush()

    def isatty(self) -> bool:
        return False


_NUMBER = re.compile(r"[+-]?\d+(\.\d+)?")


def _cell(c: object) -> Any:
    """A table cell for JSON: numbers as numbers (also a number the table printed as text, `+0.012`; NaN as
    null), None as null, anything else as its text (`0x00020192`, `1,2`, `yes`)."""
    if c is None or isinstance(c, bool | int):
        return c
    if isinstance(c, float):
        return c if math.isfinite(c) else None
    text = str(c)
    if _NUMBER.fullmatch(text.strip()):
        return float(text) if "." in text else int(text)
    return text
