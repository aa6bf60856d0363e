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
"""
from __future__ import annotations

import atexit
import math
import os
import queue
import threading
import time
import weakref
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple

import can

from bridge.errors import UserError
from bridge.outfiles import remove_stale

CAN_ERR_FLAG = 0x20000000        # SocketCAN error-frame flag, as candump prints it in the id
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
FIRST_BAD_KEPT = 5               # line numbers kept per bad-line reason
#: frames queued and not yet written beyond which the writer cannot keep up (≈ 4 s of a 16-drive bus
#: at a 10 ms SYNC, ≈ 5 MB): a run must not go on without its record
MAX_BACKLOG_FRAMES = 20_000
_HEX = "0123456789ABCDEFabcdef"


class CanRecord(NamedTuple):
    """One CAN frame read from a log (data frames and RTRs; error frames are only counted)."""

    timestamp: float
    channel: str
    arbitration_id: int
    is_extended: bool
    is_rtr: bool
    data: bytes


@dataclass
class LogStats:
    """What reading a log found; filled while the iterator runs, final once it is exhausted."""

    path: str
    format: str
    lines: int = 0                  # text lines read (binary formats: 0)
    frames: int = 0                 # records yielded
    ignored: int = 0                # blank, header and event lines (not errors)
    error_frames: int = 0           # CAN error frames, counted and not yielded
    out_of_order: int = 0           # frames earlier than a frame before them (kept in file order)
    bad: Counter[str] = field(default_factory=Counter)            # reason → lines skipped
    first_bad: dict[str, list[int]] = field(default_factory=dict)  # reason → first line numbers
    corruption: str | None = None   # binary formats: where and why reading stopped early
    corruption_offset: int | None = None  # byte offset of that point, where known
    complete: bool = False          # the iterator reached the end of the file

    @property
    def bad_lines(self) -> int:
        """Total lines skipped as bad, all reasons."""
        return sum(self.bad.values())

    def _bad(self, reason: str, lineno: int) -> None:
        self.bad[reason] += 1
        first = self.first_bad.setdefault(reason, [])
        if len(first) < FIRST_BAD_KEPT:
            first.append(lineno)

    def summary(self) -> str:
        """One line: frames read and everything skipped, with the first bad line numbers."""
        parts = [f"{self.path}: {self.frames} frames"]
        if self.lines:
            parts.append(f"{self.lines} lines")
        if self.bad:
            detail = ", ".join(f"{r} {n} (line {', '.join(map(str, self.first_bad.get(r, [])))})"
                               for r, n in sorted(self.bad.items()))
            parts.append(f"{self.bad_lines} bad lines skipped: {detail}")
        if self.out_of_order:
            parts.append(f"{self.out_of_order} out of time order (kept)")
        if self.error_frames:
            parts.append(f"{self.error_frames} error frames")
        if self.corruption:
            parts.append(f"stopped early: {self.corruption}")
        return "; ".join(parts)


# =========================================================================== formatting

def format_frame(arbitration_id: int, data: bytes = b"", *, is_extended: bool = False, is_rtr: bool = False,
                 is_fd: bool = False, fd_flags: int = 0, is_error: bool = False, dlc: int | None = None) -> str:
    """The frame field of a candump line: `201#0F00`, `12345678#R`, `123#R3`, `7FF##1AABB`."""
    if is_error:
        cid = f"{(arbitration_id & CAN_EFF_MASK) | CAN_ERR_FLAG:08X}"
    elif is_extended:
        if not 0 <= arbitration_id <= CAN_EFF_MASK:
            raise ValueError(f"extended CAN id 0x{arbitration_id:X} out of range")
        cid = f"{arbitration_id:08X}"
    else:
        if not 0 <= arbitration_id <= CAN_SFF_MASK:
            raise ValueError(f"standard CAN id 0x{arbitration_id:X} out of range (use is_extended)")
        cid = f"{arbitration_id:03X}"
    if is_fd:
        if len(data) not in FD_LENGTHS:
            raise ValueError(f"CAN FD length {len(data)} is not a valid FD length")
        return f"{cid}##{fd_flags & 0xF:X}{data.hex().upper()}"
    if is_rtr:
        n = len(data) if dlc is None else dlc
        if not 0 <= n <= 8:
            raise ValueError(f"RTR DLC {n} out of range 0..8")
        return f"{cid}#R{n:X}" if n else f"{cid}#R"
    if len(data) > 8:
        raise ValueError(f"classic CAN frame with {len(data)} data bytes (max 8; use is_fd)")
    return f"{cid}#{data.hex().upper()}"


def format_timestamp(timestamp: float) -> str:
    """candump's `(%010llu.%06llu)`, rounded to the microsecond."""
    if not (math.isfinite(timestamp) and timestamp >= 0):
        raise ValueError(f"timestamp {timestamp} is not a finite time >= 0")
    sec, usec = divmod(round(timestamp * 1_000_000), 1_000_000)
    return f"({sec:010d}.{usec:06d})"


