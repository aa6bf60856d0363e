"""Per-cycle safety checks (docs/design.md, where a fault goes): bus events, statuswords, following error, FK residual,
limits and the run's record (CAN log, telemetry) turned into supervisor Faults, each naming cause,
node, cycle and time.

Only cheap checks run here (array compares, no solver): the cycle calls `from_events`,
`check_targets` before sending and `check_feedback` after the TPDOs are in. The target checks run
as one numba kernel (≈ 1 µs instead of ≈ 25 µs of small numpy calls); messages are built only on failure.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from bridge.supervisor import Fault, FaultCause
from drivers.cia402 import SW_CSP_FOLLOWING_ERROR, State
from drivers.events import Event, EventKind

EMCY_FOLLOWING_ERROR = 0x8611
_FAULT_STATES = (State.FAULT, State.FAULT_REACTION_ACTIVE)

#: event kind → fault cause (BOOTUP only when the node was running: a reboot)
_EVENT_CAUSE = {
    EventKind.HEARTBEAT_LOST: FaultCause.HEARTBEAT_LOST,
    EventKind.EMCY: FaultCause.EMCY,
    EventKind.DRIVE_FAULT: FaultCause.DRIVE_FAULT,
    EventKind.TPDO_MISSING: FaultCause.TPDO_MISSING,
    EventKind.CAN_SEND_FAILED: FaultCause.CAN_SEND_FAILED,
    EventKind.BUS_ERROR: FaultCause.BUS_ERROR,          # error-passive past bus.error_passive_limit_ms
    EventKind.BUS_OFF: FaultCause.BUS_OFF,
    EventKind.SECOND_MASTER: FaultCause.SECOND_MASTER,
}


@dataclass(frozen=True)
class SafetyLimits:
    """Thresholds of the per-cycle checks, per carriage (arrays in node order) or robot-wide."""

    rope_max_speed_mm_s: float
    carriage_vmax_mm_s: np.ndarray
    carriage_amax_mm_s2: np.ndarray
    travel_lo_mm: np.ndarray
    travel_hi_mm: np.ndarray
    following_window_mm: np.ndarray     # master's check of |actual − lag-model prediction|
    residual_alarm_mm: float            # lag-compensated FK residual
    speed_tolerance: float = 1.02       # numeric slack on the speed limits (pre-flight holds them)
    accel_tolerance: float = 1.10


def faults_from_events(events: list[Event], cycle: int, time_s: float) -> list[Fault]:
    """Master events that are safety triggers, as Faults (EMCY 0x8611 → following_error)."""
    out: list[Fault] = []
    for ev in events:
        cause = _EVENT_CAUSE.get(ev.kind)
        if ev.kind is EventKind.BOOTUP and ev.data.get("fault"):
            cause = FaultCause.NODE_REBOOT
        if cause is None:
            continue
        if cause == FaultCause.EMCY and ev.data.get("code") == EMCY_FOLLOWING_ERROR:
            cause = FaultCause.FOLLOWING_ERROR
        out.append(Fault(cause, ev.detail, node=ev.node, cycle=cycle, time_s=time_s))
    return out


def sync_stall_fault(gap_s: float, period_s: float, cycle: int, time_s: float, why: str) -> Fault:
    """The master's own stall as the cause: no SYNC for `gap_s` (the drives ran alone, the lag model's
    following-error and residual checks are meaningless after it). `why` says which bound it broke."""
    detail = f"no SYNC for {gap_s * 1e3:.1f} ms ({gap_s / period_s:.1f} periods) — the master stalled ({why})"
    return Fault(FaultCause.SYNC_STALL, detail, cycle=cycle, time_s=time_s)


def log_write_fault(why: str, cycle: int, time_s: float) -> Fault:
    """A sink of the run's record failed or cannot keep up (`why` says which and how): the run stops on
    the synchronised ramp rather than go on without its record."""
    return Fault(FaultCause.LOG_WRITE_FAILED, f"{why} — the run stops rather than go on without its record",
                 cycle=cycle, time_s=time_s)


def telemetry_failure(tel: Any) -> str | None:
    """Why a live telemetry queue (TelemetryProcess, TelemetryWriter) no longer makes a whole recording,
    or None: its writer failed (child process gone), its thread ended, or it dropped cycles on a full
    queue (it cannot keep up). Reads the LiveQueue's own flags and counters: nothing that blocks."""
    failed = getattr(tel, "_failed", None)
    if failed:
        return f"telemetry: {failed}"
    dropped = getattr(tel, "_dropped", 0)
    if dropped:
        return f"telemetry cannot keep up: its queue of {tel.queue_size} cycles is full ({dropped} dropped)"
    thread = getattr(tel, "_thread", None)
    if thread is not None and not thread.is_alive() and not getattr(tel, "_closed", False):
        return "telemetry: its writer thread ended"
    return None


