"""Trajectories: C2 continuity (finite-difference second derivative), rest at the ends, velocity consistency."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from kinematics.trajectory import PosePath, SkatingStride, smoothstep5

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

TABLE1 = np.array([[142, 231, 1275, 0.120, 0.160, 0.210], [279, -361, 1342, 0.181, 0.239, 0.171],
                   [-299, 182, 1538, 0.117, 0.144, 0.253], [152, 203, 1603, 0.214, 0.233, 0.190],
                   [141, -179, 1751, 0.142, 0.214, 0.167]])


def _second_difference_jumps(traj: SkatingStride | PosePath, dt: float) -> tuple[float, float]:
    """Largest change of the FD acceleration between neighbouring samples, and the largest acceleration."""
    t = np.arange(0.0, traj.duration, dt)
    p = traj.sample(t)
    acc = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt ** 2
    return float(np.abs(np.diff(acc, axis=0)).max()), float(np.abs(acc).max())


def _c2_check(traj: SkatingStride | PosePath) -> None:
    """Acceleration jumps shrink with dt (continuous); a C1-only path would keep an O(1) jump."""
    j1, a1 = _second_difference_jumps(traj, 1e-3)
    j2, _ = _second_difference_jumps(traj, 5e-4)
    assert j1 < 0.02 * a1
    assert j2 < 0.6 * j1


def test_smoothstep_ends() -> None:
    s, ds = smoothstep5(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(s, [0, 0.5, 1])
    np.testing.assert_allclose(ds[[0, 2]], 0)


def test_stride_is_c2_and_starts_and_ends_at_rest() -> None:
    tr = SkatingStride(amplitude_mm=300, period_s=1.5, height_mm=60, tilt_rad=0.2, strides=2)
    assert tr.duration == pytest.approx(6.0)
    _c2_check(tr)
    np.testing.assert_allclose(tr.sample([0.0, tr.duration]), [tr.centre, tr.centre], atol=1e-9)
    np.testing.assert_allclose(tr.sample_velocity([0.0, tr.duration]), 0.0, atol=1e-9)
    p = tr.sample(np.linspace(0, tr.duration, 2001))
    assert np.abs(p[:, 1]).max() == pytest.approx(300, rel=0.02)        # amplitude reached
    assert p[:, 2].min() == pytest.approx(1500 - 60, abs=1.0)          # height dip
    assert np.abs(p[:, 3]).max() == pytest.approx(0.2, rel=0.02)       # tilt


@given(st.floats(50, 350), st.floats(0.8, 3.0), st.floats(0, 100), st.floats(0, 0.25), st.floats(0.0, 1.0))
@settings(max_examples=30, deadline=None)
def test_stride_velocity_matches_position(amp: float, period: float, height: float, tilt: float, u: float) -> None:
    tr = SkatingStride(amplitude_mm=amp, period_s=period, height_mm=height, tilt_rad=tilt, strides=1)
    t = 1e-3 + u * (tr.duration - 2e-3)
    h = 1e-6
    fd = (tr.sample(t + h) - tr.sample(t - h)) / (2 * h)
    np.testing.assert_allclose(tr.sample_velocity(t), fd, atol=1e-4 * max(amp, 1))


def test_path_through_table1_with_dwell() -> None:
    path = PosePath(TABLE1, dwell_s=0.5, max_speed_mm_s=300, max_rate_rad_s=0.3)
    _c2_check(path)
    for k, start in enumerate(path.leg_start_s):
        np.testing.assert_allclose(path.sample([start - 0.25, start])[0], TABLE1[k], atol=1e-9)   # dwelling
    np.testing.assert_allclose(path.sample(path.duration), [TABLE1[-1]], atol=1e-9)
    t = np.linspace(0, path.duration, 5001)
    v = path.sample_velocity(t)
    assert np.linalg.norm(v[:, :3], axis=1).max() <= 300 * (1 + 1e-9)
    assert np.abs(v[:, 3:]).max() <= 0.3 * (1 + 1e-9)
    fd = np.gradient(path.sample(t), t, axis=0)
    assert np.abs(fd - v)[1:-1, :3].max() < 1.0


def test_single_pose_path_and_bad_input() -> None:
    one = PosePath(TABLE1[:1], dwell_s=2.0)
    assert one.duration == 2.0
    np.testing.assert_allclose(one.sample([0.0, 1.0]), TABLE1[[0, 0]])
    with pytest.raises(ValueError, match=r"poses\[0, 1\]: expected a finite number"):
        PosePath(np.where(np.eye(5, 6, 1) > 0, np.nan, TABLE1))
    with pytest.raises(ValueError, match="dwell_s"):
        PosePath(TABLE1, dwell_s=[1.0, 2.0])
    with pytest.raises(ValueError, match="period_s"):
        SkatingStride(period_s=0.0)
    with pytest.raises(ValueError, match="t: expected finite"):
        SkatingStride().sample([np.nan])
