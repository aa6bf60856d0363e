"""`cdpr run` against `cdpr sim` in another process on a real SocketCAN vcan0, at a 40 ms SYNC.

On vcan: a skating stride and the paper's five Table 1 poses executed end to end
(boot, configure, home with method 35, enable, ramp, run, stop) by the `cdpr` CLI; once settled, the
pose from TPDOs + FK matches the commanded pose within 0.1 mm / 0.1 mrad. The run writes only its CAN
log (no live Rerun: its threads starve the guest's one CPU); `cdpr replay LOG -o R.rrd` then rebuilds
`platform/pose` (TPDO positions) and `platform/pose_target` (RPDO targets) through the same FK, the .rrd
reads back, and Debian can-utils' `log2asc` reads the CAN log.

On a failure the test keeps what it needs to explain it: the CAN log, the run's stdout and stderr, the
config and the CSV path go to `.vcan/failed/<test>-<time>/` (inside the workspace, so it survives the
guest), and the assertion message ends with `cdpr replay LOG --summary` of that log.

Guest time: about 2 min for the pair (each `cdpr run` 30-35 s, each replay 17 s on the guest's one CPU).
"""
from __future__ import annotations

import math
import re
import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest

from bridge.canlog import load_log
from bridge.config import load_config
from bridge.telemetry.readback import read_rrd
from bridge.trajectories import TABLE1_POSES, TimedPath, carriage_speed_fraction
from tests.host_stall import guest_stop, summary_row
from tools.vcan.csp_master import NODES, OD_SYNC_LOSS_PERIODS, ROOT, cdpr_command, start_sim, stop_process

#: the SYNC period of every vcan test. The guest has one CPU for the master and every `cdpr sim`, and each
#: system call there is trapped by ptrace (measured in the guest: 37 µs a clock read, about 290 µs a python-can
#: send or recv, 1.4 ms a thread hand-off). At 20 ms the master's cycle work there was 27-35 ms mean a cycle on
#: a loaded host, so most SYNCs went out late and runs stopped on the guest, not on the code under test.
PERIOD_MS = 40.0
#: the SDO timeout of the vcan runs and masters (shipped: 100 ms). Simulated drives in a Python process in the
#: emulated kernel have missed 3 × 100 ms at start-up on a loaded host, and on a slower one 3 × 300 ms on all
#: 16 nodes at once (python-can round trips down to 622/s there, a sim's 16 boot-ups 8.8 s after its start),
#: which a real drive's SDO server does not. A timeout only waits longer for an answer that is late.
SDO_TIMEOUT_MS = 1000
STRIDE_S = 6.0
POS_TOL_MM = 0.1
ANG_TOL_RAD = 1e-4
DWELL_S = 0.5           # dwell at each Table 1 pose in the test's CSV path (drive lag tau = 20 ms: 25 tau)
DWELL_MIN_S = 0.3       # a dwell: pose_target constant for at least this long
# each CSV leg sized so that its peak carriage speed is this fraction of the limit. The pre-flight's held-target
# check bounds it: a master loss mid-leg leaves the fed-forward targets one lead (τ + T: 60 ms at 40 ms) of the
# path ahead, against a cap of 0.163 mm of rope at these poses. At 40 ms, 0.4 left 0.167 mm (refused: "slow the
# path to at most 97 %"); 0.3 leaves about 0.125 mm. (At 20 ms, 0.7 left 0.33 mm and 0.4 0.12 mm.)
LEG_SPEED_FRACTION = 0.3
LEG_PROBE_S = 2.0       # leg length at which that fraction is measured (peak speed scales as 1/length)
HOLD_MIN_S = 0.1        # the stride ends at rest; the cycle then holds for settle_s (0.15 s) before stopping
# pose_target is rebuilt by the replay from the RPDO target counts (FK of quantised rope lengths): equal
# within CONST_TOL (mm, rad) counts as constant, within MATCH_TOL_* as a Table 1 pose
CONST_TOL = 3e-3          # mm (pose units) a cycle: held. With feed-forward the sent targets settle into a dwell
                          # over a few cycles (the inverse's tail, steps of 1-3 µm), not at once; a leg moves ≥ 1 mm
