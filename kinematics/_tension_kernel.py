"""numba kernels for the per-cycle tension check: structure matrix, wrench vertices, max-margin tensions.

With 8 ropes and 6 DOF the solutions of A·t = −w are t = t_p + N·λ, λ ∈ R² (N: null space of A).
The largest margin s with t_min + s ≤ t ≤ t_max − s is a 3-variable LP in (λ₁, λ₂, s) with 16
constraints, solved exactly here by enumerating its vertices (every triple of active constraints).
"""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from kinematics._jit import njit_cached
from kinematics._rotation_kernel import rotation_kernel

F64 = NDArray[np.float64]


@njit_cached
def structure_and_wrenches(anchors: F64, points: F64, q: F64, forces: F64, apoints: F64, a_out: F64,
                           w_out: F64) -> None:  # pragma: no cover - compiled
    """A (6,8) at pose q and the vertex wrenches w_k = Σ_m [F_km; (R·c_km) × F_km] (V,6)."""
    r = np.empty((3, 3))
    rotation_kernel(q, r)
    for i in range(8):
        b = np.empty(3)
        for j in range(3):
            b[j] = r[j, 0] * points[i, 0] + r[j, 1] * points[i, 1] + r[j, 2] * points[i, 2]
        ux = anchors[i, 0] - q[0] - b[0]
        uy = anchors[i, 1] - q[1] - b[1]
        uz = anchors[i, 2] - q[2] - b[2]
        n = math.sqrt(ux * ux + uy * uy + uz * uz)
        ux /= n; uy /= n; uz /= n
        a_out[0, i] = ux; a_out[1, i] = uy; a_out[2, i] = uz
        a_out[3, i] = b[1] * uz - b[2] * uy
        a_out[4, i] = b[2] * ux - b[0] * uz
        a_out[5, i] = b[0] * uy - b[1] * ux
    for k in range(forces.shape[0]):
        for j in range(6):
            w_out[k, j] = 0.0
        for m in range(forces.shape[1]):
            c = np.empty(3)
            for j in range(3):
                c[j] = r[j, 0] * apoints[k, m, 0] + r[j, 1] * apoints[k, m, 1] + r[j, 2] * apoints[k, m, 2]
            fx = forces[k, m, 0]; fy = forces[k, m, 1]; fz = forces[k, m, 2]
            w_out[k, 0] += fx; w_out[k, 1] += fy; w_out[k, 2] += fz
            w_out[k, 3] += c[1] * fz - c[2] * fy
            w_out[k, 4] += c[2] * fx - c[0] * fz
            w_out[k, 5] += c[0] * fy - c[1] * fx


@njit_cached
def max_margin_null_space(tp: F64, nb: F64, tmin: float, tmax: float,
                          t_out: F64) -> float:  # pragma: no cover - compiled
    """max s s.t. t_min + s ≤ tp + nb·λ ≤ t_max − s (nb: (8,2)); fills t_out, returns s (−inf if none)."""
    # constraint rows g·(λ1, λ2, s) ≤ h
    g = np.empty((16, 3)); h = np.empty(16)
    for i in range(8):
        g[i, 0] = -nb[i, 0]; g[i, 1] = -nb[i, 1]; g[i, 2] = 1.0; h[i] = tp[i] - tmin
        g[8 + i, 0] = nb[i, 0]; g[8 + i, 1] = nb[i, 1]; g[8 + i, 2] = 1.0; h[8 + i] = tmax - tp[i]
    scale = max(abs(tmax), abs(tmin), 1.0)
    tol = 1e-9 * scale
    best = -np.inf
    bl1 = 0.0; bl2 = 0.0
    for a in range(16):
        for b in range(a + 1, 16):
            for c in range(b + 1, 16):
                # Cramer's rule on the 3×3 system of rows a, b, c
                m00 = g[a, 0]; m01 = g[a, 1]; m02 = g[a, 2]
                m10 = g[b, 0]; m11 = g[b, 1]; m12 = g[b, 2]
                m20 = g[c, 0]; m21 = g[c, 1]; m22 = g[c, 2]
                c0 = m11 * m22 - m12 * m21
                c1 = m12 * m20 - m10 * m22
                c2 = m10 * m21 - m11 * m20
                det = m00 * c0 + m01 * c1 + m02 * c2
                if abs(det) < 1e-12:
                    continue
                ha = h[a]; hb = h[b]; hc = h[c]
                s = (m00 * (m11 * hc - hb * m21) - m01 * (m10 * hc - hb * m20) + ha * c2) / det
                if s <= best:
                    continue
                l1 = (ha * c0 - m01 * (hb * m22 - m12 * hc) + m02 * (hb * m21 - m11 * hc)) / det
                l2 = (m00 * (hb * m22 - m12 * hc) - ha * (m10 * m22 - m12 * m20) + m02 * (m10 * hc - hb * m20)) / det
                ok = True
                for j in range(16):
                    if g[j, 0] * l1 + g[j, 1] * l2 + s > h[j] + tol:
                        ok = False
                        break
                if ok:
                    best = s; bl1 = l1; bl2 = l2
    for i in range(8):
        t_out[i] = tp[i] + nb[i, 0] * bl1 + nb[i, 1] * bl2
    return best


@njit_cached
def margin_for_vertices(a: F64, w: F64, tmin: float, tmax: float, t_out: F64) -> float:  # pragma: no cover - compiled
    """Smallest max-margin over wrench vertices w (V,6) at structure matrix a (6,8); t_out (V,8)."""
    u, sv, vt = np.linalg.svd(a)          # a = u·diag(sv)·vt[:6]
    if sv[5] < 1e-9 * sv[0]:
        for k in range(w.shape[0]):
            for i in range(8):
                t_out[k, i] = np.nan
        return -np.inf
    nb = np.empty((8, 2))
    for i in range(8):
        nb[i, 0] = vt[6, i]; nb[i, 1] = vt[7, i]
    worst = np.inf
    tp = np.empty(8); tk = np.empty(8)
    for k in range(w.shape[0]):
        # tp = pinv(a)·(−w_k) = vt[:6]ᵀ·diag(1/sv)·uᵀ·(−w_k)
        y = np.empty(6)
        for j in range(6):
            s = 0.0
            for r in range(6):
                s -= u[r, j] * w[k, r]
            y[j] = s / sv[j]
        for i in range(8):
            s = 0.0
            for j in range(6):
                s += vt[j, i] * y[j]
            tp[i] = s
        m = max_margin_null_space(tp, nb, tmin, tmax, tk)
        for i in range(8):
            t_out[k, i] = tk[i]
        if m < worst:
            worst = m
    return worst


@njit_cached
def margin_at_pose(anchors: F64, points: F64, q: F64, forces: F64, apoints: F64, tmin: float, tmax: float,
                   t_out: F64) -> float:  # pragma: no cover - compiled
    """Per-cycle check: min over vertices of the max tension margin (N) at pose q; fills t_out (V,8)."""
    a = np.empty((6, 8)); w = np.empty((forces.shape[0], 6))
    structure_and_wrenches(anchors, points, q, forces, apoints, a, w)
    return margin_for_vertices(a, w, tmin, tmax, t_out)


@njit_cached
def margins_batch(anchors: F64, points: F64, qs: F64, forces: F64, apoints: F64, tmin: float, tmax: float,
                  out: F64) -> None:  # pragma: no cover - compiled
    """margin_at_pose for each row of qs (N,6) into out (N,)."""
    t = np.empty((forces.shape[0], 8))
    for n in range(qs.shape[0]):
        out[n] = margin_at_pose(anchors, points, qs[n], forces, apoints, tmin, tmax, t)
