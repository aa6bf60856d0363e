"""The SYNC cycle end to end on python-can virtual with 16 simulated drives (lockstep rig, stepped
clock): a stride and the paper's Table 1 poses executed; settled pose from TPDOs + FK = commanded."""
from __future__ import annotations

import dataclasses
import subprocess

import numpy as np
import pytest
from needs import need_tool

from bridge.canlog import CanLogWriter, load_log
from bridge.config import load_config
from bridge.demo import run_on_rig
from bridge.trajectories import TABLE1_POSES, demo_stride
from kinematics.trajectory import PosePath

T = 0.01


@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


@pytest.fixture(scope="module")
def stride_run(cfg, tmp_path_factory):
    log_path = tmp_path_factory.mktemp("stride") / "stride.log"
    log = CanLogWriter(log_path, channel="vcan0")
    traj = demo_stride(cfg, 4.0, T)
    result, rig, lines = run_on_rig(cfg, traj, can_log=log)
    log.close()
    return result, rig, lines, log_path, traj


def test_stride_runs_clean_within_the_lag_bound(stride_run) -> None:
    result, rig, lines, _, _ = stride_run
    s = result.summary
    assert result.exit_code == 0 and result.reason is None, lines
    assert s["missed_cycles"] == 0 and s["missing_tpdo_cycles"] == 0
    assert s["peak_carriage_fraction"] >= 0.80
    assert 0 < s["track_max_mm"] <= s["bound_mm"]
    assert 0 < s["track_max_mrad"] <= s["bound_mrad"]
    # the lag-compensated residual stays far below the alarm threshold; with the drives' lag fed forward
    # the measured ropes are consistent too (the raw residual was 0.14 mm without: tests/test_windows.py)
    assert s["residual_comp_max_mm"] < 0.1 * load_config(None).fk["residual_alarm_mm"]
    assert s["residual_max_mm"] < 0.1 * load_config(None).fk["residual_alarm_mm"]
    assert s["track_max_mm"] <= 2.0
    assert s["tension_min_n"] >= 20.0 and s["tension_max_n"] <= 2000.0


def test_stride_settles_on_the_commanded_pose(stride_run) -> None:
    result, *_ = stride_run
    rec = result.stats.record.arrays()
    dp = np.linalg.norm(rec["pose"][-1, :3] - rec["pose_target"][-1, :3])
    da = np.linalg.norm(rec["pose"][-1, 3:] - rec["pose_target"][-1, 3:])
    assert dp < 0.1 and da < 1e-4
    assert result.stats.record.sent[-1] is False  # the hold phase sends no new targets


def test_drives_end_disabled_and_preoperational(stride_run) -> None:
    _, rig, *_ = stride_run
    for d in rig.net.drives.values():
        assert d.state.value == "switch on disabled"
        assert d.nmt.name == "PREOPERATIONAL"


def test_can_log_has_every_frame_and_log2asc_reads_it(stride_run, tmp_path) -> None:
    result, _, _, log_path, _ = stride_run
    recs, stats = load_log(log_path)
    assert stats.bad_lines == 0
    ids = [r.arbitration_id for r in recs]
    syncs = ids.count(0x080)
    assert syncs >= result.stats.cycles
    assert sum(1 for i in ids if 0x181 <= i <= 0x190) >= 16 * result.stats.cycles
    assert sum(1 for i in ids if 0x201 <= i <= 0x210) >= 16 * result.stats.cycles
    out = tmp_path / "stride.asc"
    log2asc = need_tool("log2asc", "can-utils")
    p = subprocess.run([log2asc, "-I", str(log_path), "-O", str(out), "vcan0"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    body = out.read_text().splitlines()
    assert sum(1 for line in body if " Rx " in line) == len(recs)


def test_table1_poses_reached_within_0p1_mm_and_mrad(cfg) -> None:
    # Table 1 pose 3 has gamma = 0.253 rad, just outside skatebot.yaml's workspace angle_rad 0.25
    cfg = dataclasses.replace(cfg, workspace={**cfg.workspace, "angle_rad": 0.26})
    traj = PosePath(TABLE1_POSES, dwell_s=0.4, max_speed_mm_s=400.0, max_rate_rad_s=0.5)
    result, _, lines = run_on_rig(cfg, traj)
    assert result.exit_code == 0, lines
    rec = result.stats.record.arrays()
    tau = rec["tau_s"] - result.ramp_s
    # the end of each dwell: settled for ≥ 0.3 s = 15 τ
    ends = [traj.leg_start_s[k] - 0.02 for k in range(len(traj.leg_s))] + [traj.duration]
    for k, t_end in enumerate(ends):
        i = int(np.flatnonzero(tau <= t_end + 1e-9)[-1])
        np.testing.assert_allclose(rec["pose_target"][i], TABLE1_POSES[k], atol=1e-9)
        err = rec["pose"][i] - TABLE1_POSES[k]
        assert np.linalg.norm(err[:3]) < 0.1, (k, err)
        assert np.linalg.norm(err[3:]) < 1e-4, (k, err)
