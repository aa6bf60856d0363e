"""`TelemetryProcess`: the live telemetry writer in a child process, same live API as `TelemetryWriter`.

Why: in-process, the Rerun/arrow work (about a quarter of a CPU at a 10 ms SYNC) shares the cycle's
interpreter lock, and single `send_columns` calls held it for up to 41 ms, which made the cycle
thread wake that late. Here the cycle's side stays an O(1) enqueue; a small thread of this process
stacks each flush period's cycles into `CycleColumns` and pickles them down a pipe; the child
(spawned, normal priority, SIGINT/SIGTERM ignored: the parent decides when a run ends) sends them
to Rerun with the same `TelemetryWriter` code, so the recording is identical. If the parent dies,
the child sees the pipe close and leaves FILE.part (not a whole run); if the child dies, the
parent counts what it could not send as dropped and says why in `first_error`. The child's writer
sends an .rrd-only recording `RRD_CHUNK_S` of cycles at a time (writer.py's note on memory: Rerun's
file sink keeps metadata per chunk until close), so its memory stays flat over a long run.

Nothing here waits without a bound: the cycle's side only appends to deques (`set_meta` too), all
pipe writes are the feed thread's, and `close()` gives the child `CLOSE_TIMEOUT_S` to take the rest
and finalise the file, then stops it (SIGTERM, then SIGKILL) and reports the recording as not
written (`write_error`), its FILE.part kept. A child hung inside Rerun (it was seen on a full disk)
so costs a run at most `CLOSE_BOUND_S` at its end, and leaves no process behind.
"""
from __future__ import annotations

import atexit
import multiprocessing
import signal
import threading
import time
import weakref
from collections import deque
from collections.abc import Mapping, Sequence
from multiprocessing.connection import Connection
from typing import Any

from drivers.closing import Closing

from .records import SceneGeometry
from .sinks import SinkSpec
from .writer import LiveQueue, TelemetryStats, TelemetryWriter

READY_TIMEOUT_S = 120.0   # the child imports numpy, pyarrow and rerun before it is ready
CLOSE_TIMEOUT_S = 6.0     # close(): the child takes what is left and finalises the file within this
EXIT_WAIT_S = 1.0         # a child that answered: its own exit
TERM_WAIT_S = 0.5         # after SIGTERM (which the child ignores once it runs: then SIGKILL)
KILL_WAIT_S = 1.0         # after SIGKILL; and for the feed thread once the child is gone
CLOSE_BOUND_S = CLOSE_TIMEOUT_S + EXIT_WAIT_S + TERM_WAIT_S + 2 * KILL_WAIT_S   # close() returns within this
POLL_S = 0.05
_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_live: weakref.WeakSet[TelemetryProcess] = weakref.WeakSet()


def child_main(conn: Connection, geometry: SceneGeometry, sinks: SinkSpec, kwargs: dict[str, Any]) -> None:
    """The child: a TelemetryWriter without its own thread, fed by the parent's messages
    ("data", cols, events) / ("meta", meta) / ("close", finalise); answers ("ready",) or ("error", text)
    once, and ("stats", TelemetryStats or None, first error or None) on close."""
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
                conn.send(("stats", *_close_writer(writer, bool(msg[1]), error)))
                return
        except Exception as exc:  # noqa: BLE001 - one bad batch must not end the recording
            if error is None:
                error = f"telemetry process: {type(exc).__name__}: {exc}"


def _close_writer(writer: TelemetryWriter, finalise: bool,
                  error: str | None) -> tuple[TelemetryStats | None, str | None]:
    """The child's end: the events still held back, then the writer's close; (stats or None, first error)."""
    try:
        writer.write_drained(None, [], final=True)
    except Exception as exc:  # noqa: BLE001 - the file is still finalised below
        error = error or f"telemetry process: {type(exc).__name__}: {exc}"
    try:
        return writer.close(finalise), error
    except Exception as exc:  # noqa: BLE001 - reported to the parent
        return None, error or f"telemetry process: closing: {type(exc).__name__}: {exc}"


@atexit.register
def _end_leftovers() -> None:
    """At interpreter exit, a TelemetryProcess never closed (its run raised) is closed unfinalised and
    bounded. Registered after multiprocessing's own exit handler, so it runs before it: that one
    would wait, unbounded, for a child that ignores SIGTERM and still reads an open pipe."""
    for proc in list(_live):
        try:
            proc.close(finalise=False, timeout_s=1.0)
        except Exception:  # noqa: BLE001 - interrupted half-way through __init__: just end the child
            proc._proc.kill()
            proc._proc.join(KILL_WAIT_S)


