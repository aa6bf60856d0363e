"""The master's event stream (NMT changes, CiA 402 transitions, EMCY, faults) and its clocks.

Events are small frozen dataclasses published from the bus thread; subscribers are callbacks that
must return at once, or bounded queues that drop (and count) rather than block the bus thread.
The clock is injectable: `MonotonicClock` for the field, `SteppedClock` for deterministic tests.
"""
from __future__ import annotations

import collections
import enum
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol


class Clock(Protocol):
    """Time source of every master timeout: `now()` in s; `sleep(dt)` waits; `idle(dt)` notes dt spent in recv."""

    def now(self) -> float: ...

    def sleep(self, dt: float) -> None: ...

    def idle(self, dt: float) -> None: ...


class MonotonicClock:
    """Real time (time.perf_counter: monotonic, high resolution, the clock of the cycle's deadlines);
    `idle` is a no-op since the wait already took real time."""

    def now(self) -> float:
        """Seconds from an arbitrary origin, monotonic."""
        return time.perf_counter()

    def sleep(self, dt: float) -> None:
        """Block for dt seconds of real time."""
        if dt > 0:
            time.sleep(dt)

    def idle(self, dt: float) -> None:
        """Nothing to do: a recv timeout of dt already let dt of real time pass."""


class SteppedClock:
    """Test clock: time moves only by `advance`/`sleep`/`idle`, so timeout logic is deterministic."""

    stepped = True   # no time passes unless someone steps it (no watchdog runs out while nobody does)

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._lock = threading.Lock()

    def now(self) -> float:
        """The current stepped time in s."""
        return self._t

    def __call__(self) -> float:
        """The same as `now()`, so the clock also serves where a plain time callable is taken (drivers.sim)."""
        return self._t

    def advance(self, dt: float) -> float:
        """Move time forward by dt (≥ 0) and return the new time."""
        if dt < 0:
            raise ValueError(f"SteppedClock.advance: dt must be >= 0, got {dt}")
        with self._lock:
            self._t += dt
            return self._t

    def set(self, t: float) -> None:
        """Jump to absolute time t (never backwards)."""
        with self._lock:
            if t < self._t:
                raise ValueError(f"SteppedClock.set: time may not go back ({t} < {self._t})")
            self._t = float(t)

    def sleep(self, dt: float) -> None:
        """Advance instead of blocking."""
        if dt > 0:
            self.advance(dt)

    def idle(self, dt: float) -> None:
        """A recv that timed out after dt of real time counts as dt of stepped time."""
        if dt > 0:
            self.advance(dt)


class EventKind(str, enum.Enum):  # noqa: UP042 - not StrEnum: str()/format() give `EventKind.X`, not the value
    """What happened; the `FAULT_KINDS` subset are safety triggers (docs/design.md, where a fault goes)."""

    NMT_STATE = "nmt_state"            # heartbeat state of a node changed
    BOOTUP = "bootup"                  # boot-up frame (0x700+n, 0x00)
    HEARTBEAT_LOST = "heartbeat_lost"  # no heartbeat within the consumer time
    HEARTBEAT_BACK = "heartbeat_back"  # heartbeat seen again after a loss
    EMCY = "emcy"                      # emergency with a non-zero code
    EMCY_RESET = "emcy_reset"          # emergency 0x0000: error reset / no error
    STATE_402 = "state_402"            # CiA 402 power state changed
    DRIVE_FAULT = "drive_fault"        # statusword entered fault / fault reaction
    TPDO_MISSING = "tpdo_missing"      # N TPDOs in a row missing
    CAN_SEND_FAILED = "can_send_failed"
    BUS_STATE = "bus_state"            # CAN error tier changed, or a bus error: counted, not a stop
    BUS_ERROR = "bus_error"            # error-passive lasted past its limit (drivers/canerror.py)
    BUS_OFF = "bus_off"                # the controller went bus-off: the master sends nothing more
    SECOND_MASTER = "second_master"    # someone else sends on our NMT/SYNC/RPDO/SDO-client ids
    SDO_ERROR = "sdo_error"
    INFO = "info"


FAULT_KINDS = frozenset({
    EventKind.HEARTBEAT_LOST, EventKind.EMCY, EventKind.DRIVE_FAULT, EventKind.TPDO_MISSING,
    EventKind.CAN_SEND_FAILED, EventKind.BUS_ERROR, EventKind.BUS_OFF, EventKind.SECOND_MASTER,
})


@dataclass(frozen=True, slots=True)
class Event:
    """One thing that happened on the bus: when (clock s), which node (None: bus), what, and detail."""

    time_s: float
    node: int | None
    kind: EventKind
    detail: str
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def is_fault(self) -> bool:
        """True for safety triggers; a boot-up counts as one once the node was running."""
        return self.kind in FAULT_KINDS or bool(self.data.get("fault", False))

    def __str__(self) -> str:
        where = f"node {self.node}" if self.node is not None else "bus"
        return f"[{self.time_s:.3f}] {where} {self.kind.value}: {self.detail}"


class EventQueue:
    """A bounded, non-blocking event queue: when full the oldest event is dropped and counted."""

    def __init__(self, maxsize: int = 4096) -> None:
        self._dq: collections.deque[Event] = collections.deque(maxlen=maxsize)
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self.dropped = 0

    def put(self, event: Event) -> None:
        """Append without blocking (drops the oldest when full)."""
        with self._cond:
            if len(self._dq) == self._dq.maxlen:
                self.dropped += 1
            self._dq.append(event)
            self._cond.notify()

    def get(self, timeout: float | None = None) -> Event | None:
        """Oldest event, waiting up to timeout s (None: forever); None if none came."""
        with self._cond:
            if not self._dq and not self._cond.wait_for(lambda: bool(self._dq), timeout):
                return None
            return self._dq.popleft()

    def drain(self) -> list[Event]:
        """All queued events, oldest first, leaving the queue empty."""
        with self._lock:
            out = list(self._dq)
            self._dq.clear()
            return out

    def __len__(self) -> int:
        return len(self._dq)


class EventStream:
    """Fan-out of events to subscribers; a subscriber that raises is counted and never stops the bus."""

    def __init__(self, history: int = 1024) -> None:
        self._callbacks: list[Callable[[Event], None]] = []
        self.history: collections.deque[Event] = collections.deque(maxlen=history)
        self.subscriber_errors = 0
        self.published = 0

    def subscribe(self, callback: Callable[[Event], None]) -> Callable[[], None]:
        """Call `callback(event)` on the bus thread for each event; returns an unsubscribe function."""
        self._callbacks = [*self._callbacks, callback]

        def unsubscribe() -> None:
            self._callbacks = [c for c in self._callbacks if c is not callback]

        return unsubscribe

    def queue(self, maxsize: int = 4096) -> EventQueue:
        """A new bounded queue subscribed to this stream (for telemetry or another thread)."""
        q = EventQueue(maxsize)
        self.subscribe(q.put)
        return q

    def publish(self, event: Event) -> Event:
        """Record and fan out one event; returns it."""
        self.published += 1
        self.history.append(event)
        for cb in self._callbacks:
            try:
                cb(event)
            except Exception:  # noqa: BLE001 - a subscriber must never break the bus thread
                self.subscriber_errors += 1
        return event
