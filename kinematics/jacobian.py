"""The 8×6 kinematic Jacobian dl/dq and the 6×8 structure matrix A (wrench = A·t).

dl_i/dq = [û_iᵀ, û_iᵀ·(∂R/∂α)a_i, û_iᵀ·(∂R/∂β)a_i, û_iᵀ·(∂R/∂γ)a_i] with û_i = L_i/‖L_i‖, w.r.t.
q = [x, y, z, α, β, γ] (Euler rates, not angular velocity). Structure matrix columns are
[u_i; (R·a_i) × u_i] with u_i = −û_i, the unit vector from the platform point toward its anchor.
Both are batched: (6,) → (8,6)/(6,8), (N,6) → (N,8,6)/(N,6,8).
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics._validate import as_poses
from kinematics.geometry import Geometry
from kinematics.rotation import rotation_derivatives, rotation_matrix


def length_jacobian(geom: Geometry, poses: ArrayLike) -> NDArray[np.float64]:
    """J = ∂l/∂q (8×6 per pose), analytic: rows [û_iᵀ, û_iᵀ·∂R/∂θ_k·a_i], mm/mm and mm/rad."""
    q, single = as_poses(poses)
    r = rotation_matrix(q[:, 3:])
    dr = rotation_derivatives(q[:, 3:])                                   # (N,3,3,3)
    v = q[:, None, :3] + np.einsum("njk,ik->nij", r, geom.platform_points) - geom.frame_anchors
    u = v / np.linalg.norm(v, axis=-1, keepdims=True)                     # (N,8,3)
    dba = np.einsum("nkjl,il->nikj", dr, geom.platform_points)            # (N,8,3 angles,3)
    jac = np.empty(q.shape[:1] + (8, 6))
    jac[..., :3] = u
    jac[..., 3:] = np.einsum("nij,nikj->nik", u, dba)
    return jac[0] if single else jac


def structure_matrix(geom: Geometry, poses: ArrayLike) -> NDArray[np.float64]:
    """A (6×8 per pose): column i = [u_i; (R·a_i) × u_i], u_i unit from platform point to anchor.

    Cable wrench on the platform (force N, moment N·mm about the platform origin p) is A·t.
    """
    q, single = as_poses(poses)
    r = rotation_matrix(q[:, 3:])
    ra = np.einsum("njk,ik->nij", r, geom.platform_points)                # (N,8,3)
    v = geom.frame_anchors - (q[:, None, :3] + ra)
    u = v / np.linalg.norm(v, axis=-1, keepdims=True)
    a = np.empty(q.shape[:1] + (6, 8))
    a[:, :3, :] = np.swapaxes(u, 1, 2)
    a[:, 3:, :] = np.swapaxes(np.cross(ra, u), 1, 2)
    return a[0] if single else a
