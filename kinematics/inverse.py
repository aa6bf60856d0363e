"""Inverse kinematics: rope vectors L_i = p + R·a_i − A_i (paper eq. 3–4) and lengths l_i = ‖L_i‖ (eq. 5).

Batched over poses: (6,) → (8,) and (N,6) → (N,8).
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics._validate import as_poses
from kinematics.geometry import Geometry
from kinematics.rotation import rotation_matrix


def platform_points_world(geom: Geometry, poses: ArrayLike) -> NDArray[np.float64]:
    """Platform points in the fixed frame, p + R·a_i (paper eq. 2 plus the origin), (…,8,3)."""
    q, single = as_poses(poses)
    r = rotation_matrix(q[:, 3:])
    b = q[:, None, :3] + np.einsum("njk,ik->nij", r, geom.platform_points)
    out: NDArray[np.float64] = b[0] if single else b
    return out


def rope_vectors(geom: Geometry, poses: ArrayLike) -> NDArray[np.float64]:
    """L_i = p + R·a_i − A_i: from frame anchor A_i to platform point, mm, (…,8,3)."""
    return platform_points_world(geom, poses) - geom.frame_anchors


def inverse_kinematics(geom: Geometry, poses: ArrayLike) -> NDArray[np.float64]:
    """Rope lengths l_i = ‖p + R·a_i − A_i‖ (eq. 5) in mm: (6,) → (8,), (N,6) → (N,8)."""
    lengths: NDArray[np.float64] = np.linalg.norm(rope_vectors(geom, poses), axis=-1)
    return lengths


def unit_rope_vectors(geom: Geometry, poses: ArrayLike) -> NDArray[np.float64]:
    """û_i = L_i/‖L_i‖, from anchor toward platform point, (…,8,3)."""
    v = rope_vectors(geom, poses)
    unit: NDArray[np.float64] = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return unit
