"""`TelemetryProcess`: the live telemetry writer in a child process, same live API as `TelemetryWriter`.

Why: in-process, the Rerun/arrow work (about a quarter of a CPU at a 10 ms SYNC) shares the cycle's
interpreter lock, and single `send_columns` calls held it for up to 41 ms, which made the cycle
thread wake that late. Here the cycle's side stays an O(1) enqueue; a small thread of this process
stacks each flush period's cycles into `CycleColumns` and pickles them down a pipe; the child
(spawned, normal priority, SIGINT/SIGTERM ignored: the parent decides when a run ends) sends them
to Rerun with the same `TelemetryWriter` code, so the recording is identical. If the parent dies,
the child sees the pipe close and leaves FILE.part (not a whole run); if the child dies, the
parent counts what it could not send as dropped and says why in `first_error`.
"""
from __future__ import annotations

import multiprocessing
import signal
import threading
from collections.abc import Mapping, Sequence
from multiprocessing.connection import Connection
from typing import Any

from .records import SceneGeometry
from .sinks import SinkSpec
from .writer import LiveQueue, TelemetryStats, TelemetryWriter

READY_TIMEOUT_S = 120.0   # the child imports numpy, pyarrow and rerun before it is ready
CLOSE_TIMEOUT_S = 120.0   # the child sends what is left and finalises the file
_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def child_main(conn: Connection, geometry: SceneGeometry, sinks: SinkSpec, kwargs: dict[str, Any]) -> None:
    """The child: a TelemetryWriter without its own thread, fed by the parent's messages
    ("data", cols, events) / ("meta", meta) / ("close", finalise); answers ("ready",) or ("error", text)
    once, and ("stats", TelemetryStats, first error or None) on close."""
    for sig in _SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    try:
        writer = TelemetryWriter(geometry, sinks, threaded=False, **kwargs)
    except Exception as exc:  # noqa: BLE001 - reported to the parent as one line
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready",))
    error: str | None = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):   # the parent is gone: what was written stays in FILE.part
            writer.close(finalise=False)
            return
        try:
            if msg[0] == "data":
                writer.write_drained(msg[1], msg[2])
            elif msg[0] == "meta":
                writer.set_meta(msg[1])
            elif msg[0] == "close":
                writer.write_drained(None, [], final=True)
                conn.send(("stats", writer.close(bool(msg[1])), error))
                return
        except Exception as exc:  # noqa: BLE001 - one bad batch must not end the recording
            if error is None:
                error = f"telemetry process: {type(exc).__name__}: {exc}"


class TelemetryProcess(LiveQueue):
    """`log_cycle` / `log_event` / `set_meta` / `close` of TelemetryWriter, the writing done by a child process."""

    def __init__(self, geometry: SceneGeometry, sinks: SinkSpec | None = None, *,
                 node_ids: Sequence[int] = tuple(range(1, 17)), meta: Mapping[str, Any] | None = None,
                 flush_period_s: float = 0.1, queue_size: int = 10_000, **writer_kwargs: Any) -> None:
        super().__init__(queue_size, geometry.n_ropes, len(node_ids))
        if flush_period_s <= 0:
            raise ValueError(f"TelemetryProcess: flush_period_s: expected > 0, got {flush_period_s}")
        spec = sinks or SinkSpec()
        spec.check_rrd_dir()   # here: the child would say so too late
        self.flush_period_s = float(flush_period_s)
        self._failed: str | None = None     # why the child cannot take data (then data is dropped)
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        ctx = multiprocessing.get_context("spawn")   # never fork a process that has threads
        self._conn, child = ctx.Pipe()
        kwargs = dict(writer_kwargs, node_ids=tuple(int(n) for n in node_ids), meta=meta)
        self._proc = ctx.Process(target=child_main, args=(child, geometry, spec, kwargs),
                                 name="cdpr-telemetry", daemon=True)
        # blocked here, SIGINT/SIGTERM start blocked in the child (the mask survives exec), and one that
        # arrives meanwhile is delivered to this process once unblocked, not lost
        old = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
        try:
            self._proc.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        child.close()
        self._thread = threading.Thread(target=self._run, name="telemetry-feed", daemon=True)
        self._thread.start()

    @property
    def pid(self) -> int | None:
        """The child's process id."""
        return self._proc.pid

    # -- live path (log_cycle, log_event: LiveQueue) ----------------------------------------------
    def set_meta(self, meta: Mapping[str, Any]) -> None:
        """(Re)write the static `meta` entity."""
        self._send(("meta", dict(meta)), 0)

    # -- the feed thread ------------------------------------------------------------------------
    def _run(self) -> None:
        self._await_ready()
        while not self._stop.is_set():
            self._wake.wait(self.flush_period_s)
            self._wake.clear()
            self._drain()
        self._drain()

    def _await_ready(self) -> None:
        try:
            if not self._conn.poll(READY_TIMEOUT_S):
                self._fail(f"telemetry process not ready after {READY_TIMEOUT_S:g} s")
                return
            msg = self._conn.recv()
        except (EOFError, OSError):
            self._fail(f"telemetry process ended at start-up (exit code {self._proc.exitcode})")
            return
        if msg[0] != "ready":
            self._fail(f"telemetry process could not start: {msg[1]}")

    def _drain(self) -> None:
        """What `take_stacked` gives, down the pipe."""
        cols, events = self.take_stacked()
        if cols is None and not events:
            return
        self._send(("data", cols, events), 0 if cols is None else len(cols))

    def _send(self, msg: tuple[Any, ...], rows: int) -> None:
        if self._failed is None:
            try:
                with self._send_lock:
                    self._conn.send(msg)
                return
            except (OSError, ValueError):   # BrokenPipeError, or the connection closed
                self._proc.join(1.0)
                self._fail(f"telemetry process ended early (exit code {self._proc.exitcode})")
        self._dropped += rows

    def _fail(self, why: str) -> None:
        if self._failed is None:
            self._failed = why
            if self._first_error is None:
                self._first_error = why

    # -- end ------------------------------------------------------------------------------------
    def close(self, finalise: bool = True) -> TelemetryStats:
        """Send what is left, let the child finalise the sinks (FILE.part → FILE), wait for it."""
        if self._closed:
            return self._stats
        self._closed = True
        self._stop.set()
        self._wake.set()
        self._thread.join()
        child: TelemetryStats | None = None
        if self._failed is None:
            try:
                with self._send_lock:
                    self._conn.send(("close", finalise))
                if self._conn.poll(CLOSE_TIMEOUT_S):
                    _, child, error = self._conn.recv()
                    if error and self._first_error is None:
                        self._first_error = error
                else:
                    self._fail(f"telemetry process did not finish within {CLOSE_TIMEOUT_S:g} s")
            except (EOFError, OSError, ValueError):
                self._proc.join(1.0)
                self._fail(f"telemetry process ended before closing (exit code {self._proc.exitcode})")
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)
        self._conn.close()
        self._stats = TelemetryStats(
            cycles_queued=self._queued, cycles_sent=child.cycles_sent if child else 0,
            cycles_dropped=self._dropped, cycles_rejected=self._rejected,
            scenes_sent=child.scenes_sent if child else 0, events_sent=child.events_sent if child else 0,
            first_error=self._first_error, rrd=child.rrd if child else None)
        return self._stats

    def __enter__(self) -> TelemetryProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

