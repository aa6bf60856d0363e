"""An SDO client engine for many nodes at once: one transfer in flight per node, all nodes in parallel.

It never reads the bus itself: whoever owns the bus (the master's pump, or the cyclic exchange) feeds
it the server's frames (0x580+n) through `on_frame`, and calls `service(now)` for timeouts. This is
why it, and not canopen's per-node, blocking, non-thread-safe SdoClient, is used.
Expedited and segmented upload and download; abort codes decoded to text; timeout + retry policy.
"""
from __future__ import annotations

import collections
import enum
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers.errors import SdoAbortError, SdoError, SdoTimeoutError
from drivers.events import Clock
from drivers.protocol import abort_text as _protocol_abort_text

SDO_TX_BASE = 0x580  # server -> client
SDO_RX_BASE = 0x600  # client -> server

def abort_text(code: int) -> str:
    """Human text of a CiA 301 SDO abort code (the table lives in drivers.protocol)."""
    return _protocol_abort_text(code)


_INIT = struct.Struct("<BHB4s")      # command, index, sub, 4 data bytes
_ABORT = struct.Struct("<BHBI")
_SIZE = struct.Struct("<I")
ABORT_TIMEOUT = 0x05040000
ABORT_BAD_CS = 0x05040001
ABORT_TOGGLE = 0x05030000


class Phase(enum.Enum):
    """Where a transfer is: queued, waiting for the initiate response, in segments, finished."""

    QUEUED = 0
    INIT = 1
    SEGMENT = 2
    DONE = 3


@dataclass(eq=False)
class SdoTransfer:
    """One upload or download; poll `done`, then `value`/`error` (or call `result()`)."""

    node: int
    index: int
    sub: int
    upload: bool
    payload: bytes = b""          # download data, or the data uploaded so far
    phase: Phase = Phase.QUEUED
    attempts: int = 0
    deadline: float = 0.0
    toggle: int = 0
    offset: int = 0
    size: int | None = None
    error: SdoError | None = None
    started_s: float = 0.0
    finished_s: float = 0.0
    on_done: Callable[[SdoTransfer], None] | None = field(default=None, repr=False)

    @property
    def done(self) -> bool:
        """True once finished, successfully or not."""
        return self.phase is Phase.DONE

    def result(self) -> bytes:
        """Uploaded bytes (b'' for a download); raises the transfer's SdoError if it failed."""
        if not self.done:
            raise SdoError(f"node {self.node}: SDO 0x{self.index:04X}:{self.sub} not finished", self.node,
                           self.index, self.sub)
        if self.error is not None:
            raise self.error
        return self.payload if self.upload else b""


