"""Forward kinematics: the pose from 8 rope lengths by warm-started Gauss–Newton (LM fallback).

Solves min Σ(‖L_i(q)‖ − l_i)² (the paper's eq. 7 corrected, eq. 13 as a true Gauss–Newton step)
in a numba kernel (kinematics._fk_kernel). Convergence is judged by the step size; a result is
reported `converged` only if the rms residual is also below `residual_tol_mm` (a wrong local
minimum leaves ≥ 1 mm). Cold starts try seeds in turn and stop at the first that converges.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics import _fk_kernel as _k
from kinematics._validate import as_lengths, as_poses
from kinematics.geometry import Geometry

XTOL_MM = 1e-9            # step-size convergence: ‖δp‖² + (1000 mm·‖δθ‖)² < xtol²
RESIDUAL_TOL_MM = 0.01    # default "converged" gate on the rms residual (config fk.residual_converged_mm)
MAX_ITER_WARM = 50
MAX_ITER_COLD = 100


class FKResult(NamedTuple):
    """One FK solution: pose [x, y, z, α, β, γ] (mm, rad), rms residual (mm), iterations, converged."""

    pose: NDArray[np.float64]
    residual_mm: float
    iterations: int
    converged: bool


@dataclass(frozen=True)
class FKBatchResult:
    """FK of N rows: pose (N,6), residual_mm (N,), iterations (N,), converged (N,) bool."""

    pose: NDArray[np.float64]
    residual_mm: NDArray[np.float64]
    iterations: NDArray[np.int64]
    converged: NDArray[np.bool_]

    def __len__(self) -> int:
        return len(self.residual_mm)

    def __getitem__(self, n: int) -> FKResult:
        return FKResult(self.pose[n].copy(), float(self.residual_mm[n]), int(self.iterations[n]),
                        bool(self.converged[n]))


def _rms(cost: NDArray[np.float64] | float) -> Any:
    """rms residual in mm from the cost Σf² over 8 ropes."""
    return np.sqrt(np.asarray(cost) / 8.0)


def _check_tol(residual_tol_mm: float, xtol: float, max_iter: int) -> None:
    """Solver settings must be positive and finite."""
    if not (math.isfinite(residual_tol_mm) and residual_tol_mm > 0):
        raise ValueError(f"residual_tol_mm: expected a positive number, got {residual_tol_mm}")
    if not (math.isfinite(xtol) and xtol > 0):
        raise ValueError(f"xtol: expected a positive number, got {xtol}")
    if int(max_iter) < 1:
        raise ValueError(f"max_iter: expected >= 1, got {max_iter}")


def forward_kinematics(geom: Geometry, lengths: ArrayLike, q0: ArrayLike, *, residual_tol_mm: float = RESIDUAL_TOL_MM,
                       xtol: float = XTOL_MM, max_iter: int = MAX_ITER_WARM) -> FKResult:
    """Pose from lengths (8,), warm-started at q0 (6,) — e.g. the previous cycle's pose."""
    if not (type(lengths) is np.ndarray and lengths.dtype == np.float64 and lengths.shape == (8,)):
        lengths = _single(as_lengths(lengths), "lengths", 8)
    if not (type(q0) is np.ndarray and q0.dtype == np.float64 and q0.shape == (6,)):
        q0 = _single(as_poses(q0, "q0"), "q0", 6)
    if residual_tol_mm != RESIDUAL_TOL_MM or xtol != XTOL_MM or max_iter != MAX_ITER_WARM:
        _check_tol(residual_tol_mm, xtol, max_iter)
    q = np.empty(6)
    cost, it, ok, bad = _k.fk_solve_one(geom.frame_anchors, geom.platform_points, lengths, q0, xtol, max_iter, q)
    if bad:  # the fast path skipped validation: let the checks name the problem
        as_lengths(lengths)
        as_poses(q0, "q0")
    res = math.sqrt(cost / 8.0)
    return FKResult(q, res, it, ok and res <= residual_tol_mm)


