"""The Vector `.asc` reader: header lines, decimal or hex ids and data, bad lines skipped and counted."""
from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

from bridge.canlog.records import _HEX, CAN_EFF_MASK, CAN_SFF_MASK, FD_LENGTHS, CanRecord, LogStats
from bridge.canlog.text import _Bad, _is_text, _text_lines

_ASC_HEADER_WORDS = frozenset(("date", "base", "begin", "end", "internal", "no", "//"))


def _asc_data(tokens: list[str], hexbase: bool) -> bytes:
    if hexbase:
        if any(len(t) != 2 for t in tokens):
            raise _Bad("bad_hex")
        try:
            return bytes.fromhex("".join(tokens))
        except ValueError:
            raise _Bad("bad_hex") from None
    try:
        return bytes(int(t, 10) for t in tokens)
    except ValueError:
        raise _Bad("bad_hex") from None


def _asc_id(tok: str, hexbase: bool) -> tuple[int, bool]:
    ext = tok[-1:] in ("x", "X")
    s = tok[:-1] if ext else tok
    if not s or len(s) > 8 or s.strip(_HEX if hexbase else "0123456789"):
        raise _Bad("bad_id")
    aid = int(s, 16 if hexbase else 10)
    if aid > (CAN_EFF_MASK if ext else CAN_SFF_MASK):
        raise _Bad("bad_id")
    return aid, ext


def _looks_like_id(tok: str) -> bool:
    s = tok[:-1] if tok[-1:] in ("x", "X") else tok
    return bool(s) and not s.strip(_HEX)


def _parse_asc_frame(ts: float, parts: list[str], hexbase: bool) -> CanRecord:
    """A classic `ts ch id dir d dlc data…` / `ts ch id dir r [dlc]` or a `ts CANFD ch dir id …` line."""
    if parts[1] == "CANFD":
        # ts CANFD ch dir id [name] brs esi dlc data_length data… [trailing fields]
        if len(parts) < 9:
            raise _Bad("truncated")
        chan, aid_ext = parts[2], _asc_id(parts[4], hexbase)
        i = 5 if parts[5] in ("0", "1") else 6
        if len(parts) < i + 4:
            raise _Bad("truncated")
        try:
            length = int(parts[i + 3])
        except ValueError:
            raise _Bad("bad_length") from None
        if length not in FD_LENGTHS:
            raise _Bad("bad_length")
        tokens = parts[i + 4:i + 4 + length]
        if len(tokens) != length:
            raise _Bad("bad_dlc")
        return CanRecord(ts, chan, aid_ext[0], aid_ext[1], False, _asc_data(tokens, hexbase))
    if len(parts) < 5:
        raise _Bad("truncated")
    chan = parts[1]
    aid, ext = _asc_id(parts[2], hexbase)
    kind = parts[4]
    if kind == "r":
        return CanRecord(ts, chan, aid, ext, True, b"")
    if kind != "d":
        raise _Bad("unparsable")
    if len(parts) < 6:
        raise _Bad("truncated")
    try:
        dlc = int(parts[5], 16)
    except ValueError:
        raise _Bad("bad_length") from None
    if dlc > 15 or len(parts[5]) != 1:
        raise _Bad("bad_length")
    nbytes = min(dlc, 8)
    tokens = parts[6:6 + nbytes]
    if len(tokens) != nbytes:
        raise _Bad("bad_dlc")
    after = parts[6 + nbytes:7 + nbytes]
    if after and len(after[0]) <= 3 and not after[0].strip(_HEX if hexbase else "0123456789"):
        raise _Bad("bad_dlc")               # more data bytes than the DLC says
    return CanRecord(ts, chan, aid, ext, False, _asc_data(tokens, hexbase))


def _iter_asc(path: Path, stats: LogStats) -> Iterator[CanRecord]:
    hexbase, relative = True, False
    latest, previous = -math.inf, 0.0   # previous: the last event time, for relative stamps
    lineno = 0
    for lineno, line, terminated in _text_lines(path):
        if not _is_text(line):
            stats._bad("garbage", lineno)
            continue
        parts = line.split()
        if not parts:
            stats.ignored += 1
            continue
        try:
            ts = float(parts[0])
        except ValueError:
            word = parts[0].lower()
            if word in _ASC_HEADER_WORDS or word.startswith("//"):
                if word == "base" and len(parts) >= 2:
                    hexbase = parts[1].lower() != "dec"
                    if "relative" in (p.lower() for p in parts[2:]):
                        relative = True
                stats.ignored += 1
            else:
                stats._bad("truncated" if not terminated else "unparsable", lineno)
            continue
        if not math.isfinite(ts) or ts < 0:
            stats._bad("bad_timestamp", lineno)
            continue
        if len(parts) < 2:
            stats._bad("truncated", lineno)
            continue
        second = parts[1]
        if relative:
            ts += previous
            previous = ts
        if second.isdigit():
            third = parts[2] if len(parts) > 2 else ""
            if third == "ErrorFrame":
                stats.error_frames += 1
                continue
            if len(parts) < 4 or parts[3] not in ("Rx", "Tx"):
                if len(parts) > 2 and not _looks_like_id(third):
                    stats.ignored += 1      # events: "1 Statistic: …"
                else:
                    stats._bad("truncated" if len(parts) < 4 or not terminated else "unparsable", lineno)
                continue
        elif second != "CANFD":
            stats.ignored += 1              # events: "Start of measurement", "CAN 1 Status:…"
            continue
        try:
            rec = _parse_asc_frame(ts, parts, hexbase)
        except _Bad as bad:
            stats._bad("truncated" if not terminated else bad.args[0], lineno)
            continue
        if not terminated:                   # a final line without newline: a cut-off write
            stats._bad("truncated", lineno)
            continue
        if ts < latest:
            stats.out_of_order += 1
        else:
            latest = ts
        stats.frames += 1
        yield rec
    stats.lines = lineno