class RecordWatch:
    """The sinks of the run's record, polled by the cycle every SYNC: a CAN log (`CanLogWriter.failure`)
    and live telemetry (`telemetry_failure`). A sink never raises into the cycle; it sets a flag that
    this reads, and the cycle turns the first one into `log_write_failed`."""

    def __init__(self, can_log: Any = None, telemetry: Any = None) -> None:
        self.can_log = can_log
        self.telemetry = telemetry

    def failure(self) -> str | None:
        """What failed, as one line, or None while every sink keeps the record whole."""
        if self.can_log is not None and (why := self.can_log.failure) is not None:
            return f"CAN log: {why}"
        if self.telemetry is not None:
            return telemetry_failure(self.telemetry)
        return None


_OK, _NAN, _ROPE_SPEED, _TRAVEL, _CARRIAGE_SPEED, _CARRIAGE_ACCEL = range(6)


@numba.njit(cache=True, nogil=True)
def _target_kernel(l_star, l_prev, has_l_prev, s_star, s_prev, has_prev, s_prev2, has_prev2, T, rope_vmax,
                   vmax, amax, lo, hi, speed_tol, accel_tol):  # pragma: no cover - compiled
    """(code, index, value, max rope speed, max carriage speed) of the first failing target check."""
    for i in range(l_star.shape[0]):
        if not math.isfinite(l_star[i]):
            return _NAN, i, l_star[i], 0.0, 0.0
    for j in range(s_star.shape[0]):
        if not math.isfinite(s_star[j]):
            return _NAN, j, s_star[j], 0.0, 0.0
    v_rope = 0.0
    if has_l_prev:
        i_max = 0
        for i in range(l_star.shape[0]):
            v = abs(l_star[i] - l_prev[i]) / T
            if v > v_rope:
                v_rope = v
                i_max = i
        if v_rope > rope_vmax * speed_tol:
            return _ROPE_SPEED, i_max, v_rope, v_rope, 0.0
    for j in range(s_star.shape[0]):
        if s_star[j] < lo[j] - 1e-9 or s_star[j] > hi[j] + 1e-9:
            return _TRAVEL, j, s_star[j], v_rope, 0.0
    v_car = 0.0
    if has_prev:
        j_max = 0
        r_max = -1.0
        for j in range(s_star.shape[0]):
            v = abs(s_star[j] - s_prev[j]) / T
            if v > v_car:
                v_car = v
            r = v / vmax[j]
            if r > r_max:
                r_max = r
                j_max = j
        v = abs(s_star[j_max] - s_prev[j_max]) / T
        if v > vmax[j_max] * speed_tol:
            return _CARRIAGE_SPEED, j_max, v, v_rope, v_car
        if has_prev2:
            j_max = 0
            r_max = -1.0
            for j in range(s_star.shape[0]):
                r = abs(s_star[j] - 2.0 * s_prev[j] + s_prev2[j]) / (T * T) / amax[j]
                if r > r_max:
                    r_max = r
                    j_max = j
            a = abs(s_star[j_max] - 2.0 * s_prev[j_max] + s_prev2[j_max]) / (T * T)
            if a > amax[j_max] * accel_tol:
                return _CARRIAGE_ACCEL, j_max, a, v_rope, v_car
    return _OK, 0, 0.0, v_rope, v_car


