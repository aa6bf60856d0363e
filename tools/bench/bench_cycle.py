"""Benchmark of the whole SYNC cycle (run by hand; prints numbers, asserts nothing).

1. CPU cost per cycle of the bridge's cycle (IK + allocation + encode + I/O + decode + FK ×2 +
   tension check + telemetry enqueue), measured as this thread's CPU time inside CycleRunner's loop
   on the lockstep rig (start-up and pre-flight excluded) with the drives' share (time inside the
   lockstep pump) subtracted, against the bare frame-I/O floor (16 RPDO1, the 16 RPDO2 of the quick-stop
   deceleration where the drives map it, SYNC out, 16 TPDO1 in on the same rig, no bridge work, drives'
   share subtracted the same way). Target: ratio ≤ 2×.
   1b. The same cycle on the other vendor's drives (fixed PDO maps in another field order, their codecs
   built from the maps read back) against the default drives, interleaved: the ratio shows what the
   layout-built codecs cost the hot path.
2. Sustained SYNC rate with 16 simulated drives on `virtual` (simulator on its own thread, real
   time): the shortest period with 0 missed cycles over `--seconds` (default 60; target ≥ 250 Hz).
   Baseline in the same run: beside each run, a process with the rig's two threads and none of its
   work (sleep to the deadline, a SYNC through a queue, 16 answers back) counts its own missed cycles.
3. With `--buses N`: parts 1 and 2 with the drives split over N virtual buses (one master cycle over a
   BusGroup, drivers/busgroup.py; the floor on the same N buses), and each bus's load at every period of
   part 2: nominal and worst-case bit stuffing, on average and in the busiest cycle (TPDO2 spread by the
   SYNC counter, RPDO2 spread where the cycle spreads it: bridge/busload.py).
Usage: .venv/bin/python tools/bench/bench_cycle.py [--cycles 2000] [--seconds 60] [--periods 4,3,2.5] [--buses 2]
(--cycles 0 or --seconds 0 skips that part)
"""
from __future__ import annotations

import argparse
import json
import math
import os
import struct
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bridge.buslinks import MAX_LINKS
from bridge.busload import bus_loads
from bridge.config import Config, load_config
from bridge.cycle import CycleRunner
from bridge.demo import LockstepBus, SimRig, run_on_rig, split_over_buses
from bridge.telemetry import SceneGeometry, SinkSpec, TelemetryWriter
from bridge.telemetry.process import TelemetryProcess
from bridge.trajectories import demo_stride
from drivers.pdo import RPDO1
from tools.bench.baseline import recv_tpdo1s

_U32 = struct.Struct("<I")


class _DriveMeter:
    """Counts this thread's CPU time spent inside the lockstep drives (LockstepBus._pump), so the
    bridge's own share of a lockstep cycle can be separated from the simulated drives' work."""

    def __init__(self) -> None:
        self.cpu_s = 0.0
        self._orig = LockstepBus._pump
        meter = self

        def pump(self: LockstepBus) -> None:
            t = time.thread_time()
            meter._orig(self)
            meter.cpu_s += time.thread_time() - t

        LockstepBus._pump = pump  # type: ignore[method-assign]  # metered while the bench runs, close() restores

    def close(self) -> None:
        """Put the original pump back."""
        LockstepBus._pump = self._orig  # type: ignore[method-assign]  # the original back


def _bare_io(rig: SimRig, cycles: int, meter: _DriveMeter, decel_nodes: list[int] | None = None) -> float:
    """CPU s per cycle of bare frame I/O (drives' share taken out): build + send 16 RPDO1 (and the
    quick-stop deceleration RPDO2 of `decel_nodes`, as the cycle sends them) + SYNC, receive 16 TPDO1,
    on the same lockstep bus object the master gets (without the log tap)."""
    bus = rig.bus.inner  # LockstepBus (drives answer inside send)
    msgs = [can.Message(arbitration_id=0x200 + n, data=bytes(6), is_extended_id=False) for n in range(1, 17)]
    decels = [can.Message(arbitration_id=0x300 + n, data=bytes(4), is_extended_id=False) for n in decel_nodes or ()]
    sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    pos = [0] * 16
    d0 = meter.cpu_s
    t0 = time.thread_time()
    for k in range(cycles):
        for m in msgs:
            RPDO1.pack_into(m.data, 0, 0x0F, 2_000_000 + k)
            bus.send(m)
        for m in decels:
            _U32.pack_into(m.data, 0, 6_553_600 + k)
            bus.send(m)
        bus.send(sync)
        recv_tpdo1s(bus, pos)
        rig.clock.advance(0.01)
    return ((time.thread_time() - t0) - (meter.cpu_s - d0)) / cycles


