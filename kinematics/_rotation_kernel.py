"""The numba kernels' one rotation: R = Rz(γ)·Ry(β)·Rx(α) of a pose (the numpy form is
kinematics.rotation.rotation_matrix; tests/test_kin_core.py checks they agree)."""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from kinematics._jit import njit_cached

F64 = NDArray[np.float64]


@njit_cached
def rotation_kernel(q: F64, r: F64) -> None:  # pragma: no cover - compiled
    """Fill r (3,3) with R = Rz(γ)·Ry(β)·Rx(α) of pose q."""
    ca = math.cos(q[3]); sa = math.sin(q[3])
    cb = math.cos(q[4]); sb = math.sin(q[4])
    cg = math.cos(q[5]); sg = math.sin(q[5])
    r[0, 0] = cg * cb; r[0, 1] = cg * sb * sa - sg * ca; r[0, 2] = cg * sb * ca + sg * sa
    r[1, 0] = sg * cb; r[1, 1] = sg * sb * sa + cg * ca; r[1, 2] = sg * sb * ca - cg * sa
    r[2, 0] = -sb; r[2, 1] = cb * sa; r[2, 2] = cb * ca
