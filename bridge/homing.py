"""Where the carriages are when homed: their allocated positions at the configured home pose.

Homing method 35 sets each drive's position to its home offset (0x607C) where it stands. The
platform sits in its jig at `carriages.home_pose` then, so each carriage's home offset is its
minimum-norm allocation at that pose (plus `drives.homing.offset_mm`). The simulator powers up
there too, so `cdpr sim` and `cdpr run` agree without hand-set offsets.
"""
from __future__ import annotations

import numpy as np

from bridge.allocation import Allocator
from bridge.config import Config
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics


def home_pose(cfg: Config) -> np.ndarray:
    """The platform pose at homing, [x, y, z (mm), α, β, γ (rad)]."""
    return np.asarray(cfg.carriages["home_pose"], dtype=float)


def home_positions_mm(cfg: Config, pose: np.ndarray | None = None) -> np.ndarray:
    """Carriage positions (node order, mm) that hold `pose` (default: the home pose), minimum-norm split."""
    q = home_pose(cfg) if pose is None else np.asarray(pose, dtype=float)
    return Allocator.from_config(cfg).allocate(inverse_kinematics(Geometry.from_dict(cfg.geometry), q))


def home_offsets_counts(cfg: Config) -> dict[int, int]:
    """node → home offset 0x607C in counts: the home position plus `drives.homing.offset_mm`."""
    off_mm = float(cfg.drives.get("homing", {}).get("offset_mm", 0.0) or 0.0)
    s = home_positions_mm(cfg)
    return {c.node: int(round((s[j] + off_mm) * c.counts_per_mm)) for j, c in enumerate(cfg.carriage_list)}
