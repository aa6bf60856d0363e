"""Benchmark of the master's SYNC cycle for 16 drives on python-can `virtual` (run by hand, prints numbers).

1. CPU cost (this thread's CPU time) of `Master.exchange` per 16-drive cycle vs the bare python-can
   send/recv of the same frames (16 RPDO1 + SYNC out, 16 TPDO1 in), with ratio (target <= 1.5x).
2. The shortest sustained SYNC period with 0 missing TPDOs (target 4 ms), against the simulated drives
   of drivers/sim if importable, else a minimal echo responder thread (says which).
Usage: .venv/bin/python tools/bench/bench_master.py [--cycles 2000] [--periods 10,8,6,5,4,3]
"""
from __future__ import annotations

import argparse
import struct
import sys
import time
import uuid
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from drivers.master import Master
from drivers.settings import MasterSettings
from drivers.sim.echo import EchoResponder
from tools.bench.baseline import recv_tpdo1s

NODES = tuple(range(1, 17))
LIMITS = {n: (0, 5_242_880) for n in NODES}
_T1 = struct.Struct("<Hi")


def settings(period_ms: float, deadline_ms: float | None = None) -> MasterSettings:
    bus = {"sync_period_ms": period_ms, "master_node_id": 127, "master_heartbeat_ms": 100, "missing_tpdo_limit": 3,
           "tpdo_deadline_ms": deadline_ms or 0.8 * period_ms, "bitrate": 1_000_000}
    drives = {"heartbeat_ms": 100, "timeouts_ms": {"sdo": 100, "boot": 3000, "enable": 1000, "homing": 30000},
              "homing": {"method": 35}, "following_error_window_counts": 13107}
    return MasterSettings.from_sections(bus, drives, NODES, LIMITS)


def bare_cycle(bus: can.BusABC, targets: list[int]) -> int:
    """The baseline: what any python-can program must do for one cycle (build, send, SYNC, recv 16)."""
    for n, t in zip(NODES, targets):
        bus.send(can.Message(arbitration_id=0x200 + n, data=_T1.pack(0x0F, t), is_extended_id=False))
    bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    return recv_tpdo1s(bus, [0] * 16, time.perf_counter() + 0.05)


def cpu_cost(cycles: int) -> tuple[float, float]:
    ch = f"bench-{uuid.uuid4().hex[:8]}"
    drives = EchoResponder(ch, NODES, start=0, tpdo2_every=None)
    bus = can.Bus(interface="virtual", channel=ch)
    try:
        targets = [2_000_000 + n for n in NODES]
        for _ in range(50):
            bare_cycle(bus, targets)
        c0 = time.thread_time()
        for k in range(cycles):
            assert bare_cycle(bus, [t + k for t in targets]) == 16
        bare = (time.thread_time() - c0) / cycles
        m = Master(bus, settings(10, deadline_ms=50))
        cw = np.full(16, 0x0F, dtype=np.uint16)
        tg = np.array(targets, dtype=np.int32)
        for _ in range(50):
            m.exchange(cw, tg)
        c0 = time.thread_time()
        for k in range(cycles):
            res = m.exchange(cw, tg + k)
        ours = (time.thread_time() - c0) / cycles
        assert res.all_in
        m.close()
        return bare, ours
    finally:
        bus.shutdown()
        drives.close()


