"""numba kernels of the forward kinematics: Gauss–Newton with a Levenberg–Marquardt fallback.

Residual f_i(q) = ‖p + R·a_i − A_i‖ − l_i (the corrected paper eq. 7), analytic Jacobian (as in
kinematics.jacobian), normal equations solved by a Jacobi-scaled 6×6 Cholesky. The step is
accepted while the cost Σf² does not grow; otherwise damping λ is raised (LM) until it does.
Convergence is judged by the size of an undamped step: ‖δp‖² + (ρ·‖δθ‖)² < xtol², ρ = 1000 mm.
forward.py wraps these with validation; forward_numpy.py is the plain reference implementation.
"""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from kinematics._jit import njit_cached
from kinematics._rotation_kernel import rotation_kernel

F64 = NDArray[np.float64]

ANGLE_SCALE_MM = 1000.0   # ρ: 1 rad counts like 1000 mm in the step-size test
LAMBDA_START = 1e-4       # first damping when a Gauss–Newton step fails to reduce the cost
LAMBDA_DROP = 1e-9        # damping below this returns to pure Gauss–Newton


@njit_cached
def residual_and_jacobian(anchors: F64, points: F64, q: F64, lengths: F64, f: F64,
                          jac: F64) -> float:  # pragma: no cover - compiled
    """Fill f (8,) = ‖L_i‖ − l_i and jac (8,6) = ∂‖L_i‖/∂q at pose q; return Σf² (inf if degenerate)."""
    ca = math.cos(q[3]); sa = math.sin(q[3])
    cb = math.cos(q[4]); sb = math.sin(q[4])
    cg = math.cos(q[5]); sg = math.sin(q[5])
    r = np.empty((3, 3))
    rotation_kernel(q, r)   # the one R = Rz·Ry·Rx of the kernels; the derivatives below need the sines too
    r00 = r[0, 0]; r01 = r[0, 1]; r02 = r[0, 2]
    r10 = r[1, 0]; r11 = r[1, 1]; r12 = r[1, 2]
    r20 = r[2, 0]; r21 = r[2, 1]; r22 = r[2, 2]
    cost = 0.0
    for i in range(8):
        ax = points[i, 0]; ay = points[i, 1]; az = points[i, 2]
        bx = r00 * ax + r01 * ay + r02 * az
        by = r10 * ax + r11 * ay + r12 * az
        bz = r20 * ax + r21 * ay + r22 * az
        vx = q[0] + bx - anchors[i, 0]
        vy = q[1] + by - anchors[i, 1]
        vz = q[2] + bz - anchors[i, 2]
        n = math.sqrt(vx * vx + vy * vy + vz * vz)
        if not n > 1e-9:
            return np.inf
        ux = vx / n; uy = vy / n; uz = vz / n
        fi = n - lengths[i]
        f[i] = fi
        cost += fi * fi
        jac[i, 0] = ux; jac[i, 1] = uy; jac[i, 2] = uz
        # dR/dα·a = Rz Ry dRx/dα a: columns 1,2 of R swap roles
        dax = r02 * ay - r01 * az
        day = r12 * ay - r11 * az
        daz = r22 * ay - r21 * az
        jac[i, 3] = ux * dax + uy * day + uz * daz
        # dR/dβ·a
        dbx = cg * (-sb * ax + cb * sa * ay + cb * ca * az)
        dby = sg * (-sb * ax + cb * sa * ay + cb * ca * az)
        dbz = -cb * ax - sb * sa * ay - sb * ca * az
        jac[i, 4] = ux * dbx + uy * dby + uz * dbz
        # dR/dγ·a = ẑ × (R a)
        jac[i, 5] = -ux * by + uy * bx
    return cost


@njit_cached
def solve_damped(jac: F64, f: F64, lam: float, delta: F64) -> bool:  # pragma: no cover - compiled
    """δ = −(JᵀJ + λ·diag(JᵀJ))⁻¹Jᵀf by Jacobi-scaled Cholesky; False if not positive definite."""
    h = np.empty((6, 6))
    g = np.empty(6)
    for a in range(6):
        s = 0.0
        for i in range(8):
            s += jac[i, a] * f[i]
        g[a] = s
        for b in range(a, 6):
            s = 0.0
            for i in range(8):
                s += jac[i, a] * jac[i, b]
            h[a, b] = s
            h[b, a] = s
    d = np.empty(6)
    for a in range(6):
        if not h[a, a] > 0.0:
            return False
        d[a] = 1.0 / math.sqrt(h[a, a])
    for a in range(6):
        for b in range(6):
            h[a, b] *= d[a] * d[b]
        h[a, a] += lam
        g[a] *= d[a]
    # Cholesky h = L Lᵀ in place (lower triangle)
    for j in range(6):
        s = h[j, j]
        for k in range(j):
            s -= h[j, k] * h[j, k]
        if not s > 1e-14:
            return False
        h[j, j] = math.sqrt(s)
        for i in range(j + 1, 6):
            s = h[i, j]
            for k in range(j):
                s -= h[i, k] * h[j, k]
            h[i, j] = s / h[j, j]
    y = np.empty(6)
    for i in range(6):
        s = -g[i]
        for k in range(i):
            s -= h[i, k] * y[k]
        y[i] = s / h[i, i]
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= h[k, i] * delta[k]
        delta[i] = s / h[i, i]
    for a in range(6):
        delta[a] *= d[a]
    return True


