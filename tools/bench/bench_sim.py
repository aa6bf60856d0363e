"""Benchmark: CPU cost of one SYNC for 16 simulated drives in CSP (latch RPDOs, motion, TPDOs),
fast path against the general path (SimDrive.fast_sync = False, generic BusIO) and against the bare
python-can sends of the same 16 TPDO frames, all in the same run."""
from __future__ import annotations

import argparse
import time

import can

from drivers import protocol as p
from drivers.events import SteppedClock
from drivers.sim.network import BusIO, SimNetwork, make_io
from drivers.sim.slave import SimDrive
from drivers.sim.testing import default_params


class _NullIO:
    """Counts frames instead of sending them: isolates the simulator's own cost."""

    send_errors = 0

    def send(self, cob_id: int, data: bytes) -> None:
        pass

    def send_many(self, frames) -> None:
        pass


def _setup(bus: can.BusABC) -> SimNetwork:
    net = SimNetwork(bus, default_params(range(1, 17)), clock=SteppedClock())
    for d in net.drives.values():
        d.mode = d.mode_display = 8
        d.on_nmt(p.NmtCommand.START)
        d.write_controlword(0x06)
        d.write_controlword(0x0F)
    return net


def main() -> int:
    """Print µs per SYNC (16 drives) for: sim only, sim + sends, bare sends, on the chosen bus."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--interface", default="virtual")
    ap.add_argument("--channel", default="bench-sim")
    ap.add_argument("--cycles", type=int, default=2000)
    a = ap.parse_args()
    bus = can.Bus(interface=a.interface, channel=a.channel)
    sink = can.Bus(interface=a.interface, channel=a.channel) if a.interface == "virtual" else None
    net = _setup(bus)
    pos = {n: d.position_actual for n, d in net.drives.items()}
    frames = [(p.tpdo_cob_id(1, n), p.pack_tpdo1(0x1237, pos[n])) for n in pos]

    def run_sim(cycles: int) -> float:
        t0 = time.perf_counter()
        for k in range(cycles):
            for n in pos:
                net.drives[n].on_rpdo(1, p.pack_rpdo1(0x0F, pos[n] + 30 * k))
            net.dispatch(p.SYNC_COB_ID, b"")
        return (time.perf_counter() - t0) / cycles * 1e6

    def drain() -> None:
        if sink is not None:
            while sink.recv(0) is not None:
                pass

    real_io = net.io
    results: dict[str, float] = {}
    for label, fast in (("general", False), ("fast", True)):
        SimDrive.fast_sync = fast
        net.io = _NullIO()  # type: ignore[assignment]  # a stand-in: sends nothing, to time the logic alone
        results[f"{label} logic"] = run_sim(a.cycles)
        net.io = real_io if fast else BusIO(bus)
        results[f"{label} with io"] = run_sim(a.cycles)
        drain()
    SimDrive.fast_sync = True
    net.io = real_io
    io = make_io(bus)
    t0 = time.perf_counter()
    for _ in range(a.cycles):
        io.send_many(frames)
    fast_sends = (time.perf_counter() - t0) / a.cycles * 1e6
    drain()
    t0 = time.perf_counter()
    for _ in range(a.cycles):
        for cob, data in frames:
            bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
    bare = (time.perf_counter() - t0) / a.cycles * 1e6
    drain()
    print(f"bench_sim on {a.interface}:{a.channel}, 16 drives in CSP, {a.cycles} SYNCs (io: {type(real_io).__name__})")
    print("  simulator logic only (RPDO latch + motion + TPDO pack):")
    print(f"    general path: {results['general logic']:8.1f} us/SYNC   fast path: {results['fast logic']:8.1f} us/SYNC"
          f"   ratio {results['general logic'] / results['fast logic']:5.2f}x")
    print("  simulator incl. sending its TPDOs (16 TPDO1 + 1.6 TPDO2):")
    print(f"    general path + BusIO: {results['general with io']:8.1f} us/SYNC   fast path + "
          f"{type(real_io).__name__}: {results['fast with io']:8.1f} us/SYNC"
          f"   ratio {results['general with io'] / results['fast with io']:5.2f}x")
    print(f"  baseline: bare python-can bus.send of 16 TPDO1 frames: {bare:8.1f} us/SYNC")
    print(f"  (our send path alone for the same 16 frames:    {fast_sends:8.1f} us)")
    print(f"  ratio fast simulator incl. sends / bare sends: {results['fast with io'] / bare:5.2f}x")
    bus.shutdown()
    if sink is not None:
        sink.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
