"""The 3D scene per cycle, vectorised over many cycles: rotations, rope strips, rope colours.

R = Rz(γ)·Ry(β)·Rx(α) is the kinematics layer's (`kinematics.rotation`, numpy only), so the scene and
the robot share one pose convention.
"""
from __future__ import annotations

import numpy as np

from kinematics.rotation import rotation_matrix


def rotation_matrices(angles: np.ndarray) -> np.ndarray:
    """R = Rz(γ)·Ry(β)·Rx(α) for rows of [α, β, γ] (n, 3) → (n, 3, 3), the project's pose convention."""
    return rotation_matrix(angles)


def quaternions_xyzw(angles: np.ndarray) -> np.ndarray:
    """Unit quaternions [x, y, z, w] of R = Rz(γ)·Ry(β)·Rx(α) for rows of [α, β, γ] (n, 3) → (n, 4)."""
    h = 0.5 * angles
    cr, sr = np.cos(h[:, 0]), np.sin(h[:, 0])
    cp, sp = np.cos(h[:, 1]), np.sin(h[:, 1])
    cy, sy = np.cos(h[:, 2]), np.sin(h[:, 2])
    q = np.empty((angles.shape[0], 4))
    q[:, 0] = sr * cp * cy - cr * sp * sy
    q[:, 1] = cr * sp * cy + sr * cp * sy
    q[:, 2] = cr * cp * sy - sr * sp * cy
    q[:, 3] = cr * cp * cy + sr * sp * sy
    return q


def rope_strips(poses: np.ndarray, anchors: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Rope segments anchor A_i → platform point p + R·a_i, shape (n, n_ropes, 2, 3), mm."""
    rot = rotation_matrices(poses[:, 3:6])
    ends = np.einsum("nij,rj->nri", rot, points) + poses[:, None, 0:3]
    strips = np.empty((poses.shape[0], anchors.shape[0], 2, 3))
    strips[:, :, 0, :] = anchors[None, :, :]
    strips[:, :, 1, :] = ends
    return strips


def _ramp(u: np.ndarray, low: tuple[int, int, int], mid: tuple[int, int, int],
          high: tuple[int, int, int]) -> np.ndarray:
    """Piecewise-linear colour ramp low → mid → high for u in [0, 1] → (…, 4) uint8 RGBA."""
    u = np.clip(np.nan_to_num(u, nan=0.0), 0.0, 1.0)[..., None]
    lo, mi, hi = (np.asarray(c, dtype=float) for c in (low, mid, high))
    first = lo + (mi - lo) * (u / 0.5)
    second = mi + (hi - mi) * ((u - 0.5) / 0.5)
    rgb = np.where(u < 0.5, first, second)
    out = np.empty(u.shape[:-1] + (4,), dtype=np.uint8)
    out[..., :3] = np.round(rgb).astype(np.uint8)
    out[..., 3] = 255
    return out


def tension_colours(tensions: np.ndarray, min_n: float, max_n: float) -> np.ndarray:
    """Blue at min tension, green mid-range, red at max: (…) N → (…, 4) RGBA."""
    span = max(max_n - min_n, 1e-9)
    return _ramp((tensions - min_n) / span, (40, 90, 255), (40, 200, 80), (255, 40, 40))


def error_colours(errors_mm: np.ndarray, full_scale_mm: float) -> np.ndarray:
    """Green at zero length error, yellow at half scale, red at ≥ full scale: (…) mm → RGBA."""
    return _ramp(np.abs(errors_mm) / max(full_scale_mm, 1e-12), (40, 200, 80), (240, 220, 40), (255, 40, 40))


def decimate(time_s: np.ndarray, hz: float, last_bucket: int | None) -> tuple[np.ndarray, int | None]:
    """Row indices to draw at most `hz` scenes per second of `time_s`, and the last bucket drawn.

    A row is kept when its time falls in a new 1/hz bucket; `last_bucket` carries state across
    batches so live batching and one-shot replay pick the same rows.
    """
    if time_s.size == 0:
        return np.empty(0, dtype=np.intp), last_bucket
    if hz <= 0:
        return np.arange(time_s.size), last_bucket
    buckets = np.floor(time_s * hz + 1e-9).astype(np.int64)
    prev = np.empty_like(buckets)
    prev[0] = buckets[0] - 1 if last_bucket is None else last_bucket
    prev[1:] = buckets[:-1]
    keep = np.flatnonzero(buckets != prev)
    new_last = int(buckets[keep[-1]]) if keep.size else last_bucket
    return keep, new_last
