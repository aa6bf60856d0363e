"""Drives on two real SocketCAN buses, vcan0 and vcan1, each program in its own process: `cdpr sim --bus 1`
(nodes 1-8 on vcan0) and `cdpr sim --bus 2` (nodes 9-16 on vcan1), then `cdpr commission identify` over
both buses, then `cdpr run` of a stride at a 40 ms SYNC on the identified copy, which names no interface
or channel on its command line: the YAML's `buses:` does. The CAN log holds both buses, each line with
its channel, and `cdpr replay` reads it back with one cycle per SYNC, to the live poses.

The vcan settings (wider SYNC-loss watch, TPDO deadline, missing-TPDO limit, master consumer time, SDO
timeout) are test_vcan_run.py's, for the same reasons (one guest CPU for every process).

The SYNC is test_vcan_run.py's (40 ms): three processes share the guest's one CPU, and at 20 ms the
master's cycle work in the guest was 27-30 ms mean a cycle (every clock read and frame a system call
there), so most SYNCs went out late and the runs stopped on the guest. Identify and the run use it alike.

Guest time: about 1.5 min (identify 15-20 s, the run 30-40 s, the replay 15 s, the pose comparison 10 s).
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from bridge.config import load_config
from tests.test_demo_replay import check, compare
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
FAULT_AT_S = 3.0      # after each node's first move in operation enabled: its ramp-in (1.6 s), then the stride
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


def _start_sims(first: str, second: str, config: Path, second_extra: tuple[str, ...] = ()) -> list:
    """`cdpr sim --bus 1` on `first` and `--bus 2` on `second` (with `second_extra`), each its own process,
    the SYNC-loss watch widened as test_vcan_run's."""
    sims = [start_sim(first, BUS1, config=config, heartbeat_ms=SIM_HEARTBEAT_MS, extra=("--bus", "1"))]
    try:
        sims.append(start_sim(second, BUS2, config=config, heartbeat_ms=SIM_HEARTBEAT_MS,
                              extra=("--bus", "2", *second_extra)))
        sdo_write_u8(first, OD_SYNC_LOSS_PERIODS, 0, SYNC_LOSS_PERIODS, nodes=BUS1)
        sdo_write_u8(second, OD_SYNC_LOSS_PERIODS, 0, SYNC_LOSS_PERIODS, nodes=BUS2)
    except BaseException:
        for p in sims:
            stop_process(p)
        raise
    return sims


def _stride(config: Path, log: Path, rrd: Path | None = None) -> list[str]:
    return [*cdpr_command(), "run", "--config", str(config), "--trajectory", "stride", "--duration", f"{STRIDE_S:g}",
            "--sync-ms", f"{PERIOD_MS:g}", "--can-log", str(log), "--no-progress",
            *(["--rrd", str(rrd)] if rrd is not None else [])]


Run = subprocess.CompletedProcess[str]


def _once_more_on_a_guest_stall(cmd: list[str], which: str, timeout_s: float) -> tuple[Run, Run | None]:
    """Run `cmd`; once more if the guest stalled it (tests/host_stall.py `guest_stop`), which is said.
    Returns (the last run, the first where there were two)."""
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    stop = guest_stall(p)
    if stop is None:
        return p, None
    print(f"vcan: the two-bus {which} stopped on a guest stall ({stop[:120]}): once more")
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s), p


