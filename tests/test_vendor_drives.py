"""16 drives of a second vendor (the simulator's `--vendor other`: its own identity and EDS, fixed PDO
maps in another field order, remap refused) on python-can `virtual`: `cdpr commission check`, `write`,
`home`, then `cdpr run` (a stride); the same trajectory on the default drive and on the other vendor's
ends on the same measured pose; `cdpr replay` of the run's CAN log decodes the other field order."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from other_vendor import VendorSim, other_vendor_config

from bridge.canlog import CanLogWriter, load_log
from bridge.config import load_config
from bridge.demo import run_on_rig
from bridge.replay import LogReplayer
from bridge.trajectories import demo_stride
from drivers.sim.objects import OTHER
from tests.host_stall import host_stop
from tools.cli import main

T = 0.01
POS_TOL_MM, ANG_TOL_MRAD = 0.1, 0.1


@pytest.fixture(scope="module")
def other_cfg(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return other_vendor_config(tmp_path_factory.mktemp("other"))


def _commission(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(["commission", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_commission_check_write_home_on_16_drives_of_the_other_vendor(other_cfg: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    cfg = load_config(other_cfg)
    sim = VendorSim(cfg, "other")
    try:
        code, out, _ = _commission(capsys, *sim.args("scan", "--config", str(other_cfg)))
        assert code == 0 and "16 of 16 expected drives ok" in out and f"0x{OTHER.vendor_id:08X}" in out
        code, out, _ = _commission(capsys, *sim.args("check", "--config", str(other_cfg)))
        assert code == 1 and "`cdpr commission write` sets them" in out   # heartbeats, limits … not yet set
        assert "run on their own PDO maps: RPDO1 (0x1600) 0x607A, 0x6040; TPDO1 (0x1A00) 0x6064, 0x6041; " \
               "TPDO2 (0x1A01) 0x6077, 0x60F4 (EDS other_vendor.eds)" in out
        assert not re.search(r"^\d+\s+0x1[6A]0", out, re.MULTILINE)   # no mapping object is wanted
        assert ("quick-stop deceleration 0x6085: node(s) 1-16 keep the fixed value (their EDS or PDO maps cannot "
                "carry it)") in out
        code, out, err = _commission(capsys, *sim.args("write", "--config", str(other_cfg)))
        assert code == 0, err
        assert "verified" in out and "nodes 1-16" not in err
        code, out, _ = _commission(capsys, *sim.args("check", "--config", str(other_cfg)))
        assert code == 0 and "configuration matches the YAML" in out
        code, out, err = _commission(capsys, *sim.args("fault-reset", "--config", str(other_cfg)))  # after `write`
        assert code == 0, err
        code, out, err = _commission(capsys, *sim.args("home", "--config", str(other_cfg)))
        assert code == 0, err
        assert "homing method 35: 16 of 16" in out
        assert all(d.params.vendor == "other" and d.read_value((0x1A00, 1)) == 0x60640020
                   for d in sim.net.drives.values())
    finally:
        sim.close()


def test_cdpr_run_stride_on_the_other_vendor_and_its_replay(other_cfg: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Real time, the simulator on a thread of this process: on this shared 2-core machine a host stall
    can hold both for tens of ms, so 5 TPDOs in a row (not 3) make a missing drive here. A run that a
    longer host stall stopped (tests/host_stall.py: the master's own stop working) is said and runs once
    more, which must then pass."""
    text, n = re.subn(r"(?m)^  missing_tpdo_limit: *3\b", "  missing_tpdo_limit: 5", other_cfg.read_text())
    assert n == 1, "no single bus.missing_tpdo_limit: 3 line"
    path = tmp_path / other_cfg.name
    path.write_text(text)
    (tmp_path / OTHER.eds_file).write_text((other_cfg.parent / OTHER.eds_file).read_text())
    cfg = load_config(path)
    log = tmp_path / "run.log"
    for attempt in range(2):
        sim = VendorSim(cfg, "other", rt_priority=20)
        try:
            code = main(["run", "--config", str(path), *sim.args(), "--trajectory", "stride", "--duration", "3",
                         "--no-progress", "--can-log", str(log)])
        finally:
            sim.close()
        out, err = capsys.readouterr()
        stall = host_stop(code, err, sim.net.answers.late)
        if attempt == 0 and stall:
            print(f"test_vendor_drives: the run stopped on a host stall ({stall}; {err.splitlines()[-1][:120]}): "
                  "once more")
            continue
        break
    assert code == 0, err[-2000:]
    assert "cdpr run summary:" in out and re.search(r"result\s+ok", out), out[-2000:]
    # the bus load checked again with the drives' own (fixed, reordered) maps, once they were read back
    assert "bus load with the drives' own PDO maps: bus load 33.3-40.3 %" in err, err[-2000:]
    recs, stats = load_log(log)
    assert stats.bad_lines == 0
    cols, _, res = LogReplayer(cfg).run(iter(recs))
    assert res.undecodable == {} and res.drives[1].tpdo1 >= 300 and res.drives[1].tpdo2 >= 30
    # at rest at the end: the pose from the replayed TPDOs (position first, then statusword) is the commanded one
    dp = np.linalg.norm(cols.pose[-1, :3] - cols.pose_target[-1, :3])
    da = np.linalg.norm(cols.pose[-1, 3:] - cols.pose_target[-1, 3:]) * 1e3
    assert dp < POS_TOL_MM and da < ANG_TOL_MRAD, (dp, da)
    assert (cols.drive_states[-1] == "switch on disabled").all()


def test_same_trajectory_same_settled_pose_on_both_vendors(other_cfg: Path, tmp_path: Path) -> None:
    cfg_d, cfg_o = load_config(None), load_config(other_cfg)
    traj = demo_stride(cfg_d, 3.0, T)
    final = {}
    for name, cfg, vendor in (("cdpr", cfg_d, "cdpr"), ("other", cfg_o, "other")):
        log = CanLogWriter(tmp_path / f"{name}.log", channel="vcan0")
        result, rig, lines = run_on_rig(cfg, traj, vendor=vendor, can_log=log)
        log.close()
        assert result.exit_code == 0 and result.reason is None, lines
        rec = result.stats.record.arrays()
        final[name] = rec["pose"][-1]
        if vendor == "other":
            assert all(d.params.vendor == "other" for d in rig.net.drives.values())
            cols, _, res = LogReplayer(cfg).run(iter(load_log(tmp_path / f"{name}.log")[0]))
            assert res.undecodable == {}
            np.testing.assert_allclose(cols.pose[-1], rec["pose"][-1], rtol=0, atol=1e-9)
    d = final["other"] - final["cdpr"]
    dp, da = float(np.linalg.norm(d[:3])), float(np.linalg.norm(d[3:]) * 1e3)
    print(f"settled pose, other vendor - default drive: {dp:.2e} mm, {da:.2e} mrad")
    assert dp <= POS_TOL_MM and da <= ANG_TOL_MRAD
