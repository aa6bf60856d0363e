"""The robot's geometry: frame anchors A_i, platform points a_i and the platform's box and mass.

Built from the `geometry:` section of a robot YAML (a plain dict, docs/config.md) and validated here so
that the kinematics never sees a malformed array: every error names the key and the problem.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

N_ROPES = 8
GRAVITY_M_S2 = 9.80665


def _vector(value: Any, key: str, n: int = 3) -> NDArray[np.float64]:
    """One row of `n` finite numbers, or ValueError naming `key`."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise ValueError(f"{key}: expected {n} numbers, got {type(value).__name__} {value!r}")
    if len(value) != n:
        raise ValueError(f"{key}: expected {n} numbers, got {len(value)}")
    out = np.empty(n)
    for j, item in enumerate(value):
        if isinstance(item, bool) or not isinstance(item, (int, float, np.integer, np.floating)):
            raise ValueError(f"{key}[{j}]: expected a number, got {item!r}")
        if not math.isfinite(float(item)):
            raise ValueError(f"{key}[{j}]: expected a finite number, got {item!r}")
        out[j] = float(item)
    return out



def _section(m: Any, keys: tuple[str, ...], where: str) -> Mapping[str, Any]:
    """`m` as a mapping that has every one of `keys`; ValueError naming `where` and the missing key."""
    if not isinstance(m, Mapping):
        raise ValueError(f"{where}: expected a mapping, got {type(m).__name__}")
    for key in keys:
        if key not in m:
            raise ValueError(f"{where}.{key}: missing")
    return m

def _points(value: Any, key: str) -> NDArray[np.float64]:
    """An (8,3) array of finite numbers, or ValueError naming `key` and the bad row."""
    if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__len__"):
        raise ValueError(f"{key}: expected a list of {N_ROPES} points [x, y, z], got {type(value).__name__}")
    if len(value) != N_ROPES:
        raise ValueError(f"{key}: expected {N_ROPES} points, got {len(value)}")
    return np.stack([_vector(row, f"{key}[{i}]") for i, row in enumerate(value)])


def _number(value: Any, key: str, positive: bool = False) -> float:
    """A finite (optionally > 0) number, or ValueError naming `key`."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{key}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or (positive and v <= 0):
        raise ValueError(f"{key}: expected a {'positive' if positive else 'finite'} number, got {value!r}")
    return v


@dataclass(frozen=True, eq=False)
class Geometry:
    """Frame anchors A_i (8,3) and platform points a_i (8,3) in mm, and the platform box and mass.

    The platform frame's origin is the centre of the platform's lower face; `com_mm` is in it.
    """

    frame_anchors: NDArray[np.float64]
    platform_points: NDArray[np.float64]
    size_mm: NDArray[np.float64]
    mass_kg: float
    com_mm: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in ("frame_anchors", "platform_points", "size_mm", "com_mm"):
            arr = np.ascontiguousarray(getattr(self, name), dtype=np.float64)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if self.frame_anchors.shape != (N_ROPES, 3) or self.platform_points.shape != (N_ROPES, 3):
            raise ValueError("geometry: frame_anchors and platform_points must be (8,3)")

    @classmethod
    def from_dict(cls, geometry: Mapping[str, Any], where: str = "geometry") -> Geometry:
        """Build and validate from the YAML `geometry:` section; ValueError names the key path."""
        _section(geometry, ("frame_anchors", "platform_points", "platform"), where)
        anchors = _points(geometry["frame_anchors"], f"{where}.frame_anchors")
        points = _points(geometry["platform_points"], f"{where}.platform_points")
        plat = _section(geometry["platform"], ("size_mm", "mass_kg", "com_mm"), f"{where}.platform")
        size = _vector(plat["size_mm"], f"{where}.platform.size_mm")
        if np.any(size <= 0):
            raise ValueError(f"{where}.platform.size_mm: expected positive sizes, got {list(size)}")
        mass = _number(plat["mass_kg"], f"{where}.platform.mass_kg")
        if mass < 0:
            raise ValueError(f"{where}.platform.mass_kg: expected >= 0, got {mass}")
        com = _vector(plat["com_mm"], f"{where}.platform.com_mm")
        return cls(anchors, points, size, mass, com)

    @property
    def top_face_mm(self) -> float:
        """Height of the platform's top face above its frame origin (the lower face), mm."""
        return float(self.size_mm[2])

    def workspace_centre(self) -> NDArray[np.float64]:
        """A neutral pose between the anchor layers: mean anchor x, y; mid-height z; zero angles."""
        a = self.frame_anchors
        z = 0.5 * (a[:, 2].max() + a[:, 2].min()) - 0.5 * self.top_face_mm
        return np.array([a[:, 0].mean(), a[:, 1].mean(), z, 0.0, 0.0, 0.0])
