"""Send `CycleColumns` and `Event`s to a RecordingStream as columns (`send_columns`), many cycles a call.

One `ColumnSender` per recording; it remembers what must carry across batches (last drawn scene
bucket, last 402 state per drive, last tension vector for the rope colours, cycle → time for
stamping events) so that live batching and one-shot replay send the same rows.
"""
from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import rerun as rr

from .records import CycleColumns, Event, SceneGeometry
from .scene import decimate, error_colours, quaternions_xyzw, rope_strips, tension_colours

POSE_NAMES = ["x (mm)", "y (mm)", "z (mm)", "α (rad)", "β (rad)", "γ (rad)"]
CYCLE = "cycle"
TIME = "time"
CYCLE_MEMORY = 10_000     # cycles whose time is remembered for stamping events (100 s at 10 ms)


class CycleTimes:
    """cycle → time of the most recent `size` rows sent (for stamping events), in arrays allocated once,
    so that a long run's memory does not grow with it."""

    def __init__(self, size: int = 2 * CYCLE_MEMORY) -> None:
        self.size = int(size)
        self._cycle = np.zeros(self.size, dtype=np.int64)
        self._time = np.zeros(self.size, dtype=np.float64)
        self._seq = np.full(self.size, -1, dtype=np.int64)   # order written; -1 = empty slot
        self._n = 0

    def __len__(self) -> int:
        return min(self._n, self.size)

    def add(self, cycles: np.ndarray, times: np.ndarray) -> None:
        """Remember these rows (the last `size` of them if there are more)."""
        k = int(cycles.shape[0])
        skip = max(0, k - self.size)
        seq = self._n + np.arange(skip, k, dtype=np.int64)
        pos = seq % self.size
        self._cycle[pos] = cycles[skip:]
        self._time[pos] = times[skip:]
        self._seq[pos] = seq
        self._n += k

    def time_of(self, cycle: int) -> float | None:
        """The time of `cycle` (its latest row), or None if it is not remembered."""
        hit = np.flatnonzero((self._cycle == cycle) & (self._seq >= 0))
        if hit.size == 0:
            return None
        return float(self._time[hit[np.argmax(self._seq[hit])]])

    def last_at_or_before(self, time_s: float) -> int | None:
        """The highest remembered cycle whose time is at or before `time_s`, or None."""
        ok = (self._seq >= 0) & (self._time <= time_s)
        return int(self._cycle[ok].max()) if ok.any() else None


def _index(cycle: np.ndarray, time_s: np.ndarray) -> list[rr.TimeColumn]:
    """The two timelines for a set of rows: `cycle` (sequence) and `time` (duration, s)."""
    return [rr.TimeColumn(CYCLE, sequence=cycle), rr.TimeColumn(TIME, duration=time_s)]