MATCH_TOL_MM, MATCH_TOL_RAD = 0.01, 1e-5
RUN_TIMEOUT_S = 150.0
REPLAY_TIMEOUT_S = 120.0
LOG2ASC = Path("/usr/bin/log2asc")
# Settings for vcan inside User-Mode Linux (one guest CPU for the 16 simulated drives and `cdpr run`):
# - the drives' SYNC-loss watch (sim object 0x2000, default 3 periods = 60 ms) is widened (below):
#   while the master reads 0x6061/0x6041 over SDO between SYNCs (CSP mode, enable, homing) the SYNC
#   interval in UML reaches 70-100 ms, and with 3 periods every drive faulted before homing (measured).
# - the TPDO deadline is 0.9 of the period (`bus.tpdo_deadline_ms` in a temp copy of the config; default
#   0.8), as in test_vcan_master.py: TPDO1s arrive 1-4 ms late when the guest's CPU is busy.
# - no `--rrd` on the timed run (see the module docstring); the sim runs its normal 100 ms heartbeat
#   (`Master.reset_communication` drains the backlog before the reset, so the boot-ups are seen).
# - `bus.missing_tpdo_limit` = 5 (default 3): a fault only after 5 periods (200 ms) without a node's TPDO1.
#   The guest stalls both processes for 60-80 ms now and then (cycle work max 78 ms): at 20 ms, with 3
#   (60 ms) 2 of 3 runs stopped on `tpdo_missing` (3 in a row) mid-path, with no drive fault behind it.
# - the SYNC-loss watch is 500 ms (SYNC_LOSS_MS, in whole periods): with 200 ms, 3 of 3 runs of this
#   file at host load 0.6-1.1 stopped at the start of the run (cycle 0-1, cycle work max 56-156 ms) on
#   EMCY 0x8130 from the drives; widening the drives' 0x1016 consumer to 500 ms instead did not help.
# - `drives.master_consumer_ms` = 500 (default 2.5 x the master's 100 ms heartbeat = 250 ms), the same
#   500 ms as the SYNC-loss watch: 2 of 4 runs at host load 1.2 stopped at cycle 0 on EMCY 0x8130 after
#   the guest stalled the master for 260-330 ms (no SYNC, no heartbeat) right at the start of the run.
SYNC_LOSS_MS = 500
SYNC_LOSS_PERIODS = math.ceil(SYNC_LOSS_MS / PERIOD_MS)
MASTER_CONSUMER_MS = 500
MISSING_TPDO_LIMIT = 5
SIM_HEARTBEAT_MS = 100
TPDO_DEADLINE_SHARE = 0.9
CONFIG = ROOT / "config" / "skatebot.yaml"
KEEP_DIR = ROOT / ".vcan" / "failed"   # gitignored; written from inside the guest too
#: what a failed test keeps: the EDS/DCF files too, since a kept YAML names them beside itself, and the
#: FILE.part of a CAN log a run left unfinished (a start-up that failed)
KEPT_SUFFIXES = (".log", ".part", ".stdout", ".stderr", ".yaml", ".csv", ".eds", ".dcf")
# above the sum of the run's, the replay's and the failure summary's own limits, so those fire first
pytestmark = [pytest.mark.vcan, pytest.mark.timeout(int(RUN_TIMEOUT_S + 2 * REPLAY_TIMEOUT_S + 60))]


@dataclass
class CliRun:
    """One `cdpr run` process: its exit code, output, files, and the recording's pose columns."""

    exit_code: int
    stdout: str
    stderr: str
    wall_s: float
    replay_wall_s: float
    rrd: Path
    can_log: Path
    cycles: np.ndarray           # `cycle` timeline index (one per SYNC of the log) of platform/pose_target
    pose: np.ndarray             # (n, 6) mm, rad: FK of the TPDO positions
    target: np.ndarray           # (n, 6) mm, rad: FK of the RPDO targets (the commanded pose)

    def describe(self) -> str:
        """The last lines of the process's output, for assertion messages."""
        err = [line for line in self.stderr.strip().splitlines() if "NMT stopped" not in line][-12:]
        why = [line.strip() for line in (self.stdout + self.stderr).splitlines()
               if re.search(r"error|stopped:|refused|failed|no recording|FAULT", line)][:4]
        return (f"cdpr run exit {self.exit_code} after {self.wall_s:.1f} s: " + " | ".join(why) + "\n"
                + self.stdout.strip()[-2500:] + "\n" + "\n".join(err))


def summary_int(stdout: str, row: str) -> int:
    """The first integer of summary row `row` (e.g. `missed cycles`) in `cdpr run`'s summary table."""
    n = summary_row(stdout, row)
    assert n is not None, f"summary row {row!r} not found in:\n{stdout}"
    return n


