"""Benchmark of the whole SYNC cycle (run by hand; prints numbers, asserts nothing).

1. CPU cost per cycle of the bridge's cycle (IK + allocation + encode + I/O + decode + FK ×2 +
   tension check + telemetry enqueue), measured as this thread's CPU time on the lockstep rig with the
   drives' share subtracted, against the bare frame-I/O floor (16 RPDO1 + SYNC out, 16 TPDO1 in on
   the same rig, no bridge work). Target: ratio ≤ 2×.
2. Sustained SYNC rate with 16 simulated drives on `virtual` (simulator on its own thread, real
   time): the shortest period with 0 missed cycles over `--seconds` (default 60; target ≥ 250 Hz).
Usage: .venv/bin/python tools/bench/bench_cycle.py [--cycles 2000] [--seconds 60] [--periods 4,3,2.5]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bridge.config import load_config  # noqa: E402
from bridge.demo import SimRig, run_on_rig  # noqa: E402
from bridge.session import TimedPath, demo_stride  # noqa: E402
from drivers.pdo import RPDO1  # noqa: E402


def _bare_io(rig: SimRig, cycles: int) -> tuple[float, float]:
    """CPU s per cycle of bare frame I/O + the drives' share (lockstep: drives run in this thread)."""
    bus = rig.bus.inner.inner  # LockstepBus (drives answer inside send)
    msgs = [can.Message(arbitration_id=0x200 + n, data=bytes(6), is_extended_id=False) for n in range(1, 17)]
    sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    t0 = time.thread_time()
    for k in range(cycles):
        for m in msgs:
            RPDO1.pack_into(m.data, 0, 0x0F, 2_000_000 + k)
            bus.send(m)
        bus.send(sync)
        got = 0
        while got < 16:
            m = bus.recv(0.0)
            if m is None:
                break
            got += 0x181 <= m.arbitration_id <= 0x190
        rig.clock.advance(0.01)
    total = (time.thread_time() - t0) / cycles
    # the drives' share: SimNetwork.dispatch of the same frames, timed alone
    net = rig.net
    t0 = time.thread_time()
    for k in range(cycles):
        for n in range(1, 17):
            net.dispatch(0x200 + n, RPDO1.pack(0x0F, 2_000_000 + k))
        net.dispatch(0x080, b"")
        while rig.master_bus.recv(0.0) is not None:
            pass
    sim = (time.thread_time() - t0) / cycles
    return total, sim


def cpu_cost(cycles: int) -> None:
    """Part 1: bridge cycle vs bare I/O, CPU per cycle."""
    cfg = load_config(None)
    traj = demo_stride(cfg, max(3.0, cycles * 0.01), 0.01)
    t0 = time.thread_time()
    result, rig, _ = run_on_rig(cfg, traj, handle_signals=False)
    cyc = result.stats.cycles
    total_run = time.thread_time() - t0
    # the run's start-up (pre-flight, configure, homing) is timed separately on a 0-length trajectory
    t1 = time.thread_time()
    still = TimedPath(np.array([0.0]), traj.sample(0.0))
    r0, _, _ = run_on_rig(cfg, still, handle_signals=False)
    startup = time.thread_time() - t1
    per_cycle = (total_run - startup) / max(cyc - r0.stats.cycles, 1)
    with SimRig(cfg, mode="lockstep") as rig2:
        rig2.start()
        # drives must be operational to answer SYNCs
        from bridge.session import master_settings
        from drivers.master import Master
        m = Master(rig2.bus, master_settings(cfg, 0.01, rig2.home_offsets), clock=rig2.clock)
        m.reset_communication(); m.configure(); m.start()
        bare, sim = _bare_io(rig2, cycles)
        m.close()
    bridge_cpu = per_cycle - sim
    floor = bare - sim
    print(f"cycle CPU (lockstep, {cyc} cycles): bridge {bridge_cpu * 1e6:.0f} us/cycle "
          f"(total {per_cycle * 1e6:.0f} us incl. drives {sim * 1e6:.0f} us)")
    print(f"bare frame I/O floor: {floor * 1e6:.0f} us/cycle; ratio {bridge_cpu / floor:.2f}x (target <= 2x)")


def sustained(seconds: float, periods_ms: list[float]) -> None:
    """Part 2: real-time runs on the threaded rig, shortest period with 0 missed cycles."""
    cfg = load_config(None)
    for p_ms in periods_ms:
        T = p_ms / 1000.0
        cfg_p = cfg
        # a slow stride (10 % of the speed limit) keeps the pre-flight happy at any period
        traj = demo_stride(cfg_p, seconds, T, target_fraction=0.3)
        t0 = time.perf_counter()
        try:
            result, rig, lines = run_on_rig(cfg_p, traj, mode="threaded", period_s=T, handle_signals=False)
        except Exception as exc:  # noqa: BLE001 - report and go on with the next period
            print(f"SYNC {p_ms:g} ms: failed to run: {exc}")
            continue
        wall = time.perf_counter() - t0
        s = result.summary
        if result.stats is None:
            print(f"SYNC {p_ms:g} ms: no run ({result.reason})")
            continue
        print(f"SYNC {p_ms:g} ms ({1000 / p_ms:.0f} Hz): {s['cycles']} cycles in {wall:.1f} s, missed "
              f"{s['missed_cycles']} (late {s['late_starts']}, overrun {s['overruns']}, missing TPDOs "
              f"{s['missing_tpdo_cycles']}), work mean {s['work_mean_ms']:.2f} ms max {s['work_max_ms']:.2f} ms, "
              f"result {'ok' if result.reason is None else result.reason}")


def main(argv: list[str] | None = None) -> int:
    """Run both parts."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--periods", default="4,3")
    args = ap.parse_args(argv)
    cpu_cost(args.cycles)
    sustained(args.seconds, [float(x) for x in args.periods.split(",")])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
