"""`cdpr run` against `cdpr sim --vendor other` in another process on a real SocketCAN vcan0: 16 drives
of a second vendor (its own identity and EDS, fixed PDO maps in another field order, remap refused).

The YAML names the vendor's identity and its EDS (tests/data/other_vendor.eds); the master reads the
fixed maps back and runs the cycle on them. A 6 s stride at the vcan SYNC (test_vcan_run.PERIOD_MS):
exit 0, the CAN log replayed by `cdpr replay` (from the YAML and the EDS), and at the end of the final hold the pose
from TPDOs + FK within 0.1 mm / 0.1 mrad of the commanded pose, as tests/test_vcan_run.py checks the
default drive. The vcan settings (wider SYNC-loss watch, TPDO deadline, missing-TPDO limit, master
consumer time) are test_vcan_run.py's, for the same reasons (one guest CPU for both processes).

Guest time: about 1 min (`cdpr run` 30-35 s, the replay 17 s). A run the guest stalled (tests/host_stall.py
`guest_stop`) is said and runs once more, which must then pass.
"""
from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from other_vendor import EDS, other_vendor_yaml

from bridge.canlog import load_log
from bridge.telemetry.readback import read_rrd
from tests.test_vcan_run import (
    ANG_TOL_RAD,
    HOLD_MIN_S,
    PERIOD_MS,
    POS_TOL_MM,
    RUN_TIMEOUT_S,
    SIM_HEARTBEAT_MS,
    SYNC_LOSS_PERIODS,
    constant_windows,
    guest_stall,
    kept_on_failure,
    pose_error,
    replay_to_rrd,
    sdo_write_u8,
    summary_int,
    vcan_config,
)
from tools.vcan.csp_master import OD_SYNC_LOSS_PERIODS, ROOT, cdpr_command, start_sim, stop_process

STRIDE_S = 6.0
pytestmark = [pytest.mark.vcan, pytest.mark.timeout(int(RUN_TIMEOUT_S + 2 * 120 + 60))]


def vendor_config(out: Path) -> Path:
    """test_vcan_run's vcan config for the other vendor's drives, its EDS beside it."""
    base = vcan_config(out)
    (out / EDS.name).write_text(EDS.read_text())
    path = out / "skatebot-vcan.yaml"   # the name kept_on_failure looks for
    path.write_text(other_vendor_yaml(base.read_text(), EDS.name))
    return path


def test_stride_on_vcan_with_the_other_vendors_drives(vcan_channel: str, tmp_path: Path, record_property) -> None:
    with kept_on_failure("vendor-stride", tmp_path):
        config = vendor_config(tmp_path)
        log, rrd = tmp_path / "vendor.log", tmp_path / "vendor.rrd"
        sim = start_sim(vcan_channel, config=config, heartbeat_ms=SIM_HEARTBEAT_MS, extra=("--vendor", "other"))
        try:
            sdo_write_u8(vcan_channel, OD_SYNC_LOSS_PERIODS, 0, SYNC_LOSS_PERIODS)
            cmd = [*cdpr_command(), "run", "--config", str(config), "--interface", "socketcan", "--channel",
                   vcan_channel, "--trajectory", "stride", "--duration", f"{STRIDE_S:g}", "--sync-ms", f"{PERIOD_MS:g}",
                   "--can-log", str(log), "--no-progress"]
            for attempt in (1, 2):   # a run the guest stalled is said and runs once more (test_vcan_run's rule)
                t0 = time.monotonic()
                p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
                wall = time.monotonic() - t0
                stall = guest_stall(p) if attempt == 1 else None
                if stall is None:
                    break
                print(f"vcan: the vendor run stopped on a guest stall ({stall[:140]}): once more")
        finally:
            sim_rc = stop_process(sim)
        (tmp_path / "vendor.stdout").write_text(p.stdout)
        (tmp_path / "vendor.stderr").write_text(p.stderr)
        assert p.returncode == 0, f"cdpr run exit {p.returncode}:\n{p.stdout[-2500:]}\n{p.stderr[-2500:]}"
        assert sim_rc == 0, f"cdpr sim exit {sim_rc} on SIGINT"
        cycles = summary_int(p.stdout, "cycles")
        record_property("vendor_cycles", str(cycles))
        record_property("vendor_missed_cycles", str(summary_int(p.stdout, "missed cycles")))
        record_property("vendor_cdpr_run_wall_s", f"{wall:.1f}")
        recs, stats = load_log(log)
        assert stats.bad_lines == 0
        # the other vendor's TPDO1: position actual first, then statusword (6 bytes), and no map was written
        ids = [r.arbitration_id for r in recs]
        assert sum(1 for i in ids if 0x181 <= i <= 0x190) >= 16 * cycles * 0.95
        downs = [r for r in recs if 0x601 <= r.arbitration_id <= 0x610 and r.data[0] >> 5 == 1]
        assert downs and not [r for r in downs if (r.data[2] in (0x16, 0x1A))], "a PDO map was written"
        replay_to_rrd(config, log, rrd)
        rec = read_rrd(rrd)
        ci, pose = rec.scalars("platform/pose")
        ct, target = rec.scalars("platform/pose_target")
        common, ia, ib = np.intersect1d(ci, ct, return_indices=True)
        pose, target = pose[ia], target[ib]
        assert len(common) >= cycles >= STRIDE_S * 1000 / PERIOD_MS
        assert np.ptp(target[:, :3], axis=0).max() > 50.0, "the commanded pose did not move"
        windows = constant_windows(common, target, int(round(HOLD_MIN_S * 1000 / PERIOD_MS)))
        assert windows and windows[-1][1] == len(common) - 1, f"not held at rest at the end: {windows[-3:]}"
        dp, da = pose_error(pose[-1], target[-1])
        record_property("vendor_settled_err_mm", f"{dp:.5f}")
        record_property("vendor_settled_err_mrad", f"{da:.5f}")
        print(f"other vendor stride: {cycles} cycles; settled {dp:.5f} mm, {da:.5f} mrad; cdpr run {wall:.1f} s")
        assert dp <= POS_TOL_MM and da <= ANG_TOL_RAD * 1e3, f"settled error {dp:.4f} mm, {da:.4f} mrad"