def test_identify_then_stride_on_two_buses(vcan_channel: str, vcan_second_channel: str, tmp_path: Path,
                                           record_property) -> None:
    with kept_on_failure("two_buses", tmp_path):
        config = two_bus_config(tmp_path, vcan_channel, vcan_second_channel)
        ident, log = tmp_path / "identified.yaml", tmp_path / "two.log"
        sims = _start_sims(vcan_channel, vcan_second_channel, config)
        try:
            q, _ = _once_more_on_a_guest_stall(
                [*cdpr_command(), "commission", "identify", "--config", str(config), "--sync-ms", f"{PERIOD_MS:g}",
                 "--yes", "--write-config", str(ident)], "identify", IDENTIFY_TIMEOUT_S)
            (tmp_path / "identify.stdout").write_text(q.stdout + q.stderr)
            assert q.returncode == 0, f"identify exit {q.returncode}:\n{q.stdout[-2500:]}\n{q.stderr[-2500:]}"
            assert f"16 of 16 drive(s) identified at a {PERIOD_MS:g} ms SYNC" in q.stdout + q.stderr, q.stdout[-2500:]
            assert f"2 buses: socketcan:{vcan_channel}" in q.stdout + q.stderr, q.stdout[:800]
            p, first = _once_more_on_a_guest_stall(_stride(ident, log, tmp_path / "live.rrd"), "run", RUN_TIMEOUT_S)
            (tmp_path / "two.stdout").write_text(p.stdout)
            (tmp_path / "two.stderr").write_text(p.stderr)
        finally:
            codes = [stop_process(s) for s in sims]
        stalled = guest_stall(p)
        if stalled is not None and first is not None and "cdpr run summary:" not in p.stdout:
            p = first   # the once-more run stopped before it moved: the log and recording are the first run's
        missing = re.search(r"missing TPDOs (\d+)", p.stdout)
        assert missing is not None, p.stdout[-2500:]
        if stalled is None:
            assert p.returncode == 0, f"cdpr run exit {p.returncode}:\n{p.stdout[-2500:]}\n{p.stderr[-2500:]}"
            assert re.search(r"^\s+result\s+ok", p.stdout, re.M), p.stdout[-2500:]
            assert int(missing.group(1)) <= MISSING_TPDO_LIMIT, p.stdout[-2500:]
        else:   # the once-more run too: a clean end is not for this guest to give; the log and replay still are
            print(f"vcan: the two-bus run stopped on a guest stall again ({stalled[:140]}): its clean end is not "
                  "judged; both buses in the log and its replay to the live poses still are")
            record_property("two_buses_guest_stall", stalled[:140])
            assert p.returncode == 3, f"cdpr run exit {p.returncode}:\n{p.stdout[-2500:]}\n{p.stderr[-2500:]}"
        assert f"2 buses: socketcan:{vcan_channel}" in p.stdout + p.stderr
        assert codes == [0, 0], f"cdpr sim exit codes on SIGINT: {codes}"
        heads = {line.split()[1] for line in log.read_text().splitlines() if line.startswith("(")}
        assert heads == {vcan_channel, vcan_second_channel}, heads
        r = subprocess.run([*cdpr_command(), "replay", "--config", str(ident), "--no-progress",
                            "-o", str(tmp_path / "replay.rrd"), str(log)],
                           cwd=ROOT, capture_output=True, text=True, timeout=REPLAY_TIMEOUT_S)
        assert r.returncode == 0, r.stdout + r.stderr
        assert f"2 buses ({vcan_channel}, {vcan_second_channel})" in r.stdout + r.stderr, r.stderr[-1500:]
        cycles = summary_int(p.stdout, "cycles")
        m = re.search(r"(\d+) SYNC cycles", r.stdout + r.stderr)
        assert m is not None, r.stderr[-1500:]
        replayed = int(m.group(1))
        # one replayed cycle per SYNC of the first bus (twice the cycles would be one per bus and SYNC)
        assert 0.95 * cycles <= replayed < 1.5 * cycles, (cycles, replayed)
        # the log replays to the live poses, cycle by cycle (a cycle the live side estimated, and those
        # settling after it, are left out as in the single-bus replay tests)
        c = compare(tmp_path / "live.rrd", tmp_path / "replay.rrd", load_config(ident))
        check(c, max_estimated=0.05, min_cycles=int(STRIDE_S * 1000 / PERIOD_MS))
        record_property("two_buses_cycles", str(cycles))
        record_property("two_buses_replayed_poses", f"{c.compared} cycles equal, max {c.max_pos_mm:.2g} mm, "
                                                    f"{c.max_ang_rad:.2g} rad")
        record_property("two_buses_missing_tpdos", missing.group(1))
        print(f"two buses: identified 16 drives over {vcan_channel} + {vcan_second_channel}; stride {cycles} cycles, "
              f"{missing.group(1)} missing TPDOs; replay {replayed} SYNC cycles, poses of {c.compared} cycles equal "
              f"(max {c.max_pos_mm:.2g} mm, {c.max_ang_rad:.2g} rad)")


