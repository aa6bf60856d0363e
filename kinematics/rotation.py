"""Rotation matrices of the pose angles: R = Rz(γ)·Ry(β)·Rx(α) (fixed-axis X-Y-Z), batched.

Also the partial derivatives dR/dα, dR/dβ, dR/dγ the analytic Jacobian needs, and the map from
Euler-angle rates to angular velocity. Angles in rad; every function accepts (...,3) angle arrays.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def _cs(angles: ArrayLike) -> tuple[NDArray[np.float64], ...]:
    """cos and sin of α, β, γ for an (...,3) angle array."""
    a = np.asarray(angles, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"angles: expected shape (...,3), got {a.shape}")
    c, s = np.cos(a), np.sin(a)
    return c[..., 0], s[..., 0], c[..., 1], s[..., 1], c[..., 2], s[..., 2]


def rot_x(alpha: ArrayLike) -> NDArray[np.float64]:
    """Rx(α) = [[1,0,0],[0,cα,−sα],[0,sα,cα]] (the paper's R(X, α)), shape (...,3,3)."""
    a = np.asarray(alpha, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(a.shape + (3, 3))


def rot_y(beta: ArrayLike) -> NDArray[np.float64]:
    """Ry(β) = [[cβ,0,sβ],[0,1,0],[−sβ,0,cβ]] (the paper's R(Y, β)), shape (...,3,3)."""
    b = np.asarray(beta, dtype=np.float64)
    c, s = np.cos(b), np.sin(b)
    o, z = np.ones_like(b), np.zeros_like(b)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(b.shape + (3, 3))


def rot_z(gamma: ArrayLike) -> NDArray[np.float64]:
    """Rz(γ) = [[cγ,−sγ,0],[sγ,cγ,0],[0,0,1]] (the paper prints sβ here by mistake), shape (...,3,3)."""
    g = np.asarray(gamma, dtype=np.float64)
    c, s = np.cos(g), np.sin(g)
    o, z = np.ones_like(g), np.zeros_like(g)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(g.shape + (3, 3))


def rotation_matrix(angles: ArrayLike) -> NDArray[np.float64]:
    """R = Rz(γ)·Ry(β)·Rx(α) (paper eq. 1) in closed form for (...,3) angles [α, β, γ] → (...,3,3)."""
    ca, sa, cb, sb, cg, sg = _cs(angles)
    r = np.empty(ca.shape + (3, 3))
    r[..., 0, 0] = cg * cb
    r[..., 0, 1] = cg * sb * sa - sg * ca
    r[..., 0, 2] = cg * sb * ca + sg * sa
    r[..., 1, 0] = sg * cb
    r[..., 1, 1] = sg * sb * sa + cg * ca
    r[..., 1, 2] = sg * sb * ca - cg * sa
    r[..., 2, 0] = -sb
    r[..., 2, 1] = cb * sa
    r[..., 2, 2] = cb * ca
    return r


def rotation_derivatives(angles: ArrayLike) -> NDArray[np.float64]:
    """dR/dα, dR/dβ, dR/dγ of R = Rz·Ry·Rx, stacked as (...,3,3,3) with the angle index first."""
    ca, sa, cb, sb, cg, sg = _cs(angles)
    d = np.zeros(ca.shape + (3, 3, 3))
    # dR/dα = Rz Ry dRx/dα
    d[..., 0, 0, 1] = cg * sb * ca + sg * sa
    d[..., 0, 0, 2] = -cg * sb * sa + sg * ca
    d[..., 0, 1, 1] = sg * sb * ca - cg * sa
    d[..., 0, 1, 2] = -sg * sb * sa - cg * ca
    d[..., 0, 2, 1] = cb * ca
    d[..., 0, 2, 2] = -cb * sa
    # dR/dβ = Rz dRy/dβ Rx
    d[..., 1, 0, 0] = -cg * sb
    d[..., 1, 0, 1] = cg * cb * sa
    d[..., 1, 0, 2] = cg * cb * ca
    d[..., 1, 1, 0] = -sg * sb
    d[..., 1, 1, 1] = sg * cb * sa
    d[..., 1, 1, 2] = sg * cb * ca
    d[..., 1, 2, 0] = -cb
    d[..., 1, 2, 1] = -sb * sa
    d[..., 1, 2, 2] = -sb * ca
    # dR/dγ = dRz/dγ Ry Rx
    d[..., 2, 0, 0] = -sg * cb
    d[..., 2, 0, 1] = -sg * sb * sa - cg * ca
    d[..., 2, 0, 2] = -sg * sb * ca + cg * sa
    d[..., 2, 1, 0] = cg * cb
    d[..., 2, 1, 1] = cg * sb * sa - sg * ca
    d[..., 2, 1, 2] = cg * sb * ca + sg * sa
    return d


def euler_rate_matrix(angles: ArrayLike) -> NDArray[np.float64]:
    """E(α,β,γ) with ω = E·[α̇, β̇, γ̇] (fixed-frame angular velocity of R = Rz·Ry·Rx), (...,3,3).

    Columns are the rotation axes in the fixed frame: Rz·Ry·x̂, Rz·ŷ, ẑ.
    """
    ca, sa, cb, sb, cg, sg = _cs(angles)
    e = np.zeros(ca.shape + (3, 3))
    e[..., 0, 0] = cg * cb
    e[..., 1, 0] = sg * cb
    e[..., 2, 0] = -sb
    e[..., 0, 1] = -sg
    e[..., 1, 1] = cg
    e[..., 2, 2] = 1.0
    return e
