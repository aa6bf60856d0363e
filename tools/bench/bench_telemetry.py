"""Benchmark: what telemetry costs the SYNC cycle, and how fast replay's columnar path writes.

Prints the cost of `log_cycle` on the calling thread (µs), the busy time and lateness of a
simulated 10 ms cycle loop with and without telemetry (same run, ratio vs baseline; target
≤ 10 % slowdown), and the cycles/s of `write_columns` (replay). Run:
`.venv/bin/python -m tools.bench.bench_telemetry [--cycles 500] [--work-ms 2]`.
"""
from __future__ import annotations

import argparse
import statistics
import struct
import tempfile
import time
from pathlib import Path

import numpy as np

from bridge.allocation import allocator_for
from bridge.canlog import CanRecord
from bridge.config import Config
from bridge.telemetry import CycleColumns, CycleSample, SceneGeometry, SinkSpec, TelemetryWriter

ANCHORS = np.array([[-744, 327, 3034], [744, 327, 3034], [444, -327, 3034], [-444, -327, 3034],
                    [-1501, 751, 0], [1501, 751, 0], [1201, -751, 0], [-1201, -751, 0]], dtype=float)
POINTS = np.array([[-504, -252, 334], [504, -252, 334], [204, 252, 334], [-204, 252, 334],
                   [-504, -252, 0], [504, -252, 0], [204, 252, 0], [-204, 252, 0]], dtype=float)
GEOMETRY = SceneGeometry(ANCHORS, POINTS, np.array([1008.0, 504.0, 334.0]))


def _work(iterations: int) -> float:
    """Stand-in for the cycle's own work (IK, allocation, FK): small numpy ops, holds the GIL."""
    acc = 0.0
    v = np.linspace(0.0, 1.0, 24).reshape(8, 3)
    for _ in range(iterations):
        acc += float(np.linalg.norm(v + acc * 1e-12, axis=1).sum())
    return acc


def _calibrate(work_ms: float) -> int:
    """Iterations of `_work` that take about work_ms on this machine (median of a few tries)."""
    n = 200
    per = []
    for _ in range(5):
        t0 = time.perf_counter()
        _work(n)
        per.append((time.perf_counter() - t0) / n)
    return max(1, int(work_ms * 1e-3 / statistics.median(per)))


def _sample(k: int, period_s: float, rng: np.random.Generator) -> CycleSample:
    pose = np.array([0.0, 0.0, 1500.0, 0.0, 0.0, 0.0]) + rng.normal(size=6)
    return CycleSample(cycle=k, time_s=k * period_s, pose=pose, pose_target=pose.copy(),
                       lengths=rng.uniform(800, 2800, 8), lengths_target=rng.uniform(800, 2800, 8),
                       positions_mm=rng.uniform(0, 400, 16), targets_mm=rng.uniform(0, 400, 16),
                       tensions=rng.uniform(20, 2000, 8), following_error_mm=None if k % 10 else np.zeros(16),
                       drive_states=["operation enabled"] * 16, bus_load=0.35, cycle_time_s=period_s,
                       fk_residual_mm=1e-4)


def _loop(cycles: int, period_s: float, iterations: int, writer: TelemetryWriter | None) -> dict[str, float]:
    """A deadline-driven cycle loop: work, (log), sleep to the next deadline. Returns timings."""
    rng = np.random.default_rng(0)
    samples = [_sample(k, period_s, rng) for k in range(cycles)]  # built up front: not telemetry's cost
    busy: list[float] = []
    late: list[float] = []
    log_cost: list[float] = []
    start = time.perf_counter()
    for k in range(cycles):
        deadline = start + k * period_s
        now = time.perf_counter()
        if now < deadline:
            time.sleep(deadline - now)
        t0 = time.perf_counter()
        late.append(max(0.0, t0 - deadline))
        _work(iterations)
        if writer is not None:
            t1 = time.perf_counter()
            writer.log_cycle(samples[k])
            log_cost.append(time.perf_counter() - t1)
        busy.append(time.perf_counter() - t0)
    total = time.perf_counter() - start
    return {"busy_mean_ms": 1e3 * statistics.fmean(busy), "busy_p99_ms": 1e3 * float(np.percentile(busy, 99)),
            "late_mean_ms": 1e3 * statistics.fmean(late), "late_max_ms": 1e3 * max(late),
            "overruns": float(sum(b > period_s for b in busy)), "total_s": total,
            "log_us_mean": 1e6 * statistics.fmean(log_cost) if log_cost else 0.0,
            "log_us_median": 1e6 * statistics.median(log_cost) if log_cost else 0.0,
            "log_us_max": 1e6 * max(log_cost) if log_cost else 0.0}