def sdo_write_u8(channel: str, index: int, sub: int, value: int, nodes: tuple[int, ...] = NODES,
                 timeout_s: float = 2.0) -> None:
    """Expedited SDO download of one u8 to every node (plain python-can, no master); AssertionError
    naming the node on an abort or no answer."""
    bus = can.Bus(interface="socketcan", channel=channel,
                  can_filters=[{"can_id": 0x580, "can_mask": 0x780, "extended": False}])
    try:
        for n in nodes:
            req = bytes([0x2F, index & 0xFF, index >> 8, sub, value, 0, 0, 0])
            bus.send(can.Message(arbitration_id=0x600 + n, data=req, is_extended_id=False))
            end = time.monotonic() + timeout_s
            while (left := end - time.monotonic()) > 0:
                msg = bus.recv(left)
                if msg is not None and msg.arbitration_id == 0x580 + n and bytes(msg.data[1:4]) == req[1:4]:
                    assert msg.data[0] == 0x60, \
                        f"node {n}: SDO write 0x{index:04X}:{sub} answered {bytes(msg.data).hex()}"
                    break
            else:
                raise AssertionError(f"node {n}: no SDO answer to a write of 0x{index:04X}:{sub} within {timeout_s} s")
    finally:
        bus.shutdown()


def vcan_config(out: Path) -> Path:
    """config/skatebot.yaml with `bus.tpdo_deadline_ms` (TPDO_DEADLINE_SHARE of PERIOD_MS) and
    `drives.master_consumer_ms` added and `bus.missing_tpdo_limit` and `drives.timeouts_ms.sdo` replaced
    (line edits, so every other line, comment and key stays as it is)."""
    text = CONFIG.read_text()
    assert text.count("\nbus:\n") == 1, f"{CONFIG}: no single top-level `bus:` section"
    limit = re.compile(r"^  missing_tpdo_limit: *\d+", re.MULTILINE)
    assert len(limit.findall(text)) == 1, f"{CONFIG}: no single `bus.missing_tpdo_limit` line"
    text = limit.sub(f"  missing_tpdo_limit: {MISSING_TPDO_LIMIT}", text)
    assert text.count("\ndrives:\n") == 1 and "master_consumer_ms" not in text, \
        f"{CONFIG}: no single top-level `drives:` section, or it sets master_consumer_ms already"
    text = text.replace("\nbus:\n", f"\nbus:\n  tpdo_deadline_ms: {TPDO_DEADLINE_SHARE * PERIOD_MS:g}\n")
    text = text.replace("\ndrives:\n", f"\ndrives:\n  master_consumer_ms: {MASTER_CONSUMER_MS}\n")
    sdo = re.compile(r"^    sdo: *\d+", re.MULTILINE)
    assert len(sdo.findall(text)) == 1, f"{CONFIG}: no single `drives.timeouts_ms.sdo` line"
    text = sdo.sub(f"    sdo: {SDO_TIMEOUT_MS}", text)
    path = out / "skatebot-vcan.yaml"
    path.write_text(text)
    return path


def table1_csv(out: Path, config: Path) -> Path:
    """The five Table 1 poses as a `t,x,y,z,alpha,beta,gamma` CSV for `cdpr run --trajectory`: a DWELL_S
    dwell at each, every leg as short as LEG_SPEED_FRACTION of the carriage speed limit allows (≈ 14 s of
    path instead of `--trajectory poses`' 26.5 s, which has a fixed 1 s dwell and 200 mm/s legs)."""
    cfg = load_config(config)
    legs = []
    for a, b in zip(TABLE1_POSES[:-1], TABLE1_POSES[1:]):
        f = carriage_speed_fraction(cfg, TimedPath(np.array([0.0, LEG_PROBE_S]), np.stack([a, b])), PERIOD_MS / 1000)
        legs.append(round(LEG_PROBE_S * f / LEG_SPEED_FRACTION, 1) + 0.1)
    rows, t = [], 0.0
    for k, pose in enumerate(TABLE1_POSES):
        rows += [(t, pose), (t + DWELL_S, pose)]
        t += DWELL_S + (legs[k] if k < len(legs) else 0.0)
    path = out / "table1.csv"
    path.write_text("t,x,y,z,alpha,beta,gamma\n" + "".join(
        f"{ti:.3f}," + ",".join(f"{v:.9g}" for v in pose) + "\n" for ti, pose in rows))
    return path


