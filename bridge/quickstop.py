"""The drives' own quick stop: a deceleration per carriage (0x6085) that stops every carriage in the
same time from its share of the path speed, and the rope-length inconsistency that stop leaves.

When the master cannot command the drives (a lost master, a dead bus), each drive stops on its own
quick-stop ramp from the velocity it has. With one deceleration for all, a carriage moving at 220 mm/s
stops ten times later than one at 22 mm/s and the ropes leave the path. With d_j = v_j / t_stop,
t_stop = max_j v_j / a_max,j (v_j: the carriage's peak speed on the path; the slowest-stopping carriage
at its acceleration limit), carriages moving at their peak speeds stop together. Elsewhere on the path
their speeds are not in proportion to their peaks, so the stop is not one pose: `stop_inconsistency`
measures it at every SYNC sample of the path (rope lengths of the stopping carriages, what a pose at
the sample explains taken out, as for the caps of docs/windows.md) at four moments of the stop.

With `drives.quick_stop_decel: per_cycle` the master writes 0x6085 every SYNC (RPDO2, `StopDecel`)
from the velocity each carriage has over the coming period: d_j = |v_j| / t_stop, t_stop = max_j
|v_j| / a_max,j. A stop begun at any SYNC then takes every carriage to rest in the same time, along the
current rope velocity (consistent to first order), wherever it comes on the path. Drives that cannot
map 0x6085 keep the fixed decelerations above. Where RPDO2 on every SYNC would crowd a bus (a short
period, bridge/busload.py), each drive's goes on one SYNC in m, spread over the bus; a stop then starts
from a value up to m − 1 periods old, and `stop_inconsistency(follow_every=m)` measures it so.

Drives on several buses: when one bus is lost (bus-off) the master cannot command its drives, and
they hold their last target (CSP without a new one) until their own watch stops them; the drives on
the other buses get the quick stop above. `stop_inconsistency(held=…)` measures that stop with the
lost bus's carriages held where they were, for each bus in turn (`QuickStop.lost_bus`).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

DECEL_FLOOR = 0.1        # share of a carriage's acceleration limit its quick-stop deceleration keeps at least
FOLLOW_FLOOR = 0.01      # the same, per cycle: a carriage near rest stops a little early (≤ F·t²/8 of travel)
STOP_MOMENTS = (0.25, 0.5, 0.75, 1.0)   # shares of the stop time at which the ropes are measured


@dataclass(frozen=True)
class QuickStop:
    """The carriages' quick-stop decelerations and what their stop does to the ropes over a path."""

    decel_mm_s2: dict[int, float]      # node → 0x6085 in mm/s²
    stop_s: float                      # time to stop from the peak speeds
    inconsistency_mm: float = 0.0      # max ‖P_N·δl‖₂ of the stop over the path (mm of rope)
    time_s: float = 0.0                # path time of that sample
    rope: int = 0
    follow: tuple[float, float, int] | None = None   # the same with 0x6085 every SYNC (mm, path time, rope)
    lost_bus: tuple[float, float, int, str] | None = None   # several buses: one lost (mm, path time, rope, bus)
    every: int = 1                     # 0x6085 on one SYNC in this many (RPDO2 spread, bridge/busload.py)
    period_s: float = 0.0              # the SYNC period (for the age of a spread 0x6085)

    def describe(self, cap_mm: float | None = None, per_cycle: Sequence[int] = ()) -> str:
        """The summary's row; `per_cycle` = the nodes that took 0x6085 every SYNC."""
        d = list(self.decel_mm_s2.values())
        cap = f" (a rope tolerates {cap_mm:.3f} mm)" if cap_mm is not None else ""
        fixed = (f"0x6085 {min(d):.0f}–{max(d):.0f} mm/s², every carriage stops in {self.stop_s * 1e3:.0f} ms from "
                 f"its peak speed; the ropes {self.inconsistency_mm:.3f} mm from one pose at worst (rope {self.rope}, "
                 f"t = {self.time_s:.2f} s){cap}")
        if not per_cycle or self.follow is None:
            return fixed
        mm, t, rope = self.follow
        rest = sorted(set(self.decel_mm_s2) - set(per_cycle))
        when = ("every SYNC" if self.every == 1 else
                f"one SYNC in {self.every}, spread ({self.every * self.period_s * 1e3:g} ms old at most)")
        at = "that SYNC" if self.every == 1 else "the SYNC it was sent"
        head = (f"0x6085 {when} (RPDO2) on {len(per_cycle)} drives: every carriage stops in one time from its "
                f"speed at {at}")
        if rest:
            return f"{head}; nodes {', '.join(map(str, rest))} cannot map it and keep {fixed}" + self._lost()
        return f"{head}; the ropes {mm:.3f} mm from one pose at worst (rope {rope}, t = {t:.2f} s){cap}" + self._lost()

    def _lost(self) -> str:
        """The part of the row for one bus lost, where the drives are on several."""
        if self.lost_bus is None:
            return ""
        mm, t, rope, bus = self.lost_bus
        return (f"; one bus lost (its drives hold their last target, the others quick stop): the ropes {mm:.3f} mm "
                f"from one pose at worst ({bus} lost, rope {rope}, t = {t:.2f} s)")