def _columns(n: int, period_s: float) -> CycleColumns:
    rng = np.random.default_rng(1)
    pose = np.tile([0.0, 0.0, 1500.0, 0.0, 0.0, 0.0], (n, 1)) + rng.normal(size=(n, 6))
    return CycleColumns(cycle=np.arange(n, dtype=np.int64), time_s=np.arange(n) * period_s, pose=pose,
                        pose_target=pose.copy(), lengths=rng.uniform(800, 2800, (n, 8)),
                        lengths_target=rng.uniform(800, 2800, (n, 8)), positions_mm=rng.uniform(0, 400, (n, 16)),
                        targets_mm=rng.uniform(0, 400, (n, 16)), bus_load=np.full(n, 0.35),
                        cycle_time_s=np.full(n, period_s), fk_residual_mm=np.full(n, 1e-4))


def synthetic_run(cfg: Config, n_cycles: int, *, t_start: float = 1_797_187_280.0, emcy_at: int | None = None,
                  seed: int = 0) -> tuple[list[CanRecord], list[CycleSample]]:
    """A 16-drive CSP run as the bus carries it, and the samples a live cycle would log from it.

    Frames per cycle: 16 RPDO1, SYNC, 16 TPDO1 (drive lag model), TPDO2 every 10th SYNC, heartbeats
    every 100 ms; a preamble of NMT start, the PDO remap SDO writes for node 1 and boot heartbeats.
    Live samples use per-cycle warm FK (as the supervisor does), not replay's batched FK.
    """
    from drivers import sdo_codec as sc
    from drivers.pdo import pdo_plan
    from kinematics.forward import forward_kinematics, forward_kinematics_cold
    from kinematics.geometry import Geometry
    from kinematics.inverse import inverse_kinematics

    rng = np.random.default_rng(seed)
    alloc = allocator_for(cfg)
    geom = Geometry.from_dict(cfg.geometry)
    nodes = cfg.nodes
    period = float(cfg.bus["sync_period_ms"]) / 1e3
    lag = np.array([cfg.carriage(n).lag_s for n in nodes])
    centre = np.array([0.0, 0.0, 1500.0, 0.0, 0.0, 0.0])
    recs: list[CanRecord] = []
    t = t_start

    def frame(cob: int, data: bytes, dt: float = 2e-5) -> None:
        nonlocal t
        t += dt
        recs.append(CanRecord(t, "vcan0", cob, False, False, bytes(data)))

    frame(0x000, bytes([0x80, 0]))
    for w in pdo_plan(nodes[0]):
        frame(0x600 + nodes[0], sc.expedited_download(w.index, w.sub, w.data()))
        frame(0x580 + nodes[0], bytes([0x60, w.index & 0xFF, w.index >> 8, w.sub, 0, 0, 0, 0]))
    for n in nodes:
        frame(0x700 + n, b"\x7f")
    frame(0x000, bytes([0x01, 0]))
    q0 = centre.copy()
    s_act = alloc.allocate(inverse_kinematics(geom, q0))
    live: list[CycleSample] = []
    q_prev: np.ndarray | None = None
    sync_t0 = t + 1e-3
    for k in range(n_cycles):
        tk = k * period
        q_t = centre + np.array([120 * np.sin(0.7 * tk), 80 * np.sin(0.5 * tk), 100 * np.sin(0.3 * tk),
                                 0.04 * np.sin(0.9 * tk), 0.03 * np.sin(0.6 * tk), 0.05 * np.sin(0.4 * tk)])
        s_t = alloc.allocate(inverse_kinematics(geom, q_t))
        tgt_counts = alloc.mm_to_counts(s_t)
        t = sync_t0 + tk - 4e-4
        sw = 0x0627 if k >= 3 else (0x0640, 0x0621, 0x0623)[k]
        for j, n in enumerate(nodes):
            frame(0x200 + n, struct.pack("<Hi", 0x0F if k >= 3 else (0x06, 0x07, 0x0F)[k], int(tgt_counts[j])), 2.2e-5)
        t = sync_t0 + tk
        frame(0x080, b"", 0.0)
        s_act = s_act + (alloc.counts_to_mm(tgt_counts) - s_act) * (1 - np.exp(-period / lag))
        counts = np.rint(s_act * alloc.counts_per_mm).astype(np.int64)
        for j, n in enumerate(nodes):
            frame(0x180 + n, struct.pack("<Hi", sw, int(counts[j])), 1e-4 + 2e-5 * rng.random())
        ferr = None
        if k % 10 == 0:
            fe_counts = tgt_counts - counts
            ferr = fe_counts / alloc.counts_per_mm
            for j, n in enumerate(nodes):
                frame(0x280 + n, struct.pack("<ih", int(fe_counts[j]), 100), 1e-4)
        if k % 10 == 5:
            for n in nodes:
                frame(0x700 + n, b"\x05", 3e-5)
        if emcy_at is not None and k == emcy_at:
            frame(0x080 + nodes[4], bytes([0x11, 0x86, 0x01, 0, 0, 0, 0, 0]))
        # what the live cycle computes from the same counts
        s_mm = alloc.counts_to_mm(counts)
        lengths = alloc.lengths_from_carriages(s_mm)
        fk = (forward_kinematics_cold(geom, lengths, workspace=cfg.workspace) if q_prev is None
              else forward_kinematics(geom, lengths, q_prev))
        q_prev = fk.pose
        live.append(CycleSample(cycle=k + 1, time_s=tk, pose=fk.pose, pose_target=q_t,
                                lengths=lengths, lengths_target=inverse_kinematics(geom, q_t), positions_mm=s_mm,
                                targets_mm=alloc.counts_to_mm(tgt_counts), following_error_mm=ferr,
                                drive_states=[sw] * len(nodes), cycle_time_s=period,
                                fk_residual_mm=fk.residual_mm))  # type: ignore[arg-type]  # one row: an FKResult
    return recs, live