def format_line(timestamp: float, channel: str, arbitration_id: int, data: bytes = b"", **flags: Any) -> str:
    """One candump `-l` line, without its newline."""
    return f"{format_timestamp(timestamp)} {channel} {format_frame(arbitration_id, data, **flags)}"


# =========================================================================== writer

_STOP = object()
_open_writers: weakref.WeakSet[CanLogWriter] = weakref.WeakSet()


@atexit.register
def _close_open_writers() -> None:
    """A writer still open at interpreter exit was not closed by its run (it raised): its frames are
    written to FILE.part, and FILE is left as it was."""
    for w in list(_open_writers):
        try:
            w.close(finalise=False)
        except Exception:  # noqa: BLE001 - best effort at interpreter exit
            pass


class CanLogWriter(can.Listener):
    """candump `-l` log writer that never blocks the caller: `log()`/`on_message_received()` only
    enqueue; a background thread formats and writes in batches into `FILE.part`, renamed on close.

    Also a python-can Listener (usable with `can.Notifier`). Thread-safe for many producers.
    `failure` says when it stopped being a complete record (polled by the cycle: `log_write_failed`).
    """

    max_backlog = MAX_BACKLOG_FRAMES

    def __init__(self, path: str | Path, channel: str = "can0", *, flush_interval_s: float = 0.2,
                 line_buffered: bool = False, batch: int = 4096) -> None:
        self.path = Path(path)
        self.part_path = self.path.with_name(self.path.name + ".part")
        if any(c.isspace() for c in channel) or not channel:
            raise ValueError(f"channel name {channel!r} must be non-empty without spaces")
        self.channel = channel
        self.flush_interval_s = flush_interval_s
        self.line_buffered = line_buffered
        self.batch = batch
        self.frames_written = 0
        self.frames_rejected = 0
        self.first_reject: str | None = None
        self.error: BaseException | None = None
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._closed = False
        self._renamed = False
        self._close_lock = threading.Lock()
        try:
            remove_stale(self.part_path)
            self._file: IO[str] = open(self.part_path, "w", encoding="ascii", newline="\n")
        except OSError as exc:
            raise UserError(f"{self.part_path}: cannot write CAN log: {exc.strerror or exc}") from None
        self._thread = threading.Thread(target=self._run, name=f"canlog:{self.path.name}", daemon=True)
        self._thread.start()
        _open_writers.add(self)

    # -- producers (any thread; never touch the disk)
    def log(self, timestamp: float, arbitration_id: int, data: bytes = b"", *, is_extended: bool = False,
            is_rtr: bool = False, channel: str | None = None, is_fd: bool = False, fd_flags: int = 0,
            is_error: bool = False, dlc: int | None = None) -> None:
        """Queue one frame for the log (`dlc` only for RTRs). RuntimeError once closed or failed."""
        if self._closed or self.error is not None:
            self._refuse()
        self._queue.put((timestamp, channel or self.channel, arbitration_id, bytes(data), is_extended,
                         is_rtr, is_fd, fd_flags, is_error, dlc))

    def on_message_received(self, msg: can.Message) -> None:
        """Queue a python-can Message (a timestamp of 0 means "now")."""
        if self._closed or self.error is not None:
            self._refuse()
        fd_flags = (1 if msg.bitrate_switch else 0) | (2 if msg.error_state_indicator else 0)
        self._queue.put((msg.timestamp or time.time(), self.channel if msg.channel is None else str(msg.channel),
                         msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_remote_frame,
                         msg.is_fd, fd_flags, msg.is_error_frame, msg.dlc if msg.is_remote_frame else None))

    @property
    def failure(self) -> str | None:
        """Why this log is no longer a complete record, or None: the writer failed, it is closed, or it
        cannot keep up (more than `max_backlog` frames queued). Cheap and never blocks: the cycle polls it."""
        if self.error is not None:
            return f"writing {self.part_path} failed: {self.error}"
        if self._closed:
            return f"{self.path} is closed"
        backlog = self._queue.qsize()
        if backlog > self.max_backlog:
            return f"writing {self.part_path} cannot keep up: {backlog} frames queued (bound {self.max_backlog})"
        return None

    def _refuse(self) -> None:
        if self.error is not None:
            raise RuntimeError(f"{self.part_path}: CAN log writer failed: {self.error}")
        raise RuntimeError(f"{self.path}: CAN log writer is closed")

    # -- control
    def flush(self, timeout: float | None = 5.0) -> bool:
        """Wait until everything queued so far is written and flushed to the OS; False on timeout."""
        if self._closed:
            return True
        done = threading.Event()
        self._queue.put(done)
        return done.wait(timeout)

    def close(self, finalise: bool = True) -> Path | None:
        """Write what is queued, fsync, rename `FILE.part` → `FILE`; returns FILE. Idempotent.
        `finalise=False` (the run did not end normally): FILE stays as it was, FILE.part holds the
        frames, returns None. A failed write raises UserError and keeps FILE.part."""
        with self._close_lock:
            if self._closed:
                return self.path if self._renamed else None
            self._closed = True
            self._queue.put(_STOP)
            self._thread.join()
            _open_writers.discard(self)
        if self.error is not None:
            raise UserError(f"{self.part_path}: writing the CAN log failed: {self.error}")
        if not finalise:
            return None
        os.replace(self.part_path, self.path)
        self._renamed = True
        return self.path

    def stop(self) -> None:
        """python-can Listener API: the same as close()."""
        self.close()

    def __enter__(self) -> CanLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the writer thread
    def _format(self, item: tuple) -> str | None:
        ts, ch, aid, data, ext, rtr, fd, fdf, err, dlc = item
        if (not (rtr or fd or err) and len(data) <= 8 and 0.0 <= ts < math.inf
                and 0 <= aid <= (CAN_EFF_MASK if ext else CAN_SFF_MASK)):
            us = round(ts * 1_000_000)       # the common case, formatted inline
            if ext:
                return f"({us // 1_000_000:010d}.{us % 1_000_000:06d}) {ch} {aid:08X}#{data.hex().upper()}\n"
            return f"({us // 1_000_000:010d}.{us % 1_000_000:06d}) {ch} {aid:03X}#{data.hex().upper()}\n"
        try:
            stamp = format_timestamp(ts)
            frame = format_frame(aid, data, is_extended=ext, is_rtr=rtr, is_fd=fd, fd_flags=fdf, is_error=err, dlc=dlc)
            return f"{stamp} {ch} {frame}\n"
        except (ValueError, TypeError) as exc:
            self.frames_rejected += 1
            if self.first_reject is None:
                self.first_reject = f"{item!r}: {exc}"
            return None

    def _run(self) -> None:
        q, f = self._queue, self._file
        last_flush = time.monotonic()
        stop = False
        try:
            while not stop:
                try:
                    item = q.get(timeout=self.flush_interval_s)
                except queue.Empty:
                    f.flush()
                    last_flush = time.monotonic()
                    continue
                lines: list[str] = []
                events: list[threading.Event] = []
                while True:
                    if item is _STOP:
                        stop = True
                    elif isinstance(item, threading.Event):
                        events.append(item)
                    else:
                        s = self._format(item)
                        if s is not None:
                            lines.append(s)
                    if stop or len(lines) >= self.batch:
                        break
                    try:
                        item = q.get_nowait()
                    except queue.Empty:
                        break
                if lines:
                    f.write("".join(lines))
                    self.frames_written += len(lines)
                now = time.monotonic()
                if events or stop or self.line_buffered or now - last_flush >= self.flush_interval_s:
                    f.flush()
                    last_flush = now
                for e in events:
                    e.set()
            f.flush()
            os.fsync(f.fileno())
        except BaseException as exc:  # noqa: BLE001 - reported by close()
            self.error = exc
        finally:
            try:
                f.close()
            except OSError as exc:
                self.error = self.error or exc
            # release anyone waiting in flush()
            while True:
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    break
                if isinstance(item, threading.Event):
                    item.set()


