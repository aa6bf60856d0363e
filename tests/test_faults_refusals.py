"""Refusals before motion (pre-flight: pose outside the workspace, infeasible load — no frame at all on
the bus), SIGINT as a controlled stop (exit 130), and the residual alarm's sensitivity on every carriage."""
from __future__ import annotations

import dataclasses
import os
import signal

import numpy as np
import pytest

from bridge.allocation import Allocator
from bridge.canlog import CanLogWriter, load_log
from bridge.config import load_config
from bridge.demo import run_on_rig
from bridge.preflight import PreflightError
from bridge.residual import LagModel
from bridge.trajectories import demo_stride
from kinematics.forward import forward_kinematics
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.trajectory import PosePath

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

T = 0.01


@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


def _refused(cfg, traj, tmp_path):
    path = tmp_path / "refused.log"
    log = CanLogWriter(path, channel="vcan0")
    with pytest.raises(PreflightError) as ei:
        run_on_rig(cfg, traj, can_log=log)
    log.close()
    recs, _ = load_log(path)
    assert not any(0x201 <= r.arbitration_id <= 0x27F for r in recs)  # no RPDO, no target ever sent
    assert recs == []  # refused before boot: nothing at all went on the bus
    return ei.value


def test_pose_outside_workspace_refused_before_motion(cfg, tmp_path) -> None:
    traj = PosePath([[0, 0, 1500, 0, 0, 0], [0, 0, 1900, 0, 0, 0]], dwell_s=0.2)
    err = _refused(cfg, traj, tmp_path)
    assert "z" in str(err) and "workspace" in str(err)
    assert err.time_s is not None and 0.2 < err.time_s < traj.duration


def test_infeasible_load_refused_before_motion(cfg, tmp_path) -> None:
    heavy = dataclasses.replace(cfg, loads={**cfg.loads, "athlete": {**cfg.loads["athlete"], "mass_kg": 5000.0}})
    traj = PosePath([[0, 0, 1500, 0, 0, 0]], dwell_s=0.5)
    err = _refused(heavy, traj, tmp_path)
    assert "tension" in str(err).lower() or "wrench" in str(err).lower() or "load" in str(err).lower()


def test_sigint_is_a_controlled_stop(cfg) -> None:
    fired = {}

    def interrupt(rig, runner, k):
        if "k" not in fired and runner.tau_s > 2.5:
            fired["k"] = k
            os.kill(os.getpid(), signal.SIGINT)
    result, rig, lines = run_on_rig(cfg, demo_stride(cfg, 3.0, T), rig_hooks=[interrupt])
    assert result.exit_code == 130
    assert result.reason.cause == "interrupted" and "SIGINT" in result.reason.detail
    rec = result.stats.record.arrays()
    assert result.stats.trip_cycle <= fired["k"] + 1
    assert rec["rate"][-1] == 0.0 and result.stats.ramp_start_cycle <= fired["k"] + 2
    assert all(d.state.value == "switch on disabled" for d in rig.net.drives.values())


def test_residual_sees_a_half_mm_carriage_slip_on_every_carriage(cfg) -> None:
    """Offline, over a whole stride: the lag model tracks the drive exactly, so the compensated
    residual is ~quantisation; a 0.5 mm carriage jump (1 mm of rope), seen at e^(−T/τ) of its size
    one cycle later, exceeds the alarm on every carriage at every 10th sample."""
    geom = Geometry.from_dict(cfg.geometry)
    alloc = Allocator.from_config(cfg)
    alarm = load_config(None).fk["residual_alarm_mm"]
    traj = demo_stride(cfg, 4.0, T)
    t = np.arange(0.0, traj.duration, T)
    q = traj.sample(t)
    s_cmd = alloc.allocate(inverse_kinematics(geom, q))
    n = len(cfg.nodes)
    model = LagModel(np.full(n, 0.02), T, np.full(n, 250.0), np.full(n, 5000.0))
    plant = LagModel(np.full(n, 0.02), T, np.full(n, 250.0), np.full(n, 5000.0))
    model.reset(s_cmd[0])
    plant.reset(s_cmd[0])
    worst = np.inf
    quiet = 0.0
    for k in range(1, len(t)):
        pred = model.step(s_cmd[k]).copy()
        meas = np.round(plant.step(s_cmd[k]) * 13107.2) / 13107.2
        l = alloc.lengths_from_carriages(meas + s_cmd[k] - pred)
        quiet = max(quiet, forward_kinematics(geom, l, q[k]).residual_mm)
        if k % 10:
            continue
        for j in range(n):
            slipped = meas.copy()
            slipped[j] += 0.5 * np.exp(-T / 0.02)
            l = alloc.lengths_from_carriages(slipped + s_cmd[k] - pred)
            worst = min(worst, forward_kinematics(geom, l, q[k]).residual_mm)
    print(f"compensated residual in motion max {quiet:.2e} mm; 0.5 mm slip min {worst:.4f} mm")
    assert quiet < 0.01 * alarm
    assert worst > alarm, f"smallest residual of a 0.5 mm slip {worst:.4f} mm vs alarm {alarm} mm"
