"""Rope tensions and wrench feasibility for the configured load sets (docs/kinematics.md).

Load sets are built from the YAML `loads:` section: `gravity` (platform weight at its centre of
mass), `athlete` (gravity, and gravity plus the athlete's weight at `com_above_top_mm` above the
top face: the athlete steps on and off) and `push` (the athlete vertex plus ±force_n at the top
face in each direction; `gate: false` means reported, not gated). A pose is feasible for a set if
for every vertex wrench w some t with t_min ≤ t ≤ t_max balances it: A·t = −w. The margin is the
largest s with t_min + s ≤ t ≤ t_max − s for all vertices (N; ≥ 0 means feasible).
Exact: `wrench_feasibility` (scipy linprog, pre-flight). Per cycle: `TensionCheck` (numba, exact
null-space LP, tens of µs).
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linprog

from kinematics import _tension_kernel as _tk
from kinematics._validate import as_poses
from kinematics.geometry import GRAVITY_M_S2, Geometry
from kinematics.jacobian import structure_matrix
from kinematics.rotation import rotation_matrix

_DIRECTIONS = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0),
               "-y": (0.0, -1.0, 0.0), "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0)}


@dataclass(frozen=True, eq=False)
class LoadSet:
    """Wrench vertices of one load set: vertex k is the point forces forces_n[k, m] (world, N) at
    points_mm[k, m] (platform frame)."""

    name: str
    forces_n: NDArray[np.float64]    # (V, M, 3)
    points_mm: NDArray[np.float64]   # (V, M, 3)
    gate: bool

    def wrenches(self, pose: ArrayLike) -> NDArray[np.float64]:
        """Vertex wrenches [F; M] (N, N·mm about the platform origin) at a pose, (V,6)."""
        q = as_poses(pose, "pose")[0][0]
        c = np.einsum("ij,kmj->kmi", rotation_matrix(q[3:]), self.points_mm)
        return np.concatenate([self.forces_n.sum(1), np.cross(c, self.forces_n).sum(1)], axis=1)


@dataclass(frozen=True)
class TensionLimits:
    """Allowed rope tension range, N (the YAML `tension:` section)."""

    min_n: float
    max_n: float

    @classmethod
    def from_dict(cls, tension: Mapping[str, Any], where: str = "tension") -> TensionLimits:
        """Validate {min_n, max_n}: finite, 0 ≤ min < max."""
        if not isinstance(tension, Mapping):
            raise ValueError(f"{where}: expected a mapping, got {type(tension).__name__}")
        vals = []
        for key in ("min_n", "max_n"):
            if key not in tension:
                raise ValueError(f"{where}.{key}: missing")
            v = tension[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{where}.{key}: expected a finite number, got {v!r}")
            vals.append(float(v))
        if not 0 <= vals[0] < vals[1]:
            raise ValueError(f"{where}: expected 0 <= min_n < max_n, got {vals[0]}, {vals[1]}")
        return cls(vals[0], vals[1])


def _positive(d: Mapping[str, Any], key: str, where: str) -> float:
    """d[key] as a finite number ≥ 0, or ValueError naming where.key."""
    if key not in d:
        raise ValueError(f"{where}.{key}: missing")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise ValueError(f"{where}.{key}: expected a finite number >= 0, got {v!r}")
    return float(v)


def load_sets(geom: Geometry, loads: Mapping[str, Any] | None, where: str = "loads") -> dict[str, LoadSet]:
    """The load sets {gravity, athlete?, push?} from the YAML `loads:` section (cumulative vertices)."""
    loads = {} if loads is None else loads
    if not isinstance(loads, Mapping):
        raise ValueError(f"{where}: expected a mapping, got {type(loads).__name__}")
    unknown = set(loads) - {"athlete", "push"}
    if unknown:
        raise ValueError(f"{where}.{sorted(unknown)[0]}: unknown load (expected athlete, push)")
    weight = np.array([0.0, 0.0, -geom.mass_kg * GRAVITY_M_S2])
    base = [(weight, geom.com_mm)]
    vertices: dict[str, list[list[tuple[NDArray[np.float64], NDArray[np.float64]]]]] = {"gravity": [base]}
    gates = {"gravity": True}
    loaded = base
    if "athlete" in loads:
        ath = loads["athlete"]
        if not isinstance(ath, Mapping):
            raise ValueError(f"{where}.athlete: expected a mapping")
        mass = _positive(ath, "mass_kg", f"{where}.athlete")
        height = _positive(ath, "com_above_top_mm", f"{where}.athlete")
        loaded = base + [(np.array([0.0, 0.0, -mass * GRAVITY_M_S2]), np.array([0.0, 0.0, geom.top_face_mm + height]))]
        vertices["athlete"] = [base, loaded]
        gates["athlete"] = bool(ath.get("gate", True))
    if "push" in loads:
        push = loads["push"]
        if not isinstance(push, Mapping):
            raise ValueError(f"{where}.push: expected a mapping")
        force = _positive(push, "force_n", f"{where}.push")
        at = push.get("at", "top_face")
        if at != "top_face":
            raise ValueError(f"{where}.push.at: expected 'top_face', got {at!r}")
        dirs = push.get("directions", ["+x", "-x", "+y", "-y"])
        if not isinstance(dirs, list) or not dirs:
            raise ValueError(f"{where}.push.directions: expected a non-empty list such as [+x, -y]")
        top = np.array([0.0, 0.0, geom.top_face_mm])
        verts = [loaded]
        for j, d in enumerate(dirs):
            if d not in _DIRECTIONS:
                raise ValueError(f"{where}.push.directions[{j}]: expected one of {', '.join(_DIRECTIONS)}, got {d!r}")
            verts.append(loaded + [(force * np.array(_DIRECTIONS[d]), top)])
        vertices["push"] = verts
        gates["push"] = bool(push.get("gate", False))
    out = {}
    for name, verts in vertices.items():
        m = max(len(v) for v in verts)
        f = np.zeros((len(verts), m, 3))
        p = np.zeros((len(verts), m, 3))
        for k, v in enumerate(verts):
            for j, (force_j, point_j) in enumerate(v):
                f[k, j] = force_j
                p[k, j] = point_j
        out[name] = LoadSet(name, f, p, gates[name])
    return out


def gated_load_set(sets: Mapping[str, LoadSet]) -> LoadSet:
    """All gated sets' vertices together: the set the pre-flight and per-cycle checks hold."""
    gated = [s for s in sets.values() if s.gate]
    m = max(s.forces_n.shape[1] for s in gated)
    pad = [np.pad(a, ((0, 0), (0, m - a.shape[1]), (0, 0))) for s in gated for a in (s.forces_n, s.points_mm)]
    forces, points = np.concatenate(pad[0::2]), np.concatenate(pad[1::2])
    keys = np.concatenate([forces, points], axis=2).reshape(len(forces), -1)
    _, first = np.unique(keys, axis=0, return_index=True)      # the same vertex in two sets counts once
    keep = np.sort(first)
    return LoadSet("gate", forces[keep], points[keep], True)


