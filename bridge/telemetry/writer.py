"""`TelemetryWriter`: the one writer live runs and replay share, so both give the same recording.

Live: `log_cycle` only appends to a bounded deque (never blocks, counts drops when full); a
background thread drains it every `flush_period_s` and sends columns of many cycles at once.
Replay: `write_batch` / `write_columns` send synchronously, columnar, on the caller's thread.

Memory: every `send_columns` call is one Rerun chunk of one entity, and Rerun 0.41's file sink keeps
a row of metadata per chunk (~1.3 KB, plus its vectors' spare capacity: the RRD footer's manifest,
written at close) for the whole run; see `rerun.FileSink(write_footer=...)`. Sending the ~80 entities
of a 10 ms run every 0.1 s grew the writer by ~120 MB per 10,000 cycles (and wrote 11.6 KB a cycle,
mostly per-chunk overhead). So a recording that goes only to an .rrd holds drained cycles back
(`HeldColumns`, bounded) and sends them `RRD_CHUNK_S` at a time, waiting (bounded) until each chunk is
written: the same rows, in 1/600 of the chunks (~1.2 KB a cycle on disk, ~0.35 MB of footer metadata
per 10,000 cycles). The cost: up to `RRD_CHUNK_S` of cycles are only in the writer's memory, so a
writer killed outright loses them from FILE.part (not a whole run anyway; the CAN log has them). A
viewer attached (--spawn/--connect) gets every drain at once, as before.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rerun as rr

from drivers.closing import Closing

from .blueprint import build_blueprint
from .columns import ColumnSender
from .records import CycleColumns, CycleSample, Event, SceneGeometry
from .sinks import OpenRecording, SinkSpec

APPLICATION_ID = "cdpr-bridge"
#: full scale of the length-error colours when no config is given: skatebot's normal lag bound,
#: rope speed limit × (drive lag + SYNC period) = 1000 mm/s × (0.02 + 0.01) s
DEFAULT_LENGTH_ERROR_SCALE_MM = 30.0
#: cycle time sent to an .rrd-only recording as one set of columns (one chunk per entity, each ~1.3 KB
#: of footer metadata, ~2 KB with its vectors' spare room, that Rerun's file sink keeps until close):
#: ~80 entities every 60 s, measured in the telemetry child over an hour of 10 ms cycles: +0.34 MB per
#: 10k cycles, ~2 MB per 10 min (30 s: +0.97 MB per 10k cycles; tools/bench/bench_telemetry_memory.py)
RRD_CHUNK_S = 60.0
#: ... and at most this many rows at once (a faster cycle), which bounds the columns held back
#: (~1 KB a row: ~6 MB at 10 ms)
RRD_CHUNK_MAX_ROWS = 8192


#: the switch for that batching (off: every drain is sent at once, for a measurement against it); a full
#: disk under a held-back batch is found at close by the file sink's watched flush (sinks.FILE_STALL_S)
RRD_BATCHING = True


def default_chunk_s(sinks: SinkSpec) -> float:
    """`RRD_CHUNK_S` for a recording that goes only to an .rrd file; 0 (send every drain at once) when a
    viewer shows it live (--spawn/--connect) or nothing is written."""
    return 0.0 if not RRD_BATCHING else (
        RRD_CHUNK_S if sinks.rrd is not None and not sinks.spawn and sinks.connect is None else 0.0)


def stack_samples(batch: Sequence[CycleSample], n_ropes: int, n_drives: int,
                  reject: Callable[[str], None]) -> CycleColumns | None:
    """`CycleColumns.from_samples`, except that each malformed sample goes to `reject(reason)` and is
    left out (None if none is left): the live path must never stop on one bad sample."""
    try:
        return CycleColumns.from_samples(batch, n_ropes, n_drives)
    except ValueError:
        good: list[CycleSample] = []
        for s in batch:
            try:
                CycleColumns.from_samples([s], n_ropes, n_drives)
                good.append(s)
            except ValueError as exc:
                reject(str(exc))
        return CycleColumns.from_samples(good, n_ropes, n_drives) if good else None


def length_error_scale_mm(cfg: Any, period_s: float | None = None) -> float:
    """|l − l*| a healthy lagging drive reaches at full rope speed: v_rope,max · (τ_max + T), mm.

    A first-order-lag drive trails its target by v·τ, and the measurement is one SYNC period
    older than the target, so this is where the length-error colours reach red. `cfg` is a
    bridge Config (ropes.max_speed_mm_s, carriages' lag_s, bus.sync_period_ms).
    """
    period = float(cfg.bus["sync_period_ms"]) / 1e3 if period_s is None else float(period_s)
    lag = max(float(c.lag_s) for c in cfg.carriage_list)
    return float(cfg.ropes["max_speed_mm_s"]) * (lag + period)


@dataclass(frozen=True)
class TelemetryStats:
    """What the writer did: cycles sent, dropped on a full queue, rejected as malformed; the .rrd
    written (None if none was) and, when one was asked for and not written, why (`write_error`)."""

    cycles_queued: int
    cycles_sent: int
    cycles_dropped: int
    cycles_rejected: int
    scenes_sent: int
    events_sent: int
    first_error: str | None
    rrd: Path | None
    write_error: str | None = None


class LiveQueue:
    """The cycle's side of live telemetry (TelemetryWriter, TelemetryProcess): O(1) enqueue of cycles and
    events, drop and reject counters, and `take_stacked` for the thread that empties it."""

    def __init__(self, queue_size: int, n_ropes: int, n_drives: int) -> None:
        if queue_size < 1:
            raise ValueError(f"{type(self).__name__}: queue_size: expected >= 1, got {queue_size}")
        self.queue_size = int(queue_size)
        self._shape = (int(n_ropes), int(n_drives))
        self._cycles: deque[CycleSample] = deque()
        self._events: deque[Event] = deque()
        self._queued = 0
        self._dropped = 0
        self._rejected = 0
        self._first_error: str | None = None
        self._closed = False

    def log_cycle(self, sample: CycleSample) -> None:
        """Enqueue one cycle; O(1), never blocks; counts a drop if the queue is full."""
        if len(self._cycles) >= self.queue_size or self._closed:
            self._dropped += 1
            return
        self._cycles.append(sample)
        self._queued += 1

    def log_event(self, event: Event) -> None:
        """Enqueue one event for the `events` TextLog (never dropped: events are rare)."""
        self._events.append(event)

    def take_stacked(self) -> tuple[CycleColumns | None, list[Event]]:
        """Empty the queues: (the queued cycles as columns, malformed ones rejected and counted, or None;
        the queued events). Events are taken first, so every cycle an event names was queued before it:
        it is in these columns or in an earlier batch."""
        events: list[Event] = []
        while self._events:
            events.append(self._events.popleft())
        batch: list[CycleSample] = []
        while self._cycles:
            batch.append(self._cycles.popleft())
        return (stack_samples(batch, *self._shape, self._reject) if batch else None), events

    def _reject(self, text: str) -> None:
        """Count a malformed sample (the first reason is kept for the stats)."""
        self._rejected += 1
        if self._first_error is None:
            self._first_error = text


class HeldColumns:
    """Drained cycles held back until they span `span_s` of cycle time or `max_rows` rows, then taken as
    one set of columns (`CycleColumns.concat`: the same rows as the parts one by one). Holds at most
    `max_rows` plus one drain's rows; `span_s` 0 makes every drain due at once."""

    def __init__(self, span_s: float, max_rows: int = RRD_CHUNK_MAX_ROWS) -> None:
        if span_s < 0 or max_rows < 1:
            raise ValueError(f"HeldColumns: expected span_s >= 0 and max_rows >= 1, got {span_s}, {max_rows}")
        self.span_s = float(span_s)
        self.max_rows = int(max_rows)
        self._parts: list[CycleColumns] = []
        self._t0 = 0.0
        self.rows = 0

    def add(self, cols: CycleColumns) -> None:
        """Hold these rows (after those held already)."""
        if len(cols) == 0:
            return
        if not self._parts:
            self._t0 = float(cols.time_s[0])
        self._parts.append(cols)
        self.rows += len(cols)

    def due(self) -> bool:
        """True when the rows held span `span_s` or number `max_rows`."""
        if not self._parts:
            return False
        return self.rows >= self.max_rows or float(self._parts[-1].time_s[-1]) - self._t0 >= self.span_s

    def take(self) -> CycleColumns | None:
        """All rows held, as one set of columns (None if none); holds nothing afterwards."""
        parts, self._parts, self.rows = self._parts, [], 0
        return CycleColumns.concat(parts) if parts else None


class TelemetryWriter(LiveQueue, Closing):
    """Writes CycleSamples and Events as Rerun entities (docs/telemetry.md) to the sinks of a SinkSpec.

    Use as a context manager or call `close()`; geometry is given once (plain arrays). Live cycles are
    sent `chunk_s` of cycle time at a time (None: `default_chunk_s`, see the module's note on memory).
    """

    def __init__(self, geometry: SceneGeometry, sinks: SinkSpec | None = None, *,
                 node_ids: Sequence[int] = tuple(range(1, 17)), meta: Mapping[str, Any] | None = None,
                 scene_hz: float = 30.0, flush_period_s: float = 0.1, queue_size: int = 10_000,
                 tension_range_n: tuple[float, float] = (20.0, 2000.0),
                 length_error_full_scale_mm: float = DEFAULT_LENGTH_ERROR_SCALE_MM,
                 application_id: str = APPLICATION_ID,
                 recording_id: str | None = None, threaded: bool = True, chunk_s: float | None = None) -> None:
        super().__init__(queue_size, geometry.n_ropes, len(node_ids))
        if flush_period_s <= 0:
            raise ValueError(f"TelemetryWriter: flush_period_s: expected > 0, got {flush_period_s}")
        self.geometry = geometry
        self.node_ids = tuple(int(n) for n in node_ids)
        self.sinks = sinks or SinkSpec()
        self._rec = OpenRecording(self.sinks, application_id=application_id, recording_id=recording_id,
                                  blueprint=build_blueprint(self.node_ids, geometry.n_ropes))
        self.sender = ColumnSender(self._rec.stream, geometry, self.node_ids, scene_hz=scene_hz,
                                   tension_range_n=tension_range_n,
                                   length_error_full_scale_mm=length_error_full_scale_mm, yield_gil=True)
        self.sender.send_static()
        if meta:
            self.sender.send_meta(meta)
        self.flush_period_s = float(flush_period_s)
        self.chunk_s = default_chunk_s(self.sinks) if chunk_s is None else float(chunk_s)
        self._held = HeldColumns(self.chunk_s)   # drained cycles not sent yet (bounded)
        self._pending: list[Event] = []      # events whose cycle has not been sent yet
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._drain_lock = threading.Lock()
        self._rrd: Path | None = None
        if threaded:  # (the telemetry process writes with threaded=False: `write_drained` on its thread)
            self._start()  # now, so the first log_cycle does not pay for a thread start

    @classmethod
    def for_config(cls, cfg: Any, sinks: SinkSpec | None = None, *, period_s: float | None = None,
                   **kwargs: Any) -> TelemetryWriter:
        """A writer for a robot config: its geometry, nodes, tension range and lag error scale."""
        kwargs.setdefault("node_ids", cfg.nodes)
        kwargs.setdefault("tension_range_n", (float(cfg.tension["min_n"]), float(cfg.tension["max_n"])))
        kwargs.setdefault("length_error_full_scale_mm", length_error_scale_mm(cfg, period_s))
        return cls(SceneGeometry.from_config(cfg), sinks, **kwargs)

    @property
    def stream(self) -> rr.RecordingStream:
        """The underlying RecordingStream (for extra, caller-specific entities)."""
        return self._rec.stream

    # -- live path (log_cycle, log_event: LiveQueue) ----------------------------------------------
    def set_meta(self, meta: Mapping[str, Any]) -> None:
        """(Re)write the static `meta` entity, e.g. once drive identities are known."""
        self.sender.send_meta(meta)

    def _start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.flush_period_s)
            self._wake.clear()
            self._drain()
        self._drain(final=True)

    def _drain(self, final: bool = False) -> None:
        """Send what is queued: all queued cycles as one set of columns, then the events."""
        with self._drain_lock:
            self._drain_locked(final)

    def _drain_locked(self, final: bool = False) -> None:
        """Send what `take_stacked` gives (see `write_drained`)."""
        cols, events = self.take_stacked()
        self.write_drained(cols, events, final)

    def write_drained(self, cols: CycleColumns | None, events: list[Event], final: bool = False) -> None:
        """Cycles first (so their times are known), then the events. Cycles are held back until they
        span `chunk_s` (`HeldColumns`), and events with them (their stamps may need the held cycles);
        with none held, an event naming a cycle not sent yet waits for the next drain (its sample may
        still be on its way). At the end (`final`) everything goes."""
        if cols is not None and len(cols):
            cols.validate(self.geometry.n_ropes, len(self.node_ids))   # a bad batch fails alone, not held
            self._held.add(cols)
        if final or self._held.due():
            self._send_held()
        events = self._pending + list(events)
        if final:
            ready, self._pending = events, []
        elif self._held.rows:
            ready, self._pending = [], events
        else:
            ready = [e for e in events if not self.sender.waits_for_its_cycle(e)]
            self._pending = [e for e in events if self.sender.waits_for_its_cycle(e)]
        if ready:
            self.sender.send_events(ready)

    def _send_held(self) -> None:
        """Send the cycles held back, as one set of columns; with `chunk_s` > 0, waiting (bounded) after
        each entity until it is written (`OpenRecording.settle`), so that a batch of a minute of cycles
        never has all its ~80 chunks in Rerun's queues at once: that peak would stay resident."""
        cols = self._held.take()
        if cols is not None:
            self.sender.send(cols, settle=self._rec.settle if self.chunk_s > 0 else None)

    # -- replay path ----------------------------------------------------------------------------
    def write_batch(self, samples: Sequence[CycleSample], events: Iterable[Event] = ()) -> None:
        """Send many samples now, on this thread (replay); a malformed sample raises ValueError.
        Events are stamped on their cycle's time (`ColumnSender.stamp`)."""
        with self._drain_lock:   # live cycles held back go first
            self._send_held()
        self.sender.send(CycleColumns.from_samples(samples, self.geometry.n_ropes, len(self.node_ids)))
        self.sender.send_events(list(events))

    def write_columns(self, cols: CycleColumns, events: Iterable[Event] = ()) -> None:
        """Send already-stacked columns now (the fastest path, used by replay), then the events."""
        with self._drain_lock:   # live cycles held back go first
            self._send_held()
        self.sender.send(cols)
        self.sender.send_events(list(events))

    # -- end ------------------------------------------------------------------------------------
    def flush(self, timeout_s: float = 5.0) -> None:
        """Wait until everything queued so far has been sent, the cycles held back too (tests)."""
        deadline = time.monotonic() + timeout_s
        while (self._cycles or self._events) and time.monotonic() < deadline:
            self._wake.set()
            time.sleep(0.005)
        with self._drain_lock:  # a drain that already popped its batch finishes sending it
            self._send_held()
            self.write_drained(None, [])   # the events that waited for those cycles

    def stats(self) -> TelemetryStats:
        """Counters so far (the supervisor reports drops; replay reports rejects)."""
        return TelemetryStats(cycles_queued=self._queued, cycles_sent=self.sender.rows_sent,
                              cycles_dropped=self._dropped, cycles_rejected=self._rejected,
                              scenes_sent=self.sender.scenes_sent, events_sent=self.sender.events_sent,
                              first_error=self._first_error, rrd=self._rrd, write_error=self._rec.error)

    def close(self, finalise: bool = True) -> TelemetryStats:
        """Send what is left, stop the thread, finalise the sinks (rename FILE.part → FILE when the file
        is whole, else `rrd` is None and `write_error` says why; with `finalise=False`, because the run
        feeding it did not end normally, FILE.part stays and `rrd` is None)."""
        if not self._closed:
            self._closed = True
            self._stop.set()
            self._wake.set()
            if self._thread is not None:
                self._thread.join()   # its last drain sent everything
            else:
                try:
                    self._drain(final=True)   # threaded=False: the cycles held back, the events waiting
                except Exception as exc:  # noqa: BLE001 - the sinks are still closed below
                    if self._first_error is None:
                        self._first_error = f"telemetry: closing: {type(exc).__name__}: {exc}"
            self._rrd = self._rec.close(finalise)
        return self.stats()
