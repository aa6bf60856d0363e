"""Text for a person (progress, the session's log lines, the commissioning monitor), written off the
SYNC thread: that thread only puts the text in a bounded queue and never waits; a display thread writes it.

Why: a write to stderr or stdout blocks while nobody reads the pipe or the terminal is stopped (Ctrl-S),
and the thread that sends SYNC must not block on anything. Measured before: a full stderr pipe held SYNC
back 13 s (`sync_stall`), a pipe nobody ever read kept the demo from ending, Ctrl-S stopped SYNC for 5 s
and the drives stopped on their own SYNC watch instead of on the synchronised ramp.

- A full queue drops the text and counts it (`dropped`); the cycle goes on.
- The display thread waits at most `write_timeout_s` for room in the stream's file descriptor and drops
  the rest of that text otherwise (`lost`); a stream without a descriptor gets its own `write()`.
- `close()` writes what is queued and gives up after `timeout_s` (the thread may stay blocked in a
  write: it is a daemon and holds no lock of the interpreter's streams).
"""
from __future__ import annotations

import os
import queue
import select
import sys
import threading
import time
from typing import Any, TextIO

QUEUE_SIZE = 64            # texts waiting for the display thread (progress comes ≤ 4×/s)
WRITE_TIMEOUT_S = 0.25     # the display thread's wait for room in a blocked stream, per text
CLOSE_TIMEOUT_S = 1.0      # the end of a run waits at most this long for a blocked stream
_CHUNK = 4096              # ≤ PIPE_BUF: a write after poll() said "room" does not block on a pipe
_END = object()


def _fileno(stream: Any) -> int | None:
    """The stream's file descriptor, or None (StringIO, pytest's capture, a test double)."""
    try:
        return int(stream.fileno())
    except (AttributeError, OSError, ValueError):   # io.UnsupportedOperation is both
        return None


def write_within(stream: TextIO, text: str, timeout_s: float) -> bool:
    """Write `text` to `stream`, waiting at most `timeout_s` for room; False when the stream stayed
    blocked (a pipe nobody reads, a stopped terminal) or is gone, and the rest of the text is dropped.

    With a descriptor the bytes go straight to it (poll, then os.write of ≤ PIPE_BUF): nothing waits
    inside the stream object's lock. Without one the object's own write() is called (it may block)."""
    fd = _fileno(stream)
    try:
        if fd is None:
            stream.write(text)
            stream.flush()
            return True
        data = text.encode(getattr(stream, "encoding", None) or "utf-8", "backslashreplace")
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        deadline = time.monotonic() + timeout_s
        while data:
            left_ms = max(0, int((deadline - time.monotonic()) * 1000))
            if not poller.poll(left_ms):
                return False
            data = data[os.write(fd, data[:_CHUNK]):]
        return True
    except (OSError, ValueError):   # EPIPE (reader gone), a closed stream: the text is lost
        return False


ERR_WAIT_S = 1.0                      # how long a command's own line may wait for a blocked stderr
_err_wait = {"s": ERR_WAIT_S}         # 0 once one line timed out: a stderr nobody reads stays so


def err_line(text: str) -> None:
    """A command's line on stderr, off the SYNC thread (an error, `stopped: …`, the end of a run): it waits
    at most ERR_WAIT_S for room, and after one timeout never again, so that a stderr nobody reads cannot
    keep the command from ending with its exit code (the line is dropped)."""
    if not write_within(sys.stderr, text + "\n", _err_wait["s"]):
        _err_wait["s"] = 0.0


class Display:
    """A stream written by its own thread: `put(text)` from any thread never blocks (see module doc)."""

    def __init__(self, stream: TextIO | None = None, *, queue_size: int = QUEUE_SIZE,
                 write_timeout_s: float = WRITE_TIMEOUT_S) -> None:
        self.stream: TextIO = stream if stream is not None else sys.stderr
        self.write_timeout_s = float(write_timeout_s)
        self.dropped = 0            # texts not queued: the queue was full (or the display closed)
        self.lost = 0               # texts queued but not (fully) written: the stream stayed blocked
        self.written = 0
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="display", daemon=True)
        self._thread.start()

    def isatty(self) -> bool:
        """Whether the stream is a terminal (False when it cannot say)."""
        try:
            return bool(self.stream.isatty())
        except (AttributeError, OSError, ValueError):
            return False

    def put(self, text: str) -> bool:
        """Queue `text` for the display thread; never waits. False (counted in `dropped`) when full."""
        if self._closed:
            self.dropped += 1
            return False
        try:
            self._queue.put_nowait(text)
        except queue.Full:
            self.dropped += 1
            return False
        return True

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
        """Write what is queued and end the display thread, waiting at most `timeout_s`; False when
        some text could not be written (what was still queued when it gave up is counted in `lost`)."""
        if not self._closed:
            self._closed = True
            deadline = time.monotonic() + timeout_s
            try:
                self._queue.put(_END, timeout=timeout_s)
                ended = True
            except queue.Full:
                ended = False
            self._thread.join(max(0.0, deadline - time.monotonic()))
            if self._thread.is_alive():   # blocked in a write: that text and the queued ones are lost
                self.lost += self._queue.qsize() + (0 if ended else 1)
        return not self._thread.is_alive() and self.lost == 0

    def _run(self) -> None:
        while True:
            text = self._queue.get()
            if text is _END:
                return
            if write_within(self.stream, text, self.write_timeout_s):
                self.written += 1
            else:
                self.lost += 1