class _EnqueueOnly:
    """A telemetry sink that only enqueues (what the cycle itself pays for telemetry)."""

    def __init__(self) -> None:
        self.cycles: deque = deque()
        self.events: deque = deque()

    def log_cycle(self, sample) -> None:
        """Enqueue a sample."""
        self.cycles.append(sample)

    def log_event(self, event) -> None:
        """Enqueue an event."""
        self.events.append(event)

    def close(self) -> None:
        """Nothing to flush."""


def _loop_cpu(cfg, traj, meter: _DriveMeter, writer: str = "", vendor: str = "cdpr") -> tuple[float, int, dict]:
    """Bridge CPU s per cycle of CycleRunner's loop on the lockstep rig (start-up and pre-flight
    excluded, drives' share taken out), the cycle count and the run's summary. Telemetry goes to
    an enqueue-only sink, or to a real writer of an .rrd: `writer="thread"` the TelemetryWriter on
    its own thread, `writer="process"` the TelemetryProcess that `cdpr run` and `cdpr demo` use."""
    box: dict[str, float] = {}
    orig = CycleRunner._loop

    def loop(self, *a, **k):
        d0, t0 = meter.cpu_s, time.thread_time()
        try:
            return orig(self, *a, **k)
        finally:
            box["cpu"] = (time.thread_time() - t0) - (meter.cpu_s - d0)

    CycleRunner._loop = loop  # type: ignore[method-assign]  # metered for this run, restored below
    with tempfile.TemporaryDirectory() as tmp:
        kind = {"thread": TelemetryWriter, "process": TelemetryProcess}.get(writer)
        tel = (kind(SceneGeometry.from_config(cfg), SinkSpec(rrd=Path(tmp) / "bench.rrd"), node_ids=cfg.nodes,
                    flush_period_s=0.1) if kind is not None else _EnqueueOnly())
        try:
            result, _, lines = run_on_rig(cfg, traj, handle_signals=False, telemetry=tel, vendor=vendor)
        finally:
            CycleRunner._loop = orig  # type: ignore[method-assign]  # the original back
            tel.close()
    if result.stats is None or result.reason is not None:
        raise RuntimeError(f"bench run did not complete: {result.reason} {lines[-3:]}")
    return box["cpu"] / result.stats.cycles, result.stats.cycles, result.summary


def _robot(buses: int) -> Config:
    """The shipped robot, its drives split over `buses` virtual buses (bench-1, bench-2, …) where > 1."""
    return split_over_buses(load_config(None), buses, "bench")


def cpu_cost(cycles: int, repeats: int = 3, buses: int = 1) -> float:
    """Part 1: bridge cycle vs bare I/O, CPU per cycle; returns the ratio."""
    from bridge.assembly import master_settings
    from drivers.master import Master

    cfg = _robot(buses)
    traj = demo_stride(cfg, max(3.0, cycles * 0.01), 0.01)
    meter = _DriveMeter()
    try:
        _loop_cpu(cfg, demo_stride(cfg, 3.0, 0.01), meter)  # warm-up (numba, caches)
        # best of `repeats` for both sides: the machine is shared, the minimum is the cost
        runs = [_loop_cpu(cfg, traj, meter) for _ in range(repeats)]
        per_cycle, cyc = min(r[0] for r in runs), runs[0][1]
        with_thread = min(_loop_cpu(cfg, traj, meter, writer="thread")[0] for _ in range(repeats))
        with_process = min(_loop_cpu(cfg, traj, meter, writer="process")[0] for _ in range(repeats))
        with SimRig(cfg, mode="lockstep") as rig2:
            rig2.start()
            m = Master(rig2.bus, master_settings(cfg, 0.01, rig2.home_offsets),
                       clock=rig2.clock)
            m.reset_communication()
            m.configure()
            m.start()  # drives operational: they answer SYNCs
            dn = m.cycle.decel_nodes   # the frames the cycle sends count in the floor too
            _bare_io(rig2, 200, meter, dn)
            floor = min(_bare_io(rig2, cycles, meter, dn) for _ in range(repeats))
            m.close()
    finally:
        meter.close()
    ratio = per_cycle / floor
    on = f", {buses} buses" if buses > 1 else ""
    print(f"cycle CPU (lockstep{on}, {cyc} cycles, best of {repeats}, drives' share excluded): "
          f"bridge {per_cycle * 1e6:.0f} us/cycle")
    print(f"bare frame I/O floor: {floor * 1e6:.0f} us/cycle; ratio {ratio:.2f}x (target <= 2x)")
    print(f"with a real .rrd writer, cycle thread CPU: in a child process (TelemetryProcess, as cdpr run/demo) "
          f"{with_process * 1e6:.0f} us/cycle ({with_process / floor:.2f}x); on a thread of this process "
          f"(TelemetryWriter) {with_thread * 1e6:.0f} us/cycle ({with_thread / floor:.2f}x: its GIL and cache "
          f"interference, not enqueue work)")
    return ratio


