"""Drives on two real SocketCAN buses, vcan0 and vcan1, each program in its own process: `cdpr sim --bus 1`
(nodes 1-8 on vcan0) and `cdpr sim --bus 2` (nodes 9-16 on vcan1), then `cdpr commission identify` over
both buses, then `cdpr run` of a stride at a 20 ms SYNC on the identified copy, which names no interface
or channel on its command line: the YAML's `buses:` does. The CAN log holds both buses, each line with
its channel, and `cdpr replay` reads it back with one cycle per SYNC.

The vcan settings (wider SYNC-loss watch, TPDO deadline, missing-TPDO limit, master consumer time, SDO
timeout) are test_vcan_run.py's, for the same reasons (one guest CPU for every process).

Guest time: about 1.5 min (identify 15-20 s, the run 30-40 s, the replay 15 s).
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from tests.test_vcan_identify import IDENTIFY_TIMEOUT_S, STRIDE_S
from tests.test_vcan_run import (
    MISSING_TPDO_LIMIT,
    PERIOD_MS,
    REPLAY_TIMEOUT_S,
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

BUS1, BUS2 = tuple(range(1, 9)), tuple(range(9, 17))
pytestmark = [pytest.mark.vcan,
              pytest.mark.timeout(int(2 * IDENTIFY_TIMEOUT_S + 2 * RUN_TIMEOUT_S + REPLAY_TIMEOUT_S + 120))]


def two_bus_config(out: Path, first: str, second: str) -> Path:
    """test_vcan_run's vcan config with the drives split over `first` (nodes 1-8) and `second` (9-16)."""
    path = vcan_config(out)
    text = path.read_text() + (f"\nbuses:\n  - {{interface: socketcan, channel: {first}, nodes: \"1-8\"}}\n"
                               f"  - {{interface: socketcan, channel: {second}, nodes: \"9-16\"}}\n")
    two = out / "skatebot-two-buses.yaml"
    two.write_text(text)
    return two


def _once_more_on_a_guest_stall(cmd: list[str], which: str, timeout_s: float) -> subprocess.CompletedProcess[str]:
    """Run `cmd`; once more if the guest stalled it (tests/host_stall.py `guest_stop`), which is said."""
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    stop = guest_stall(p)
    if stop is not None:
        print(f"vcan: the two-bus {which} stopped on a guest stall ({stop[:120]}): once more")
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    return p


def test_identify_then_stride_on_two_buses(vcan_channel: str, vcan_second_channel: str, tmp_path: Path,
                                           record_property) -> None:
    with kept_on_failure("two_buses", tmp_path):
        config = two_bus_config(tmp_path, vcan_channel, vcan_second_channel)
        ident, log = tmp_path / "identified.yaml", tmp_path / "two.log"
        sims = [start_sim(vcan_channel, BUS1, config=config, heartbeat_ms=SIM_HEARTBEAT_MS, extra=("--bus", "1")),
                start_sim(vcan_second_channel, BUS2, config=config, heartbeat_ms=SIM_HEARTBEAT_MS,
                          extra=("--bus", "2"))]
        try:
            sdo_write_u8(vcan_channel, OD_SYNC_LOSS_PERIODS, 0, SYNC_LOSS_PERIODS, nodes=BUS1)
            sdo_write_u8(vcan_second_channel, OD_SYNC_LOSS_PERIODS, 0, SYNC_LOSS_PERIODS, nodes=BUS2)
            q = _once_more_on_a_guest_stall(
                [*cdpr_command(), "commission", "identify", "--config", str(config), "--sync-ms", f"{PERIOD_MS:g}",
                 "--yes", "--write-config", str(ident)], "identify", IDENTIFY_TIMEOUT_S)
            (tmp_path / "identify.stdout").write_text(q.stdout + q.stderr)
            assert q.returncode == 0, f"identify exit {q.returncode}:\n{q.stdout[-2500:]}\n{q.stderr[-2500:]}"
            assert "16 of 16 drive(s) identified at a 20 ms SYNC" in q.stdout + q.stderr, q.stdout[-2500:]
            assert f"2 buses: socketcan:{vcan_channel}" in q.stdout + q.stderr, q.stdout[:800]
            p = _once_more_on_a_guest_stall(
                [*cdpr_command(), "run", "--config", str(ident), "--trajectory", "stride", "--duration",
                 f"{STRIDE_S:g}", "--sync-ms", f"{PERIOD_MS:g}", "--can-log", str(log), "--no-progress"],
                "run", RUN_TIMEOUT_S)
            (tmp_path / "two.stdout").write_text(p.stdout)
            (tmp_path / "two.stderr").write_text(p.stderr)
        finally:
            codes = [stop_process(s) for s in sims]
        assert p.returncode == 0, f"cdpr run exit {p.returncode}:\n{p.stdout[-2500:]}\n{p.stderr[-2500:]}"
        assert re.search(r"^\s+result\s+ok", p.stdout, re.M), p.stdout[-2500:]
        missing = re.search(r"missing TPDOs (\d+)", p.stdout)
        assert missing is not None and int(missing.group(1)) <= MISSING_TPDO_LIMIT, p.stdout[-2500:]
        assert f"2 buses: socketcan:{vcan_channel}" in p.stdout + p.stderr
        assert codes == [0, 0], f"cdpr sim exit codes on SIGINT: {codes}"
        heads = {line.split()[1] for line in log.read_text().splitlines() if line.startswith("(")}
        assert heads == {vcan_channel, vcan_second_channel}, heads
        r = subprocess.run([*cdpr_command(), "replay", "--config", str(ident), "--summary", "--no-progress", str(log)],
                           cwd=ROOT, capture_output=True, text=True, timeout=REPLAY_TIMEOUT_S)
        assert r.returncode == 0, r.stdout + r.stderr
        assert f"2 buses ({vcan_channel}, {vcan_second_channel})" in r.stdout + r.stderr, r.stderr[-1500:]
        cycles = summary_int(p.stdout, "cycles")
        m = re.search(r"(\d+) SYNC cycles", r.stdout + r.stderr)
        assert m is not None, r.stderr[-1500:]
        replayed = int(m.group(1))
        # one replayed cycle per SYNC of the first bus (twice the cycles would be one per bus and SYNC)
        assert 0.95 * cycles <= replayed < 1.5 * cycles, (cycles, replayed)
        record_property("two_buses_cycles", str(cycles))
        record_property("two_buses_missing_tpdos", missing.group(1))
        print(f"two buses: identified 16 drives over {vcan_channel} + {vcan_second_channel}; stride {cycles} cycles, "
              f"{missing.group(1)} missing TPDOs; replay {replayed} SYNC cycles")