def quick_stop_decels(cfg: Any, peak_mm_s: Mapping[int, float] | None = None) -> tuple[dict[int, float], float]:
    """({node: deceleration mm/s²}, stop time s): one stop time for every carriage from its peak speed
    (default: its speed limit), at least DECEL_FLOOR of its acceleration limit."""
    pc = cfg.per_carriage
    v = pc.max_speed_mm_s if peak_mm_s is None else np.array([float(peak_mm_s[n]) for n in pc.nodes])
    a = pc.max_accel_mm_s2
    stop = float(np.max(v / a)) if np.any(v > 0) else float(np.max(pc.max_speed_mm_s / a))
    d = np.maximum(v / stop, DECEL_FLOOR * a) if stop > 0 else a
    return {n: float(x) for n, x in zip(pc.nodes, d)}, stop


def follow_decels(v: NDArray[np.float64], amax: NDArray[np.float64],
                  floor: float = FOLLOW_FLOOR) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(decelerations, stop times) that take every carriage from velocities v (…, 16) to rest in one
    time per row, the slowest-stopping carriage at its acceleration limit `amax` (16,), each at least
    `floor` of its limit (units: v's per second)."""
    speed = np.abs(v)
    t_stop = np.max(speed / amax, axis=-1, keepdims=True)
    d = np.divide(speed, t_stop, out=np.zeros_like(speed), where=t_stop > 0)
    return np.maximum(d, floor * amax), t_stop


class StopDecel:
    """The 0x6085 each carriage gets every SYNC (counts/s²) from the targets of the coming period: the
    velocity a drive interpolates between the last target and this one is the one it stops from."""

    def __init__(self, amax_counts_s2: NDArray[np.float64], period_s: float) -> None:
        self.amax = np.minimum(np.asarray(amax_counts_s2, dtype=float), float(0xFFFFFFFF))   # every d ≤ it: a u32
        self.rate = 1.0 / float(period_s)

    def step(self, counts: NDArray[np.int64], prev_counts: NDArray[np.int64]) -> NDArray[np.int64]:
        """0x6085 per carriage (u32 > 0) for the period that starts with `counts`, after `prev_counts`:
        `follow_decels`, rounded up (never a slower stop than computed)."""
        d, _ = follow_decels(np.asarray(counts - prev_counts, dtype=np.float64) * self.rate, self.amax)
        return np.maximum(np.ceil(d), 1.0).astype(np.int64)


def decel_counts(cfg: Any, decel_mm_s2: Mapping[int, float]) -> dict[int, int]:
    """{node: 0x6085 in counts/s²}, rounded up (never a slower stop than computed)."""
    return {n: int(np.ceil(d * cfg.carriage(n).counts_per_mm)) for n, d in decel_mm_s2.items()}


def stale_decels(v: NDArray[np.float64], amax: NDArray[np.float64], a: int, b: int, every: int,
                 phase: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(decelerations, stop times) at samples a … b−1 of velocities v (N, 16) when carriage j's 0x6085
    is sent on samples k ≡ phase_j (mod every) only: each holds the value of its last one (the first
    samples, before any, the first sample's). Stop time: the latest carriage's at these values."""
    lo = max(0, a - every + 1)
    fresh, _ = follow_decels(v[lo:b], amax)
    k = np.arange(a, b)[:, None]
    src = np.maximum(k - (k - phase[None, :]) % every, lo) - lo
    d = np.take_along_axis(fresh, src, axis=0)
    t_stop = np.max(np.abs(v[a:b]) / d, axis=-1, keepdims=True)
    return d, t_stop


def stop_positions(s_mm: NDArray[np.float64], v_mm_s: NDArray[np.float64], decel_mm_s2: NDArray[np.float64],
                   after_s: float | NDArray[np.float64]) -> NDArray[np.float64]:
    """Carriage positions `after_s` (a time, or one per row) into a quick stop from positions s and
    velocities v (N, 16) at decelerations d (16,) or (N, 16): each ramps its own velocity to 0 and stays."""
    t = np.minimum(after_s, np.abs(v_mm_s) / decel_mm_s2)
    return s_mm + v_mm_s * t - 0.5 * np.sign(v_mm_s) * decel_mm_s2 * t * t


def stop_inconsistency(geom: Any, alloc: Any, poses: NDArray[np.float64], s_mm: NDArray[np.float64],
                       v_mm_s: NDArray[np.float64], times_s: NDArray[np.float64], decel_mm_s2: Mapping[int, float],
                       stop_s: float, block: int = 4096,
                       follow_amax: NDArray[np.float64] | None = None,
                       held: NDArray[np.bool_] | None = None, follow_every: int = 1,
                       follow_phase: NDArray[np.int64] | None = None) -> tuple[float, float, int]:
    """(max ‖P_N·δl‖₂ mm, its path time, its rope) of a quick stop started at any SYNC sample of the
    path: the stopping carriages' rope lengths against those at the start, with what a pose at the
    start explains taken out (the platform moving on along its tangent), at STOP_MOMENTS of the stop.
    With `follow_amax` (the carriages' acceleration limits, mm/s²) the decelerations are those of that
    sample's speeds (`follow_decels`, 0x6085 every SYNC) instead of `decel_mm_s2`. `held`: the carriages
    that do not stop on the ramp but hold where they are (a lost bus's, module doc). `follow_every` > 1:
    each carriage's 0x6085 goes on one SYNC in that many, on its `follow_phase` (16,): the stop at a
    sample uses the value of the last sample it was sent on (`stale_decels`)."""
    from bridge.windows import null_space_part
    from kinematics.jacobian import length_jacobian

    d: NDArray[np.float64] = np.array([decel_mm_s2[n] for n in alloc.nodes])
    t_stop: float | NDArray[np.float64] = stop_s
    worst, t_worst, rope = 0.0, 0.0, 0
    for a in range(0, len(times_s), block):
        b = slice(a, a + block)
        jac = length_jacobian(geom, poses[b]).reshape(-1, 8, 6)
        l_start = alloc.lengths_from_carriages(s_mm[b]).reshape(-1, 8)
        if follow_amax is not None and follow_every > 1 and follow_phase is not None:
            d, t_stop = stale_decels(v_mm_s, follow_amax, a, min(a + block, len(times_s)), follow_every, follow_phase)
        elif follow_amax is not None:
            d, t_stop = follow_decels(v_mm_s[b], follow_amax)
        for share in STOP_MOMENTS:
            x = stop_positions(s_mm[b], v_mm_s[b], d, share * t_stop)
            if held is not None:
                x = np.where(held, s_mm[b], x)
            part = null_space_part(jac, alloc.lengths_from_carriages(x).reshape(-1, 8) - l_start)
            norm = np.linalg.norm(part, axis=1)
            k = int(np.argmax(norm)) if len(norm) else 0
            if len(norm) and norm[k] > worst:
                worst, t_worst, rope = float(norm[k]), float(times_s[a + k]), int(np.argmax(np.abs(part[k]))) + 1
    return worst, t_worst, rope


__all__ = ["DECEL_FLOOR", "FOLLOW_FLOOR", "QuickStop", "STOP_MOMENTS", "StopDecel", "decel_counts", "follow_decels",
           "quick_stop_decels", "stale_decels", "stop_inconsistency", "stop_positions"]