def sustained(period_ms: float, cycles: int, use_sim: bool) -> tuple[int, int, float]:
    """Run `cycles` at the period; returns (missing TPDOs, late TPDOs, worst cycle time ms)."""
    ch = f"bench-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=ch)
    if use_sim:
        from drivers.sim.network import SimNetwork
        from drivers.sim.testing import default_params

        sim_bus = can.Bus(interface="virtual", channel=ch)
        net = SimNetwork(sim_bus, default_params(NODES))
        net.start()

        class _Sim:
            def close(self) -> None:
                net.stop()
                sim_bus.shutdown()
        drives = _Sim()
    else:
        drives = EchoResponder(ch, NODES, start=0, tpdo2_every=None)  # type: ignore[assignment]  # also has close()
    try:
        m = Master(bus, settings(period_ms))
        m.nmt(0x01)  # start: the drives send TPDO1 on every SYNC (default mapping), not enabled
        cw = np.zeros(16, dtype=np.uint16)
        tg = np.full(16, 2_621_440, dtype=np.int32)
        time.sleep(0.05)
        p = period_ms / 1000
        nxt = time.perf_counter()
        worst = 0.0
        for _ in range(cycles):
            t0 = time.perf_counter()
            m.exchange(cw, tg)
            worst = max(worst, time.perf_counter() - t0)
            nxt += p
            d = nxt - time.perf_counter()
            if d > 0:
                time.sleep(d)
            else:
                nxt = time.perf_counter()
        c = m.cycle.counters
        m.close()
        return sum(c.missing), sum(c.late), worst * 1000
    finally:
        bus.shutdown()
        drives.close()


def configure_time() -> tuple[float, float, int]:
    """Configure 16 canopen LocalNodes: our parallel engine vs canopen's SdoClient node by node (s, s, transfers)."""
    import canopen

    from drivers.pdo import config_plan

    eds = str(Path(__file__).resolve().parents[2] / "drivers" / "eds" / "cdpr_drive.eds")
    ch = f"bench-{uuid.uuid4().hex[:8]}"
    slaves = canopen.Network()
    slaves.NOTIFIER_CYCLE = 0.05
    slaves.connect(interface="virtual", channel=ch)
    for n in NODES:
        slaves.add_node(canopen.LocalNode(n, canopen.import_od(eds, n)))
    bus = can.Bus(interface="virtual", channel=ch)
    s = settings(10)
    try:
        m = Master(bus, s)
        rep = m.configure()
        m.close()
    finally:
        bus.shutdown()
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05
    net.connect(interface="virtual", channel=ch)
    try:
        t0 = time.perf_counter()
        for n in NODES:
            node = net.add_node(n, eds)
            for w in config_plan(s, n):
                node.sdo.download(w.index, w.sub, w.data())
            for w in config_plan(s, n):
                if w.verify:
                    node.sdo.upload(w.index, w.sub)
        theirs = time.perf_counter() - t0
    finally:
        net.disconnect()
        slaves.disconnect()
    return rep.duration_s, theirs, rep.writes + rep.reads


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--periods", default="10,8,6,5,4,3,2")
    a = ap.parse_args(argv)
    bare, ours = cpu_cost(a.cycles)
    print(f"CPU per 16-drive cycle (thread time, {a.cycles} cycles, virtual bus, echo drives):")
    print(f"  bare python-can send/recv : {bare * 1e6:8.1f} us")
    print(f"  Master.exchange           : {ours * 1e6:8.1f} us")
    print(f"  ratio                     : {ours / bare:8.2f} x  (target <= 1.5 x)")
    ours_c, theirs_c, n_tr = configure_time()
    print(f"configure 16 drives ({n_tr} SDO transfers incl. identity + read-back) on virtual vs canopen LocalNodes:")
    print(f"  Master.configure (parallel engine)   : {ours_c * 1000:8.1f} ms")
    print(f"  canopen SdoClient, node by node      : {theirs_c * 1000:8.1f} ms (writes + read-back, no identity)")
    print(f"  ratio                                : {theirs_c / ours_c:8.2f} x")
    for use_sim, label in ((True, "16 drivers.sim drives, threaded"), (False, "echo responder")):
        print(f"sustained SYNC period, 0 missing TPDOs wanted ({label}, in this process):")
        best = None
        for ps in a.periods.split(","):
            pm = float(ps)
            n = max(200, min(a.cycles, int(2000 / pm)))
            miss, late, worst = sustained(pm, n, use_sim)
            print(f"  {pm:5.1f} ms x {n:5d}: missing {miss:4d}  late {late:4d}  worst cycle {worst:6.2f} ms")
            if miss == 0:
                best = pm if best is None else min(best, pm)
        print(f"  shortest period with 0 missing: {best} ms (target 4 ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
