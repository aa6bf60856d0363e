"""Drives the project did not write, on a real SocketCAN vcan0, each program in its own process:
`cdpr sim --dynamics MIXED` (a response that differs per axis and from the YAML's guess), then
`cdpr commission identify --write-config` and `cdpr run` on the identified copy, both at the vcan SYNC
(test_vcan_run.PERIOD_MS): a clean stride (0 missing TPDOs). Then a second run on a fresh `cdpr sim` that
jumps node 7's encoder by 3 mm on its own, 4 s after node 7 first moves (2.4 s into the stride, wherever
the guest's timing puts the start): it stops with `fk_residual` or `following_error` on node 7, naming its rope.

The jump's size is set by what a master sampling every T can see of it: node 7's position loop (τ 14.8 ms)
takes the glitch out within a period, and at T = 40 ms e^(−40/14.8) = 6.7 % of it is left at the next
SYNC. 3 mm leaves 0.2 mm there, near what 1 mm leaves at 20 ms (0.26 mm); 1 mm would leave 0.07 mm,
which the FK spreads over 16 ropes to about the 0.03 mm alarm. 3 mm stays inside the drive's own 0x6065
window (1 mm + the 5 mm lag allowance), so the drive does not fault first and the master's check is judged.

The vcan settings (wider SYNC-loss watch, TPDO deadline, missing-TPDO limit, master consumer time, SDO
timeout) are test_vcan_run.py's, for the same reasons (one guest CPU for all processes).

Guest time: about 2 min (identify 15 s, each run 30-40 s).
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from tests.test_vcan_run import (
    MISSING_TPDO_LIMIT,
    PERIOD_MS,
    RUN_TIMEOUT_S,
    SIM_HEARTBEAT_MS,
    SYNC_LOSS_PERIODS,
    guest_stall,
    kept_on_failure,
    sdo_write_u8,
    summary_int,
    vcan_config,
)
from tools.vcan.csp_master import OD_SYNC_LOSS_PERIODS, ROOT, cdpr_command, start_sim, stop_process

# τ 8–25 ms over the nodes, linear interpolation with velocity feed-forward, one period of delay;
# nodes 9–12 a pure delay without interpolation, 13–16 a pure delay with it
MIXED = "tau_ms=8..25,delay=1,interp=linear,vff=on;9-12:tau_ms=0,interp=none,vff=off;13-16:tau_ms=0,vff=off"
JUMP_NODE = 7                  # τ 14.8 ms: e^(−40/14.8) = 6.7 % of a jump is left at the next SYNC
JUMP_COUNTS = 3 * 13107        # 3 mm of carriage (module docstring)
JUMP_AT_S = 4.0                # after node 7 first moves in operation enabled (`from=motion`): its ramp-in
                               # (1.6 s) and 2.4 s of the stride come before
JUMP_STRIDE_S = 6.0
STRIDE_S = 6.0
IDENTIFY_TIMEOUT_S = 120.0
pytestmark = [pytest.mark.vcan, pytest.mark.timeout(int(IDENTIFY_TIMEOUT_S + 2 * RUN_TIMEOUT_S + 120))]


def _identify(channel: str, config: Path, out: Path, record_property) -> Path:
    """`cdpr commission identify --write-config`; once more if the guest starved it (`_guest_stall`)."""
    ident = out / "identified.yaml"
    cmd = [*cdpr_command(), "commission", "identify", "--config", str(config), "--interface", "socketcan",
           "--channel", channel, "--sync-ms", f"{PERIOD_MS:g}", "--yes", "--write-config", str(ident)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=IDENTIFY_TIMEOUT_S)
    if _guest_stall(p, record_property, "identify"):
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=IDENTIFY_TIMEOUT_S)
    (out / "identify.stdout").write_text(p.stdout)
    (out / "identify.stderr").write_text(p.stderr)
    assert p.returncode == 0, f"identify exit {p.returncode}:\n{p.stdout[-2500:]}\n{p.stderr[-2500:]}"
    assert f"16 of 16 drive(s) identified at a {PERIOD_MS:g} ms SYNC" in p.stdout + p.stderr, p.stdout[-2500:]
    return ident


def _run_cmd(channel: str, config: Path, log: Path, progress: bool, stride_s: float = STRIDE_S) -> list[str]:
    return [*cdpr_command(), "run", "--config", str(config), "--interface", "socketcan", "--channel", channel,
            "--trajectory", "stride", "--duration", f"{stride_s:g}", "--sync-ms", f"{PERIOD_MS:g}",
            "--can-log", str(log), *([] if progress else ["--no-progress"])]


def _run_with_jump(channel: str, config: Path, out: Path) -> subprocess.CompletedProcess[str]:
    """A second `cdpr sim` with the jump scheduled JUMP_AT_S after node 7 first moves (its ramp-in and the
    first of the stride come before), then `cdpr run`. The jump comes from the
    simulator itself: an SDO from this process during the run would be a second master, and stop it."""
    jump = f"node={JUMP_NODE},kind=jump,counts={JUMP_COUNTS},at={JUMP_AT_S:g},from=motion"
    sim = start_sim(channel, config=config, heartbeat_ms=SIM_HEARTBEAT_MS, extra=("--dynamics", MIXED, "--fault", jump))
    try:
        sdo_write_u8(channel, OD_SYNC_LOSS_PERIODS, 0, SYNC_LOSS_PERIODS)
        return subprocess.run(_run_cmd(channel, config, out / "jump.log", False, JUMP_STRIDE_S), cwd=ROOT,
                              capture_output=True,
                              text=True, timeout=RUN_TIMEOUT_S)
    finally:
        stop_process(sim)


def _guest_stall(p: subprocess.CompletedProcess[str], record_property, which: str) -> bool:
    """Whether command `which` stopped on a guest stall (tests/host_stall.py `guest_stop`: the master's
    stop or identify's own refusal worked, nothing is said of the drives); said, so that it runs once more."""
    stop = guest_stall(p)
    if stop is None:
        return False
    print(f"vcan: the {which} run stopped on a guest stall ({stop[:120]}): once more")
    record_property(f"identify_{which}_guest_stall", stop[:120])
    return True


def test_identify_then_run_on_drives_unlike_the_yaml_and_catch_a_jump(vcan_channel: str, tmp_path: Path,
                                                                      record_property) -> None:
    with kept_on_failure("identify", tmp_path):
        config = vcan_config(tmp_path)
        sim = start_sim(vcan_channel, config=config, heartbeat_ms=SIM_HEARTBEAT_MS, extra=("--dynamics", MIXED))
        try:
            sdo_write_u8(vcan_channel, OD_SYNC_LOSS_PERIODS, 0, SYNC_LOSS_PERIODS)
            ident = _identify(vcan_channel, config, tmp_path, record_property)
            p = subprocess.run(_run_cmd(vcan_channel, ident, tmp_path / "clean.log", False), cwd=ROOT,
                               capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
            if _guest_stall(p, record_property, "clean"):
                p = subprocess.run(_run_cmd(vcan_channel, ident, tmp_path / "clean.log", False), cwd=ROOT,
                                   capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
            (tmp_path / "clean.stdout").write_text(p.stdout)
            (tmp_path / "clean.stderr").write_text(p.stderr)
        finally:
            sim_rc = stop_process(sim)
        j = _run_with_jump(vcan_channel, ident, tmp_path)
        if _guest_stall(j, record_property, "jump"):
            j = _run_with_jump(vcan_channel, ident, tmp_path)
        code, stdout, stderr = j.returncode, j.stdout, j.stderr
        (tmp_path / "jump.stdout").write_text(stdout)
        (tmp_path / "jump.stderr").write_text(stderr)
        assert p.returncode == 0, f"cdpr run exit {p.returncode}:\n{p.stdout[-2500:]}\n{p.stderr[-2500:]}"
        assert "result                           ok" in p.stdout or re.search(r"^\s+result\s+ok", p.stdout, re.M)
        missing = re.search(r"missing TPDOs (\d+)", p.stdout)
        assert missing is not None and int(missing.group(1)) <= MISSING_TPDO_LIMIT, p.stdout[-2500:]
        record_property("identify_clean_cycles", str(summary_int(p.stdout, "cycles")))
        record_property("identify_clean_missing_tpdos", missing.group(1))
        assert code == 3, f"jump run exit {code}:\n{stdout[-2500:]}\n{stderr[-2500:]}"
        stop = next((x for x in (stdout + stderr).splitlines() if x.startswith("stopped: ")), "")
        assert re.match(rf"stopped: (fk_residual|following_error) on node {JUMP_NODE}\b", stop), stop
        assert f"rope {(JUMP_NODE + 1) // 2}" in stop, stop
        record_property("identify_jump_stop", stop.split(" — ")[0][:160])
        assert sim_rc == 0, f"cdpr sim exit {sim_rc} on SIGINT"
        print(f"identified 16 drives at {PERIOD_MS:g} ms; clean stride: {summary_int(p.stdout, 'cycles')} cycles, "
              f"{missing.group(1)} missing TPDOs; jump: {stop}")