class SdoEngine:
    """Per-node serialised SDO client for any number of nodes, fed frames by the bus owner."""

    def __init__(self, send: Callable[[int, bytes], object], clock: Clock, timeout_s: float = 0.1,
                 retries: int = 2) -> None:
        self._send = send
        self._clock = clock
        self.timeout_s = timeout_s
        self.retries = retries
        self._queues: dict[int, collections.deque[SdoTransfer]] = {}
        self._active: dict[int, SdoTransfer] = {}
        self.frames_sent = 0
        self.timeouts = 0
        self.unexpected = 0

    # -- submitting -------------------------------------------------------------------------
    def upload(self, node: int, index: int, sub: int) -> SdoTransfer:
        """Queue a read of node's index:sub; starts at once if the node is idle."""
        return self._submit(SdoTransfer(node, index, sub, True))

    def download(self, node: int, index: int, sub: int, data: bytes) -> SdoTransfer:
        """Queue a write of `data` to node's index:sub (expedited ≤ 4 bytes, else segmented)."""
        if not data:
            raise ValueError(f"node {node}: SDO download 0x{index:04X}:{sub}: empty data")
        return self._submit(SdoTransfer(node, index, sub, False, bytes(data)))

    def _submit(self, tr: SdoTransfer) -> SdoTransfer:
        if not 1 <= tr.node <= 127:
            raise ValueError(f"SDO node id must be 1..127, got {tr.node}")
        if tr.node in self._active:
            self._queues.setdefault(tr.node, collections.deque()).append(tr)
        else:
            self._start(tr)
        return tr

    def pending(self, node: int | None = None) -> int:
        """Transfers not finished (for one node, or all)."""
        if node is not None:
            return (node in self._active) + len(self._queues.get(node, ()))
        return len(self._active) + sum(len(q) for q in self._queues.values())

    # -- protocol ---------------------------------------------------------------------------
    def _tx(self, node: int, data: bytes) -> None:
        self.frames_sent += 1
        self._send(SDO_RX_BASE + node, data)

    def _arm(self, tr: SdoTransfer) -> None:
        tr.deadline = self._clock.now() + self.timeout_s

    def _start(self, tr: SdoTransfer) -> None:
        self._active[tr.node] = tr
        tr.attempts += 1
        if tr.attempts == 1:
            tr.started_s = self._clock.now()
        tr.phase = Phase.INIT
        tr.toggle = 0
        tr.offset = 0
        if tr.upload:
            tr.payload = b""
            tr.size = None
            frame = _INIT.pack(0x40, tr.index, tr.sub, b"\0\0\0\0")
        else:
            n = len(tr.payload)
            if n <= 4:
                frame = _INIT.pack(0x23 | ((4 - n) << 2), tr.index, tr.sub, tr.payload.ljust(4, b"\0"))
            else:
                frame = _INIT.pack(0x21, tr.index, tr.sub, _SIZE.pack(n))
        self._arm(tr)
        self._tx(tr.node, frame)

    def _finish(self, tr: SdoTransfer, error: SdoError | None = None) -> None:
        tr.phase = Phase.DONE
        tr.error = error
        tr.finished_s = self._clock.now()
        del self._active[tr.node]
        q = self._queues.get(tr.node)
        if q:
            self._start(q.popleft())
        if tr.on_done is not None:
            tr.on_done(tr)

    def _abort(self, tr: SdoTransfer, code: int) -> None:
        self._tx(tr.node, _ABORT.pack(0x80, tr.index, tr.sub, code))
        self._finish(tr, SdoAbortError(tr.node, tr.index, tr.sub, code, abort_text(code), by_server=False))

    def on_frame(self, node: int, data: bytes | bytearray) -> None:
        """Handle one server→client frame (COB-ID 0x580+node)."""
        tr = self._active.get(node)
        if tr is None or len(data) < 8:
            self.unexpected += 1
            return
        cs = data[0]
        scs = cs >> 5
        if scs == 4:  # abort from server
            _, index, sub, code = _ABORT.unpack_from(data)
            if (index, sub) != (tr.index, tr.sub) and tr.phase is Phase.INIT:
                self.unexpected += 1
                return
            self._finish(tr, SdoAbortError(node, tr.index, tr.sub, code, abort_text(code)))
            return
        if tr.phase is Phase.INIT:
            _, index, sub, body = _INIT.unpack_from(data)
            if (index, sub) != (tr.index, tr.sub):
                self.unexpected += 1  # a stale answer to an earlier attempt: ignore it
                return
            if tr.upload:
                if scs != 2:
                    self._abort(tr, ABORT_BAD_CS)
                elif cs & 0x02:  # expedited
                    n = 4 - ((cs >> 2) & 0x3) if cs & 0x01 else 4
                    tr.payload = bytes(body[:n])
                    self._finish(tr)
                else:  # segmented
                    tr.size = _SIZE.unpack(body)[0] if cs & 0x01 else None
                    tr.phase = Phase.SEGMENT
                    self._arm(tr)
                    self._tx(node, bytes((0x60, 0, 0, 0, 0, 0, 0, 0)))
            else:
                if scs != 3:
                    self._abort(tr, ABORT_BAD_CS)
                elif len(tr.payload) <= 4:
                    self._finish(tr)
                else:
                    tr.phase = Phase.SEGMENT
                    self._send_segment(tr)
            return
        # segment phase
        if tr.upload:
            if scs != 0:
                self._abort(tr, ABORT_BAD_CS)
                return
            if (cs >> 4) & 1 != tr.toggle:
                self._abort(tr, ABORT_TOGGLE)
                return
            n = 7 - ((cs >> 1) & 0x7)
            tr.payload += bytes(data[1:1 + n])
            if cs & 0x01:
                if tr.size is not None and len(tr.payload) != tr.size:
                    self._abort(tr, 0x06070010)
                else:
                    self._finish(tr)
                return
            tr.toggle ^= 1
            self._arm(tr)
            self._tx(node, bytes((0x60 | (tr.toggle << 4), 0, 0, 0, 0, 0, 0, 0)))
        else:
            if scs != 1:
                self._abort(tr, ABORT_BAD_CS)
                return
            if (cs >> 4) & 1 != tr.toggle:
                self._abort(tr, ABORT_TOGGLE)
                return
            if tr.offset >= len(tr.payload):
                self._finish(tr)
                return
            tr.toggle ^= 1
            self._send_segment(tr)

    def _send_segment(self, tr: SdoTransfer) -> None:
        chunk = tr.payload[tr.offset:tr.offset + 7]
        tr.offset += len(chunk)
        last = tr.offset >= len(tr.payload)
        cs = (tr.toggle << 4) | ((7 - len(chunk)) << 1) | (1 if last else 0)
        self._arm(tr)
        self._tx(tr.node, bytes((cs,)) + chunk.ljust(7, b"\0"))

    def service(self, now: float) -> None:
        """Time out transfers past their deadline: abort to the server, then retry or fail."""
        for tr in [t for t in self._active.values() if now >= t.deadline]:
            self.timeouts += 1
            self._tx(tr.node, _ABORT.pack(0x80, tr.index, tr.sub, ABORT_TIMEOUT))
            if tr.attempts <= self.retries:
                del self._active[tr.node]
                self._start(tr)
            else:
                self._finish(tr, SdoTimeoutError(tr.node, tr.index, tr.sub, self.timeout_s, tr.attempts))

    def cancel_all(self, reason: str = "cancelled") -> None:
        """Fail every queued and in-flight transfer (e.g. the bus went away)."""
        for q in self._queues.values():
            while q:
                tr = q.popleft()
                tr.phase = Phase.DONE
                tr.error = SdoError(f"node {tr.node}: SDO 0x{tr.index:04X}:{tr.sub} {reason}", tr.node, tr.index,
                                    tr.sub)
        for tr in list(self._active.values()):
            del self._active[tr.node]
            tr.phase = Phase.DONE
            tr.error = SdoError(f"node {tr.node}: SDO 0x{tr.index:04X}:{tr.sub} {reason}", tr.node, tr.index, tr.sub)
