"""The trajectories `cdpr run` and `cdpr demo` drive: the demo stride (scaled to 80–95 % of the carriage
speed limit), the paper's Table 1 poses, timed waypoints from a CSV file, and the chain of the start-up
ramp and the path (the path clock samples it)."""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from bridge.allocation import Allocator
from bridge.config import Config
from bridge.errors import UserError, num, text as echo
from bridge.preflight import MAX_PATH_SAMPLES, max_path_s, path_limit_text
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.trajectory import PosePath, SkatingStride, smoothstep5

#: the paper's Table 1 poses [x, y, z (mm), α, β, γ (rad)]
TABLE1_POSES = np.array([[142, 231, 1275, 0.120, 0.160, 0.210], [279, -361, 1342, 0.181, 0.239, 0.171],
                         [-299, 182, 1538, 0.117, 0.144, 0.253], [152, 203, 1603, 0.214, 0.233, 0.190],
                         [141, -179, 1751, 0.142, 0.214, 0.167]], dtype=float)
CSV_HEADER = ("t", "x", "y", "z", "alpha", "beta", "gamma")
STRIDE_SPEED_FRACTION = (0.80, 0.95)
POSES_DWELL_S = 1.0       # `--trajectory poses` defaults: dwell at each Table 1 pose,
POSES_SPEED_MM_S = 200.0  # peak pose speed of a leg
POSES_RATE_RAD_S = 0.3    # and peak rate of a leg
POSES_MAX_DURATION_S = 3600.0  # the pre-flight samples the whole path at the SYNC period