class TelemetryProcess(LiveQueue, Closing):
    """`log_cycle` / `log_event` / `set_meta` / `close` of TelemetryWriter, the writing done by a child process."""

    def __init__(self, geometry: SceneGeometry, sinks: SinkSpec | None = None, *,
                 node_ids: Sequence[int] = tuple(range(1, 17)), meta: Mapping[str, Any] | None = None,
                 flush_period_s: float = 0.1, queue_size: int = 10_000, **writer_kwargs: Any) -> None:
        super().__init__(queue_size, geometry.n_ropes, len(node_ids))
        if flush_period_s <= 0:
            raise ValueError(f"TelemetryProcess: flush_period_s: expected > 0, got {flush_period_s}")
        spec = sinks or SinkSpec()
        spec.check_rrd_dir()   # here: the child would say so too late
        self.sinks = spec
        self.flush_period_s = float(flush_period_s)
        self._failed: str | None = None     # why the child cannot take data (then data is dropped)
        self._metas: deque[dict[str, Any]] = deque()   # set_meta's, sent by the feed thread
        self._finalise = True                # close()'s choice, sent by the feed thread
        self._stats: TelemetryStats          # set by the first close()
        self._deadline = float("inf")        # set by close(): the feed thread stops waiting for the child then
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
            _live.add(self)   # from here on, the interpreter's exit ends the child whatever happens
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        child.close()
        self._started = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="telemetry-feed", daemon=True)
        self._thread.start()

    @property
    def pid(self) -> int | None:
        """The child's process id."""
        return self._proc.pid

    # -- live path (log_cycle, log_event: LiveQueue) ----------------------------------------------
    def set_meta(self, meta: Mapping[str, Any]) -> None:
        """(Re)write the static `meta` entity; queued for the feed thread, never blocks."""
        self._metas.append(dict(meta))
        self._wake.set()

    # -- the feed thread (the only writer of the pipe) -----------------------------------------
    def _run(self) -> None:
        self._await_ready()
        while not self._stop.is_set():
            self._wake.wait(self.flush_period_s)
            self._wake.clear()
            self._drain()
        self._drain()
        self._send(("close", self._finalise), 0)

    def _await_ready(self) -> None:
        """The child's first answer, waited for until it is late or close() gives up on it."""
        try:
            while not self._conn.poll(POLL_S):
                if time.monotonic() > min(self._started + READY_TIMEOUT_S, self._deadline):
                    self._fail(f"telemetry process not ready after {time.monotonic() - self._started:.0f} s")
                    return
            msg = self._conn.recv()
        except (EOFError, OSError):
            self._proc.join(EXIT_WAIT_S)
            self._fail(f"telemetry process ended at start-up (exit code {self._proc.exitcode})")
            return
        if msg[0] != "ready":
            self._fail(f"telemetry process could not start: {msg[1]}")

    def _drain(self) -> None:
        """The newest meta, then what `take_stacked` gives, down the pipe."""
        meta = None
        while self._metas:
            meta = self._metas.popleft()
        if meta is not None:
            self._send(("meta", meta), 0)
        cols, events = self.take_stacked()
        if cols is None and not events:
            return
        self._send(("data", cols, events), 0 if cols is None else len(cols))

    def _send(self, msg: tuple[Any, ...], rows: int) -> None:
        if self._failed is None:
            try:
                self._conn.send(msg)
                return
            except (OSError, ValueError):   # BrokenPipeError, or the connection closed
                self._proc.join(EXIT_WAIT_S)
                self._fail(f"telemetry process ended early (exit code {self._proc.exitcode})")
        self._dropped += rows

    def _fail(self, why: str) -> None:
        if self._failed is None:
            self._failed = why
            if self._first_error is None:
                self._first_error = why

    # -- end ------------------------------------------------------------------------------------
    def close(self, finalise: bool = True, timeout_s: float = CLOSE_TIMEOUT_S) -> TelemetryStats:
        """Send what is left, let the child finalise the sinks (FILE.part → FILE if the file is whole),
        end it. Bounded: a child that has not answered within `timeout_s` is stopped, and close()
        returns within `timeout_s` + 3.5 s (`CLOSE_BOUND_S`) with `rrd` None and `write_error` saying why.
        `finalise=False` (the run did not end normally): FILE.part stays, `rrd` is None."""
        if self._closed:
            return self._stats
        self._closed = True
        self._finalise = finalise
        self._deadline = time.monotonic() + timeout_s
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():   # blocked writing to a child that no longer reads
            self._fail(f"telemetry process stopped taking data (nothing taken for {timeout_s:g} s)")
        child = self._answer(timeout_s)
        self._end_child(answered=child is not None)
        self._thread.join(KILL_WAIT_S)   # a send blocked on the stopped child has failed by now
        if not self._thread.is_alive():
            self._conn.close()
        _live.discard(self)
        self._stats = self._collect(child)
        return self._stats

    def _answer(self, timeout_s: float) -> TelemetryStats | None:
        """The child's ("stats", …) reply, waited for until close()'s deadline; None if there is none."""
        if self._failed is not None:
            return None
        try:
            if not self._conn.poll(max(0.0, self._deadline - time.monotonic())):
                self._fail(f"telemetry process did not finish within {timeout_s:g} s (hung)")
                return None
            _, child, error = self._conn.recv()
        except (EOFError, OSError):
            self._proc.join(EXIT_WAIT_S)
            self._fail(f"telemetry process ended before closing (exit code {self._proc.exitcode})")
            return None
        if error and self._first_error is None:
            self._first_error = error
        if child is None:
            self._fail(error or "telemetry process: closing failed")
        return child

    def _end_child(self, answered: bool) -> None:
        """Reap the child: its own exit (if it answered), else SIGTERM, then SIGKILL; each wait bounded."""
        self._proc.join(EXIT_WAIT_S if answered else 0.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(TERM_WAIT_S)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(KILL_WAIT_S)

    def _collect(self, child: TelemetryStats | None) -> TelemetryStats:
        """The parent's counters with the child's; `write_error` when an .rrd was asked for and not written."""
        write_error = child.write_error if child is not None else self._failed
        return TelemetryStats(
            cycles_queued=self._queued, cycles_sent=child.cycles_sent if child else 0,
            cycles_dropped=self._dropped, cycles_rejected=self._rejected,
            scenes_sent=child.scenes_sent if child else 0, events_sent=child.events_sent if child else 0,
            first_error=self._first_error, rrd=child.rrd if child else None,
            write_error=write_error if self.sinks.rrd is not None else None)
