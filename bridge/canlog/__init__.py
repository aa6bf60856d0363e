"""CAN logs: a candump `-l` writer off the SYNC thread, and tolerant log readers.

Writing: `CanLogWriter` formats exactly as can-utils' candump `-l` does
(`(1797187280.799295) vcan0 201#0F00A0860100`), in a background thread fed by a queue, into
`FILE.part`, renamed to `FILE` on `close()` (`close(finalise=False)`, for a run that did not end
normally, leaves FILE as it was and FILE.part beside it). A run that is killed leaves `FILE.part`
holding every line flushed so far (at most `flush_interval_s` old), possibly ending in one partial
line, which the reader counts as `truncated` and skips.

Reading: `read_log(path)` → (iterator of `CanRecord`, `LogStats`). Text formats (candump `.log`,
Vector `.asc`) use our own line parsers that skip and count bad lines; frames are yielded in file
order (lines out of time order are kept and counted, never reordered). `.blf` / `.mf4` are read
with python-can up to the first corruption, whose position is reported in the stats.

One module per concern, as python-can's `can/io`: `records` (the shared vocabulary), `writer`,
`candump`, `asc`, `binary`; this module picks the reader of a file.
"""
from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

from bridge.canlog.asc import _iter_asc
from bridge.canlog.binary import _iter_python_can
from bridge.canlog.candump import _iter_candump
from bridge.canlog.records import (
    CAN_EFF_MASK,
    CAN_ERR_FLAG,
    CAN_SFF_MASK,
    FD_LENGTHS,
    FIRST_BAD_KEPT,
    MAX_BACKLOG_FRAMES,
    CanRecord,
    LogStats,
    format_frame,
    format_line,
    format_timestamp,
)
from bridge.canlog.writer import CanLogWriter, write_log
from bridge.errors import UserError

_SUFFIX_FORMATS = {".log": "candump", ".asc": "asc", ".blf": "blf", ".mf4": "mf4"}


def detect_format(path: str | Path) -> str:
    """`candump`, `asc`, `blf` or `mf4` from the suffix (a trailing `.part` ignored), else sniffed."""
    p = Path(path)
    suffixes = [s.lower() for s in p.suffixes]
    if suffixes and suffixes[-1] == ".part":
        suffixes.pop()
    if suffixes and suffixes[-1] in _SUFFIX_FORMATS:
        return _SUFFIX_FORMATS[suffixes[-1]]
    with open(p, "rb") as f:
        head = f.read(256)
    if head.startswith(b"LOGG"):
        return "blf"
    if head.startswith(b"MDF "):
        return "mf4"
    first = head.lstrip().split(b"\n", 1)[0].lower()
    if first.startswith(b"("):
        return "candump"
    if first.startswith((b"date", b"base", b"begin")):
        return "asc"
    raise UserError(f"{p}: unknown CAN log format (expected .log candump, .asc, .blf or .mf4)")


def read_log(path: str | Path, fmt: str | None = None) -> tuple[Iterator[CanRecord], LogStats]:
    """Open a CAN log → (records in file order, stats filled as they are read). Raises UserError
    at once for a missing file, an unknown format, or .mf4 without its extra."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such CAN log file" if not p.exists() else f"{p}: not a file")
    if not os.access(p, os.R_OK):
        raise UserError(f"{p}: CAN log not readable")
    kind = fmt or detect_format(p)
    stats = LogStats(path=str(p), format=kind)
    if kind == "candump":
        return _finishing(_iter_candump(p, stats), stats), stats
    if kind == "asc":
        return _finishing(_iter_asc(p, stats), stats), stats
    if kind in ("blf", "mf4"):
        if kind == "mf4":
            try:
                import asammdf  # noqa: F401 - only whether it is installed
            except ImportError:
                raise UserError(f"{p}: reading .mf4 needs the asammdf package (python-can's 'mf4' "
                                "extra), which is not installed") from None
        return _iter_python_can(p, stats, kind), stats
    raise UserError(f"{p}: unknown CAN log format {kind!r}")


def _finishing(records: Iterator[CanRecord], stats: LogStats) -> Iterator[CanRecord]:
    yield from records
    stats.complete = True


def load_log(path: str | Path, fmt: str | None = None) -> tuple[list[CanRecord], LogStats]:
    """Read a whole log into a list; stats are final."""
    records, stats = read_log(path, fmt)
    return list(records), stats


__all__ = ["CAN_EFF_MASK", "CAN_ERR_FLAG", "CAN_SFF_MASK", "FD_LENGTHS", "FIRST_BAD_KEPT", "MAX_BACKLOG_FRAMES",
           "CanLogWriter", "CanRecord", "LogStats", "detect_format", "format_frame", "format_line",
           "format_timestamp", "load_log", "read_log", "write_log"]