def replay_to_rrd(config: Path, log: Path, rrd: Path) -> float:
    """`cdpr replay LOG -o RRD` (outside the timed run); returns its wall time. AssertionError on failure."""
    t0 = time.monotonic()
    p = subprocess.run([*cdpr_command(), "replay", "--config", str(config), "-o", str(rrd), "--no-progress", str(log)],
                       cwd=ROOT, capture_output=True, text=True, timeout=REPLAY_TIMEOUT_S)
    assert p.returncode == 0, f"cdpr replay exit {p.returncode}: {(p.stdout + p.stderr).strip()[-1500:]}"
    assert rrd.is_file() and rrd.stat().st_size > 0, f"{rrd}: not written by cdpr replay"
    return time.monotonic() - t0


def guest_stall(p: subprocess.CompletedProcess[str]) -> str | None:
    """The line of a run the guest stalled, or None (tests/host_stall.py `guest_stop`)."""
    return guest_stop(p.returncode, p.stdout + p.stderr)


def run_cli(channel: str, trajectory: str, out: Path, extra: tuple[str, ...] = ()) -> CliRun:
    """`cdpr sim` (16 drives) in one process, `cdpr run --trajectory … --can-log L` against it in another;
    then `cdpr replay L -o R.rrd` and the recording read back (pose and pose_target aligned on `cycle`).
    A run the guest stalled (`guest_stall`: this 2-core host's stalls reach the guest too) is said and
    runs once more, which must then pass on its own."""
    name = Path(trajectory).stem
    rrd, log = out / f"{name}.rrd", out / f"{name}.log"
    config = vcan_config(out)
    sim = start_sim(channel, heartbeat_ms=SIM_HEARTBEAT_MS)
    try:
        sdo_write_u8(channel, OD_SYNC_LOSS_PERIODS, 0, SYNC_LOSS_PERIODS)
        cmd = [*cdpr_command(), "run", "--config", str(config), "--interface", "socketcan", "--channel", channel,
               "--trajectory", trajectory, "--sync-ms", f"{PERIOD_MS:g}",
               "--can-log", str(log), "--no-progress", *extra]
        for attempt in (1, 2):
            t0 = time.monotonic()
            try:
                p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
            except subprocess.TimeoutExpired as exc:   # keep what it printed before the limit
                for ext, part in ((".stdout", exc.stdout), (".stderr", exc.stderr)):
                    text = part.decode(errors="replace") if isinstance(part, bytes) else (part or "")
                    (out / f"{name}{ext}").write_text(text)
                raise
            wall = time.monotonic() - t0
            stall = guest_stall(p) if attempt == 1 else None
            if stall is None:
                break
            print(f"vcan: the {name} run stopped on a guest stall ({stall[:140]}): once more")
    finally:
        sim_rc = stop_process(sim)
    (out / f"{name}.stdout").write_text(p.stdout)
    (out / f"{name}.stderr").write_text(p.stderr)
    empty = np.zeros((0, 6))
    run = CliRun(p.returncode, p.stdout, p.stderr, wall, 0.0, rrd, log, np.zeros(0, np.int64), empty, empty)
    assert p.returncode == 0, run.describe()
    assert sim_rc == 0, f"cdpr sim exit {sim_rc} on SIGINT"
    assert "cdpr run summary:" in p.stdout and "result" in p.stdout, run.describe()
    assert log.is_file() and log.stat().st_size > 0, f"{log}: not written\n{run.describe()}"
    run.replay_wall_s = replay_to_rrd(config, log, rrd)
    rec = read_rrd(rrd)
    ci, pose = rec.scalars("platform/pose")
    ct, target = rec.scalars("platform/pose_target")
    common, ia, ib = np.intersect1d(ci, ct, return_indices=True)
    run.cycles, run.pose, run.target = common, pose[ia], target[ib]
    return run