@dataclass(frozen=True)
class Feasibility:
    """Result of a feasibility check: margin (N, ≥ 0 feasible), and one tension vector per vertex (V,8)."""

    feasible: bool
    margin_n: float
    tensions_n: NDArray[np.float64]


def wrench_feasibility(geom: Geometry, pose: ArrayLike, load_set: LoadSet, limits: TensionLimits) -> Feasibility:
    """Exact max-margin check by scipy linprog (HiGHS), all vertices stacked in one LP: pre-flight."""
    q = as_poses(pose, "pose")[0][0]
    a = structure_matrix(geom, q)
    w = load_set.wrenches(q)
    v = len(w)
    nv = 8 * v
    span = limits.max_n - limits.min_n
    a_eq = np.zeros((6 * v, nv + 1))
    for k in range(v):
        a_eq[6 * k:6 * k + 6, 8 * k:8 * k + 8] = a
    a_ub = np.zeros((2 * nv, nv + 1))
    a_ub[:nv, :nv] = -np.eye(nv)
    a_ub[nv:, :nv] = np.eye(nv)
    a_ub[:, nv] = 1.0
    b_ub = np.concatenate([np.full(nv, -limits.min_n), np.full(nv, limits.max_n)])
    c = np.zeros(nv + 1)
    c[-1] = -1.0
    bounds = [(None, None)] * nv + [(-10.0 * span, span / 2)]
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=-w.ravel(), bounds=bounds, method="highs")
    if res.status != 0:
        return Feasibility(False, -math.inf, np.full((v, 8), np.nan))
    margin = float(res.x[-1])
    return Feasibility(margin >= 0.0, margin, res.x[:nv].reshape(v, 8))


class TensionCheck:
    """The per-cycle check: exact max-margin tensions by the numba null-space LP, no scipy, ~tens of µs."""

    def __init__(self, geom: Geometry, load_set: LoadSet, limits: TensionLimits) -> None:
        self.geom = geom
        self.load_set = load_set
        self.limits = limits
        self._forces = np.ascontiguousarray(load_set.forces_n)
        self._points = np.ascontiguousarray(load_set.points_mm)
        self._t = np.empty((len(self._forces), 8))

    def margin(self, pose: NDArray[np.float64]) -> float:
        """Max margin (N) at pose (6,) float64 array; ≥ 0 feasible, −inf if the pose is singular."""
        return float(_tk.margin_at_pose(self.geom.frame_anchors, self.geom.platform_points, pose, self._forces,
                                        self._points, self.limits.min_n, self.limits.max_n, self._t))

    def check(self, pose: ArrayLike) -> Feasibility:
        """Feasibility, margin and a tension vector per vertex at one pose."""
        q = as_poses(pose, "pose")[0][0]
        m = self.margin(q)
        return Feasibility(m >= 0.0, m, self._t.copy())

    def margins(self, poses: ArrayLike) -> NDArray[np.float64]:
        """Margins (N,) for poses (N,6): the workspace analysis' fast exact pass."""
        q = as_poses(poses)[0]
        out = np.empty(len(q))
        _tk.margins_batch(self.geom.frame_anchors, self.geom.platform_points, q, self._forces, self._points,
                          self.limits.min_n, self.limits.max_n, out)
        return out


def tension_distribution(geom: Geometry, pose: ArrayLike, limits: TensionLimits,
                         reference_n: float | None = None) -> NDArray[np.float64]:
    """Representative tensions (8,) for gravity at a pose (telemetry): closed form t = t_ref + A⁺(−w − A·t_ref).

    t_ref defaults to mid-range (Pott's closed-form method); if that leaves [min, max], the
    max-margin tensions of the exact check are returned instead (NaN if the pose cannot hold).
    """
    q = as_poses(pose, "pose")[0][0]
    gravity = load_sets(geom, None)["gravity"]
    a = structure_matrix(geom, q)
    w = gravity.wrenches(q)[0]
    t_ref = np.full(8, 0.5 * (limits.min_n + limits.max_n) if reference_n is None else float(reference_n))
    t: NDArray[np.float64] = t_ref + np.linalg.pinv(a) @ (-w - a @ t_ref)
    if np.all(t >= limits.min_n - 1e-9) and np.all(t <= limits.max_n + 1e-9):
        return t
    res = TensionCheck(geom, gravity, limits).check(q)
    tensions: NDArray[np.float64] = res.tensions_n[0] if res.feasible else np.full(8, np.nan)
    return tensions
