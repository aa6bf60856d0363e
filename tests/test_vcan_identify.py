"""Drives the project did not write, on a real SocketCAN vcan0, each program in its own process:
`cdpr sim --dynamics MIXED` (a response that differs per axis and from the YAML's guess), then
`cdpr commission identify --sync-ms 20 --write-config`, then `cdpr run` on the identified copy at a
20 ms SYNC: a clean stride (0 missing TPDOs). Then a second run, into whose stride a 1 mm encoder jump
is injected on node 7 over SDO (object 0x2F00, as tests/test_vcan_master.py injects faults): it stops
with `fk_residual` or `following_error` on node 7, naming its rope.

The vcan settings (wider SYNC-loss watch, TPDO deadline, missing-TPDO limit, master consumer time) are
test_vcan_run.py's, for the same reasons (one guest CPU for all processes).

Guest time: about 2 min (identify 15 s, each run 30-40 s).
"""
from __future__ import annotations

import re
import subprocess
import threading
import time
from pathlib import Path

import canopen
import pytest

from tests.test_vcan_run import (
    MISSING_TPDO_LIMIT,
    PERIOD_MS,
    RUN_TIMEOUT_S,
    SIM_HEARTBEAT_MS,
    SYNC_LOSS_PERIODS,
    kept_on_failure,
    sdo_write_u8,
    summary_int,
    vcan_config,
)
from tools.vcan.csp_master import OD_SYNC_LOSS_PERIODS, ROOT, cdpr_command, start_sim, stop_process

# τ 8–25 ms over the nodes, linear interpolation with velocity feed-forward, one period of delay;
# nodes 9–12 a pure delay without interpolation, 13–16 a pure delay with it
MIXED = "tau_ms=8..25,delay=1,interp=linear,vff=on;9-12:tau_ms=0,interp=none,vff=off;13-16:tau_ms=0,vff=off"
JUMP_NODE = 7                  # τ 14.8 ms: e^(−20/14.8) = 26 % of a jump is left at the next SYNC
JUMP_COUNTS = 13107            # 1 mm of carriage
JUMP_AFTER_S = 3.5             # after the first progress line: past the ramp-in (≈ 1.6 s), inside the stride
STRIDE_S = 6.0
IDENTIFY_TIMEOUT_S = 120.0
pytestmark = [pytest.mark.vcan, pytest.mark.timeout(int(IDENTIFY_TIMEOUT_S + 2 * RUN_TIMEOUT_S + 120))]


def _identify(channel: str, config: Path, out: Path) -> Path:
    ident = out / "identified.yaml"
    cmd = [*cdpr_command(), "commission", "identify", "--config", str(config), "--interface", "socketcan",
           "--channel", channel, "--sync-ms", f"{PERIOD_MS:g}", "--yes", "--write-config", str(ident)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=IDENTIFY_TIMEOUT_S)
    (out / "identify.stdout").write_text(p.stdout)
    (out / "identify.stderr").write_text(p.stderr)
    assert p.returncode == 0, f"identify exit {p.returncode}:\n{p.stdout[-2500:]}\n{p.stderr[-2500:]}"
    assert re.search(r"16 of 16 drive\(s\) identified at a 20 ms SYNC", p.stdout + p.stderr), p.stdout[-2500:]
    return ident


def _run_cmd(channel: str, config: Path, log: Path, progress: bool) -> list[str]:
    return [*cdpr_command(), "run", "--config", str(config), "--interface", "socketcan", "--channel", channel,
            "--trajectory", "stride", "--duration", f"{STRIDE_S:g}", "--sync-ms", f"{PERIOD_MS:g}",
            "--can-log", str(log), *([] if progress else ["--no-progress"])]


def _inject_jump(channel: str) -> None:
    """The jump over SDO, from a second CANopen client (the run's master does no SDO while cycling)."""
    net = canopen.Network()
    net.connect(interface="socketcan", channel=channel)
    try:
        node = net.add_node(JUMP_NODE, canopen.ObjectDictionary())
        node.sdo.download(0x2F00, 0, f"kind=jump,counts={JUMP_COUNTS}".encode())
    finally:
        net.disconnect()


def _run_with_jump(channel: str, config: Path, out: Path) -> tuple[int, str, str]:
    """`cdpr run` with progress on stderr; the jump JUMP_AFTER_S after its first progress line."""
    p = subprocess.Popen(_run_cmd(channel, config, out / "jump.log", True), cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    err: list[str] = []
    started = threading.Event()

    def read_err() -> None:
        assert p.stderr is not None
        for line in p.stderr:
            err.append(line)
            if line.startswith("cycle "):
                started.set()
    reader = threading.Thread(target=read_err, daemon=True)
    reader.start()
    try:
        t_end = time.monotonic() + RUN_TIMEOUT_S
        while not started.wait(0.2) and p.poll() is None and time.monotonic() < t_end:
            pass
        if started.is_set():
            time.sleep(JUMP_AFTER_S)
            _inject_jump(channel)
        stdout, _ = p.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    reader.join(5.0)
    return p.returncode, stdout, "".join(err)


def test_identify_then_run_on_drives_unlike_the_yaml_and_catch_a_jump(vcan_channel: str, tmp_path: Path,
                                                                      record_property) -> None:
    with kept_on_failure("identify", tmp_path):
        config = vcan_config(tmp_path)
        sim = start_sim(vcan_channel, config=config, heartbeat_ms=SIM_HEARTBEAT_MS, extra=("--dynamics", MIXED))
        try:
            sdo_write_u8(vcan_channel, OD_SYNC_LOSS_PERIODS, 0, SYNC_LOSS_PERIODS)
            ident = _identify(vcan_channel, config, tmp_path)
            p = subprocess.run(_run_cmd(vcan_channel, ident, tmp_path / "clean.log", False), cwd=ROOT,
                               capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
            (tmp_path / "clean.stdout").write_text(p.stdout)
            (tmp_path / "clean.stderr").write_text(p.stderr)
            code, stdout, stderr = _run_with_jump(vcan_channel, ident, tmp_path)
            (tmp_path / "jump.stdout").write_text(stdout)
            (tmp_path / "jump.stderr").write_text(stderr)
        finally:
            sim_rc = stop_process(sim)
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
        assert sim_rc == 0, f"cdpr sim exit {sim_rc} on SIGINT"
        print(f"identified 16 drives at 20 ms; clean stride: {summary_int(p.stdout, 'cycles')} cycles, "
              f"{missing.group(1)} missing TPDOs; jump: {stop}")
