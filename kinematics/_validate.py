"""Input checks shared by the kinematics functions: shape and finiteness, with one-line errors.

Each returns a float64 C-contiguous (N,k) array and whether the input was a single row.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def as_rows(value: ArrayLike, width: int, name: str) -> tuple[NDArray[np.float64], bool]:
    """`value` as (N,width) finite float64 rows; (width,) counts as one row. ValueError otherwise."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected numbers, got {type(value).__name__} ({exc})") from None
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width:
        shape = arr.shape[1:] if single else arr.shape
        raise ValueError(f"{name}: expected shape ({width},) or (N,{width}), got {tuple(shape)}")
    bad = ~np.isfinite(arr)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        where = f"[{col}]" if single else f"[{row}, {col}]"
        raise ValueError(f"{name}{where}: expected a finite number, got {arr[row, col]}")
    return np.ascontiguousarray(arr), single


def as_poses(poses: ArrayLike, name: str = "poses") -> tuple[NDArray[np.float64], bool]:
    """Poses [x, y, z, α, β, γ] (mm, rad) as (N,6)."""
    return as_rows(poses, 6, name)


def as_lengths(lengths: ArrayLike, name: str = "lengths") -> tuple[NDArray[np.float64], bool]:
    """Rope lengths l_1..l_8 (mm) as (N,8); lengths must also be positive."""
    arr, single = as_rows(lengths, 8, name)
    if (arr <= 0).any():
        row, col = np.argwhere(arr <= 0)[0]
        where = f"[{col}]" if single else f"[{row}, {col}]"
        raise ValueError(f"{name}{where}: expected a positive length in mm, got {arr[row, col]}")
    return arr, single
