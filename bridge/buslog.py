"""A python-can bus wrapper that copies every frame sent and received into a CanLogWriter.

The master owns the bus during the cycle and is the only reader, so wrapping its bus object puts
every frame on the wire (ours and everyone else's) into the candump `-l` log without
a second reader. In front of a BusGroup (drives on several buses, drivers/busgroup.py) each line names
its bus as candump does: a broadcast sent is a line per bus, a frame received names the bus it came
from. Logging only enqueues (CanLogWriter formats on its own thread): the cycle never waits for the disk.
A log that failed never fails a send or a receive: its frames are counted in `unlogged`, and the
cycle, which polls `CanLogWriter.failure`, stops the run (`log_write_failed`).
"""
from __future__ import annotations

import time
from typing import Any

import can

from bridge.canlog import CanLogWriter
from drivers.busgroup import group_of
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
        self._group = group_of(inner)   # drives on several buses: each line names its bus

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send on the wrapped bus, then queue the frame for the log with the send time."""
        try:
            self.inner.send(msg, timeout)
        except can.CanError:
            self.send_errors += 1
            raise
        self.sent += 1
        if self.log is not None:
            group = self._group
            if group is not None:   # each bus's copy at the time that bus took it
                for i in group.members_of(msg):
                    self._copy(group.sent_at[i], msg, group.names[i])
            else:
                self._copy(time.time(), msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """A frame from the wrapped bus, queued for the log with its receive timestamp."""
        msg = self.inner.recv(timeout)
        if msg is not None:
            self.received += 1
            if self.log is not None:
                self._copy(msg.timestamp or time.time(), msg,
                           None if self._group is None else str(msg.channel))
        return msg, True

    def _copy(self, timestamp: float, msg: can.Message, channel: str | None = None) -> None:
        """Queue the frame for the log; a log that failed or was closed refuses it (counted, not raised:
        a sink's failure must not abort the cycle, whose `log_write_failed` check stops the run)."""
        log: Any = self.log
        try:
            log.log(timestamp, msg.arbitration_id, bytes(msg.data), is_extended=msg.is_extended_id,
                    is_rtr=msg.is_remote_frame, is_error=msg.is_error_frame,
                    dlc=msg.dlc if msg.is_remote_frame else None, channel=channel)
        except RuntimeError:
            self.unlogged += 1
