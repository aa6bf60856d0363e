"""The candump `-l` writer off the SYNC thread (`CanLogWriter`) and a synchronous one for tools and
tests (`write_log`): `FILE.part`, renamed to `FILE` only at a normal end."""
from __future__ import annotations

import atexit
import math
import os
import queue
import threading
import time
import weakref
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any

import can

from bridge.canlog.records import (
    CAN_EFF_MASK,
    CAN_SFF_MASK,
    MAX_BACKLOG_FRAMES,
    CanRecord,
    format_frame,
    format_line,
    format_timestamp,
)
from bridge.errors import UserError
from bridge.outfiles import claim_part
from drivers.closing import Closing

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


class CanLogWriter(can.Listener, Closing):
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
        fd = claim_part(self.part_path, "the CAN log")
        self._lock_fd = os.dup(fd)   # the claim's lock, held until FILE.part is renamed or left
        self._file: IO[str] = open(fd, "w", encoding="ascii", newline="\n")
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
        try:
            if self.error is not None:
                raise UserError(f"{self.part_path}: writing the CAN log failed: {self.error}")
            if not finalise:
                return None
            os.replace(self.part_path, self.path)
            self._renamed = True
            return self.path
        finally:
            os.close(self._lock_fd)

    def stop(self) -> None:
        """python-can Listener API: the same as close()."""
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
