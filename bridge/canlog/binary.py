"""The binary logs (`.blf`, `.mf4`) through python-can's readers, up to the first corruption."""
from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can

from bridge.canlog.records import CanRecord, LogStats


def _iter_python_can(path: Path, stats: LogStats, kind: str) -> Iterator[CanRecord]:
    """python-can's BLF/MF4 reader up to the first corruption (recorded in stats)."""
    reader_cls: Any = can.MF4Reader if kind == "mf4" else can.BLFReader
    try:
        reader = reader_cls(str(path))
    except Exception as exc:  # noqa: BLE001 - any parse failure is a corrupt header
        stats.corruption = f"unreadable {kind} header: {type(exc).__name__}: {exc}"
        stats.corruption_offset = 0
        return
    latest = -math.inf
    try:
        for msg in reader:
            if msg.is_error_frame:
                stats.error_frames += 1
                continue
            ts = float(msg.timestamp)
            if ts < latest:
                stats.out_of_order += 1
            else:
                latest = ts
            stats.frames += 1
            yield CanRecord(ts, "" if msg.channel is None else str(msg.channel), msg.arbitration_id,
                            msg.is_extended_id, msg.is_remote_frame, bytes(msg.data))
    except Exception as exc:  # noqa: BLE001 - python-can raises assorted errors on corrupt data
        offset = _tell(reader)
        stats.corruption_offset = offset
        at = f" near byte {offset}" if offset is not None else ""
        stats.corruption = f"after frame {stats.frames}{at}: {type(exc).__name__}: {exc}".rstrip(": ")
    else:
        declared = getattr(reader, "file_size", None)
        actual = path.stat().st_size
        if kind == "blf" and declared and actual < declared:
            stats.corruption = f"file truncated: {actual} of {declared} bytes, after frame {stats.frames}"
            stats.corruption_offset = actual
        else:
            stats.complete = True
    finally:
        try:
            reader.stop()
        except Exception:  # noqa: BLE001 - python-can's readers raise their own types on a cut file; nothing to keep
            pass


def _tell(reader: Any) -> int | None:
    try:
        return int(reader.file.tell())
    except Exception:  # noqa: BLE001 - a reader without a seekable file: the offset is unknown
        return None