# =========================================================================== text readers

class _Bad(Exception):
    """A line that is not a frame; args[0] is the reason."""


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


def _text_lines(path: Path) -> Iterator[tuple[int, str, bool]]:
    """(1-based line number, line without its ending, terminated by a newline)."""
    with open(path, encoding="latin-1", newline="\n") as f:
        for lineno, raw in enumerate(f, 1):
            yield lineno, raw.rstrip("\r\n"), raw.endswith("\n")


def _is_text(line: str) -> bool:
    if line.isascii() and line.isprintable():
        return True
    return line.isascii() and line.replace("\t", " ").isprintable()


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


# =========================================================================== binary readers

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
        except Exception:  # noqa: BLE001
            pass


def _tell(reader: Any) -> int | None:
    try:
        return int(reader.file.tell())
    except Exception:  # noqa: BLE001
        return None


# =========================================================================== entry point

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
                import asammdf  # noqa: F401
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


def write_log(path: str | Path, records: Iterable[CanRecord], channel: str | None = None) -> int:
    """Write records as a candump `-l` file synchronously (tools, tests); returns frames written."""
    n = 0
    tmp = Path(str(path) + ".part")
    with open(tmp, "w", encoding="ascii", newline="\n") as f:
        for r in records:
            f.write(format_line(r.timestamp, channel or r.channel or "can0", r.arbitration_id, r.data,
                                is_extended=r.is_extended, is_rtr=r.is_rtr, is_fd=len(r.data) > 8) + "\n")
            n += 1
    os.replace(tmp, path)
    return n