def replay_summary(config: Path, log: Path) -> str:
    """`cdpr replay LOG --summary` (per-drive statistics of a log), for a failure message."""
    try:
        p = subprocess.run([*cdpr_command(), "replay", "--config", str(config), "--summary", "--no-progress", str(log)],
                           cwd=ROOT, capture_output=True, text=True, timeout=REPLAY_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return f"cdpr replay --summary: no answer within {REPLAY_TIMEOUT_S:.0f} s"
    return f"cdpr replay --summary (exit {p.returncode}):\n" + (p.stdout + p.stderr).strip()[-3000:]


@contextmanager
def kept_on_failure(test: str, out: Path) -> Iterator[None]:
    """On any failure inside the block: copy the files of `out` (CAN log, stdout, stderr, config, its EDS
    files, CSV; not the .rrd) to KEEP_DIR/<test>-<time>/; an AssertionError or a subprocess timeout is
    re-raised with that folder and the log's replay summary appended, anything else as it was, so a failure
    in the guest can be explained afterwards."""
    try:
        yield
    except BaseException as exc:  # pytest-timeout's Failed too; re-raised below
        dest = KEEP_DIR / f"{test}-{time.strftime('%Y%m%d-%H%M%S')}"
        dest.mkdir(parents=True, exist_ok=True)
        for f in out.iterdir():
            if f.is_file() and f.suffix in KEPT_SUFFIXES:
                shutil.copy2(f, dest / f.name)
        if not isinstance(exc, (AssertionError, subprocess.TimeoutExpired)):
            raise   # a test timeout or an interrupt: the files are kept, no time for a summary
        logs = sorted(dest.glob("*.log"))
        config = dest / "skatebot-vcan.yaml"
        summary = replay_summary(config if config.is_file() else CONFIG, logs[0]) if logs else "no CAN log written"
        raise AssertionError(f"{exc}\n-- kept in {dest}\n{summary}") from exc


def constant_windows(cycles: np.ndarray, target: np.ndarray, min_cycles: int) -> list[tuple[int, int]]:
    """(first, last) row indices of runs of consecutive cycles over which `target` stays constant
    (within CONST_TOL) for at least `min_cycles` cycles."""
    same = np.all(np.abs(np.diff(target, axis=0)) <= CONST_TOL, axis=1) & (np.diff(cycles) == 1)
    out: list[tuple[int, int]] = []
    start = 0
    for i, s in enumerate(np.append(same, False)):
        if not s:
            if i - start >= min_cycles:
                out.append((start, i))
            start = i + 1
    return out


def pose_error(pose: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """(position error mm, rotation error mrad) between two poses [x, y, z, α, β, γ]."""
    d = pose - target
    return float(np.linalg.norm(d[:3])), float(np.linalg.norm(d[3:]) * 1e3)


def check_log2asc(log: Path, out: Path) -> int:
    """Convert the CAN log with can-utils' log2asc; returns the number of frames it wrote."""
    assert LOG2ASC.is_file(), f"{LOG2ASC} missing: can-utils is not installed"
    asc = out / (log.stem + ".asc")
    p = subprocess.run([str(LOG2ASC), "-I", str(log), "-O", str(asc), "vcan0"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0 and not p.stderr.strip(), f"log2asc exit {p.returncode}: {p.stderr.strip()[:300]}"
    return sum(1 for line in asc.read_text().splitlines() if " Rx " in line)


def record_common(run: CliRun, record_property, prefix: str) -> tuple[int, int]:
    """Record cycles, missed cycles and the run's wall time; returns (cycles, missed cycles)."""
    cycles = summary_int(run.stdout, "cycles")
    missed = summary_int(run.stdout, "missed cycles")
    record_property(f"{prefix}_cycles", str(cycles))
    record_property(f"{prefix}_missed_cycles", str(missed))
    record_property(f"{prefix}_cdpr_run_wall_s", f"{run.wall_s:.1f}")
    record_property(f"{prefix}_cdpr_replay_wall_s", f"{run.replay_wall_s:.1f}")
    return cycles, missed


def test_stride_on_vcan_settles_on_the_commanded_pose(vcan_channel: str, tmp_path: Path, record_property) -> None:
    """A 6 s stride at the vcan SYNC (PERIOD_MS): exit 0, summary and CAN log written, the replayed .rrd reads back; at
    the end of the final hold (at rest) within 0.1 mm / 0.1 mrad of the commanded pose; log2asc reads
    every frame of the log."""
    with kept_on_failure("stride", tmp_path):
        run = run_cli(vcan_channel, "stride", tmp_path, ("--duration", f"{STRIDE_S:g}"))
        cycles, missed = record_common(run, record_property, "stride")
        n = len(run.cycles)
        assert n >= STRIDE_S * 1000 / PERIOD_MS, f"only {n} cycles in the recording for a {STRIDE_S} s stride"
        # the replay has a cycle per SYNC of the whole log (ramps and holds included): at least the run's cycles
        assert n >= cycles >= STRIDE_S * 1000 / PERIOD_MS, f"run: {cycles} cycles, replayed log: {n}"
        # the target moved (a stride, not a hold) ...
        span = np.ptp(run.target[:, :3], axis=0).max()
        assert span > 50.0, f"the commanded pose moved only {span:.1f} mm"
        # ... and ends at rest: the recording ends with the target held (the cycle's settle hold, ≥ 0.1 s);
        # at its end the pose from TPDOs + FK is on the commanded pose
        windows = constant_windows(run.cycles, run.target, int(round(HOLD_MIN_S * 1000 / PERIOD_MS)))
        assert windows and windows[-1][1] == n - 1, f"the stride does not end held at rest: windows {windows[-3:]}"
        first, last = windows[-1]
        dp, da = pose_error(run.pose[last], run.target[last])
        hold_s = (last - first) * PERIOD_MS / 1000
        record_property("stride_final_hold_s", f"{hold_s:.2f}")
        record_property("stride_settled_err_mm", f"{dp:.5f}")
        record_property("stride_settled_err_mrad", f"{da:.5f}")
        print(f"stride: {cycles} cycles, {missed} missed; after a {hold_s:.2f} s hold: {dp:.5f} mm, {da:.5f} mrad; "
              f"cdpr run {run.wall_s:.1f} s")
        assert dp <= POS_TOL_MM and da <= ANG_TOL_RAD * 1e3, f"settled error {dp:.4f} mm, {da:.4f} mrad"
        recs, stats = load_log(run.can_log)
        assert stats.bad_lines == 0
        ids = [r.arbitration_id for r in recs]
        assert ids.count(0x080) >= n - 1, "fewer SYNCs in the CAN log than cycles recorded"
        assert sum(1 for i in ids if 0x181 <= i <= 0x190) >= 16 * (n - 1) * 0.95, "TPDO1s missing from the CAN log"
        assert check_log2asc(run.can_log, tmp_path) == len(recs)


def test_table1_poses_on_vcan_reached_at_the_end_of_each_dwell(vcan_channel: str, tmp_path: Path,
                                                                record_property) -> None:
    """The paper's five Table 1 poses (a CSV path, 0.5 s dwell) at the vcan SYNC: each is held for ≥ 0.3 s,
    in order, and at the end of each dwell the pose from TPDOs + FK is within 0.1 mm / 0.1 mrad of it."""
    with kept_on_failure("table1", tmp_path):
        run = run_cli(vcan_channel, str(table1_csv(tmp_path, CONFIG)), tmp_path)
        cycles, missed = record_common(run, record_property, "poses")
        windows = constant_windows(run.cycles, run.target, int(round(DWELL_MIN_S * 1000 / PERIOD_MS)))
        # the dwell windows at a Table 1 pose, in order (the start-up ramp's own dwells are at other poses)
        at_pose: list[tuple[int, tuple[int, int]]] = []
        for w in windows:
            d = np.abs(TABLE1_POSES - run.target[w[1]])
            hit = np.flatnonzero(np.all(d[:, :3] <= MATCH_TOL_MM, axis=1) & np.all(d[:, 3:] <= MATCH_TOL_RAD, axis=1))
            if hit.size:
                at_pose.append((int(hit[0]), w))
        assert [k for k, _ in at_pose] == list(range(len(TABLE1_POSES))), \
            f"dwells at Table 1 poses {[k for k, _ in at_pose]}, expected 0-4 once each; windows {windows}"
        worst = (0.0, 0.0)
        for k, (_, last) in at_pose:
            dp, da = pose_error(run.pose[last], run.target[last])
            print(f"Table 1 pose {k + 1}: {dp:.5f} mm, {da:.5f} mrad at the end of its dwell "
                  f"(cycle {run.cycles[last]})")
            assert dp <= POS_TOL_MM and da <= ANG_TOL_RAD * 1e3, f"pose {k + 1}: {dp:.4f} mm, {da:.4f} mrad"
            worst = (max(worst[0], dp), max(worst[1], da))
        record_property("poses_settled_err_max_mm", f"{worst[0]:.5f}")
        record_property("poses_settled_err_max_mrad", f"{worst[1]:.5f}")
        print(f"poses: {cycles} cycles, {missed} missed; cdpr run {run.wall_s:.1f} s")
        recs, stats = load_log(run.can_log)
        assert stats.bad_lines == 0 and recs
        assert check_log2asc(run.can_log, tmp_path) == len(recs)
