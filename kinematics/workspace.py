"""Workspace analysis: wrench feasibility, tension margins, rope clearance and lengths over the box.

≥ 10,000 seeded uniform samples of the workspace box plus its 64 corners (every coordinate at
its min or max), reported separately. Feasibility uses the exact null-space LP of
kinematics.tension (numba); margins within 1 mN of zero are re-decided by scipy linprog.
"""
from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics, platform_points_world
from kinematics.tension import LoadSet, TensionCheck, TensionLimits, load_sets, wrench_feasibility

PAIRS = np.array(list(itertools.combinations(range(8), 2)))     # the 28 rope pairs


def workspace_box(workspace: Mapping[str, Any],
                  where: str = "workspace") -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(lo, hi) pose bounds (6,) from the YAML `workspace:` section {x_mm, y_mm, z_mm: [min, max], angle_rad}."""
    if not isinstance(workspace, Mapping):
        raise ValueError(f"{where}: expected a mapping, got {type(workspace).__name__}")
    lo, hi = [], []
    for key in ("x_mm", "y_mm", "z_mm"):
        v = workspace.get(key)
        if not (isinstance(v, (list, tuple)) and len(v) == 2
                and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)):
            raise ValueError(f"{where}.{key}: expected [min, max] in mm, got {v!r}")
        if not v[0] <= v[1]:
            raise ValueError(f"{where}.{key}: expected min <= max, got {v!r}")
        lo.append(float(v[0]))
        hi.append(float(v[1]))
    ang = workspace.get("angle_rad")
    if (isinstance(ang, bool) or not isinstance(ang, (int, float))
            or not (math.isfinite(ang) and 0 <= ang < math.pi / 2)):
        raise ValueError(f"{where}.angle_rad: expected a number in [0, pi/2), got {ang!r}")
    return np.array(lo + [-float(ang)] * 3), np.array(hi + [float(ang)] * 3)


def sample_poses(workspace: Mapping[str, Any], n: int, seed: int = 0) -> NDArray[np.float64]:
    """n uniform random poses (n,6) of the workspace box, reproducible from `seed`."""
    lo, hi = workspace_box(workspace)
    return np.random.default_rng(seed).uniform(lo, hi, (int(n), 6))


def box_corners(workspace: Mapping[str, Any]) -> NDArray[np.float64]:
    """The 64 corners of the 6-D workspace box, (64,6)."""
    lo, hi = workspace_box(workspace)
    return np.array([[hi[j] if bits >> j & 1 else lo[j] for j in range(6)] for bits in range(64)])


def segment_distances(p0: NDArray[np.float64], p1: NDArray[np.float64], q0: NDArray[np.float64],
                      q1: NDArray[np.float64]) -> NDArray[np.float64]:
    """Closest distance between segments p0–p1 and q0–q1 (…,3) → (…) (clamped closest points, Ericson §5.1.9)."""
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = np.einsum("...i,...i", d1, d1)
    e = np.einsum("...i,...i", d2, d2)
    f = np.einsum("...i,...i", d2, r)
    c = np.einsum("...i,...i", d1, r)
    b = np.einsum("...i,...i", d1, d2)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-12 * a * e, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        t_c = np.clip(t, 0.0, 1.0)
        s = np.where(t < 0.0, np.clip(-c / a, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a, 0.0, 1.0), s))
    diff = (p0 + s[..., None] * d1) - (q0 + t_c[..., None] * d2)
    dist: NDArray[np.float64] = np.linalg.norm(diff, axis=-1)
    return dist


def rope_clearances(geom: Geometry, poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """Closest approach (mm) of each of the 28 rope pairs (anchor-to-platform-point segments), (N,28)."""
    b = platform_points_world(geom, np.atleast_2d(poses))
    a = np.broadcast_to(geom.frame_anchors, b.shape)
    i, j = PAIRS[:, 0], PAIRS[:, 1]
    return segment_distances(a[:, i], b[:, i], a[:, j], b[:, j])


@dataclass
class LoadSetReport:
    """Feasibility of one load set over samples and corners, and the margin distribution (N)."""

    name: str
    gate: bool
    fraction: float
    corner_fraction: float
    margin_min_n: float
    margin_median_n: float
    margin_p5_n: float
    margins_n: NDArray[np.float64] = field(repr=False)
    corner_margins_n: NDArray[np.float64] = field(repr=False)


@dataclass
class WorkspaceReport:
    """Everything `cdpr workspace` prints; arrays kept for tests and plots."""

    samples: int
    seed: int
    load_sets: dict[str, LoadSetReport]
    clearance_min_mm: float
    clearance_median_mm: float
    clearance_below_fraction: float
    corner_clearance_min_mm: float
    clearance_limit_mm: float | None
    closest_pair: tuple[int, int]
    length_min_mm: NDArray[np.float64]
    length_max_mm: NDArray[np.float64]


def _decide_near_zero(geom: Geometry, poses: NDArray[np.float64], margins: NDArray[np.float64], load_set: LoadSet,
                      limits: TensionLimits) -> NDArray[np.float64]:
    """Margins within 1 mN of zero re-solved by linprog (the fast LP is exact up to rounding)."""
    out = margins.copy()
    for n in np.flatnonzero(np.abs(margins) < 1e-3):
        out[n] = wrench_feasibility(geom, poses[n], load_set, limits).margin_n
    return out


def analyse_workspace(geom: Geometry, workspace: Mapping[str, Any], loads: Mapping[str, Any] | None,
                      tension: Mapping[str, Any], *, samples: int = 10_000, seed: int = 0,
                      clearance_mm: float | None = None) -> WorkspaceReport:
    """Feasible fractions per load set, tension margins, rope clearances and length ranges over the box."""
    if int(samples) < 1:
        raise ValueError(f"samples: expected >= 1, got {samples}")
    limits = TensionLimits.from_dict(tension)
    sets = load_sets(geom, loads)
    poses = sample_poses(workspace, samples, seed)
    corners = box_corners(workspace)
    reports = {}
    for name, ls in sets.items():
        check = TensionCheck(geom, ls, limits)
        m = _decide_near_zero(geom, poses, check.margins(poses), ls, limits)
        mc = _decide_near_zero(geom, corners, check.margins(corners), ls, limits)
        finite = np.where(np.isfinite(m), m, -np.inf)
        reports[name] = LoadSetReport(name, ls.gate, float(np.mean(m >= 0)), float(np.mean(mc >= 0)),
                                      float(finite.min()), float(np.median(finite)), float(np.percentile(finite, 5)),
                                      m, mc)
    clr = rope_clearances(geom, poses)
    clr_c = rope_clearances(geom, corners)
    per_pose = clr.min(axis=1)
    pair = PAIRS[int(np.argmin(clr.min(axis=0)))]
    lengths = inverse_kinematics(geom, np.concatenate([poses, corners]))
    below = float(np.mean(per_pose < clearance_mm)) if clearance_mm is not None else float("nan")
    return WorkspaceReport(int(samples), int(seed), reports, float(per_pose.min()), float(np.median(per_pose)), below,
                           float(clr_c.min()), clearance_mm, (int(pair[0]) + 1, int(pair[1]) + 1),
                           lengths.min(axis=0), lengths.max(axis=0))


def format_report(report: WorkspaceReport, title: str = "") -> str:
    """Human-readable lines of a WorkspaceReport (what `cdpr workspace` prints)."""
    lines = [f"workspace analysis{(' of ' + title) if title else ''}: {report.samples} random poses "
             f"(seed {report.seed}) + 64 box corners"]
    lines.append("wrench-feasible (tensions within limits, all vertices of the set together):")
    for r in report.load_sets.values():
        lines.append(f"  {r.name:8s} {'gate' if r.gate else 'info'}  samples {100 * r.fraction:6.2f} %   "
                     f"corners {100 * r.corner_fraction:6.2f} %   margin min {r.margin_min_n:9.1f} N  "
                     f"p5 {r.margin_p5_n:8.1f} N  median {r.margin_median_n:7.1f} N")
    lines.append(f"rope-rope closest approach: min {report.clearance_min_mm:.1f} mm "
                 f"(ropes {report.closest_pair[0]}-{report.closest_pair[1]}),"
                 f" median {report.clearance_median_mm:.1f} mm; corners min {report.corner_clearance_min_mm:.1f} mm")
    if report.clearance_limit_mm is not None:
        lines.append(f"  poses closer than clearance_mm = {report.clearance_limit_mm:g}: "
                     f"{100 * report.clearance_below_fraction:.2f} %")
    lines.append("rope lengths over samples and corners (mm):")
    lines.append("  " + "  ".join(f"l{i + 1} {lo:.0f}-{hi:.0f}"
                                  for i, (lo, hi) in enumerate(zip(report.length_min_mm, report.length_max_mm))))
    return "\n".join(lines)