def _single(checked: tuple[NDArray[np.float64], bool], name: str, width: int) -> NDArray[np.float64]:
    """The one row of a validated input, or ValueError if several rows were given."""
    arr, single = checked
    if not single:
        raise ValueError(f"{name}: expected shape ({width},), got {arr.shape}; use forward_kinematics_batch for rows")
    row: NDArray[np.float64] = arr[0]
    return row


def _outputs(n: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
    """The kernels' output arrays for n rows: poses (n, 6), costs, iterations, converged flags."""
    return np.empty((n, 6)), np.empty(n), np.empty(n, dtype=np.int64), np.empty(n, dtype=np.bool_)


def forward_kinematics_batch(geom: Geometry, lengths: ArrayLike, q0: ArrayLike, *,
                             residual_tol_mm: float = RESIDUAL_TOL_MM, xtol: float = XTOL_MM,
                             max_iter: int = MAX_ITER_WARM) -> FKBatchResult:
    """FK of rows (N,8) in order, each warm-started from the previous solution (row 0 from q0): for logs."""
    l, _ = as_lengths(lengths)
    q, single_q = as_poses(q0, "q0")
    if not single_q:
        raise ValueError(f"q0: expected shape (6,), got {q.shape}")
    _check_tol(residual_tol_mm, xtol, max_iter)
    out_q, out_cost, out_it, out_ok = _outputs(l.shape[0])
    _k.fk_batch_warm(geom.frame_anchors, geom.platform_points, l, q[0], float(xtol), int(max_iter),
                     out_q, out_cost, out_it, out_ok)
    res = _rms(out_cost)
    return FKBatchResult(out_q, res, out_it, out_ok & (res <= residual_tol_mm))


def cold_start_seeds(geom: Geometry, workspace: Mapping[str, Any] | None = None) -> NDArray[np.float64]:
    """Seeds for cold starts: the workspace centre first, then the 8 half-box corners and ±half angle on each axis."""
    if workspace is None:
        centre = geom.workspace_centre()
        half = np.array([200.0, 200.0, 200.0])
        angle = 0.2
    else:
        try:
            lo = np.array([workspace[k][0] for k in ("x_mm", "y_mm", "z_mm")], dtype=float)
            hi = np.array([workspace[k][1] for k in ("x_mm", "y_mm", "z_mm")], dtype=float)
            angle = float(workspace["angle_rad"])
        except (KeyError, TypeError, IndexError, ValueError) as exc:
            raise ValueError(f"workspace: expected x_mm, y_mm, z_mm as [min, max] and angle_rad ({exc})") from None
        centre = np.concatenate([(lo + hi) / 2, np.zeros(3)])
        half = (hi - lo) / 4
    seeds = [centre]
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                s = centre.copy()
                s[:3] += half * (sx, sy, sz)
                seeds.append(s)
    for a in range(3):
        for sign in (-1, 1):
            s = centre.copy()
            s[3 + a] = sign * angle / 2
            seeds.append(s)
    return np.ascontiguousarray(seeds)


def forward_kinematics_cold(geom: Geometry, lengths: ArrayLike, *, workspace: Mapping[str, Any] | None = None,
                            seeds: ArrayLike | None = None, residual_tol_mm: float = RESIDUAL_TOL_MM,
                            xtol: float = XTOL_MM, max_iter: int = MAX_ITER_COLD) -> FKResult | FKBatchResult:
    """FK with no previous pose: seeds tried in turn (residual-gated restarts); (8,) → FKResult, (N,8) → batch.

    Seeds default to `cold_start_seeds(geom, workspace)`; `iterations` counts all seeds tried.
    """
    l, single = as_lengths(lengths)
    s = cold_start_seeds(geom, workspace) if seeds is None else as_poses(seeds, "seeds")[0]
    _check_tol(residual_tol_mm, xtol, max_iter)
    out_q, out_cost, out_it, out_ok = _outputs(l.shape[0])
    gate = 8.0 * residual_tol_mm ** 2
    _k.fk_batch_cold(geom.frame_anchors, geom.platform_points, l, s, float(xtol), int(max_iter), gate,
                     out_q, out_cost, out_it, out_ok)
    res = _rms(out_cost)
    batch = FKBatchResult(out_q, res, out_it, out_ok & (res <= residual_tol_mm))
    return batch[0] if single else batch