def vendor_cost(cycles: int, repeats: int = 3) -> float:
    """Part 1b: the cycle on the other vendor's drives (fixed PDO maps in another field order: TPDO1
    position first, RPDO1 target first; decoded by the codecs built from the read-back maps) against the
    default drives, best of `repeats` each, interleaved; returns the ratio."""
    from tools.vendor_config import other_vendor_config

    cfg = load_config(None)
    meter = _DriveMeter()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            other = load_config(other_vendor_config(Path(tmp)))
            traj = demo_stride(cfg, max(3.0, cycles * 0.01), 0.01)
            _loop_cpu(other, demo_stride(other, 3.0, 0.01), meter, vendor="other")   # warm-up
            best = {"cdpr": math.inf, "other": math.inf}
            for _ in range(repeats):
                best["cdpr"] = min(best["cdpr"], _loop_cpu(cfg, traj, meter)[0])
                best["other"] = min(best["other"], _loop_cpu(other, traj, meter, vendor="other")[0])
    finally:
        meter.close()
    ratio = best["other"] / best["cdpr"]
    print(f"fixed vendor PDO maps (lockstep, best of {repeats}, interleaved): bridge {best['other'] * 1e6:.0f} "
          f"us/cycle vs {best['cdpr'] * 1e6:.0f} us/cycle on the default maps; ratio {ratio:.2f}x")
    return ratio


def steal_s() -> float | None:
    """CPU time the hypervisor took from this VM so far (/proc/stat `steal`, all CPUs), s; None if unknown."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


FLOOR_CODE = """
import json, os, queue, sys, threading, time
seconds, T, prio = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
sys.setswitchinterval(0.0005)                       # as the cycle sets it
def fifo():
    if prio:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except OSError:
            pass
sync, tpdo, stop = queue.Queue(), queue.Queue(), []
def drives():                                       # the simulator thread's part: 16 answers per SYNC
    fifo()
    while not stop:
        try:
            k = sync.get(timeout=0.002)
        except queue.Empty:
            continue
        for _ in range(16):
            tpdo.put(k)
threading.Thread(target=drives, daemon=True).start()
fifo()
late, worst, t0, k = [], 0.0, time.perf_counter(), 0
end = t0 + seconds
while True:
    k += 1
    d = t0 + k * T
    if d > end:
        break
    now = time.perf_counter()
    if now < d:
        time.sleep(d - now)
        now = time.perf_counter()
    worst = max(worst, now - d)
    bad = now - d > 0.5 * T
    if bad:
        t0 += now - d
    sync.put(k)
    got, dl = 0, now + 0.8 * T
    while got < 16:
        try:
            tpdo.get(timeout=max(0.0, dl - time.perf_counter()))
            got += 1
        except queue.Empty:
            break
    if bad or got < 16:
        late.append([d, now - d])
stop.append(1)
print(json.dumps({"late": late, "worst": worst}))
"""


def start_floor(seconds: float, period_s: float, rt_priority: int) -> subprocess.Popen[str]:
    """The floor of this machine and interpreter, run beside the cycle for the same time: a separate process
    with the rig's thread structure and none of its work. One thread sleeps to each deadline t0 + k·T (the
    cycle's clock and wait) and sends a "SYNC" through a queue; a second thread (the simulator's place)
    answers with 16 items, which the first waits for until 0.8 T (the TPDO deadline); both at the same
    priority, the same GIL switch interval. It reports each cycle with a wake-up later than T/2 or an
    answer missing, on the shared CLOCK_MONOTONIC, so the run's missed cycles can be matched to them."""
    return subprocess.Popen([sys.executable, "-c", FLOOR_CODE, str(seconds), str(period_s), str(rt_priority)],
                            stdout=subprocess.PIPE, text=True)


def floor_result(proc: subprocess.Popen[str]) -> tuple[list[tuple[float, float]], float]:
    """(missed cycles as (deadline, lateness) in s, the latest wake-up in s) of a finished floor process."""
    out, _ = proc.communicate(timeout=600)
    data = json.loads(out.strip().splitlines()[-1])
    return [(float(d), float(x)) for d, x in data["late"]], float(data["worst"])


def missed_times(stats) -> np.ndarray:
    """Clock times of the run's missed cycles (the cycle's own flag: late SYNC, overrun, a TPDO1 missing,
    drives found ahead), s."""
    r = stats.record.arrays()
    return stats.origin_s + r["time_s"][r["missed"].astype(bool)]


