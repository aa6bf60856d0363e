"""The SYNC cycle (docs/design.md): path time → pose → IK → limits → allocation → counts → RPDOs/SYNC/TPDOs
→ carriages → rope lengths → warm FK → residual, tensions → safety checks → telemetry.

One thread runs it and owns the bus (through the Master). Timing uses deadlines next = t0 + k·T on
the injected clock: `drivers.events.MonotonicClock` in the field, a stepped clock in tests. A cycle whose SYNC goes out
more than T/2 late, that overruns its period, misses a TPDO or finds the drives a period ahead (they
ran on their own through a host stall) counts as missed; a late SYNC re-bases the schedule (no burst
of catch-up SYNCs). None of these is a fault by itself: the lag model re-identifies how many periods
the drives ran (`LagModel.step_after_gap`) and a TPDO that answers the previous SYNC is recognised.
A SYNC gap the model cannot explain, longer than SYNC_STALL_PERIODS while moving, or (at rest too) long
enough that the drives' watch of the master heartbeat runs out, is one fault of its own (`sync_stall`):
the lag-model checks are off from then on, so the reason names the stall, not its consequences.
A sink of the run's record (CAN log, telemetry) that failed or cannot keep up is one too
(`log_write_failed`): the cycle polls its flag (`sink_failure`, never blocking) and a sink never raises into it.
Nothing here writes to a stream: progress only queues a line for a display thread (bridge/display.py).
On the first fault the path clock ramps the path rate to 0 (all 16 targets decelerate together along
the path); a faulty carriage is pinned at its actual position and its partner takes the rest of it.
Each cycle computes its targets first and then waits for its deadline, so the SYNC goes out on time
even when that computation is slow; "work" counts the computation on both sides of the wait.
Per cycle the nominal targets (pose, IK, allocation at the path clock's grid) come from a table
computed in blocks, so only the checks, the exchange, FK and the bookkeeping run every cycle.
`CycleRunner._loop` runs each cycle as phases over one `CycleState` (one object per run, overwritten each
cycle): plan → exchange → estimate → check → react → record, then the end conditions; each phase reads what
the ones before it left there, so each can be driven on its own (tests/test_cycle_phases.py).
"""
from __future__ import annotations

import gc
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from bridge.allocation import PULLEY_GAIN, AllocationError, Allocator, ScalingError
from bridge.feedforward import FeedForward
from bridge.pathclock import PathClock, stop_time_s
from bridge.quickstop import StopDecel
from bridge.residual import LagModel
from bridge.runstats import CycleRecord  # the per-cycle record: a bounded ring and running figures
from bridge.safety import SafetyMonitor, faults_from_events, log_write_fault, sync_stall_fault
from bridge.supervisor import Fault, FaultCause, State, Supervisor
from bridge.windows import MIN_EXPLAINED, TimingCheck, Windows, mismatch_line
from drivers import cia402
from drivers.cia402 import State as DriveState
from drivers.errors import TargetError
from drivers.events import EventKind
from drivers.realtime import fifo
from kinematics.forward import forward_kinematics
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.tension import TensionCheck

if TYPE_CHECKING:
    from drivers.master import Master

#: causes whose node is not pinned: a target refused before it went out, or a drive that follows another
#: response than its model (healthy: it stops on the path like the others)
NO_PIN_CAUSES = frozenset({FaultCause.CARRIAGE_SPEED, FaultCause.CARRIAGE_ACCEL, FaultCause.TRAVEL, FaultCause.SCALING,
                           FaultCause.MODEL_MISMATCH})
#: causes after which the master cannot command the drives: the drives' own quick stop is the fallback
#: (after bus-off the master sends nothing at all: their heartbeat and SYNC watches stop them).
#: `bus_error` (error-passive past its limit) is not one: frames still get through, so the ramp is driven.
BUS_DEAD_CAUSES = frozenset({FaultCause.CAN_SEND_FAILED, FaultCause.BUS_OFF})
#: drives on several buses: a fault of one of these with every drive of one bus missing is that bus lost
LOST_DRIVE_CAUSES = frozenset({FaultCause.TPDO_MISSING, FaultCause.HEARTBEAT_LOST})
TELEMETRY_TENSION_EVERY = 10      # cycles between tension vectors sent to telemetry (≥ 10 Hz at 10 ms)
MARGIN_EVERY = 5                  # cycles between tension margins while running (every cycle once stopping)
SYNC_STALL_PERIODS = 4.5          # a SYNC gap longer than this while moving is a fault: `sync_stall`
HEARTBEAT_SILENCE_FRACTION = 0.9  # ... and at rest, one that kept our heartbeat silent this share of 0x1016's time
STALL_CONSEQUENCE_CYCLES = 5      # ... or one a drive's communication EMCY follows within this many cycles
WATCH_EMCY_CODES = frozenset({0x8100, 0x8130})   # a drive's own watch ran out: communication, life guard/heartbeat
FREE_RUN_TRIGGER_MM = 0.02        # model deviation that starts a search for periods the drives ran alone
FREE_RUN_MAX_RUN = 3              # on-time SYNCs in a row the drives may seem to have run alone (a stall is one)
UNSEEN_GAP_MAX = 4               # SYNCs after a late one without a measurement that may still decide its free periods
TABLE_BLOCK = 128                 # nominal targets computed per block
SWITCH_INTERVAL_S = 0.0005        # GIL switch interval while the cycle runs (Python default 5 ms)
_NAN2 = np.array([math.nan, math.nan])
_OE = DriveState.OPERATION_ENABLED
_GAIN = float(PULLEY_GAIN)        # K entry as a float (rope length per mm of carriage)