class SafetyMonitor:
    """The cheap per-cycle checks; `nodes` gives the column order of every per-carriage array."""

    def __init__(self, nodes: list[int], limits: SafetyLimits, period_s: float,
                 ropes: list[int] | None = None) -> None:
        self.nodes = list(nodes)
        self.ropes = list(ropes) if ropes is not None else None   # rope of each column, for the messages
        self.limits = limits
        self.period_s = period_s
        self.max_rope_speed = 0.0
        self.max_carriage_speed = 0.0
        f64 = np.float64
        self._vmax = np.ascontiguousarray(limits.carriage_vmax_mm_s, dtype=f64)
        self._amax = np.ascontiguousarray(limits.carriage_amax_mm_s2, dtype=f64)
        self._lo = np.ascontiguousarray(limits.travel_lo_mm, dtype=f64)
        self._hi = np.ascontiguousarray(limits.travel_hi_mm, dtype=f64)
        self._window = np.ascontiguousarray(limits.following_window_mm, dtype=f64)
        self._dummy_l = np.zeros(8)
        self._dummy_s = np.zeros(len(self.nodes))

    def warm_up(self) -> None:
        """Load the compiled target kernel now (its first call costs milliseconds), not in a cycle."""
        z = self._dummy_s
        _target_kernel(self._dummy_l, self._dummy_l, False, self._lo.copy(), z, False, z, False, self.period_s,
                       1.0, self._vmax, self._amax, self._lo, self._hi, 1.0, 1.0)
        _target_kernel(self._dummy_l, self._dummy_l, True, self._lo.copy(), z, True, z, True, self.period_s,
                       1.0, self._vmax, self._amax, self._lo, self._hi, 1.0, 1.0)

    def check_targets(self, l_star: np.ndarray, l_prev: np.ndarray | None, s_star: np.ndarray,
                      s_prev: np.ndarray | None, s_prev2: np.ndarray | None, cycle: int,
                      time_s: float, skip: list[int] | None = None) -> Fault | None:
        """Before sending: rope speed, carriage travel, speed and acceleration of the new targets.
        `skip`: carriage columns whose speed and acceleration are not checked (pinned after a fault,
        and their partners: their targets are rate-limited by the cycle instead)."""
        lim = self.limits
        if skip and s_prev is not None:
            s_star = s_star.copy()
            s_star[skip] = s_prev[skip] + (s_prev[skip] - s_prev2[skip] if s_prev2 is not None else 0.0)
        use_l_prev = l_prev is not None and not skip
        dummy = self._dummy_l if not use_l_prev else l_prev
        code, i, val, v_rope, v_car = _target_kernel(
            l_star, dummy, use_l_prev, s_star, self._dummy_s if s_prev is None else s_prev, s_prev is not None,
            self._dummy_s if s_prev2 is None else s_prev2, s_prev2 is not None, self.period_s,
            lim.rope_max_speed_mm_s, self._vmax, self._amax, self._lo, self._hi, lim.speed_tolerance,
            lim.accel_tolerance)
        if v_rope > self.max_rope_speed:
            self.max_rope_speed = v_rope
        if v_car > self.max_carriage_speed:
            self.max_carriage_speed = v_car
        if code == _OK:
            return None
        if code == _NAN:
            return Fault(FaultCause.TARGET_NAN, "a rope or carriage target is not a number", cycle=cycle, time_s=time_s)
        if code == _ROPE_SPEED:
            return Fault(FaultCause.ROPE_SPEED,
                         f"rope {i + 1}: {val:.1f} mm/s > limit {lim.rope_max_speed_mm_s:g} mm/s",
                         cycle=cycle, time_s=time_s)
        if code == _TRAVEL:
            return Fault(FaultCause.TRAVEL, f"target {val:.3f} mm outside travel [{lim.travel_lo_mm[i]:g}, "
                                   f"{lim.travel_hi_mm[i]:g}] mm", node=self.nodes[i], cycle=cycle, time_s=time_s)
        if code == _CARRIAGE_SPEED:
            return Fault(FaultCause.CARRIAGE_SPEED, f"{val:.1f} mm/s > limit {lim.carriage_vmax_mm_s[i]:g} mm/s",
                         node=self.nodes[i], cycle=cycle, time_s=time_s)
        return Fault(FaultCause.CARRIAGE_ACCEL, f"{val:.0f} mm/s² > limit {lim.carriage_amax_mm_s2[i]:g} mm/s²",
                     node=self.nodes[i], cycle=cycle, time_s=time_s)

    def check_feedback(self, states: list[State], statuswords: np.ndarray, fresh: np.ndarray,
                       s_meas: np.ndarray, s_pred: np.ndarray, residual_comp_mm: float, expect_enabled: np.ndarray,
                       cycle: int, time_s: float, *, model_checks: bool = True, window_mm: np.ndarray | None = None,
                       alarm_mm: float | None = None) -> list[Fault]:
        """After the TPDOs: drive states and statusword bit 13 (`check_drives`), then the master's
        following-error check (actual vs lag model) and the lag-compensated FK residual (`check_model`).
        `fresh` marks TPDO1s received this cycle; `expect_enabled` the drives that should be in operation
        enabled. `model_checks` False skips the two lag-model checks (after a master stall the model no
        longer applies). `window_mm`/`alarm_mm`: this cycle's windows (bridge/windows.py), else the limits'."""
        out = self.check_drives(states, statuswords, fresh, expect_enabled, cycle, time_s)
        if model_checks:
            out += self.check_model(fresh, expect_enabled, s_meas, s_pred, residual_comp_mm, cycle, time_s,
                                    window_mm=window_mm, alarm_mm=alarm_mm)
        return out

    def check_drives(self, states: list[State], statuswords: np.ndarray, fresh: np.ndarray,
                     expect_enabled: np.ndarray, cycle: int, time_s: float) -> list[Fault]:
        """The drives' own reports: a state other than operation enabled, statusword bit 13."""
        out: list[Fault] = []
        sw_all = statuswords
        # fast path: every drive in operation enabled (0x6F → 0x27) without bit 13 needs no loop
        quiet = bool(((sw_all & 0x6F) == 0x27).all()) and not bool((sw_all & SW_CSP_FOLLOWING_ERROR).any()) \
            and all(st is State.OPERATION_ENABLED for st in states)
        for j, (st, sw) in enumerate(zip(states, statuswords.tolist()) if not quiet else ()):
            if not fresh[j] or not expect_enabled[j]:
                continue
            node = self.nodes[j]
            if st is not State.OPERATION_ENABLED and st not in _FAULT_STATES:
                out.append(Fault(FaultCause.DRIVE_STATE,
                                 f"drive left operation enabled: {st.value} (statusword 0x{sw:04X})",
                                 node=node, cycle=cycle, time_s=time_s))
            elif st is State.OPERATION_ENABLED and sw & SW_CSP_FOLLOWING_ERROR:
                out.append(Fault(FaultCause.FOLLOWING_ERROR,
                                 f"statusword 0x{sw:04X}: drive reports following error (bit 13)",
                                 node=node, cycle=cycle, time_s=time_s))
        return out

    def _where(self, j: int) -> str:
        """'node 7, rope 4' (the rope when known)."""
        return f"node {self.nodes[j]}" + (f", rope {self.ropes[j]}" if self.ropes is not None else "")

    def check_model(self, fresh: np.ndarray, expect_enabled: np.ndarray, s_meas: np.ndarray, s_pred: np.ndarray,
                    residual_comp_mm: float, cycle: int, time_s: float, *, window_mm: np.ndarray | None = None,
                    alarm_mm: float | None = None) -> list[Fault]:
        """The two checks against the lag model: the lag-compensated FK residual above the alarm, and a
        carriage further from the model's prediction than its window. `s_pred` is the lag model's, never a
        figure the drive reports (its demand 0x6062 or following error 0x60F4): corrected lengths built
        from the drive's own view of itself are consistent whatever the encoder does. When both trip in
        one cycle the residual comes first (it says what the deviation does to the ropes)."""
        lim = self.limits
        window = self._window if window_mm is None else window_mm
        alarm = lim.residual_alarm_mm if alarm_mm is None else float(alarm_mm)
        out: list[Fault] = []
        dev = np.abs(s_meas - s_pred)
        if residual_comp_mm > alarm:
            j = int(np.argmax(np.where(fresh & expect_enabled, dev, -1.0)))
            # a node is named only when its own deviation from the model explains the residual
            node = self.nodes[j] if dev[j] > alarm else None
            where = f"largest deviation: {self._where(j)}, {dev[j]:.3f} mm" if node else "no single carriage"
            out.append(Fault(FaultCause.FK_RESIDUAL, f"lag-compensated FK residual {residual_comp_mm:.4f} mm > alarm "
                                            f"{alarm:.4g} mm ({where}): rope slip or encoder fault",
                             node=node, cycle=cycle, time_s=time_s))
        over = dev > window
        if over.any() and (bad := fresh & expect_enabled & over).any():
            j = int(np.argmax(np.where(bad, dev, -1.0)))
            rope = f"rope {self.ropes[j]}: " if self.ropes is not None else ""
            out.append(Fault(FaultCause.FOLLOWING_ERROR,
                             f"{rope}actual {s_meas[j]:.3f} mm is {dev[j]:.3f} mm from the lag "
                             f"model's {s_pred[j]:.3f} mm (window {window[j]:.4f} mm)",
                             node=self.nodes[j], cycle=cycle, time_s=time_s))
        return out