class TimedPath:
    """Rest-to-rest quintic legs between timed waypoints (from a CSV), C2; holds the first pose before t0."""

    def __init__(self, times: np.ndarray, poses: np.ndarray) -> None:
        self.times = np.asarray(times, dtype=float)
        self.poses = np.asarray(poses, dtype=float)
        self.duration = float(self.times[-1])

    def _state(self, t: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tt = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        if len(self.times) == 1:
            z = np.zeros(len(tt), dtype=np.intp)
            return z, np.zeros(len(tt)), np.zeros(len(tt))
        k = np.clip(np.searchsorted(self.times, tt, side="right") - 1, 0, len(self.times) - 2)
        h = self.times[k + 1] - self.times[k]
        u = np.where(tt < self.times[0], 0.0, (tt - self.times[k]) / h)
        s, ds = smoothstep5(u)
        return k, s, np.where((u > 0) & (u < 1), ds / h, 0.0)

    def sample(self, t: Any) -> np.ndarray:
        """Poses (N, 6) at times t."""
        k, s, _ = self._state(t)
        if len(self.times) == 1:
            return np.repeat(self.poses, len(k), axis=0)
        return self.poses[k] + s[:, None] * (self.poses[k + 1] - self.poses[k])

    def sample_velocity(self, t: Any) -> np.ndarray:
        """Pose rates (N, 6) at times t."""
        k, _, ds = self._state(t)
        if len(self.times) == 1:
            return np.zeros((len(k), 6))
        return ds[:, None] * (self.poses[k + 1] - self.poses[k])


class ChainedPath:
    """A start-up ramp followed by the main trajectory, one path time (both C2 and ending at rest)."""

    def __init__(self, first: Any, second: Any) -> None:
        self.first = first
        self.second = second
        self.split_s = float(first.duration)
        self.duration = self.split_s + float(second.duration)

    def _parts(self, t: Any) -> tuple[np.ndarray, np.ndarray]:
        tt = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        return tt, tt < self.split_s

    def _piecewise(self, t: Any, what: str) -> np.ndarray:
        """`first.<what>` before the split, `second.<what>` (its own time from 0) after it, (N, 6)."""
        tt, a = self._parts(t)
        out = np.empty((len(tt), 6))
        if a.any():
            out[a] = getattr(self.first, what)(tt[a])
        if (~a).any():
            out[~a] = getattr(self.second, what)(tt[~a] - self.split_s)
        return out

    def sample(self, t: Any) -> np.ndarray:
        """Poses (N, 6)."""
        return self._piecewise(t, "sample")

    def sample_velocity(self, t: Any) -> np.ndarray:
        """Pose rates (N, 6)."""
        return self._piecewise(t, "sample_velocity")


def carriage_speed_fraction(cfg: Config, traj: Any, period_s: float) -> float:
    """Peak |Δs|/T over the nodes' limits for `traj` sampled at the SYNC period (IK + allocation)."""
    geom = Geometry.from_dict(cfg.geometry)
    alloc = Allocator.from_config(cfg)
    t = np.arange(0.0, traj.duration + 0.5 * period_s, period_s)
    s = alloc.allocate(inverse_kinematics(geom, traj.sample(t)))
    v = np.abs(np.diff(s, axis=0)).max(axis=0) / period_s
    return float(np.max(v / cfg.per_carriage.max_speed_mm_s))


def demo_stride(cfg: Config, duration_s: float = 20.0, period_s: float = 0.01,
                target_fraction: float = 0.88) -> SkatingStride:
    """A skating stride of about `duration_s` whose peak carriage speed is ≈ target_fraction of the limit."""
    if not (math.isfinite(duration_s) and duration_s >= 3.0):
        raise UserError(f"--duration {duration_s:g}: a stride needs at least 3 s (one stride plus ramps)", 2)
    if duration_s > max_path_s(period_s):
        raise UserError(f"--duration {duration_s:g}: a stride that long is past the longest path: "
                        f"{path_limit_text(period_s)}", 2)
    period = 2.0
    strides = max(1, int(round(duration_s / period)) - 2)
    period = duration_s / (strides + 2)
    scale = 1.0
    for _ in range(4):
        traj = SkatingStride(amplitude_mm=250.0 * scale, period_s=period, height_mm=50.0 * scale,
                             tilt_rad=0.15 * scale, strides=strides)
        f = carriage_speed_fraction(cfg, traj, period_s)
        if abs(f - target_fraction) < 0.01:
            break
        scale *= target_fraction / f
        scale = min(scale, 1.4)  # y amplitude 350 mm: stays inside the ±400 mm workspace
    return traj


def load_csv_path(path: str | Path, max_t_s: float | None = None) -> TimedPath:
    """A TimedPath from a CSV with header t,x,y,z,alpha,beta,gamma (a UTF-8 byte-order mark before it is
    fine); errors name file, row and column. `max_t_s`: the latest time a row may have (the longest path
    the pre-flight holds)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise UserError(f"{p}: trajectory file not found", 2) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{p}: cannot read trajectory file: {exc}", 2) from None
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        raise UserError(f"{p}: empty trajectory file (expected header {','.join(CSV_HEADER)})", 2)
    header = tuple(h.strip() for h in rows[0])
    if header != CSV_HEADER:
        raise UserError(f"{p}: row 1: header must be {','.join(CSV_HEADER)}, got {echo(','.join(header), 80)}", 2)
    data: list[list[float]] = []
    for r, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 7:
            raise UserError(f"{p}: row {r}: expected 7 values, got {len(row)}", 2)
        vals = []
        for c, cell in enumerate(row):
            try:
                v = float(cell)
            except ValueError:
                raise UserError(f"{p}: row {r}, column {CSV_HEADER[c]}: {echo(cell.strip())} is not a number",
                                2) from None
            if not math.isfinite(v):
                raise UserError(f"{p}: row {r}, column {CSV_HEADER[c]}: {echo(cell.strip())} is not finite", 2)
            vals.append(v)
        if data and vals[0] <= data[-1][0]:
            raise UserError(f"{p}: row {r}, column t: {num(vals[0])} s is not after the previous row's "
                            f"{num(data[-1][0])} s", 2)
        if not data and vals[0] < 0:
            raise UserError(f"{p}: row {r}, column t: {num(vals[0])} s is negative", 2)
        if max_t_s is not None and vals[0] > max_t_s:
            raise UserError(f"{p}: row {r}, column t: {num(vals[0])} s is past the longest path, {num(max_t_s)} s "
                            f"(the pre-flight holds the whole path in memory, at most {MAX_PATH_SAMPLES:,} SYNC "
                            "samples)", 2)
        data.append(vals)
    if not data:
        raise UserError(f"{p}: no poses after the header", 2)
    a = np.array(data)
    return TimedPath(a[:, 0], a[:, 1:])


def build_trajectory(kind: str, cfg: Config, duration_s: float | None, period_s: float, *,
                     dwell_s: float | None = None, speed_mm_s: float | None = None,
                     rate_rad_s: float | None = None) -> tuple[Any, str]:
    """`stride` | `poses` | FILE.csv → (trajectory, description).

    `dwell_s`, `speed_mm_s`, `rate_rad_s` (None = POSES_DWELL_S, POSES_SPEED_MM_S, POSES_RATE_RAD_S) time
    the Table 1 poses: the dwell at each pose and the peak pose speed and rate of each leg (the legs are
    sized to them, at least 0.5 s). A stride and a CSV carry their own timing: given there, refused."""
    given = [f"--{name}" for name, v in (("dwell", dwell_s), ("speed", speed_mm_s), ("rate", rate_rad_s))
             if v is not None]
    if given and kind != "poses":
        raise UserError(f"{' '.join(given)}: only for --trajectory poses (a stride or a CSV file sets its own "
                        f"timing), got --trajectory {kind}", 2)
    if kind == "stride":
        traj = demo_stride(cfg, 20.0 if duration_s is None else duration_s, period_s)
        return traj, (f"skating stride: {traj.strides} strides of {traj.period_s:.2f} s, amplitude "
                      f"{traj.amplitude_mm:.0f} mm")
    if kind == "poses":
        dwell = POSES_DWELL_S if dwell_s is None else _pose_option("--dwell", dwell_s, "s", zero_ok=True)
        speed = POSES_SPEED_MM_S if speed_mm_s is None else _pose_option("--speed", speed_mm_s, "mm/s")
        rate = POSES_RATE_RAD_S if rate_rad_s is None else _pose_option("--rate", rate_rad_s, "rad/s")
        with np.errstate(all="ignore"):   # a tiny --speed: an overflow is a refusal below, not a warning
            poses = PosePath(TABLE1_POSES, dwell_s=dwell, max_speed_mm_s=speed, max_rate_rad_s=rate)
        if not poses.duration <= POSES_MAX_DURATION_S:
            raise UserError(f"--dwell {dwell:g} --speed {speed:g} --rate {rate:g}: the poses would take "
                            f"{poses.duration:.3g} s, more than {POSES_MAX_DURATION_S:g} s", 2)
        return poses, (f"the paper's Table 1 poses, {dwell:g} s dwell each, legs at ≤ {speed:g} mm/s and "
                       f"≤ {rate:g} rad/s ({poses.duration:.1f} s)")
    if kind.lower().endswith(".csv"):
        return load_csv_path(kind, max_path_s(period_s)), f"poses from {kind}"
    raise UserError(f"--trajectory {echo(kind)}: expected stride, poses or a FILE.csv", 2)


def _pose_option(name: str, value: float, unit: str, zero_ok: bool = False) -> float:
    """A finite number > 0 (≥ 0 with zero_ok), else the one-line UserError naming the option."""
    v = float(value)
    if not (math.isfinite(v) and (v >= 0 if zero_ok else v > 0)):
        want = "≥ 0" if zero_ok else "> 0"
        raise UserError(f"{name} {value:g}: expected a finite number {want} ({unit})", 2)
    return v


def pose_speed_peaks(traj: Any, period_s: float) -> tuple[float, float]:
    """Peak translational (mm/s) and angular (rad/s) speed of a trajectory at the SYNC samples."""
    t = np.arange(0.0, traj.duration + 0.5 * period_s, period_s)
    v = traj.sample_velocity(t)
    return float(np.max(np.linalg.norm(v[:, :3], axis=1))), float(np.max(np.linalg.norm(v[:, 3:], axis=1)))