def main(argv: list[str] | None = None) -> int:
    """Run the three measurements and print them with the ratio against the no-telemetry baseline."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=500)
    ap.add_argument("--period-ms", type=float, default=10.0)
    ap.add_argument("--work-ms", type=float, default=2.0, help="simulated cycle work per SYNC")
    ap.add_argument("--replay-cycles", type=int, default=3000)
    ap.add_argument("--log-frames", type=int, default=100_000, help="frames in the replayed CAN log")
    args = ap.parse_args(argv)
    period = args.period_ms / 1e3
    iters = _calibrate(args.work_ms)
    with tempfile.TemporaryDirectory() as tmp:
        base = _loop(args.cycles, period, iters, None)
        writer = TelemetryWriter(GEOMETRY, SinkSpec(rrd=Path(tmp) / "bench.rrd"))
        with_t = _loop(args.cycles, period, iters, writer)
        stats = writer.close()
        cols = _columns(args.replay_cycles, period)
        w2 = TelemetryWriter(GEOMETRY, SinkSpec(rrd=Path(tmp) / "replay.rrd"))
        t0 = time.perf_counter()
        w2.write_columns(cols)
        w2.close()
        replay_s = time.perf_counter() - t0
    print(f"simulated cycle: {args.cycles} cycles, period {args.period_ms} ms, work {args.work_ms} ms")
    print(f"log_cycle on the cycle thread: median {with_t['log_us_median']:.1f} µs, "
          f"mean {with_t['log_us_mean']:.1f} µs, max {with_t['log_us_max']:.1f} µs")
    for key in ("busy_mean_ms", "busy_p99_ms", "late_mean_ms", "late_max_ms", "overruns", "total_s"):
        b, w = base[key], with_t[key]
        ratio = f"{w / b:.3f}x" if b > 0 else "-"
        print(f"  {key:13s} without {b:9.3f}   with telemetry {w:9.3f}   ratio {ratio}")
    slowdown = with_t["busy_mean_ms"] / base["busy_mean_ms"] - 1.0
    print(f"cycle busy-time slowdown with telemetry: {100 * slowdown:+.1f} % (target <= 10 %)")
    print(f"telemetry: sent {stats.cycles_sent}, dropped {stats.cycles_dropped}, scenes {stats.scenes_sent}")
    print(f"write_columns (replay path): {args.replay_cycles} cycles in {replay_s * 1e3:.0f} ms = "
          f"{args.replay_cycles / replay_s:,.0f} cycles/s = {args.replay_cycles * period / replay_s:.0f}x real time")
    _bench_replay(args.log_frames)
    return 0


def _bench_replay(n_frames: int) -> None:
    """`cdpr replay` of a synthetic 10 ms run of about n_frames frames: speed vs real time (target >= 20x)."""
    from bridge.canlog import write_log
    from bridge.config import load_config
    from bridge.replay import replay_log

    cfg = load_config(None)
    per_cycle = 36.2  # 16 RPDO1 + SYNC + 16 TPDO1 + 1.6 TPDO2 + 1.6 heartbeats
    recs, _ = synthetic_run(cfg, int(n_frames / per_cycle))
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "run.log"
        write_log(log, recs[:n_frames], channel="vcan0")
        replay_log(log, cfg, write=False, progress=False)  # warm-up: numba FK kernels, imports
        for label, kwargs in (("summary only (decode + FK)", {"write": False}),
                              ("to .rrd", {"sinks": SinkSpec(rrd=Path(tmp) / "replay.rrd")})):
            res = replay_log(log, cfg, progress=False, **kwargs)
            print(f"replay {label}: {res.frames:,} frames, {res.cycles:,} cycles, {res.log_duration_s:.1f} s of log "
                  f"in {res.elapsed_s:.2f} s = {res.log_duration_s / res.elapsed_s:.0f}x real time (target >= 20x)")


if __name__ == "__main__":
    raise SystemExit(main())
