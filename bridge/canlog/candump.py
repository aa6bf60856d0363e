"""The candump `-l` reader (`(1797187280.799295) vcan0 201#0F00A0860100`): bad lines skipped and
counted, lines out of time order kept."""
from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

from bridge.canlog.records import _HEX, CAN_EFF_MASK, CAN_ERR_FLAG, CAN_SFF_MASK, FD_LENGTHS, CanRecord, LogStats
from bridge.canlog.text import _Bad, _is_text


def _parse_candump_line(parts: list[str]) -> CanRecord | None:
    """Fields of one candump line → record (None for an error frame); raises _Bad(reason)."""
    n = len(parts)
    if n < 3:
        raise _Bad("truncated")
    if n > 4 or (n == 4 and parts[3] not in ("R", "T")):  # python-can appends R/T
        raise _Bad("unparsable")
    ts_s, chan, frame = parts[0], parts[1], parts[2]
    if len(ts_s) < 3 or ts_s[0] != "(" or ts_s[-1] != ")":
        raise _Bad("bad_timestamp")
    try:
        ts = float(ts_s[1:-1])
    except ValueError:
        raise _Bad("bad_timestamp") from None
    if not (ts >= 0.0 and ts != math.inf):
        raise _Bad("bad_timestamp")
    h = frame.find("#")
    if h < 0:
        raise _Bad("truncated")
    id_s = frame[:h]
    if (len(id_s) != 3 and len(id_s) != 8) or id_s.strip(_HEX):
        raise _Bad("bad_id")
    aid = int(id_s, 16)
    ext = len(id_s) == 8
    if ext:
        if aid & CAN_ERR_FLAG:
            return None
        if aid > CAN_EFF_MASK:
            raise _Bad("bad_id")
    elif aid > CAN_SFF_MASK:
        raise _Bad("bad_id")
    rest = frame[h + 1:]
    if rest[:1] == "#":                      # CAN FD: ##<flags><data>
        if len(rest) < 2 or rest[1] not in _HEX:
            raise _Bad("truncated" if len(rest) < 2 else "bad_hex")
        try:
            data = bytes.fromhex(rest[2:])
        except ValueError:
            raise _Bad("bad_hex") from None
        if len(data) not in FD_LENGTHS:
            raise _Bad("bad_length")
        return CanRecord(ts, chan, aid, ext, False, data)
    if rest[:1] in ("R", "r"):               # remote frame, optional DLC digit
        tail = rest[1:]
        if tail and (len(tail) != 1 or tail not in "012345678"):
            raise _Bad("bad_length")
        return CanRecord(ts, chan, aid, ext, True, b"")
    if "_" in rest:                          # classic frame with a len8 DLC 9..F suffix
        rest, _, dlc = rest.partition("_")
        if len(rest) != 16 or len(dlc) != 1 or dlc not in "9ABCDEFabcdef":
            raise _Bad("bad_length")
    try:
        data = bytes.fromhex(rest)
    except ValueError:
        raise _Bad("bad_hex") from None
    if len(data) > 8:
        raise _Bad("bad_length")
    return CanRecord(ts, chan, aid, ext, False, data)



def _iter_candump(path: Path, stats: LogStats) -> Iterator[CanRecord]:
    """candump lines → records. A fast path takes canonical data-frame lines (single spaces, a
    3- or 8-digit id, ≤ 8 data bytes); anything else goes through the careful parser."""
    latest = -math.inf
    fromhex, new, Rec, inf = bytes.fromhex, tuple.__new__, CanRecord, math.inf
    lineno = 0
    with open(path, encoding="latin-1", newline="\n") as f:
        for lineno, raw in enumerate(f, 1):
            parts = raw.split()
            if len(parts) == 3:
                a, chan, frame = parts
                h = frame.find("#")
                if ((h == 3 or h == 8) and len(raw) == len(a) + len(chan) + len(frame) + 3
                        and raw[-1] == "\n" and a[0] == "(" and a[-1] == ")"
                        and chan.isascii() and chan.isprintable() and not frame[:h].strip(_HEX)):
                    rest = frame[h + 1:]
                    first = rest[:1]
                    if first != "#" and first != "R" and first != "r" and "_" not in rest:
                        aid = int(frame[:h], 16)
                        try:
                            ts = float(a[1:-1])
                            data = fromhex(rest)
                        except ValueError:
                            ts, data = -1.0, b""
                        if (ts >= 0.0 and ts != inf and len(data) <= 8
                                and (aid <= CAN_SFF_MASK if h == 3 else aid <= CAN_EFF_MASK)):
                            if ts < latest:
                                stats.out_of_order += 1
                            else:
                                latest = ts
                            stats.frames += 1
                            yield new(Rec, (ts, chan, aid, h == 8, False, data))
                            continue
            rec = _candump_slow(raw, parts, lineno, stats)
            if rec is not None:
                if rec.timestamp < latest:
                    stats.out_of_order += 1
                else:
                    latest = rec.timestamp
                stats.frames += 1
                yield rec
    stats.lines = lineno


def _candump_slow(raw: str, parts: list[str], lineno: int, stats: LogStats) -> CanRecord | None:
    """The careful path for one candump line: a record, or None after counting why not."""
    terminated = raw.endswith("\n")
    line = raw.rstrip("\r\n")
    if not _is_text(line):
        stats._bad("garbage", lineno)
        return None
    if not parts:
        stats.ignored += 1
        return None
    try:
        rec = _parse_candump_line(parts)
    except _Bad as bad:
        stats._bad("truncated" if not terminated else bad.args[0], lineno)
        return None
    if not terminated:                       # a final line without newline: a cut-off write
        stats._bad("truncated", lineno)
        return None
    if rec is None:
        stats.error_frames += 1
    return rec