@njit_cached
def fk_solve(anchors: F64, points: F64, lengths: F64, q: F64, xtol: float,
             max_iter: int) -> tuple[float, int, bool]:  # pragma: no cover - compiled
    """Solve in place from the start pose q; return (Σf², iterations, step_converged)."""
    f = np.empty(8); jac = np.empty((8, 6))
    ft = np.empty(8); jact = np.empty((8, 6))
    qt = np.empty(6); delta = np.empty(6)
    cost = residual_and_jacobian(anchors, points, q, lengths, f, jac)
    if not math.isfinite(cost):
        return cost, 0, False
    lmax = 0.0
    for i in range(8):
        lmax = max(lmax, abs(lengths[i]))
    ulp = 2.220446049250313e-16 * max(lmax, 1.0)
    lam = 0.0
    it = 0
    while it < max_iter:
        it += 1
        if not solve_damped(jac, f, lam, delta):
            lam = LAMBDA_START if lam == 0.0 else lam * 10.0
            if lam > 1e12:
                return cost, it, False
            continue
        step2 = delta[0] ** 2 + delta[1] ** 2 + delta[2] ** 2
        step2 += ANGLE_SCALE_MM ** 2 * (delta[3] ** 2 + delta[4] ** 2 + delta[5] ** 2)
        small = step2 < xtol * xtol
        for a in range(6):
            qt[a] = q[a] + delta[a]
        cost_t = residual_and_jacobian(anchors, points, qt, lengths, ft, jact)
        noise = 16.0 * ulp * (math.sqrt(8.0 * cost) + ulp)   # rounding level of Σf²
        if cost_t <= cost + noise or (small and math.isfinite(cost_t)):
            for a in range(6):
                q[a] = qt[a]
            f, ft = ft, f
            jac, jact = jact, jac
            cost = cost_t
            if small and lam == 0.0:
                return cost, it, True
            lam = lam * 0.1
            if lam < LAMBDA_DROP:
                lam = 0.0
        else:
            if small and lam > 0.0 and step2 < 1e-6 * xtol * xtol:
                return cost, it, False  # damped to nothing: stalled, not converged
            lam = LAMBDA_START if lam == 0.0 else lam * 10.0
            if lam > 1e12:
                return cost, it, False
    return cost, it, False


@njit_cached
def wrap_angles(q: F64) -> None:  # pragma: no cover - compiled
    """Canonical Euler angles in place: |β| ≤ π/2 (R(α+π, π−β, γ+π) is the same R), α, γ in (−π, π]."""
    b = math.atan2(math.sin(q[4]), math.cos(q[4]))
    if abs(b) > 0.5 * math.pi:
        q[3] += math.pi
        q[4] = math.pi - b
        q[5] += math.pi
    for a in range(3, 6):
        if q[a] > math.pi or q[a] <= -math.pi:
            q[a] = math.atan2(math.sin(q[a]), math.cos(q[a]))


@njit_cached
def fk_batch_warm(anchors: F64, points: F64, lengths: F64, q0: F64, xtol: float, max_iter: int, out_q: F64,
                  out_cost: F64, out_it: NDArray[np.int64],
                  out_ok: NDArray[np.bool_]) -> None:  # pragma: no cover - compiled
    """Rows solved in order, each warm-started from the previous row's solution (q0 for row 0)."""
    q = q0.copy()
    start = q0.copy()
    for n in range(lengths.shape[0]):
        for a in range(6):
            q[a] = start[a]
        cost, it, ok = fk_solve(anchors, points, lengths[n], q, xtol, max_iter)
        wrap_angles(q)
        out_q[n] = q
        out_cost[n] = cost
        out_it[n] = it
        out_ok[n] = ok
        if ok and math.isfinite(cost):
            for a in range(6):
                start[a] = q[a]


@njit_cached
def fk_batch_cold(anchors: F64, points: F64, lengths: F64, seeds: F64, xtol: float, max_iter: int, cost_gate: float,
                  out_q: F64, out_cost: F64, out_it: NDArray[np.int64],
                  out_ok: NDArray[np.bool_]) -> None:  # pragma: no cover - compiled
    """Each row solved from seeds in turn until one converges with Σf² ≤ cost_gate; best kept."""
    q = np.empty(6)
    for n in range(lengths.shape[0]):
        best = np.inf
        total = 0
        out_ok[n] = False
        for k in range(seeds.shape[0]):
            for a in range(6):
                q[a] = seeds[k, a]
            cost, it, ok = fk_solve(anchors, points, lengths[n], q, xtol, max_iter)
            total += it
            if ok and cost <= cost_gate:
                wrap_angles(q)
                out_q[n] = q
                out_ok[n] = True
                best = cost
                break
            if k == 0 or cost < best:
                best = cost
                wrap_angles(q)
                out_q[n] = q
        out_cost[n] = best
        out_it[n] = total


@njit_cached
def fk_solve_one(anchors: F64, points: F64, lengths: F64, q0: F64, xtol: float, max_iter: int,
                 out_q: F64) -> tuple[float, int, bool, bool]:  # pragma: no cover - compiled
    """Checked single solve for the per-cycle path: returns (Σf², iterations, step_converged, bad_input).

    bad_input is True (and nothing solved) if a length is not finite and positive or q0 not finite.
    """
    for i in range(8):
        if not (math.isfinite(lengths[i]) and lengths[i] > 0.0):
            return np.inf, 0, False, True
    for a in range(6):
        if not math.isfinite(q0[a]):
            return np.inf, 0, False, True
        out_q[a] = q0[a]
    cost, it, ok = fk_solve(anchors, points, lengths, out_q, xtol, max_iter)
    wrap_angles(out_q)
    return cost, it, ok, False
