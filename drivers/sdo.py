"""An SDO client engine for many nodes at once: one transfer in flight per node, all nodes in parallel.

It never reads the bus itself: whoever owns the bus (the master's pump, or the cyclic exchange) feeds
it the server's frames (0x580+n) through `on_frame`, and calls `service(now)` for timeouts. This is
why it, and not canopen's per-node, blocking, non-thread-safe SdoClient, is used.
Expedited and segmented upload and download; abort codes decoded to text; timeout + retry policy.
"""
from __future__ import annotations

import collections
import enum
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers import protocol as p, sdo_codec as sc
from drivers.errors import SdoAbortError, SdoError, SdoTimeoutError
from drivers.events import Clock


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
        self._send(p.sdo_rx_cob_id(node), data)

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
            frame = sc.upload_request(tr.index, tr.sub)
        elif len(tr.payload) <= sc.EXPEDITED_MAX:
            frame = sc.expedited_download(tr.index, tr.sub, tr.payload)
        else:
            frame = sc.download_initiate(tr.index, tr.sub, len(tr.payload))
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
        self._tx(tr.node, sc.abort(tr.index, tr.sub, code))
        self._finish(tr, SdoAbortError(tr.node, tr.index, tr.sub, code, p.abort_text(code), by_server=False))

    def on_frame(self, node: int, data: bytes | bytearray) -> None:
        """Handle one server→client frame (COB-ID 0x580+node)."""
        tr = self._active.get(node)
        if tr is None or len(data) < sc.FRAME_LEN:
            self.unexpected += 1
            return
        if sc.command(data) == sc.CS_ABORT:
            index, sub, code = sc.decode_abort(data)
            if (index, sub) != (tr.index, tr.sub) and tr.phase is Phase.INIT:
                self.unexpected += 1
                return
            self._finish(tr, SdoAbortError(node, tr.index, tr.sub, code, p.abort_text(code)))
        elif tr.phase is Phase.INIT:
            if sc.multiplexer(data) != (tr.index, tr.sub):
                self.unexpected += 1  # a stale answer to an earlier attempt: ignore it
            elif tr.upload:
                self._upload_initiated(tr, data)
            else:
                self._download_initiated(tr, data)
        elif tr.upload:
            self._upload_segment(tr, data)
        else:
            self._download_segment_confirmed(tr, data)

    def _upload_initiated(self, tr: SdoTransfer, data: bytes | bytearray) -> None:
        """The server's initiate upload response: the data (expedited), or the start of segments."""
        if sc.command(data) != sc.SCS_UPLOAD_INITIATE:
            self._abort(tr, p.SDO_ABORT_COMMAND)
        elif sc.is_expedited(data):
            tr.payload = sc.expedited_data(data)
            self._finish(tr)
        else:
            tr.size = sc.indicated_size(data)
            tr.phase = Phase.SEGMENT
            self._arm(tr)
            self._tx(tr.node, sc.upload_segment_request(0))

    def _download_initiated(self, tr: SdoTransfer, data: bytes | bytearray) -> None:
        """The server's initiate download response: done (expedited), or send the first segment."""
        if sc.command(data) != sc.SCS_DOWNLOAD_INITIATE:
            self._abort(tr, p.SDO_ABORT_COMMAND)
        elif len(tr.payload) <= sc.EXPEDITED_MAX:
            self._finish(tr)
        else:
            tr.phase = Phase.SEGMENT
            self._send_segment(tr)

    def _upload_segment(self, tr: SdoTransfer, data: bytes | bytearray) -> None:
        """One upload segment: append it, then ask for the next or finish (checking the size)."""
        if not self._segment_ok(tr, data, sc.SCS_UPLOAD_SEGMENT):
            return
        chunk, last = sc.segment_data(data)
        tr.payload += chunk
        if last:
            if tr.size is not None and len(tr.payload) != tr.size:
                self._abort(tr, p.SDO_ABORT_LENGTH_MISMATCH)
            else:
                self._finish(tr)
            return
        tr.toggle ^= 1
        self._arm(tr)
        self._tx(tr.node, sc.upload_segment_request(tr.toggle))

    def _download_segment_confirmed(self, tr: SdoTransfer, data: bytes | bytearray) -> None:
        """A download segment confirmed: send the next, or finish after the last."""
        if not self._segment_ok(tr, data, sc.SCS_DOWNLOAD_SEGMENT):
            return
        if tr.offset >= len(tr.payload):
            self._finish(tr)
            return
        tr.toggle ^= 1
        self._send_segment(tr)

    def _segment_ok(self, tr: SdoTransfer, data: bytes | bytearray, scs: int) -> bool:
        """A segment-phase response with the expected specifier and toggle; else the transfer is aborted."""
        if sc.command(data) != scs:
            self._abort(tr, p.SDO_ABORT_COMMAND)
            return False
        if sc.toggle(data) != tr.toggle:
            self._abort(tr, p.SDO_ABORT_TOGGLE)
            return False
        return True

    def _send_segment(self, tr: SdoTransfer) -> None:
        chunk = tr.payload[tr.offset:tr.offset + sc.SEGMENT_MAX]
        tr.offset += len(chunk)
        self._arm(tr)
        self._tx(tr.node, sc.download_segment(tr.toggle, chunk, tr.offset >= len(tr.payload)))

    def service(self, now: float) -> None:
        """Time out transfers past their deadline: abort to the server, then retry or fail."""
        for tr in [t for t in self._active.values() if now >= t.deadline]:
            self.timeouts += 1
            self._tx(tr.node, sc.abort(tr.index, tr.sub, p.SDO_ABORT_TIMEOUT))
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
