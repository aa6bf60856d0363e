"""C2-continuous pose trajectories sampled at any rate: a skating stride and a path through poses.

Both expose `duration` (s), `sample(t) -> (N,6)` poses and `sample_velocity(t) -> (N,6)`; t is
clamped to [0, duration]. Continuity of position, velocity and acceleration comes from the
quintic smoothstep s(u) = 10u³ − 15u⁴ + 6u⁵ (s' = s'' = 0 at both ends) and smooth sinusoids.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics._validate import as_poses


def smoothstep5(u: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Quintic smoothstep s(u) = 10u³ − 15u⁴ + 6u⁵ on u ∈ [0,1] (clamped) and its derivative ds/du."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u * u), 30 * u * u * (1 - u) ** 2


def _times(t: ArrayLike, duration: float) -> NDArray[np.float64]:
    """Sample times as a finite 1-D array clamped to [0, duration]."""
    tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
    if tt.ndim != 1 or not np.all(np.isfinite(tt)):
        raise ValueError("t: expected finite times in s (a number or a 1-D array)")
    return np.clip(tt, 0.0, duration)


class SkatingStride:
    """Lateral skating strides about a centre pose: push-off (fast outward in y), glide, recovery.

    y(φ) = A·(sin φ + ¼ sin 2φ)/k is asymmetric (quick push, slow return); z dips by height_mm·(1 − cos φ)/2
    during the push; the platform rolls (α) by tilt_rad with the push and yaws (γ) slightly. The whole
    motion is multiplied by a smoothstep envelope over the first and last period: starts and ends at rest.
    """

    def __init__(self, centre: ArrayLike = (0.0, 0.0, 1500.0, 0.0, 0.0, 0.0), *, amplitude_mm: float = 250.0,
                 period_s: float = 2.0, height_mm: float = 50.0, tilt_rad: float = 0.15, strides: int = 3) -> None:
        c = as_poses(centre, "centre")[0][0]
        for name, v in (("amplitude_mm", amplitude_mm), ("period_s", period_s), ("height_mm", height_mm),
                        ("tilt_rad", tilt_rad)):
            if not math.isfinite(v):
                raise ValueError(f"{name}: expected a finite number, got {v}")
        if period_s <= 0:
            raise ValueError(f"period_s: expected > 0, got {period_s}")
        if int(strides) < 1:
            raise ValueError(f"strides: expected >= 1, got {strides}")
        self.centre = c
        self.amplitude_mm, self.period_s = float(amplitude_mm), float(period_s)
        self.height_mm, self.tilt_rad = float(height_mm), float(tilt_rad)
        self.strides = int(strides)
        self.duration = (self.strides + 2) * self.period_s      # one ramp-in and one ramp-out period

    _PEAK_PHASE = math.acos((math.sqrt(3.0) - 1.0) / 2.0)            # where d/dφ (sin φ + ¼ sin 2φ) = 0
    _NORM = 1.0 / (math.sin(_PEAK_PHASE) + 0.25 * math.sin(2 * _PEAK_PHASE))   # so that |y| peaks at amplitude

    def _shape(self, phi: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Offsets (N,6) from the centre at phase φ, and their φ-derivatives."""
        s1, c1, s2, c2 = np.sin(phi), np.cos(phi), np.sin(2 * phi), np.cos(2 * phi)
        off = np.zeros(phi.shape + (6,))
        d = np.zeros_like(off)
        off[:, 1] = self.amplitude_mm * self._NORM * (s1 + 0.25 * s2)
        d[:, 1] = self.amplitude_mm * self._NORM * (c1 + 0.5 * c2)
        off[:, 2] = -0.5 * self.height_mm * (1 - c2)
        d[:, 2] = -self.height_mm * s2
        off[:, 3] = self.tilt_rad * s1
        d[:, 3] = self.tilt_rad * c1
        off[:, 5] = 0.3 * self.tilt_rad * s2
        d[:, 5] = 0.6 * self.tilt_rad * c2
        off[:, 0] = 0.2 * self.amplitude_mm * (1 - c1) * 0.5
        d[:, 0] = 0.1 * self.amplitude_mm * s1
        return off, d

    def _envelope(self, t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Ramp-in over the first period, ramp-out over the last: value and time derivative."""
        up, dup = smoothstep5(t / self.period_s)
        down, ddown = smoothstep5((self.duration - t) / self.period_s)
        return up * down, (dup * down - up * ddown) / self.period_s

    def sample(self, t: ArrayLike) -> NDArray[np.float64]:
        """Poses (N,6) at times t (s)."""
        tt = _times(t, self.duration)
        off, _ = self._shape(2 * math.pi * tt / self.period_s)
        env, _ = self._envelope(tt)
        poses: NDArray[np.float64] = self.centre + env[:, None] * off
        return poses

    def sample_velocity(self, t: ArrayLike) -> NDArray[np.float64]:
        """Pose rates (N,6) (mm/s, rad/s) at times t (s)."""
        tt = _times(t, self.duration)
        w = 2 * math.pi / self.period_s
        off, d = self._shape(w * tt)
        env, denv = self._envelope(tt)
        return denv[:, None] * off + env[:, None] * d * w


class PosePath:
    """A smooth path through given poses (e.g. the paper's Table 1) with a dwell at each.

    Each leg is a quintic smoothstep in time (rest to rest), sized so that the peak speed stays
    below max_speed_mm_s and max_rate_rad_s (peak of s' is 1.875·Δ/T); at least min_leg_s long.
    """

    def __init__(self, poses: ArrayLike, *, dwell_s: float | Sequence[float] = 1.0, max_speed_mm_s: float = 200.0,
                 max_rate_rad_s: float = 0.2, min_leg_s: float = 0.5) -> None:
        p, _ = as_poses(poses, "poses")
        if len(p) < 1:
            raise ValueError("poses: expected at least one pose")
        dw = (np.broadcast_to(np.asarray(dwell_s, dtype=float), (len(p),)).copy() if np.ndim(dwell_s) == 0
              else np.asarray(dwell_s, dtype=float))
        if dw.shape != (len(p),) or not np.all(np.isfinite(dw)) or np.any(dw < 0):
            raise ValueError(f"dwell_s: expected one number >= 0 or one per pose ({len(p)}), got {dwell_s!r}")
        for name, v in (("max_speed_mm_s", max_speed_mm_s), ("max_rate_rad_s", max_rate_rad_s),
                        ("min_leg_s", min_leg_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number, got {v}")
        self.poses = p
        legs = []
        for k in range(len(p) - 1):
            dp = np.linalg.norm(p[k + 1, :3] - p[k, :3])
            da = np.abs(p[k + 1, 3:] - p[k, 3:]).max()
            legs.append(max(min_leg_s, 1.875 * dp / max_speed_mm_s, 1.875 * da / max_rate_rad_s))
        # timeline: dwell at pose 0, leg 0, dwell at pose 1, ...
        starts, t = [], 0.0
        for k in range(len(p)):
            t += dw[k]
            if k < len(p) - 1:
                starts.append(t)
                t += legs[k]
        self.leg_start_s = np.array(starts)
        self.leg_s = np.array(legs)
        self.duration = float(t)

    def _leg_state(self, t: NDArray[np.float64]) -> tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.float64]]:
        """Leg index and smoothstep value/derivative (per s) for each time."""
        if len(self.leg_s) == 0:
            return np.zeros(len(t), dtype=np.intp), np.zeros(len(t)), np.zeros(len(t))
        k = np.clip(np.searchsorted(self.leg_start_s, t, side="right") - 1, 0, len(self.leg_s) - 1)
        u = (t - self.leg_start_s[k]) / self.leg_s[k]
        s, ds = smoothstep5(u)
        ds = np.where((u > 0) & (u < 1), ds, 0.0) / self.leg_s[k]
        before = t < self.leg_start_s[0]
        return k, np.where(before, 0.0, s), np.where(before, 0.0, ds)

    def sample(self, t: ArrayLike) -> NDArray[np.float64]:
        """Poses (N,6) at times t (s)."""
        tt = _times(t, self.duration)
        k, s, _ = self._leg_state(tt)
        if len(self.leg_s) == 0:
            return np.repeat(self.poses, len(tt), axis=0)
        return self.poses[k] + s[:, None] * (self.poses[k + 1] - self.poses[k])

    def sample_velocity(self, t: ArrayLike) -> NDArray[np.float64]:
        """Pose rates (N,6) at times t (s)."""
        tt = _times(t, self.duration)
        k, _, ds = self._leg_state(tt)
        if len(self.leg_s) == 0:
            return np.zeros((len(tt), 6))
        return ds[:, None] * (self.poses[k + 1] - self.poses[k])
