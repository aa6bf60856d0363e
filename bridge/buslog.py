"""A python-can bus wrapper that copies every frame sent and received into a CanLogWriter.

The master owns the bus during the cycle and is the only reader, so wrapping its bus object puts
every frame on the wire (ours and everyone else's) into the candump `-l` log without
a second reader. Logging only enqueues (CanLogWriter formats on its own thread): the cycle never
waits for the disk. A log that failed never fails a send or a receive: its frames are counted in
`unlogged`, and the cycle, which polls `CanLogWriter.failure`, stops the run (`log_write_failed`).
"""
from __future__ import annotations

import time
from typing import Any

import can

from bridge.canlog import CanLogWriter
from drivers.busproxy import ProxyBus


class LoggedBus(ProxyBus):
    """A python-can bus (drivers/busproxy.py) whose frames, sent and received, are copied to `log` (if any).

    Counts what it saw (`sent`, `received`, `send_errors`, `unlogged`: frames a failed log refused)
    so tests and the summary can report it; a failed send is logged nowhere (it never reached the
    wire) and re-raised to the caller.
    """

    def __init__(self, inner: can.BusABC, log: CanLogWriter | None = None) -> None:
        super().__init__(inner)
        self.log = log
        self.sent = 0
        self.received = 0
        self.send_errors = 0
        self.unlogged = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send on the wrapped bus, then queue the frame for the log with the send time."""
        try:
            self.inner.send(msg, timeout)
        except can.CanError:
            self.send_errors += 1
            raise
        self.sent += 1
        if self.log is not None:
            self._copy(time.time(), msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """A frame from the wrapped bus, queued for the log with its receive timestamp."""
        msg = self.inner.recv(timeout)
        if msg is not None:
            self.received += 1
            if self.log is not None:
                self._copy(msg.timestamp or time.time(), msg)
        return msg, True

    def _copy(self, timestamp: float, msg: can.Message) -> None:
        """Queue the frame for the log; a log that failed or was closed refuses it (counted, not raised:
        a sink's failure must not abort the cycle, whose `log_write_failed` check stops the run)."""
        log: Any = self.log
        try:
            log.log(timestamp, msg.arbitration_id, bytes(msg.data), is_extended=msg.is_extended_id,
                    is_rtr=msg.is_remote_frame, is_error=msg.is_error_frame,
                    dlc=msg.dlc if msg.is_remote_frame else None)
        except RuntimeError:
            self.unlogged += 1
