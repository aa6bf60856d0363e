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
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

DECEL_FLOOR = 0.1        # share of a carriage's acceleration limit its quick-stop deceleration keeps at least
STOP_MOMENTS = (0.25, 0.5, 0.75, 1.0)   # shares of the stop time at which the ropes are measured


@dataclass(frozen=True)
class QuickStop:
    """The carriages' quick-stop decelerations and what their stop does to the ropes over a path."""

    decel_mm_s2: dict[int, float]      # node → 0x6085 in mm/s²
    stop_s: float                      # time to stop from the peak speeds
    inconsistency_mm: float = 0.0      # max ‖P_N·δl‖₂ of the stop over the path (mm of rope)
    time_s: float = 0.0                # path time of that sample
    rope: int = 0

    def describe(self, cap_mm: float | None = None) -> str:
        """The summary's row."""
        d = list(self.decel_mm_s2.values())
        cap = f" (a rope tolerates {cap_mm:.3f} mm)" if cap_mm is not None else ""
        return (f"0x6085 {min(d):.0f}–{max(d):.0f} mm/s², every carriage stops in {self.stop_s * 1e3:.0f} ms from "
                f"its peak speed; the ropes {self.inconsistency_mm:.3f} mm from one pose at worst (rope {self.rope}, "
                f"t = {self.time_s:.2f} s){cap}")


def quick_stop_decels(cfg: Any, peak_mm_s: Mapping[int, float] | None = None) -> tuple[dict[int, float], float]:
    """({node: deceleration mm/s²}, stop time s): one stop time for every carriage from its peak speed
    (default: its speed limit), at least DECEL_FLOOR of its acceleration limit."""
    cl = cfg.carriage_list
    v = np.array([float(peak_mm_s[c.node]) if peak_mm_s is not None else c.max_speed_mm_s for c in cl])
    a = np.array([c.max_accel_mm_s2 for c in cl])
    stop = float(np.max(v / a)) if np.any(v > 0) else float(np.max(np.array([c.max_speed_mm_s for c in cl]) / a))
    d = np.maximum(v / stop, DECEL_FLOOR * a) if stop > 0 else a
    return {c.node: float(x) for c, x in zip(cl, d)}, stop


def decel_counts(cfg: Any, decel_mm_s2: Mapping[int, float]) -> dict[int, int]:
    """{node: 0x6085 in counts/s²}, rounded up (never a slower stop than computed)."""
    return {n: int(np.ceil(d * cfg.carriage(n).counts_per_mm)) for n, d in decel_mm_s2.items()}


def stop_positions(s_mm: NDArray[np.float64], v_mm_s: NDArray[np.float64], decel_mm_s2: NDArray[np.float64],
                   after_s: float) -> NDArray[np.float64]:
    """Carriage positions `after_s` into a quick stop from positions s and velocities v (N, 16) at
    decelerations d (16,): each ramps its own velocity to 0 and stays."""
    t = np.minimum(after_s, np.abs(v_mm_s) / decel_mm_s2)
    return s_mm + v_mm_s * t - 0.5 * np.sign(v_mm_s) * decel_mm_s2 * t * t


def stop_inconsistency(geom: Any, alloc: Any, poses: NDArray[np.float64], s_mm: NDArray[np.float64],
                       v_mm_s: NDArray[np.float64], times_s: NDArray[np.float64], decel_mm_s2: Mapping[int, float],
                       stop_s: float, block: int = 4096) -> tuple[float, float, int]:
    """(max ‖P_N·δl‖₂ mm, its path time, its rope) of a quick stop started at any SYNC sample of the
    path: the stopping carriages' rope lengths against those at the start, with what a pose at the
    start explains taken out (the platform moving on along its tangent), at STOP_MOMENTS of the stop."""
    from bridge.windows import null_space_part
    from kinematics.jacobian import length_jacobian

    d = np.array([decel_mm_s2[n] for n in alloc.nodes])
    worst, t_worst, rope = 0.0, 0.0, 0
    for a in range(0, len(times_s), block):
        b = slice(a, a + block)
        jac = length_jacobian(geom, poses[b]).reshape(-1, 8, 6)
        l_start = alloc.lengths_from_carriages(s_mm[b]).reshape(-1, 8)
        for share in STOP_MOMENTS:
            x = stop_positions(s_mm[b], v_mm_s[b], d, share * stop_s)
            part = null_space_part(jac, alloc.lengths_from_carriages(x).reshape(-1, 8) - l_start)
            norm = np.linalg.norm(part, axis=1)
            k = int(np.argmax(norm)) if len(norm) else 0
            if len(norm) and norm[k] > worst:
                worst, t_worst, rope = float(norm[k]), float(times_s[a + k]), int(np.argmax(np.abs(part[k]))) + 1
    return worst, t_worst, rope


__all__ = ["DECEL_FLOOR", "QuickStop", "STOP_MOMENTS", "decel_counts", "quick_stop_decels", "stop_inconsistency",
           "stop_positions"]
