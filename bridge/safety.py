"""Per-cycle safety checks (DESIGN §8): bus events, statuswords, following error, FK residual and
limits turned into supervisor Faults, each naming cause, node, cycle and time.

Only cheap checks run here (array compares, no solver): the cycle calls `from_events`,
`check_targets` before sending and `check_feedback` after the TPDOs are in.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bridge.supervisor import Fault
from drivers.cia402 import SW_CSP_FOLLOWING_ERROR, State
from drivers.events import Event, EventKind

EMCY_FOLLOWING_ERROR = 0x8611
_FAULT_STATES = (State.FAULT, State.FAULT_REACTION_ACTIVE)

#: event kind → fault cause (BOOTUP only when the node was running: a reboot)
_EVENT_CAUSE = {
    EventKind.HEARTBEAT_LOST: "heartbeat_lost",
    EventKind.EMCY: "emcy",
    EventKind.DRIVE_FAULT: "drive_fault",
    EventKind.TPDO_MISSING: "tpdo_missing",
    EventKind.CAN_SEND_FAILED: "can_send_failed",
    EventKind.BUS_ERROR: "bus_error",
    EventKind.SECOND_MASTER: "second_master",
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
            cause = "node_reboot"
        if cause is None:
            continue
        if cause == "emcy" and ev.data.get("code") == EMCY_FOLLOWING_ERROR:
            cause = "following_error"
        out.append(Fault(cause, ev.detail, node=ev.node, cycle=cycle, time_s=time_s))
    return out


class SafetyMonitor:
    """The cheap per-cycle checks; `nodes` gives the column order of every per-carriage array."""

    def __init__(self, nodes: list[int], limits: SafetyLimits, period_s: float) -> None:
        self.nodes = list(nodes)
        self.limits = limits
        self.period_s = period_s
        self.max_rope_speed = 0.0
        self.max_carriage_speed = 0.0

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
        T = self.period_s
        if not (np.all(np.isfinite(l_star)) and np.all(np.isfinite(s_star))):
            return Fault("target_nan", "a rope or carriage target is not a number", cycle=cycle, time_s=time_s)
        if l_prev is not None and not skip:
            v = np.abs(l_star - l_prev) / T
            i = int(np.argmax(v))
            self.max_rope_speed = max(self.max_rope_speed, float(v[i]))
            if v[i] > lim.rope_max_speed_mm_s * lim.speed_tolerance:
                return Fault("rope_speed", f"rope {i + 1}: {v[i]:.1f} mm/s > limit {lim.rope_max_speed_mm_s:g} mm/s",
                             cycle=cycle, time_s=time_s)
        out = (s_star < lim.travel_lo_mm - 1e-9) | (s_star > lim.travel_hi_mm + 1e-9)
        if out.any():
            j = int(np.argmax(out))
            return Fault("travel", f"target {s_star[j]:.3f} mm outside travel [{lim.travel_lo_mm[j]:g}, "
                                   f"{lim.travel_hi_mm[j]:g}] mm", node=self.nodes[j], cycle=cycle, time_s=time_s)
        if s_prev is not None:
            v = np.abs(s_star - s_prev) / T
            j = int(np.argmax(v / lim.carriage_vmax_mm_s))
            self.max_carriage_speed = max(self.max_carriage_speed, float(v.max()))
            if v[j] > lim.carriage_vmax_mm_s[j] * lim.speed_tolerance:
                return Fault("carriage_speed", f"{v[j]:.1f} mm/s > limit {lim.carriage_vmax_mm_s[j]:g} mm/s",
                             node=self.nodes[j], cycle=cycle, time_s=time_s)
            if s_prev2 is not None:
                a = np.abs(s_star - 2.0 * s_prev + s_prev2) / (T * T)
                j = int(np.argmax(a / lim.carriage_amax_mm_s2))
                if a[j] > lim.carriage_amax_mm_s2[j] * lim.accel_tolerance:
                    return Fault("carriage_accel", f"{a[j]:.0f} mm/s² > limit {lim.carriage_amax_mm_s2[j]:g} mm/s²",
                                 node=self.nodes[j], cycle=cycle, time_s=time_s)
        return None

    def check_feedback(self, states: list[State], statuswords: np.ndarray, fresh: np.ndarray,
                       s_meas: np.ndarray, s_pred: np.ndarray, residual_comp_mm: float, expect_enabled: np.ndarray,
                       cycle: int, time_s: float) -> list[Fault]:
        """After the TPDOs: drive states and statusword bit 13, the master's following-error check
        (actual vs lag model), and the lag-compensated FK residual. `fresh` marks TPDO1s received
        this cycle; `expect_enabled` the drives that should be in operation enabled."""
        lim = self.limits
        out: list[Fault] = []
        for j, (st, sw) in enumerate(zip(states, statuswords.tolist())):
            if not fresh[j] or not expect_enabled[j]:
                continue
            node = self.nodes[j]
            if st is not State.OPERATION_ENABLED and st not in _FAULT_STATES:
                out.append(Fault("drive_state", f"drive left operation enabled: {st.value} (statusword 0x{sw:04X})",
                                 node=node, cycle=cycle, time_s=time_s))
            elif st is State.OPERATION_ENABLED and sw & SW_CSP_FOLLOWING_ERROR:
                out.append(Fault("following_error", f"statusword 0x{sw:04X}: drive reports following error (bit 13)",
                                 node=node, cycle=cycle, time_s=time_s))
        dev = np.abs(s_meas - s_pred)
        bad = fresh & expect_enabled & (dev > lim.following_window_mm)
        if bad.any():
            j = int(np.argmax(np.where(bad, dev, -1.0)))
            out.append(Fault("following_error", f"actual {s_meas[j]:.3f} mm is {dev[j]:.3f} mm from the lag model's "
                                                f"{s_pred[j]:.3f} mm (window {lim.following_window_mm[j]:.3f} mm)",
                             node=self.nodes[j], cycle=cycle, time_s=time_s))
        if residual_comp_mm > lim.residual_alarm_mm:
            j = int(np.argmax(np.where(fresh & expect_enabled, dev, -1.0)))
            # a node is named only when its own deviation from the model explains the residual
            node = self.nodes[j] if dev[j] > lim.residual_alarm_mm else None
            where = f"largest deviation: node {self.nodes[j]}, {dev[j]:.3f} mm" if node else "no single carriage"
            out.append(Fault("fk_residual", f"lag-compensated FK residual {residual_comp_mm:.4f} mm > alarm "
                                            f"{lim.residual_alarm_mm:g} mm ({where}): rope slip or encoder fault",
                             node=node, cycle=cycle, time_s=time_s))
        return out