class TargetTable:
    """Nominal targets at the path clock's grid τ_i (i SYNC periods after the start, clamped to the
    end): pose, rope lengths (IK) and carriage split (allocation), computed TABLE_BLOCK rows at a time.
    A block that cannot be allocated ends the table: those cycles compute (and refuse) on their own."""

    def __init__(self, trajectory: Trajectory, geom: Geometry, alloc: Allocator, period_s: float) -> None:
        self.traj = trajectory
        self.geom = geom
        self.alloc = alloc
        self.T = float(period_s)
        self.duration = float(trajectory.duration)
        self._start = -1
        self._tau_last = 0.0        # τ of the row before the current block (same sums as PathClock)
        self._next_start = 0
        self.q = self.l = self.s = self.tau = None  # type: ignore[assignment]  # arrays once the first block is computed
        self.broken_at: int | None = None

    def _fill(self, start: int) -> bool:
        if start != self._next_start or (self.broken_at is not None and start >= self.broken_at):
            return False
        taus = np.empty(TABLE_BLOCK)
        t = self._tau_last
        for j in range(TABLE_BLOCK):
            t += self.T
            taus[j] = t
        tt = np.minimum(taus, self.duration)
        try:
            q = self.traj.sample(tt)
            l = inverse_kinematics(self.geom, q)
            s = self.alloc.allocate(l)
        except Exception:  # noqa: BLE001 - the cycle computes these rows itself (and trips there)
            self.broken_at = start
            return False
        self.q, self.l, self.s, self.tau = q, l, s, tt
        self._start = start
        self._tau_last = float(taus[-1])
        self._next_start = start + TABLE_BLOCK
        return True

    def row(self, i: int) -> tuple[float, np.ndarray, np.ndarray, np.ndarray] | None:
        """(τ, q*, l*, s*) of grid row i ≥ 1 (τ_i = i advances of the path clock), or None."""
        j = i - 1 - self._start
        if self._start < 0 or not 0 <= j < TABLE_BLOCK:
            if i < 1 or not self._fill((i - 1) // TABLE_BLOCK * TABLE_BLOCK):
                return None
            j = i - 1 - self._start
        return float(self.tau[j]), self.q[j], self.l[j], self.s[j]


class PathRows:
    """Nominal (q*, l*, s*) at the path times one cycle needs: its own SYNC's and those its fed-forward
    targets aim at (up to 3 SYNCs ahead). Rows on the path clock's grid come from the TargetTable (asked
    in order: one new row a cycle); others (during a stop) are computed; recent rows are kept by path
    time, so each is computed once."""

    def __init__(self, table: TargetTable, trajectory: Trajectory, geom: Geometry, alloc: Allocator) -> None:
        self.table = table
        self.traj = trajectory
        self.geom = geom
        self.alloc = alloc
        self._rows: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def rows(self, taus: list[float], grid_i: int | None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(q*, l*, s*) at each path time; taus[m] is grid row grid_i + m when grid_i is given.
        AllocationError (or ScalingError) when a row cannot be allocated: no target from it."""
        rows = self._rows
        out: list[Any] = [None] * len(taus)
        missing = []
        for m, t in enumerate(taus):
            r = rows.get(t)
            if r is None and grid_i is not None:
                row = self.table.row(grid_i + m)
                if row is not None and row[0] == t:
                    r = rows[t] = row[1:]
            if r is None:
                missing.append(m)
            else:
                out[m] = r
        if missing:
            q = self.traj.sample(np.array([taus[m] for m in missing]))
            l = inverse_kinematics(self.geom, q)
            s = self.alloc.allocate(l)
            for i, m in enumerate(missing):
                out[m] = rows[taus[m]] = (q[i], l[i], s[i])
        if len(rows) > 2 * len(taus) + 2:
            for t in [t for t in rows if t < taus[0]]:
                del rows[t]
        return out


class Trajectory(Protocol):
    """What the cycle samples: `duration` (s) and `sample(t) -> (N, 6)` poses."""

    duration: float

    def sample(self, t: Any) -> np.ndarray: ...


@dataclass
class RunStats:
    """Outcome of one `CycleRunner.run`: counts, the record (CycleRecord: the last RECORD_CAPACITY cycles'
    rows and the whole run's running figures, bridge/runstats.py), the reason if a fault stopped it."""

    cycles: int
    missed_cycles: int
    late_starts: int
    overruns: int
    missing_tpdo_cycles: int
    reason: Fault | None
    quick_stop_fallback: bool
    record: CycleRecord
    trip_cycle: int | None
    ramp_start_cycle: int | None
    rest_cycle: int | None
    pinned_nodes: list[int]
    drives_ahead_cycles: int = 0     # cycles where the drives had run periods of their own (host stall)
    stale_tpdos: int = 0             # TPDO1s recognised as answering the previous SYNC
    rt_note: str = ""                # the cycle thread's scheduling, e.g. "SCHED_FIFO 20"
    origin_s: float = 0.0            # clock time of record.time_s = 0 (the run's t = 0)
    sync_skew_max_s: float = 0.0     # drives on several buses: the last bus's SYNC after the first's, at most
    sync_skew_over: int = 0          # cycles with that skew above T/2 (counted as missed)
    buses: int = 1                   # the buses the drives are on
    lost_bus: str = ""               # several buses: the one lost and why ("" if none)


@dataclass(slots=True, eq=False)
class CycleState:
    """What the phases of one SYNC cycle hand each other (plan → exchange → estimate → check → react →
    record) and what carries over to the next cycle. One object per run (`CycleRunner._new_state`), its
    fields overwritten every cycle, so the hot path allocates no state of its own."""

    # the run's fixed context
    rec: CycleRecord
    pc: PathClock
    rows_at: Callable[[list[float], int | None], list[tuple[np.ndarray, np.ndarray, np.ndarray]]]
    duration: float                   # the trajectory's, s of path time
    stop_at_s: float | None           # path time of a controlled stop (not a fault), or None
    origin: float                     # clock time of the run's t = 0
    ahead_max: int                    # the longest feed-forward lead, SYNCs (0: no feed-forward)
    one_ahead: int | None             # the lead when every drive has the same one
    cols: np.ndarray                  # 0 … n − 1 (picks each drive's lead row)
    window_min: float                 # the narrowest fixed following window, mm (a gap the model cannot explain)
    alarm: float | None               # the windows' residual alarm, mm (None: the SafetyLimits' own)
    cap_window: np.ndarray | None     # the ramp-in's following window: each drive's cap
    expect_all: np.ndarray            # every drive expected operation enabled
    cw_enable: np.ndarray             # the controlwords while running
    cw_quick: np.ndarray              # the controlwords once the bus cannot be trusted (0x605A quick stop)
    # carried from cycle to cycle
    t0: float                         # the schedule: deadline of cycle k = t0 + k·T (a late SYNC re-bases it)
    s_meas: np.ndarray                # carriage positions, mm (where a TPDO1 is missing: the lag model's)
    q_prev: np.ndarray                # the last FK pose (the next FK's warm start)
    q_comp_prev: np.ndarray           # the last lag-compensated FK pose (its warm start)
    s_prev: np.ndarray | None         # the last targets that went out, mm
    s_prev2: np.ndarray | None        # the ones before
    s_ref: np.ndarray                 # the path's carriage positions at this SYNC (the residual corrects to them)
    counts: np.ndarray                # the targets this SYNC carries, counts
    cw: np.ndarray                    # the controlwords it carries
    fresh: np.ndarray                 # TPDO1s in and current (last cycle's, until the exchange)
    k: int = 0                        # this cycle's index in the run
    path_i: int = 0                   # the path clock's grid row of this SYNC (TargetTable)
    tau: float = 0.0                  # path time of this SYNC's targets, s
    l_prev: np.ndarray | None = None  # the ropes of the last targets sent, mm
    model_ok: bool = True             # False once the master stalled: the lag model no longer describes the drives
    sink_failed: bool = False         # a record sink's failure was tripped (reported once)
    qs_mode: bool = False             # the drives' quick stop replaces the ramp-down (bus dead)
    hold_left: int | None = None      # cycles still to hold at rest (None: not yet at rest)
    qs_left: int = 0                  # cycles the quick stop may still take
    # handed on within one cycle
    deadline: float = 0.0             # when this SYNC is due (clock time)
    t_begin: float = 0.0              # when this cycle's work began
    t_start: float = 0.0              # when its SYNC went out (before the exchange: when it will)
    t_rel: float = 0.0                # t_start on the run's time base
    pre_work: float = 0.0             # work before the wait, s
    new_targets: bool = False         # new targets go out this cycle
    res: Any = None                   # the master's CycleResult
    s_sent: np.ndarray | None = None  # the targets that went out, mm
    sync_late: float = 0.0            # SYNC send time − its deadline, s
    all_in: bool = True               # every TPDO1 arrived in time (the master's CycleResult.all_in)
    all_fresh: bool = True            # every TPDO1 in and current (none stale either): `fresh.all()`
    states: list[DriveState] = field(default_factory=list)
    following: np.ndarray | None = None   # per drive: operation enabled (None: all of them)
    moving: bool = False              # a carriage faster than 1 mm/s before this SYNC
    drives_ahead: bool = False        # the drives ran periods of their own before this SYNC
    s_pred: np.ndarray | None = None  # the lag model's positions at this SYNC, mm
    l_meas: np.ndarray | None = None  # rope lengths from s_meas, mm
    q_act: np.ndarray | None = None   # the pose by FK from them
    residual_mm: float = 0.0          # that FK's residual
    residual_comp_mm: float = 0.0     # the lag-compensated FK's residual (the alarm's)
    margin: float = math.nan          # tension margin, N (NaN: not computed this cycle)
    tens_mm: np.ndarray = field(default_factory=lambda: _NAN2)   # [min, max] tension, N (NaN: not this cycle)
    faults: list[Fault] = field(default_factory=list)   # this cycle's, for the react phase
    # the run's counts and outcome
    missed: int = 0
    late: int = 0
    overruns: int = 0
    missing_cycles: int = 0
    ahead: int = 0
    stale: int = 0
    skew_max: float = 0.0             # drives on several buses: the largest SYNC skew between them, s
    lost_bus: str = ""                # drives on several buses: the one lost (bus-off, every drive gone), why
    skew_over: int = 0                # cycles whose skew was above T/2 (counted as missed)
    trip_cycle: int | None = None
    ramp_start: int | None = None
    rest_cycle: int | None = None


class CycleRunner:
    """Runs trajectories through the SYNC cycle on a started, enabled Master (see module docstring)."""

    def __init__(self, master: Master, *, geom: Geometry, allocator: Allocator, supervisor: Supervisor,
                 safety: SafetyMonitor, lag: LagModel, tension: TensionCheck | None, period_s: float,
                 clock: Any, telemetry: Any = None, bus_load: float | None = None,
                 hooks: list[Callable[[CycleRunner, int], None]] | None = None,
                 progress: Callable[[int, float, float, float], None] | None = None,
                 stop_request: Callable[[], Fault | None] | None = None,
                 sink_failure: Callable[[], str | None] | None = None,
                 settle_s: float = 0.15, quick_stop_timeout_s: float = 2.0,
                 time_origin: float | None = None, feed_forward: FeedForward | None = None,
                 windows: Windows | None = None) -> None:
        self.master = master
        self.geom = geom
        self.alloc = allocator
        self.sup = supervisor
        self.safety = safety
        self.lag = lag
        self.tension = tension
        self.T = float(period_s)
        self.clock = clock
        self.telemetry = telemetry
        self.bus_load = bus_load
        self.hooks = list(hooks or [])
        self.progress = progress
        self.stop_request = stop_request
        self.sink_failure = sink_failure  # polled every cycle: why the record is no longer whole, or None
        self.ff = feed_forward            # targets sent ahead by each drive's response (None: the path as is)
        self.windows = windows            # the model checks' windows (None: the SafetyLimits' fixed ones)
        # the ramp-in from the measured pose: until this path time the drives are compared with their model
        # (TimingCheck) and a mismatch stops the run before the trajectory; peak speeds for the verdict
        self.ramp_in_until_s = 0.0
        self.ramp_in_speed_mm_s: np.ndarray | None = None
        self.ramp_in_offsets_s: np.ndarray | None = None   # the verdict's timing offsets (s, + later)
        self._timing: TimingCheck | None = None
        self.settle_cycles = max(2, int(math.ceil(settle_s / self.T)))
        self.qs_timeout_cycles = int(math.ceil(quick_stop_timeout_s / self.T))
        n = len(allocator.nodes)
        self.n = n
        self.partner = np.empty(n, dtype=int)
        self.partner[allocator.col_a] = allocator.col_b
        self.partner[allocator.col_b] = allocator.col_a
        self.col_of_node = {node: j for j, node in enumerate(allocator.nodes)}
        self.amin = float(np.min(safety.limits.carriage_amax_mm_s2))
        self.cycle_index = 0
        self.sync_count = 0               # the master's SYNC count of this cycle (telemetry's `cycle`)
        self.pinned: dict[int, float] = {}
        self.last_counts: np.ndarray | None = None
        self.last_s: np.ndarray | None = None
        self.null_offset: np.ndarray | None = None
        self.null_offset_until_s = 0.0
        self._prev_sent: np.ndarray | None = None
        self.tau_s = 0.0                  # path time of the last cycle (hooks read it)
        self.time_origin = time_origin    # clock time of the run's t = 0 (default: the first cycle)
        self._origin = 0.0
        self._sample_cls: Any = None
        self._event_cls: Any = None
        self._pos_reads: dict[int, Any] = {}
        self._tensions: np.ndarray | None = None
        self.sync_stall_periods = SYNC_STALL_PERIODS
        # 0x6085 every SYNC where the drives map it (bridge/quickstop.py): their own stop stays one pose;
        # set at the start of each run, once the drives are configured
        self.stop_decel: StopDecel | None = None
        self._prepared: tuple[Any, TargetTable] | None = None   # prepare()'s result for run()
        self.rt_priority = 0              # SCHED_FIFO priority of the cycle thread while it runs (0 = off)
        self._rest_gap: tuple[int, float] | None = None   # (cycle, s) of the last long SYNC gap at rest
        self._gap_dev = 0.0               # after a late SYNC: worst |measured − model| the search left
        # a late SYNC that brought no measurement: (model before it, its targets, the most periods the drives
        # may have run alone, the targets of the SYNCs since), until a measurement decides (`_predict`)
        self._unseen_gap: tuple[tuple, np.ndarray, int, list[np.ndarray]] | None = None
        self._free_run = 0                # on-time SYNCs in a row before which the drives seemed to run alone
        self._free_run_at = -10           # ... the last of them (a count of `_predictions`)
        self._predictions = 0
        self._ahead_of_model: tuple[int, float] | None = None   # (column, s) once that is a model mismatch

    # -- helpers ------------------------------------------------------------------------------
    def set_split_blend(self, offset_mm: np.ndarray, until_s: float) -> None:
        """Blend a null-space carriage offset (K·offset = 0) out over path time [0, until_s], so a
        start from a split other than the minimum-norm one never jumps."""
        self.null_offset = np.asarray(offset_mm, dtype=float)
        self.null_offset_until_s = float(until_s)

    def _blend(self, s: np.ndarray, tau: float) -> np.ndarray:
        if self.null_offset is None or self.null_offset_until_s <= 0 or tau >= self.null_offset_until_s:
            return s
        u = min(max(tau / self.null_offset_until_s, 0.0), 1.0)
        w = 1.0 - u ** 3 * (10 - 15 * u + 6 * u * u)
        return s + w * self.null_offset

    def _pin(self, node: int | None, s_meas: np.ndarray) -> None:
        """Freeze a faulty carriage at its actual position (its partner takes the rest of the rope)."""
        if node is None or node not in self.col_of_node:
            return
        j = self.col_of_node[node]
        if j not in self.pinned:
            self.pinned[j] = float(s_meas[j])

    def _apply_pins(self, s: np.ndarray, s_meas: np.ndarray, fresh: np.ndarray, s_prev: np.ndarray | None,
                    s_prev2: np.ndarray | None) -> np.ndarray:
        """Pinned carriages hold their frozen position; each partner takes d − (the pinned one's actual).
        Both move there within the carriage speed and acceleration limits (no target jump)."""
        if not self.pinned:
            return s
        s = s.copy()
        lo, hi = self.safety.limits.travel_lo_mm, self.safety.limits.travel_hi_mm
        for j, frozen in self.pinned.items():
            p = self.partner[j]
            d = s[j] + s[p]
            s[j] = self._limit_step(frozen, j, s_prev, s_prev2)
            if p in self.pinned:
                s[p] = self._limit_step(self.pinned[p], p, s_prev, s_prev2)
                continue
            actual_j = float(s_meas[j]) if fresh[j] else self._sdo_actual(j, float(s[j]))
            s[p] = self._limit_step(min(max(d - actual_j, lo[p]), hi[p]), p, s_prev, s_prev2)
        return s

    def _sdo_actual(self, j: int, fallback: float) -> float:
        """The position a silent pinned node reported by SDO (0x6064, read once, asynchronously), else fallback."""
        tr = self._pos_reads.get(j)
        if tr is None:
            try:
                self._pos_reads[j] = self.master.sdo.upload(self.alloc.nodes[j], 0x6064, 0)
            except Exception:  # noqa: BLE001 - no SDO: keep the fallback
                self._pos_reads[j] = None
            return fallback
        if not tr.done or tr.error is not None or len(tr.payload) < 4:
            return fallback
        counts = int.from_bytes(bytes(tr.payload[:4]), "little", signed=True)
        return counts / float(self.alloc.counts_per_mm[j])

    def _limit_step(self, want: float, j: int, s_prev: np.ndarray | None, s_prev2: np.ndarray | None) -> float:
        """The next target of carriage j towards `want` within 95 % of its speed and acceleration limits."""
        if s_prev is None or s_prev2 is None:
            return want
        lim = self.safety.limits
        T = self.T
        v0 = (s_prev[j] - s_prev2[j]) / T
        amax = 0.95 * lim.carriage_amax_mm_s2[j]
        vmax = 0.95 * lim.carriage_vmax_mm_s[j]
        err = want - s_prev[j]
        # brake-aware: the speed that can still stop at `want`
        v_want = math.copysign(min(abs(err) / T, math.sqrt(2.0 * amax * abs(err)), vmax), err)
        v1 = min(max(v_want, v0 - amax * T), v0 + amax * T)
        return float(s_prev[j] + v1 * T)

    def _event(self, kind: str, text: str, node: int | None, t: float) -> None:
        if self.telemetry is not None:
            from bridge.telemetry import Event as TEvent
            self.telemetry.log_event(TEvent(time_s=t, cycle=self.sync_count, node=node, kind=kind, text=text))

    # -- the loop -----------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Load what the first cycle would otherwise load: the compiled safety and lag kernels (their
        first call costs milliseconds) and the telemetry classes. The session calls it before boot."""
        self.safety.warm_up()
        self.lag.warm_up()
        if self.ff is not None:
            self.ff.warm_up()
        if self.windows is not None:
            self.windows.following_mm(self.lag.tau)
        if self.telemetry is not None:  # imported before the cycle, not in it
            from bridge.telemetry import CycleSample, Event as TEvent
            self._sample_cls, self._event_cls = CycleSample, TEvent

    def prepare(self, trajectory: Trajectory) -> TargetTable:
        """The work of `run` before its first SYNC: the first block of targets. It can take longer than
        the drives' watchdogs allow without SYNC on a slow host, so the session calls it while holding
        (SYNC and heartbeat going) and `run` then starts with the first SYNC."""
        table = TargetTable(trajectory, self.geom, self.alloc, self.T)
        table.row(1)  # the first block before the first SYNC
        self._prepared = (trajectory, table)
        return table

    def run(self, trajectory: Trajectory, q_start: np.ndarray, *, stop_at_s: float | None = None) -> RunStats:
        """Execute `trajectory` from path time 0 until its end (at rest), a fault's stop, or a controlled
        stop begun at path time `stop_at_s` (not a fault); returns RunStats."""
        master, alloc, sup = self.master, self.alloc, self.sup
        rec = CycleRecord()
        pc = PathClock(period_s=self.T)
        res0 = master.last_result
        if res0 is None:
            raise RuntimeError("CycleRunner.run: the master has not run a cycle yet (start and enable first)")
        s_meas = alloc.counts_to_mm(res0.positions.astype(np.int64))
        self.lag.reset(s_meas)
        self.stop_decel = (StopDecel(self.safety.limits.carriage_amax_mm_s2 * alloc.counts_per_mm, self.T)
                           if getattr(master.cycle, "decel_nodes", None) else None)
        if self.ff is not None:
            self.ff.reset(s_meas)
        self._timing = TimingCheck(self.n, self.T) if self.windows is not None and self.ramp_in_until_s > 0 else None
        self.ramp_in_offsets_s = None
        q_prev = np.asarray(q_start, dtype=float).copy()
        counts = np.rint(s_meas * alloc.counts_per_mm).astype(np.int64)
        self.last_counts = counts
        self.last_s = alloc.counts_to_mm(counts)
        self._q_star = q_prev.copy()
        if self.telemetry is not None and self._sample_cls is None:
            self.warm_up()   # not called by the owner: done here, before the first SYNC
        prepared = self._prepared
        table = prepared[1] if prepared is not None and prepared[0] is trajectory else self.prepare(trajectory)
        self._prepared = None
        sup.go(State.MOVING, "trajectory start")
        producer = getattr(self.master, "producer", None)
        if producer is not None:   # silences before the run (start-up) are not this run's
            producer.take_silence(self.clock.now())
        self._rest_gap = None
        gc.freeze()  # start-up objects leave the collector's view: no long gen-2 pauses mid-run
        # (collect beforehand, while the drives are not yet cyclic: a full collection takes > 3 SYNCs)
        thresholds = gc.get_threshold()
        # no automatic full collection during the run (one took 33 ms here); young generations stay
        gc.set_threshold(thresholds[0], thresholds[1], 1 << 30)
        # other Python threads (telemetry writer, an in-process simulator) must hand the interpreter
        # lock back within 0.5 ms when the cycle thread wakes, not after the default 5 ms
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, SWITCH_INTERVAL_S))
        try:
            with fifo(self.rt_priority) as rt:   # real-time only for the cyclic phase
                stats = self._loop(trajectory, rec, pc, s_meas, q_prev, stop_at_s, table)
                stats.rt_note = rt.note
                stats.origin_s = self._origin
                return stats
        finally:
            sys.setswitchinterval(switch)
            gc.set_threshold(*thresholds)
            gc.unfreeze()

    def _predict(self, res: Any, s_sent: np.ndarray, s_meas: np.ndarray, fresh: np.ndarray,
                 following: np.ndarray | None) -> tuple[np.ndarray, bool]:
        """Step the lag model over this SYNC; returns (prediction, drives ran periods of their own).

        A late SYNC (gap > 1.5 T): each carriage keeps the number of free periods its measurement
        fits. Otherwise a deviation above FREE_RUN_TRIGGER_MM on most moving carriages at once, that
        one common number of free periods explains, is the simulator's thread stalled between SYNCs;
        a deviation on a single carriage is left alone (a slip stays visible). A stall is one event:
        drives that seem to run ahead of their model on FREE_RUN_MAX_RUN SYNCs in a row that came on
        time follow earlier than their model: that is a `model_mismatch`
        (`_check_model`; in the ramp-in the
        line `node N follows … ms earlier than its model`), and the search stays off for the run."""
        lag, T = self.lag, self.T
        m = fresh if following is None else fresh & following
        amb = res.ambiguous_mask
        if amb is not None and amb.any():
            m = m & ~amb
        gap = res.sync_gap_s
        unseen = self._unseen_gap
        if gap > 1.5 * T:
            n_max = min(int(gap / T) + 1, 50)
            # no measurement at a late SYNC: its free periods are decided at the first one after it
            self._unseen_gap = None if m.any() else (lag.snapshot(), s_sent.copy(), n_max, [])
            s_pred = lag.step_after_gap(s_sent, n_max, s_meas, m)
            self._gap_dev = float(np.max(np.abs(s_meas - s_pred)[m])) if m.any() else 0.0
            return s_pred, bool(lag.extra_periods.any())
        if unseen is not None:
            maybe_stale = fresh & amb if amb is not None else np.zeros_like(fresh)
            if m.any() or maybe_stale.any():
                self._unseen_gap = None
                snap, s_gap, n_max, later = unseen
                s_pred = lag.replay_gap(snap, s_gap, n_max, [*later, s_sent], s_meas, m, maybe_stale)
                self._gap_dev = float(np.max(np.abs(s_meas - s_pred)[m])) if m.any() else 0.0
                return s_pred, bool(lag.extra_periods.any())
            unseen[3].append(s_sent.copy())
            if len(unseen[3]) >= UNSEEN_GAP_MAX:   # measurements long gone: the guess at the late SYNC stands
                self._unseen_gap = None
        self._predictions += 1
        saved = lag.snapshot()
        s_pred = lag.step(s_sent)
        if not m.any():
            return s_pred, False
        dev = np.abs(s_meas - s_pred)
        if float(dev[m].max()) <= FREE_RUN_TRIGGER_MM or self._free_run >= FREE_RUN_MAX_RUN:
            return s_pred, False     # once the drives ran ahead that often, the search is off for the run
        lag.restore(saved)
        s_alt = lag.step_after_gap(s_sent, 4, s_meas, m, common=True, within_mm=FREE_RUN_TRIGGER_MM)
        ahead = bool(lag.extra_periods.any())
        if ahead:       # a stall is one event: runs of them (at most a SYNC apart) count
            self._free_run = self._free_run + 1 if self._predictions - self._free_run_at <= 2 else 1
            self._free_run_at = self._predictions
            if self._free_run >= FREE_RUN_MAX_RUN:   # not a stall: the drives follow earlier than modelled
                j = int(np.argmax(np.where(m, dev, -1.0)))
                self._ahead_of_model = (j, float(lag.extra_periods[j]) * T)
        return s_alt, ahead

    def _new_state(self, trajectory: Trajectory, rec: CycleRecord, pc: PathClock, s_meas: np.ndarray,
                   q_prev: np.ndarray, stop_at_s: float | None, table: TargetTable) -> CycleState:
        """The run's CycleState before its first cycle, at the measured start; the schedule starts now."""
        n, ff, windows = self.n, self.ff, self.windows
        cw_enable = np.full(n, cia402.CW_ENABLE_OPERATION, dtype=np.int64)
        st = CycleState(
            rec=rec, pc=pc, rows_at=PathRows(table, trajectory, self.geom, self.alloc).rows,
            duration=float(trajectory.duration), stop_at_s=stop_at_s, origin=0.0,
            ahead_max=int(ff.ahead.max()) if ff is not None else 0,
            one_ahead=int(ff.ahead[0]) if ff is not None and (ff.ahead == ff.ahead[0]).all() else None,
            cols=np.arange(n), window_min=float(np.min(self.safety.limits.following_window_mm)),
            alarm=windows.residual_mm if windows is not None else None,
            cap_window=np.full(n, windows.caps.following_mm) if windows is not None else None,
            expect_all=np.ones(n, dtype=bool), cw_enable=cw_enable,
            cw_quick=np.full(n, cia402.CW_QUICK_STOP, dtype=np.int64),
            t0=0.0, s_meas=s_meas, q_prev=q_prev, q_comp_prev=q_prev.copy(), s_prev=s_meas.copy(),
            s_prev2=s_meas.copy(), s_ref=s_meas.copy(), counts=self.last_counts, cw=cw_enable,
            fresh=np.ones(n, dtype=bool), qs_left=self.qs_timeout_cycles)
        st.t0 = self.clock.now()
        st.origin = st.t0 if self.time_origin is None else float(self.time_origin)
        self._origin = st.origin
        return st

    def _loop(self, trajectory: Trajectory, rec: CycleRecord, pc: PathClock, s_meas: np.ndarray,
              q_prev: np.ndarray, stop_at_s: float | None, table: TargetTable) -> RunStats:
        """The cycle loop proper (see `run`): one CycleState through the phases, cycle after cycle."""
        st = self._new_state(trajectory, rec, pc, s_meas, q_prev, stop_at_s, table)
        plan, exchange, estimate, check = self._plan, self._exchange, self._estimate, self._check
        react, record, finished = self._react, self._record, self._finished
        while True:
            plan(st)
            exchange(st)
            estimate(st)
            check(st)
            react(st)
            record(st)
            st.k += 1
            if finished(st):
                break
        return self._stats(st)

    # -- the phases of one cycle ------------------------------------------------------------------
    def _plan(self, st: CycleState) -> None:
        """Phase 1, before the deadline: this cycle's timing, the hooks, an operator's stop request, then
        what its SYNC carries: the path's targets (`_plan_path`; after a trip the path clock's ramp-down),
        the quick stop's controlwords, or while holding at rest the last targets again."""
        k = st.k
        self.cycle_index = k
        self.sync_count = self.master.cycle.cycle + 1   # the SYNC count this cycle's SYNC will have
        self.tau_s = st.pc.tau_s
        st.deadline = deadline = st.t0 + k * self.T
        st.t_begin = t_begin = self.clock.now()  # the targets are computed before the deadline (slack time):
        st.t_start = max(t_begin, deadline)      # a stall there delays no SYNC; t_start = when it goes out
        st.t_rel = st.t_start - st.origin
        for hook in self.hooks:
            hook(self, k)
        if self.stop_request is not None and not self.sup.faults:
            req = self.stop_request()
            if req is not None:
                self._trip(Fault(req.cause, req.detail, cycle=k, time_s=st.t_rel), st.s_meas, st.pc, st.s_prev)
                st.trip_cycle = k
        st.new_targets = False
        if st.qs_mode:
            st.cw = st.cw_quick
            st.tau = st.pc.tau_s
        elif st.hold_left is None:
            self._plan_path(st)

    def _plan_path(self, st: CycleState) -> None:
        """This SYNC's targets on the path: advance the path clock, the nominal rows (this SYNC's and,
        fed forward, those d + 1 SYNCs ahead), the pins, the targets' checks; a refused target trips (the
        last counts go out again) and an unallocatable row too."""
        pc, duration, k = st.pc, st.duration, st.k
        grid_i = None
        if not pc.at_rest:
            if not pc.stopping:
                st.path_i += 1
                grid_i = st.path_i
            tau = pc.advance()
        else:
            tau = pc.tau_s
        st.tau = tau = min(tau, duration)
        q_star = self._q_star
        try:
            # this SYNC's path row and, fed forward, the rows d + 1 SYNCs ahead (the path clock's
            # own future: during a stop the lead follows the slowing path)
            taus = [tau] + [min(t, duration) for t in pc.peek(st.ahead_max)] if st.ahead_max else [tau]
            rows = st.rows_at(taus, grid_i)
            q_star, l_star, s_nom = rows[0]
            s_nom = self._blend(s_nom, tau)
            s_star, l_star = self._aim(st, rows, taus, s_nom, l_star)
            skip = list(self.pinned) + [int(self.partner[j]) for j in self.pinned] if self.pinned else None
            fault = self.safety.check_targets(l_star, st.l_prev, s_star, st.s_prev, st.s_prev2, k, st.t_rel,
                                              skip=skip)
            if fault is None:
                # check_targets has verified finite values within travel: the encode is exact
                st.counts = np.rint(s_star * self.alloc.counts_per_mm).astype(np.int64)
                st.new_targets = True
                st.s_ref = s_nom   # pinned or not: only the ropes (sums of a pair) enter the FK
            else:
                self._trip(fault, st.s_meas, pc, st.s_prev)
                st.trip_cycle = k if st.trip_cycle is None else st.trip_cycle
        except AllocationError as exc:  # includes ScalingError: no frame with that target
            cause = FaultCause.SCALING if isinstance(exc, ScalingError) else FaultCause.ALLOCATION
            self._trip(Fault(cause, str(exc), node=getattr(exc, "node", None), cycle=k, time_s=st.t_rel),
                       st.s_meas, pc, st.s_prev)
            st.trip_cycle = k if st.trip_cycle is None else st.trip_cycle
        if st.new_targets:
            st.l_prev = l_star
            st.s_prev2, st.s_prev = st.s_prev, s_star
        self._q_star = q_star

    def _aim(self, st: CycleState, rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]], taus: list[float],
             s_nom: np.ndarray, l_nom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s*, l*) to send: the nominal row, or fed forward each drive's row d + 1 SYNCs ahead through its
        response model within its limits; pinned carriages hold and their partners take the rope."""
        ff = self.ff
        if ff is None:
            if self.pinned:
                return self._apply_pins(s_nom, st.s_meas, st.fresh, st.s_prev, st.s_prev2), l_nom
            return s_nom, l_nom
        alloc = self.alloc
        if st.one_ahead is not None:
            aims = self._blend(rows[st.one_ahead][2], taus[st.one_ahead])
        else:
            aims = np.stack([self._blend(r[2], t) for r, t in zip(rows, taus)])[ff.ahead, st.cols]
        if self.pinned:   # the pair's rope as fed forward, less the pinned one's actual
            s_star = self._apply_pins(ff.step(aims), st.s_meas, st.fresh, st.s_prev, st.s_prev2)
            s_star = ff.limit(s_star, st.s_prev, st.s_prev2)
            return s_star, alloc.l0_mm + _GAIN * (s_star[alloc.col_a] + s_star[alloc.col_b])   # sent: checked
        return ff.step_limited(aims, st.s_prev, st.s_prev2, alloc.l0_mm, alloc.col_a, alloc.col_b, _GAIN)

    def _exchange(self, st: CycleState) -> None:
        """Phase 2, at the deadline: wait for it, send the RPDOs and the SYNC and gather the TPDOs (the
        master). A late SYNC re-bases the schedule (no catch-up burst); targets the master refuses trip
        and the last counts go out instead. Leaves this SYNC's positions, states and which TPDO1s came in."""
        clock, master, T, k = self.clock, self.master, self.T, st.k
        deadline = st.deadline
        now = clock.now()
        if now < deadline:
            clock.sleep(deadline - now)
        st.t_start = t_start = max(now, deadline)
        st.t_rel = t_rel = t_start - st.origin
        st.pre_work = now - st.t_begin
        sd, last = self.stop_decel, self.last_counts
        try:
            # in the drives' quick stop the targets stand still: a 0x6085 from them would be the slowest
            # there is and the carriages would coast, so each drive keeps the one it stops on
            if sd is None or last is None or st.qs_mode:
                res = master.exchange(st.cw, st.counts, t_start)
            else:   # 0x6085 for the velocity of the period this SYNC starts
                res = master.exchange(st.cw, st.counts, t_start, sd.step(st.counts, last))
        except TargetError as exc:
            self._trip(Fault(FaultCause.SCALING, str(exc), cycle=k, time_s=t_rel), st.s_meas, st.pc, st.s_prev)
            st.trip_cycle = k if st.trip_cycle is None else st.trip_cycle
            res = master.exchange(st.cw, self.last_counts, t_start)
            st.counts = self.last_counts
        st.res = res
        self.last_counts = st.counts
        cpm = self.alloc.counts_per_mm
        st.s_sent = s_sent = st.counts / cpm
        self._prev_sent = self.last_s
        self.last_s = s_sent
        st.sync_late = sync_late = res.sync_s - deadline
        if sync_late > 0.5 * T:
            st.late += 1
            st.t0 += sync_late  # re-base: the next SYNC one period after this one, no catch-up burst
        # the TPDOs this SYNC brought
        st.fresh = ~res.missing_mask
        st.all_in = all_in = res.all_in   # a reduction over the mask: once a cycle
        if not all_in:
            st.missing_cycles += 1
        st.s_meas = res.positions / cpm
        st.states = states = res.states
        # (Enum members compare by identity: count() is `all(s is _OE ...)` without a Python-level loop)
        st.following = None if states.count(_OE) == len(states) else np.array([s is _OE for s in states])

    def _estimate(self, st: CycleState) -> None:
        """Phase 3: step the lag model over this SYNC (periods the drives ran on their own, a TPDO1 that
        answers an earlier SYNC taken as stale); a missing position becomes the model's. Then the pose by
        FK from the measured ropes and from the ropes the model corrects (`_fk`), and the tensions."""
        lag, res, fresh, following = self.lag, st.res, st.fresh, st.following
        s_meas = st.s_meas
        st.moving = st.k > 0 and float(np.abs(lag.velocity).max()) > 1.0   # mm/s, before this SYNC
        self._gap_dev = 0.0
        s_pred, st.drives_ahead = self._predict(res, st.s_sent, s_meas, fresh, following)
        if st.drives_ahead:
            st.ahead += 1
        amb = res.ambiguous_mask
        if amb is not None and amb.any():
            for j in np.flatnonzero(amb & fresh):
                # the only TPDO1 of a node that owed some: does it answer an earlier SYNC?
                behind = lag.cycles_behind(int(j), float(s_meas[j]))
                if behind:
                    fresh[j] = False
                    st.stale += 1
                    self.master.cycle.reclassify_stale(int(j), st.t_start, behind)
        if following is not None:
            lag.freeze(s_meas, ~following & fresh)
            s_pred = lag.actual
        st.all_fresh = all_fresh = bool(fresh.all())   # fresh is final from here on
        if not all_fresh:  # a missing TPDO: the model's estimate stands in for the stale value
            st.s_meas = s_meas = np.where(fresh, s_meas, s_pred)
        st.s_pred = s_pred
        self._fk(st, s_meas, s_pred)
        self._tensions_at(st)

    def _fk(self, st: CycleState, s_meas: np.ndarray, s_pred: np.ndarray) -> None:
        """The pose by FK (warm-started at the last one) from the measured ropes, and the residual of the
        ropes the lag model corrects: the path's carriage positions at this SYNC (consistent: one pose) plus
        each drive's deviation from its model. s_pred is the model's, never the drive's own demand or
        following error (0x6062, 0x60F4): s_meas + (s_cmd − s_drive) is consistent by construction and
        blind to the encoder (tests/test_windows.py)."""
        alloc, geom, following = self.alloc, self.geom, st.following
        l0, ca, cb = alloc.l0_mm, alloc.col_a, alloc.col_b
        st.l_meas = l_meas = l0 + _GAIN * (s_meas[ca] + s_meas[cb])     # l = l0 + K·s
        fk = forward_kinematics(geom, l_meas, st.q_prev)
        q_act = fk.pose if math.isfinite(float(fk.pose.sum())) else st.q_prev
        comp = st.s_ref - s_pred
        if self.pinned:   # a pinned pair no longer follows the path: its ropes enter as the model has them
            comp = comp.copy()
            comp[[*self.pinned, *(int(self.partner[j]) for j in self.pinned)]] = 0.0
        if following is not None:
            comp = np.where(following, comp, 0.0)
        sc = s_meas + comp
        l_comp = l0 + _GAIN * (sc[ca] + sc[cb])
        fkc = forward_kinematics(geom, l_comp, st.q_comp_prev)
        if math.isfinite(float(fkc.pose.sum())):
            st.q_comp_prev = fkc.pose
        st.q_act = st.q_prev = q_act
        st.residual_mm = fk.residual_mm
        st.residual_comp_mm = fkc.residual_mm

    def _tensions_at(self, st: CycleState) -> None:
        """Tension margin at the FK pose: the full check (tensions for telemetry and the record) every
        TELEMETRY_TENSION_EVERY cycles, the margin every MARGIN_EVERY (every cycle once a fault stops the run)."""
        st.margin = math.nan
        st.tens_mm = _NAN2
        self._tensions = None
        tension, k = self.tension, st.k
        if tension is None:
            return
        if k % TELEMETRY_TENSION_EVERY == 0:
            feas = tension.check(st.q_act)
            st.margin = feas.margin_n
            if feas.feasible:
                self._tensions = feas.tensions_n[0]
                st.tens_mm = np.array([feas.tensions_n.min(), feas.tensions_n.max()])
        elif k % MARGIN_EVERY == 0 or self.sup.faults:
            st.margin = tension.margin(st.q_act)

    def _check(self, st: CycleState) -> None:
        """Phase 4: this cycle's faults, none tripped yet (`_react` does): a SYNC stall, the bus's events,
        a failed record sink (its flag polled, never waited on), the drives' own reports and, while the lag
        model holds, its following windows and the lag-compensated FK residual (`_check_model`)."""
        k, t_rel, res = st.k, st.t_rel, st.res
        stall = self._stall(st)
        if stall is None and self._rest_gap is not None and res.events:
            stall = self._stall_consequence(st)
        faults = faults_from_events(res.events, k, t_rel) if res.events else []
        if stall is not None:
            faults.insert(0, stall)
        if self.sink_failure is not None and not st.sink_failed and (why := self.sink_failure()) is not None:
            st.sink_failed = True
            faults.append(log_write_fault(why, k, t_rel))
        if self.pinned or st.qs_mode:
            expect = st.expect_all.copy()
            for j in self.pinned:
                expect[j] = False
            if st.qs_mode:
                expect[:] = False
        else:
            expect = st.expect_all
        faults += self.safety.check_drives(st.states, res.statuswords, st.fresh, expect, k, t_rel)
        if st.model_ok:
            faults += self._check_model(st, expect)
        st.faults = faults

    def _stall(self, st: CycleState) -> Fault | None:
        """`sync_stall` for a SYNC gap the lag model cannot explain, or longer than sync_stall_periods while
        moving; the model checks are off from then on (model_ok), so the reason names the stall."""
        T, gap = self.T, st.res.sync_gap_s
        if not (st.model_ok and gap > 1.5 * T):
            return None
        # only after a gap: our heartbeat goes out every cycle, so no long silence passes without one
        silent = self._heartbeat_silence()
        if not st.moving and gap > self.sync_stall_periods * T:
            self._rest_gap = (st.k, gap)   # harmless at rest, unless the drives' own watch ran out in it
        if st.moving and gap > self.sync_stall_periods * T:
            why = f"bound {self.sync_stall_periods:g} periods"
        elif silent is not None:
            why = (f"{'moving' if st.moving else 'at rest'}, but our heartbeat was silent for "
                   f"{silent[0] * 1e3:.0f} ms and the drives' watch of it (0x1016) allows {silent[1]} ms")
        elif self._gap_dev > st.window_min:
            why = f"the lag model cannot explain it: {self._gap_dev:.3f} mm off"
        else:
            return None
        st.model_ok = False
        return sync_stall_fault(gap, T, st.k, st.t_rel, why)

    def _stall_consequence(self, st: CycleState) -> Fault | None:
        """`sync_stall` when, within STALL_CONSEQUENCE_CYCLES of a long SYNC gap at rest, a drive reports
        that its own watch ran out (EMCY 0x8130 life guard/heartbeat, which drives also send on SYNC loss,
        or 0x8100 communication) or its heartbeat is lost: the stall is the cause, the reports are what it
        caused. A CAN overrun, error-passive or bus-off EMCY (0x8110/0x8120/0x8140) stays its own."""
        k0, gap = self._rest_gap or (0, 0.0)
        if not st.model_ok or st.k - k0 > STALL_CONSEQUENCE_CYCLES:
            self._rest_gap = None
            return None
        for ev in st.res.events:
            code = int(ev.data.get("code", 0)) if ev.kind is EventKind.EMCY else 0
            if code in WATCH_EMCY_CODES or ev.kind is EventKind.HEARTBEAT_LOST:
                self._rest_gap = None
                st.model_ok = False
                what = f"EMCY 0x{code:04X}" if code else "its heartbeat lost"
                return sync_stall_fault(gap, self.T, st.k, st.t_rel,
                                        f"at rest; then node {ev.node}'s own watch ran out: {what}")
        return None

    def _heartbeat_silence(self) -> tuple[float, int] | None:
        """(silence s, consumer ms) when the stall also kept our heartbeat silent for nearly as long as
        the drives' 0x1016 entry allows (HEARTBEAT_SILENCE_FRACTION): they drop out whether or not the
        platform moves, and the stop names the stall, not the heartbeat EMCYs it causes. Else None."""
        s, producer = getattr(self.master, "settings", None), getattr(self.master, "producer", None)
        if s is None or producer is None or not producer.enabled:
            return None
        silent = producer.take_silence(self.clock.now())
        if silent <= HEARTBEAT_SILENCE_FRACTION * s.master_consumer_ms / 1e3:
            return None
        return silent, s.master_consumer_ms

    def _check_model(self, st: CycleState, expect: np.ndarray) -> list[Fault]:
        """The drives against their lag model (following windows) and the lag-compensated FK residual
        against its alarm; in the ramp-in the timing check judges a deviation (`_ramp_in`)."""
        windows, T, k = self.windows, self.T, st.k
        win = None
        if windows is not None:
            if self._timing is not None:   # the ramp-in: up to the cap, the timing check judges
                win = st.cap_window
            else:
                off_t = min(abs(st.res.sync_gap_s - T), 0.5 * T) if k > 0 else 0.0   # this SYNC's timing
                win = windows.following_mm(self.lag.velocity, off_t)
        alarm, skew = st.alarm, st.res.sync_skew_s
        if skew > 0.0 and windows is not None:   # drives on several buses: the later buses' SYNC came later
            skewed, v = self.master.cycle.skewed, self.lag.velocity
            if win is not None:
                win = windows.with_skew_mm(win, v, skew, skewed)
            if alarm is not None:
                alarm = alarm + windows.skew_residual_mm(v, skew, skewed)
        fresh, s_meas, s_pred = st.fresh, st.s_meas, st.s_pred
        mf = self.safety.check_model(fresh, expect, s_meas, s_pred, st.residual_comp_mm, k, st.t_rel,
                                     window_mm=win, alarm_mm=alarm)
        if self._timing is not None:
            mask = fresh & expect if st.following is None else fresh & expect & st.following
            mf = self._ramp_in(mf, s_meas - s_pred, mask, st.tau, k, st.t_rel)
        if self._ahead_of_model is not None:
            j, early_s = self._ahead_of_model
            self._ahead_of_model = None
            node = self.alloc.nodes[j]
            off = -early_s
            if self._timing is not None:   # the ramp-in's timing fit, where it has one, says how far and which way
                fit = float(self._timing.offsets_s()[j])
                off = fit if math.isfinite(fit) and abs(fit) > 0.3 * T else off
            mf = [Fault(FaultCause.MODEL_MISMATCH, mismatch_line(node, off), node=node, cycle=k, time_s=st.t_rel)] + mf
        return mf

    def _react(self, st: CycleState) -> None:
        """Phase 5: trip the supervisor with this cycle's faults (the first starts the synchronised
        ramp-down of the path clock, a faulty node is pinned: `_trip`); a dead bus hands the stop to the
        drives' quick stop. Notes the first cycle of the ramp."""
        k, pc, s_meas, s_prev = st.k, st.pc, st.s_meas, st.s_prev
        for f in st.faults:
            if self._trip(f, s_meas, pc, s_prev):
                st.trip_cycle = k
            if f.cause in LOST_DRIVE_CAUSES and not st.qs_mode and (bus := self._bus_gone(st)) is not None:
                st.qs_mode = True
                st.lost_bus = f"{bus}: every drive's TPDO1 gone ({f.cause.value})"
                self._event("WARN", f"every drive on {bus} is gone: nothing more is sent there; quick stop "
                                    f"(0x605A) on the drives of the other buses", None, st.t_rel)
            if f.cause in BUS_DEAD_CAUSES and not st.qs_mode:
                st.qs_mode = True
                if self._part_lost():
                    st.lost_bus = f"{self._silenced_names()}: {f.cause.value}"
                self._event("WARN", "bus cannot be trusted: quick stop (0x605A) on every drive"
                            + (" it still reaches (the lost bus's drives stop on their own watches)"
                               if self._part_lost() else ""), None, st.t_rel)
        if self.sup.faults and st.ramp_start is None and (pc.stopping or st.qs_mode):
            st.ramp_start = k + 1

    def _record(self, st: CycleState) -> None:
        """Phase 6: this cycle's work and missed-cycle counts, its telemetry sample (enqueued only), its
        CycleRecord row (written into the record's preallocated ring, the running figures updated: O(1))
        and the progress callback (which only queues a line): nothing here waits."""
        T, res, rec, pc = self.T, st.res, st.rec, st.pc
        work = self.clock.now() - st.t_start + st.pre_work
        if work > T:
            st.overruns += 1
        skew = res.sync_skew_s
        if skew > st.skew_max:
            st.skew_max = skew
        if skew > 0.5 * T:
            st.skew_over += 1
        is_missed = work > T or not st.all_in or st.sync_late > 0.5 * T or st.drives_ahead or skew > 0.5 * T
        if is_missed:
            st.missed += 1
        s_meas, s_pred, fresh, t_rel = st.s_meas, st.s_pred, st.fresh, st.t_rel
        if self.telemetry is not None:
            self.sync_count = res.cycle
            self._log(res.cycle, t_rel, res, st.q_act, s_meas, st.s_sent, st.l_meas, st.residual_mm, work)
        if st.all_fresh:
            following = float(np.abs(s_meas - s_pred).max())
        else:
            following = float(np.max(np.abs(s_meas - s_pred)[fresh])) if fresh.any() else math.nan
        rec.add(t_rel, pc.tau_s, pc.rate, st.q_act, self._q_star, st.s_sent, s_meas, st.residual_mm,
                st.residual_comp_mm, st.margin, st.tens_mm, following, st.cw, st.new_targets, self.sup.state.value,
                work, st.sync_late, st.all_fresh, bool(is_missed))
        if self.progress is not None:
            self.progress(st.k, pc.tau_s, st.duration, t_rel)

    def _finished(self, st: CycleState) -> bool:
        """The end conditions after a cycle (st.k counts the cycles done): the quick stop done or timed out;
        the path at its end or stopped, the targets settled, then settle_cycles of hold. A controlled stop
        at stop_at_s starts here."""
        pc = st.pc
        if st.qs_mode:
            st.qs_left -= 1
            done = all(s in (DriveState.QUICK_STOP_ACTIVE, DriveState.FAULT, DriveState.SWITCH_ON_DISABLED)
                       for s in st.states) and st.all_in
            if done or st.qs_left <= 0:
                st.rest_cycle = st.k
                return True
        elif st.hold_left is None:
            if st.stop_at_s is not None and st.tau >= st.stop_at_s and not pc.stopping:
                pc.stop(stop_time_s(max(self._speed_now(), 1e-3), self.amin))
            path_done = (pc.at_rest and pc.stopping) or (not pc.stopping and st.tau >= st.duration)
            # pinned partners may still be catching up (rate-limited): rest once targets stop changing;
            # fed-forward targets once they have reached their standing aim
            ff = self.ff
            settled = (self._prev_sent is not None and float(np.abs(st.s_sent - self._prev_sent).max()) < 1e-6
                       if self.pinned or ff is not None else True) and (ff is None or ff.settled)
            if path_done and settled:
                st.hold_left = self.settle_cycles
                st.rest_cycle = st.k
        else:
            st.hold_left -= 1
            if st.hold_left <= 0:
                return True
        return False

    def _stats(self, st: CycleState) -> RunStats:
        """The run's outcome once the loop ends (the supervisor back to ENABLED if the trajectory is done)."""
        sup = self.sup
        if sup.state is State.MOVING:
            sup.go(State.ENABLED, "trajectory done")
        return RunStats(cycles=st.k, missed_cycles=st.missed, late_starts=st.late, overruns=st.overruns,
                        missing_tpdo_cycles=st.missing_cycles, reason=sup.reason, quick_stop_fallback=st.qs_mode,
                        record=st.rec, trip_cycle=st.trip_cycle, ramp_start_cycle=st.ramp_start,
                        rest_cycle=st.rest_cycle, pinned_nodes=[self.alloc.nodes[j] for j in sorted(self.pinned)],
                        drives_ahead_cycles=st.ahead, stale_tpdos=st.stale, sync_skew_max_s=st.skew_max,
                        sync_skew_over=st.skew_over, buses=self._buses(), lost_bus=st.lost_bus)

    def _bus_gone(self, st: CycleState) -> str | None:
        """Drives on several buses: the bus whose every drive missed this SYNC's TPDO1 (a link down, a
        power supply off), silenced as a bus-off is; None if there is none or it would be every bus. The
        lost drives hold their last target and stop on their own watches, so the others must stop as
        soon: on their quick stop, not on the path's ramp."""
        group = getattr(self.master.cycle, "group", None)
        if group is None:
            return None
        missing = ~st.fresh
        for i, name in enumerate(group.names):
            cols = [j for j, n in enumerate(self.alloc.nodes) if group.bus_of(n) == i]
            if cols and len(cols) < len(self.alloc.nodes) and bool(missing[cols].all()):
                group.silence(name)
                return name if len(group.silenced) < len(group.buses) else None
        return None

    def _silenced_names(self) -> str:
        """The buses the master sends nothing more on, by name."""
        group = self.master.cycle.group
        return ", ".join(group.names[i] for i in sorted(group.silenced)) if group is not None else ""

    def _part_lost(self) -> bool:
        """Drives on several buses, and some (not all) of them gone bus-off."""
        group = getattr(self.master.cycle, "group", None)
        return group is not None and 0 < len(group.silenced) < len(group.buses)

    def _buses(self) -> int:
        """How many buses the drives are on (drivers/busgroup.py), 1 without a group."""
        group = getattr(self.master.cycle, "group", None)
        return 1 if group is None else len(group.buses)

    def _ramp_in(self, faults: list[Fault], dev: np.ndarray, mask: np.ndarray, tau: float, k: int,
                 t_rel: float) -> list[Fault]:
        """The ramp-in's comparison of the drives with their model: the timing check takes this SYNC's
        deviations; a model fault now, or the verdict once the ramp's motion is over, whose carriage
        follows its model later (or earlier) than its window allows at the trajectory's peak speed, becomes
        one `model_mismatch` naming the node and the time (a fault the timing does not explain stays)."""
        tc = self._timing
        lag = self.lag
        tc.add(dev, (lag.actual - lag.prev_actual) / self.T, mask)
        verdict = tau >= self.ramp_in_until_s
        if not faults and not verdict:
            return faults
        off = tc.offsets_s()
        v = self.ramp_in_speed_mm_s if self.ramp_in_speed_mm_s is not None else self.safety.limits.carriage_vmax_mm_s
        # a timing offset only where it explains the deviation (a slip or an encoder jump does not)
        timing = np.isfinite(off) & (tc.explained() >= MIN_EXPLAINED)
        ratio = np.where(timing, np.abs(off) / self.windows.timing_allowance_s(v), 0.0)
        nodes = self.alloc.nodes
        if faults:
            node = faults[0].node
            j = self.col_of_node[node] if node in self.col_of_node else int(np.argmax(ratio))
            if ratio[j] <= 1.0:
                return faults
        else:
            self._timing = None   # judged: the trajectory's own windows from the next SYNC on
            self.ramp_in_offsets_s = off
            j = int(np.argmax(ratio))
            if ratio[j] <= 1.0:
                return []
        return [Fault(FaultCause.MODEL_MISMATCH, mismatch_line(nodes[j], float(off[j])), node=nodes[j], cycle=k,
                      time_s=t_rel)]

    def _trip(self, fault: Fault, s_meas: np.ndarray, pc: PathClock, s_prev: np.ndarray | None) -> bool:
        """Record a fault; on the first one start the synchronised ramp-down; pin a faulty node."""
        first = self.sup.trip(fault)
        self._event("FAULT", str(fault), fault.node, fault.time_s)
        # pin the faulty carriage; a residual alarm names a node only as the first fault (later ones are
        # consequences of the stop itself, e.g. a drive that stopped on its own ramp)
        pin = fault.cause not in NO_PIN_CAUSES
        if fault.cause == FaultCause.FK_RESIDUAL and not first:
            pin = False
        if fault.node is not None and pin:
            self._pin(fault.node, s_meas)
        if not pc.stopping:
            pc.stop(stop_time_s(max(self._speed_now(), 1e-3), self.amin))
        return first

    def _speed_now(self) -> float:
        """Fastest carriage target speed of the last two cycles, mm/s (sizes the stop ramp)."""
        if self._prev_sent is None or self.last_s is None:
            return 0.0
        return float(np.max(np.abs(self.last_s - self._prev_sent))) / self.T

    def _log(self, k: int, t: float, res: Any, q: np.ndarray, s_meas: np.ndarray, s_sent: np.ndarray,
             l_meas: np.ndarray, residual: float, work: float) -> None:
        """Enqueue this cycle's sample and its bus events, on the `cycle` timeline as the master's SYNC
        count `k` (what replay counts in the CAN log) and stamped on the run's time base."""
        TEvent = self._event_cls
        tel = self.telemetry
        alloc = self.alloc
        fe = res.following_errors / self.alloc.counts_per_mm if self.cycle_index % 10 == 0 else None
        if res.events:
            origin = self._origin
            for ev in res.events:
                e = TEvent.from_bus_event(ev, k)
                e.time_s = float(ev.time_s) - origin
                tel.log_event(e)
        tel.log_cycle(self._sample_cls(
            cycle=k, time_s=t, pose=q, pose_target=self._q_star, lengths=l_meas,
            lengths_target=alloc.l0_mm + PULLEY_GAIN * (s_sent[alloc.col_a] + s_sent[alloc.col_b]), positions_mm=s_meas,
            targets_mm=s_sent, tensions=self._tensions, following_error_mm=fe,
            drive_states=res.statuswords.tolist(), bus_load=self.bus_load, cycle_time_s=work,
            fk_residual_mm=residual))