class ColumnSender:
    """Turns columns of cycles into Rerun entities (docs/telemetry.md) on one RecordingStream."""

    def __init__(self, stream: rr.RecordingStream, geometry: SceneGeometry, node_ids: Sequence[int], *,
                 scene_hz: float = 30.0, tension_range_n: tuple[float, float] = (20.0, 2000.0),
                 length_error_full_scale_mm: float = 1.0, yield_gil: bool = False) -> None:
        self.stream = stream
        # On the live telemetry thread, give the GIL back after every send so that the cycle
        # thread, waking for its deadline, waits ~0.1 ms instead of a full switch interval (5 ms).
        self._yield = (lambda: time.sleep(0)) if yield_gil else (lambda: None)
        self._settle: Callable[[], None] | None = None   # `send(settle=...)`, for the call's duration
        self.geometry = geometry
        self.node_ids = [int(n) for n in node_ids]
        self.scene_hz = float(scene_hz)
        self.tension_range_n = tension_range_n
        self.length_error_full_scale_mm = float(length_error_full_scale_mm)
        self._last_bucket: int | None = None
        self._last_states: list[str] = [""] * len(self.node_ids)
        self._last_tensions: np.ndarray | None = None   # last complete tension vector (colours)
        self._cycle_time = CycleTimes()                  # cycle → time of recent rows (events)
        self.max_cycle = -(2 ** 62)                      # highest cycle sent so far
        self._lock = threading.Lock()
        self.rows_sent = 0
        self.scenes_sent = 0
        self.events_sent = 0

    # -- static parts ---------------------------------------------------------------------------
    def send_static(self) -> None:
        """World axes, anchors, platform box and its ghost, platform points, series names."""
        g = self.geometry
        log = self.stream.log
        n = g.n_ropes
        log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        log("world/anchors", rr.Points3D(g.frame_anchors, radii=15.0, colors=[230, 230, 230],
                                         labels=[f"A{i}" for i in range(1, n + 1)]), static=True)
        half = g.box_size_mm / 2.0
        centre = [0.0, 0.0, half[2]]
        log("world/platform", rr.Boxes3D(half_sizes=[half], centers=[centre], colors=[[90, 140, 220, 255]],
                                         fill_mode="solid"), static=True)
        log("world/platform/points", rr.Points3D(g.platform_points, radii=10.0, colors=[255, 200, 0],
                                                 labels=[f"a{i}" for i in range(1, n + 1)]), static=True)
        log("world/platform_target", rr.Boxes3D(half_sizes=[half], centers=[centre],
                                                colors=[[200, 200, 200, 90]], fill_mode="majorwireframe"),
            static=True)
        for path in ("platform/pose", "platform/pose_target"):
            log(path, rr.SeriesLines(names=POSE_NAMES), static=True)

    def send_meta(self, meta: Mapping[str, Any]) -> None:
        """Static `meta`: config hash, program version, drive identities (any JSON-able values)."""
        flat: dict[str, Any] = {k: (v if isinstance(v, (str, int, float, bool)) else json.dumps(v, sort_keys=True,
                                                                                        default=str))
                for k, v in meta.items()}
        lines = ["# cdpr-bridge recording", ""] + [f"- **{k}**: `{v}`" for k, v in flat.items()]
        with self._lock:
            self.stream.log("meta", rr.AnyValues(**flat), rr.TextDocument("\n".join(lines), media_type="text/markdown"),
                            static=True)

    # -- per-cycle columns ----------------------------------------------------------------------
    def _pause(self) -> None:
        """After each `send_columns`: wait until it is written if `send` was given `settle`, then give
        the GIL back if `yield_gil`."""
        if self._settle is not None:
            self._settle()
        self._yield()

    def _scalars(self, path: str, idx: list[rr.TimeColumn], values: np.ndarray) -> None:
        self.stream.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=values))
        self._pause()

    def _masked(self, path: str, cols: CycleColumns, values: np.ndarray, mask: np.ndarray) -> None:
        """Send only the rows where `mask` holds (a quantity measured on some cycles only)."""
        if mask.all():
            self._scalars(path, _index(cols.cycle, cols.time_s), values)
        elif mask.any():
            self._scalars(path, _index(cols.cycle[mask], cols.time_s[mask]), values[mask])

    def _finite(self, path: str, cols: CycleColumns, values: np.ndarray | None) -> None:
        """A quantity measured on some cycles only (NaN on the others; None: not recorded): its finite rows."""
        if values is not None:
            self._masked(path, cols, values, np.isfinite(values))

    def _per_column(self, cols: CycleColumns, idx: list[rr.TimeColumn], bases: list[str],
                    every_row: dict[str, np.ndarray], measured: tuple[str, np.ndarray | None]) -> None:
        """One entity group per column j (a rope, a drive) under `bases[j]`: each of `every_row` on every
        row, and `measured` (name, values or None) on the rows where it is finite."""
        name, some = measured
        for j, base in enumerate(bases):
            for leaf, values in every_row.items():
                self._scalars(f"{base}/{leaf}", idx, values[:, j])
            self._finite(f"{base}/{name}", cols, None if some is None else some[:, j])

    def send(self, cols: CycleColumns, settle: Callable[[], None] | None = None) -> None:
        """Send every entity for these rows; the 3D scene only on rows `decimate` keeps. `settle` is called
        after each entity's columns (the writer waits there until they are written, so that a large
        batch never has all its entities in Rerun's queues at once)."""
        n = len(cols)
        if n == 0:
            return
        cols.validate(self.geometry.n_ropes, len(self.node_ids))
        with self._lock:
            self._settle = settle
            try:
                self._send_locked(cols)
            finally:
                self._settle = None

    def _send_locked(self, cols: CycleColumns) -> None:
        """`send`'s work, under its lock."""
        idx = _index(cols.cycle, cols.time_s)
        self._scalars("platform/pose", idx, cols.pose)
        self._scalars("platform/pose_target", idx, cols.pose_target)
        self._finite("platform/fk_residual", cols, cols.fk_residual_mm)
        self._per_column(cols, idx, [f"cables/{i + 1}" for i in range(cols.n_ropes)],
                         {"length": cols.lengths, "target": cols.lengths_target}, ("tension", cols.tensions))
        self._per_column(cols, idx, [f"drives/{node}" for node in self.node_ids],
                         {"position": cols.positions_mm, "target": cols.targets_mm},
                         ("following_error", cols.following_error_mm))
        if cols.drive_states is not None:
            self._send_states(cols)
        self._finite("bus/load", cols, cols.bus_load)
        self._finite("bus/cycle_time", cols, cols.cycle_time_s)
        self._send_scene(cols)
        self._remember_cycles(cols)
        self.rows_sent += len(cols)

    def _send_states(self, cols: CycleColumns) -> None:
        """`drives/{node}/state` as StateChange, only on rows where the state changed."""
        states = cols.drive_states
        assert states is not None
        for j, node in enumerate(self.node_ids):
            col = states[:, j]
            rows: list[int] = []
            last = self._last_states[j]
            for k, st in enumerate(col):
                if st and st != last:
                    rows.append(k)
                    last = st
            self._last_states[j] = last
            if rows:
                r = np.asarray(rows)
                self.stream.send_columns(f"drives/{node}/state", indexes=_index(cols.cycle[r], cols.time_s[r]),
                                         columns=rr.StateChange.columns(state=[str(s) for s in col[r]]))
                self._pause()

    def _send_scene(self, cols: CycleColumns) -> None:
        """Platform and target transforms and coloured rope strips, decimated to `scene_hz`."""
        keep, self._last_bucket = decimate(cols.time_s, self.scene_hz, self._last_bucket)
        m = keep.size
        if m == 0:
            return
        idx = _index(cols.cycle[keep], cols.time_s[keep])
        pose = cols.pose[keep]
        target = cols.pose_target[keep]
        for path, q in (("world/platform", pose), ("world/platform_target", target)):
            self.stream.send_columns(path, indexes=idx,
                                     columns=rr.Transform3D.columns(translation=q[:, 0:3],
                                                                    quaternion=quaternions_xyzw(q[:, 3:6])))
            self._pause()
        g = self.geometry
        strips = rope_strips(pose, g.frame_anchors, g.platform_points)
        tens, have = self._carried_tensions(cols, keep)
        colours = error_colours(cols.lengths[keep] - cols.lengths_target[keep], self.length_error_full_scale_mm)
        if have.any():
            colours[have] = tension_colours(tens[have], *self.tension_range_n)
        n_r = g.n_ropes
        self.stream.send_columns(
            "world/cables", indexes=idx,
            columns=rr.LineStrips3D.columns(strips=strips.reshape(m * n_r, 2, 3), colors=colours.reshape(m * n_r, 4),
                                            radii=np.full(m * n_r, 6.0, dtype=np.float32)).partition([n_r] * m))
        self._pause()
        self.scenes_sent += m

    def _carried_tensions(self, cols: CycleColumns, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The last complete tension vector at or before each kept row (carried across batches).

        Tensions arrive on some cycles only (every 10th live); between them the ropes keep the
        colour of the last vector seen. Returns (tensions (m, n_ropes), mask of rows that have one).
        """
        n_r = cols.n_ropes
        m = keep.size
        out = np.full((m, n_r), np.nan)
        rows = np.arange(len(cols))
        if cols.tensions is not None:
            full = np.isfinite(cols.tensions).all(axis=1)
            last = np.maximum.accumulate(np.where(full, rows, -1))     # last tension row ≤ r, −1 if none
            src = last[keep]
            got = src >= 0
            out[got] = cols.tensions[src[got]]
            if full.any():
                carry = cols.tensions[int(np.flatnonzero(full)[-1])].copy()
            else:
                carry = self._last_tensions
        else:
            got = np.zeros(m, dtype=bool)
            carry = self._last_tensions
        if self._last_tensions is not None:
            out[~got] = self._last_tensions
            got = np.ones(m, dtype=bool)
        self._last_tensions = carry
        return out, got

    # -- events on the run's own timeline ------------------------------------------------------
    def _remember_cycles(self, cols: CycleColumns) -> None:
        """Keep cycle → time of the rows sent (at least the most recent `CYCLE_MEMORY` cycles)."""
        self._cycle_time.add(cols.cycle, cols.time_s)
        self.max_cycle = max(self.max_cycle, int(cols.cycle.max()))

    def waits_for_its_cycle(self, ev: Event) -> bool:
        """True if `ev` names a cycle not sent yet (live: its sample is still queued)."""
        return ev.cycle is not None and ev.cycle > self.max_cycle

    def stamp(self, ev: Event) -> tuple[int, float]:
        """(cycle, time) an event is shown at: its cycle's own time when that cycle was sent, else its
        own time (and, for an event without a cycle, the last sent cycle at or before that time)."""
        if ev.cycle is not None:
            t = self._cycle_time.time_of(ev.cycle)
            return ev.cycle, (float(ev.time_s) if t is None else t)
        before = self._cycle_time.last_at_or_before(float(ev.time_s))
        return (0 if before is None else before), float(ev.time_s)

    def send_events(self, events: Sequence[Event]) -> None:
        """The `events` TextLog rows, one per event, on both timelines (see `stamp`)."""
        if not events:
            return
        with self._lock:
            stamped = [self.stamp(e) for e in events]
            cyc = np.fromiter((c for c, _ in stamped), dtype=np.int64, count=len(events))
            ts = np.fromiter((t for _, t in stamped), dtype=np.float64, count=len(events))
            self.stream.send_columns("events", indexes=_index(cyc, ts),
                                     columns=rr.TextLog.columns(text=[e.line() for e in events],
                                                                level=[e.level for e in events]))
            self.events_sent += len(events)