def print_loads(cfg: Config, period_s: float) -> None:
    """Each bus's load at `period_s`: nominal, worst-case stuffing, and the busiest cycle's share of the
    period (nominal and worst case), TPDO2 spread by the SYNC counter, RPDO2 as the cycle spreads it."""
    for load in bus_loads(cfg, sync_period_s=period_s):
        rpdo2 = "" if load.decel_every == 1 else f", RPDO2 on one SYNC in {load.decel_every}"
        print(f"  bus load at {period_s * 1e3:g} ms{' on ' + load.link if load.link else ''} ({load.nodes} drives): "
              f"{100 * load.fraction:.1f} % nominal, {100 * load.fraction_worst:.1f} % worst case; busiest cycle "
              f"{100 * load.peak_cycle_bits / load.bitrate / period_s:.1f} % nominal, "
              f"{100 * load.busiest_fraction_worst:.1f} % worst case (TPDO2 spread by the SYNC counter{rpdo2})")


def sustained(seconds: float, periods_ms: list[float], rt_priority: int, buses: int = 1) -> None:
    """Part 2: real-time runs on the threaded rig, shortest period with 0 missed cycles; beside each run the
    floor of the rig's thread structure in its own process (same time, same priority) and the VM's steal."""
    cfg = _robot(buses)
    for p_ms in periods_ms:
        T = p_ms / 1000.0
        print_loads(cfg, T)
        # a slow stride (30 % of the speed limit) keeps the pre-flight happy at any period
        traj = demo_stride(cfg, seconds, T, target_fraction=0.3)
        floor = start_floor(seconds + 8.0, T, rt_priority)   # + start-up and the ramps
        t0 = time.perf_counter()
        st0 = steal_s()
        try:
            result, rig, lines = run_on_rig(cfg, traj, mode="threaded", period_s=T, handle_signals=False,
                                            rt_priority=rt_priority)
        except Exception as exc:  # noqa: BLE001 - report and go on with the next period
            floor.kill()
            print(f"SYNC {p_ms:g} ms: failed to run: {exc}")
            continue
        wall = time.perf_counter() - t0
        st1 = steal_s()
        stolen = f", VM steal {st1 - st0:.2f} s" if st0 is not None and st1 is not None else ""
        s = result.summary
        if result.stats is None:
            floor.kill()
            print(f"SYNC {p_ms:g} ms: no run ({result.reason})")
            continue
        late, worst = floor_result(floor)
        t_end = result.stats.origin_s + (result.stats.record.time_s[-1] if result.stats.record.time_s else 0.0)
        late = [(d, x) for d, x in late if result.stats.origin_s <= d <= t_end]
        missed = missed_times(result.stats)
        # a missed cycle "coincides" with a late wake-up of the floor within 3 periods either side
        near = sum(1 for tm in missed if any(abs(tm - d) <= 3 * T + x for d, x in late))
        print(f"SYNC {p_ms:g} ms ({1000 / p_ms:.0f} Hz) {result.stats.rt_note}: {s['cycles']} cycles in "
              f"{wall:.1f} s, missed {s['missed_cycles']} (late {s['late_starts']}, overrun {s['overruns']}, "
              f"missing TPDOs {s['missing_tpdo_cycles']}), work mean {s['work_mean_ms']:.2f} ms max "
              f"{s['work_max_ms']:.2f} ms{stolen}, result {'ok' if result.reason is None else result.reason}")
        print(f"  floor beside it (the rig's two threads, no work, same priority, same "
              f"{t_end - result.stats.origin_s:.1f} s): {len(late)} missed cycles, "
              f"latest wake-up {worst * 1e3:.2f} ms; "
              f"{near} of the run's {len(missed)} missed cycles fall within 3 periods of one of those")


def main(argv: list[str] | None = None) -> int:
    """Run both parts."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--periods", default="4,3")
    ap.add_argument("--rt-priority", type=int, default=20,
                    help="SCHED_FIFO priority of the cycle and simulator threads in part 2 (0 = off; default 20)")
    ap.add_argument("--buses", type=int, default=1, help="split the drives over N virtual buses (default 1)")
    args = ap.parse_args(argv)
    if not 0 <= args.rt_priority <= 98:
        ap.error(f"--rt-priority {args.rt_priority}: must be 0 (off) to 98")
    if not 1 <= args.buses <= MAX_LINKS:
        ap.error(f"--buses {args.buses}: must be 1 to {MAX_LINKS}")
    if args.cycles > 0:
        cpu_cost(args.cycles, buses=args.buses)
        if args.buses == 1:
            vendor_cost(args.cycles)
    if args.seconds > 0 and args.periods.strip():
        sustained(args.seconds, [float(x) for x in args.periods.split(",")], args.rt_priority, args.buses)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