def _faulted_run(first: str, second: str, out: Path, faults: list[str], name: str) -> subprocess.CompletedProcess[str]:
    """A stride over both buses with `faults` scheduled in bus 2's `cdpr sim` (each `from=motion`); once
    more, with fresh simulators, if the guest stalled it."""
    config = two_bus_config(out, first, second)
    extra = tuple(x for f in faults for x in ("--fault", f))
    for attempt in (1, 2):
        sims = _start_sims(first, second, config, extra)
        try:
            p = subprocess.run(_stride(config, out / f"{name}.log"), cwd=ROOT, capture_output=True, text=True,
                               timeout=RUN_TIMEOUT_S)
        finally:
            for s in sims:
                stop_process(s)
        (out / f"{name}.stdout").write_text(p.stdout)
        (out / f"{name}.stderr").write_text(p.stderr)
        stop = guest_stall(p)
        if stop is None or attempt == 2:
            return p
        print(f"vcan: the two-bus {name} run stopped on a guest stall ({stop[:120]}): once more")
    raise AssertionError("unreachable")


def test_a_drive_lost_on_bus_2_ramps_every_healthy_drive_down_on_the_path(vcan_channel: str, vcan_second_channel: str,
                                                                          tmp_path: Path, record_property) -> None:
    """Node 12 (bus 2) stops its heartbeat mid-stride: a `heartbeat_lost` stop on the synchronised ramp,
    not the quick stop, on both buses."""
    with kept_on_failure("two_buses_hb", tmp_path):
        p = _faulted_run(vcan_channel, vcan_second_channel, tmp_path,
                         [f"node=12,kind=heartbeat_stop,at={FAULT_AT_S:g},from=motion"], "hb12")
        text = p.stdout + p.stderr
        stop = next((x for x in text.splitlines() if x.startswith("stopped: ")), "")
        assert p.returncode == 3 and stop.startswith("stopped: heartbeat_lost on node 12"), text[-2500:]
        assert not re.search(r"^\s+bus lost", p.stdout, re.M), p.stdout[-2500:]   # the path's ramp, no quick stop
        record_property("two_buses_hb_stop", stop[:160])


def test_bus_2_gone_whole_quick_stops_the_drives_of_bus_1(vcan_channel: str, vcan_second_channel: str,
                                                          tmp_path: Path, record_property) -> None:
    """Every drive of bus 2 loses power at once mid-stride (its `cdpr sim` schedules it): `tpdo_missing`,
    the bus taken as lost, and the drives of bus 1 on their quick stop."""
    with kept_on_failure("two_buses_gone", tmp_path):
        p = _faulted_run(vcan_channel, vcan_second_channel, tmp_path,
                         [f"node={n},kind=power_off,at={FAULT_AT_S:g},from=motion" for n in BUS2], "gone")
        text = p.stdout + p.stderr
        stop = next((x for x in text.splitlines() if x.startswith("stopped: ")), "")
        assert p.returncode == 3 and re.match(r"stopped: (tpdo_missing|heartbeat_lost) on node (9|1[0-6])\b", stop), \
            text[-2500:]
        assert re.search(rf"^\s+bus lost\s+{vcan_second_channel}: every drive's TPDO1 gone", p.stdout, re.M), \
            p.stdout[-2500:]
        record_property("two_buses_gone_stop", stop[:160])
