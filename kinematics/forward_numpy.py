"""Plain-numpy reference of the FK solver (same algorithm as kinematics._fk_kernel, no numba).

Slow but readable; the tests compare the numba kernel against it. Built on kinematics.inverse
and kinematics.jacobian, so it also cross-checks the kernel's inlined Jacobian.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from kinematics._fk_kernel import ANGLE_SCALE_MM, LAMBDA_DROP, LAMBDA_START
from kinematics._validate import as_lengths, as_poses
from kinematics.forward import MAX_ITER_WARM, RESIDUAL_TOL_MM, XTOL_MM, FKResult
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.jacobian import length_jacobian


def _damped_step(jac: np.ndarray, f: np.ndarray, lam: float) -> np.ndarray | None:
    """δ = −(JᵀJ + λ·diag(JᵀJ))⁻¹Jᵀf via the Jacobi-scaled normal equations; None if singular."""
    h = jac.T @ jac
    g = jac.T @ f
    if np.any(np.diag(h) <= 0):
        return None
    d = 1.0 / np.sqrt(np.diag(h))
    hs = h * np.outer(d, d) + lam * np.eye(6)
    try:
        c = np.linalg.cholesky(hs)
    except np.linalg.LinAlgError:
        return None
    y = np.linalg.solve(c.T, np.linalg.solve(c, -g * d))
    return y * d


def forward_kinematics_numpy(geom: Geometry, lengths: ArrayLike, q0: ArrayLike, *,
                             residual_tol_mm: float = RESIDUAL_TOL_MM, xtol: float = XTOL_MM,
                             max_iter: int = MAX_ITER_WARM) -> FKResult:
    """Reference Gauss–Newton/LM FK of one length vector (8,) from q0 (6,)."""
    l = as_lengths(lengths)[0][0]
    q = as_poses(q0, "q0")[0][0].copy()
    f = inverse_kinematics(geom, q) - l
    jac = length_jacobian(geom, q)
    cost = float(f @ f)
    ulp = np.finfo(float).eps * max(float(np.abs(l).max()), 1.0)
    lam, it, ok = 0.0, 0, False
    while it < max_iter:
        it += 1
        delta = _damped_step(jac, f, lam)
        if delta is None:
            lam = LAMBDA_START if lam == 0.0 else lam * 10.0
            continue
        step2 = float(delta[:3] @ delta[:3] + ANGLE_SCALE_MM ** 2 * (delta[3:] @ delta[3:]))
        small = step2 < xtol ** 2
        qt = q + delta
        ft = inverse_kinematics(geom, qt) - l
        cost_t = float(ft @ ft)
        noise = 16.0 * ulp * (np.sqrt(8.0 * cost) + ulp)     # rounding level of Σf²
        if cost_t <= cost + noise or (small and np.isfinite(cost_t)):
            q, f, cost = qt, ft, cost_t
            jac = length_jacobian(geom, q)
            if small and lam == 0.0:
                ok = True
                break
            lam = 0.0 if lam * 0.1 < LAMBDA_DROP else lam * 0.1
        else:
            if small and lam > 0.0 and step2 < 1e-6 * xtol ** 2:
                break
            lam = LAMBDA_START if lam == 0.0 else lam * 10.0
            if lam > 1e12:
                break
    b = np.arctan2(np.sin(q[4]), np.cos(q[4]))
    if abs(b) > np.pi / 2:                      # same R, canonical branch |β| ≤ π/2
        q[3], q[4], q[5] = q[3] + np.pi, np.pi - b, q[5] + np.pi
    q[3:] = np.arctan2(np.sin(q[3:]), np.cos(q[3:]))
    res = float(np.sqrt(cost / 8.0))
    return FKResult(q, res, it, bool(ok and res <= residual_tol_mm))
