"""Benchmark: does the telemetry writer's memory stay flat over a long recording?

Writes N synthetic 10 ms cycles through the code path of the telemetry child process
(`TelemetryWriter(threaded=False).write_drained`, one drain of `--batch` cycles per flush period, an
event every 1,000 cycles, the meta `cdpr run` sends) to an .rrd, and samples the process's RSS
(/proc/self/status VmRSS) every `--every` cycles. Each configuration runs in a fresh interpreter:

  old  `chunk_s=0`: every drain sent at once (the writer before the fix): ~80 Rerun chunks per drain,
       and Rerun's file sink keeps a row of footer metadata per chunk until close
  new  the default for an .rrd-only recording (`RRD_CHUNK_S` of cycles per send)

`--process` feeds a real `TelemetryProcess` instead and samples the child's RSS and the parent's.
Prints RSS at 5k/10k/20k/40k/60k cycles, the growth after the warm-up (`--warmup`, 20k cycles: the
new mode's first two batches, allocator pools) as a fitted MB per 10k cycles and per 10 min of
cycles (requirement: < 5 MB), chunks sent, the .rrd's bytes per cycle and whether it passed Rerun's
footer check. The old mode takes ~3 min for 60k cycles (the new one ~2 s). Run:
`.venv/bin/python -m tools.bench.bench_telemetry_memory [--cycles 60000] [--mode both|old|new] [--process]
[--chunk-s S]`.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

MARKS = (5_000, 10_000, 20_000, 40_000, 60_000)
META = {"config": "config/skatebot.yaml", "config_sha256": "0" * 64, "program": "cdpr-bridge bench"}


def rss_mb(pid: int | str = "self") -> float:
    """Resident set size of a process, MB (VmRSS)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


class _Feed:
    """Synthetic cycles, `batch` at a time, from a fixed pool of samples re-stamped with new cycle
    numbers and times (so the benchmark itself holds no more memory as it goes)."""

    def __init__(self, batch: int, period_s: float) -> None:
        from tools.bench.bench_telemetry import _sample

        rng = np.random.default_rng(0)
        self.period_s = period_s
        self.pool = [_sample(k, period_s, rng) for k in range(batch)]
        self.next_cycle = 0

    def samples(self) -> list[Any]:
        for s in self.pool:
            s.cycle = self.next_cycle
            s.time_s = self.next_cycle * self.period_s
            self.next_cycle += 1
        return self.pool


def _event(cycle: int, period_s: float) -> Any:
    from bridge.telemetry import Event

    return Event(time_s=cycle * period_s, cycle=cycle, node=3, kind="EMCY", text=f"0x8611 bench {cycle}")


def _finish(res: dict[str, Any], rrd: Path, stats: Any, t0: float) -> dict[str, Any]:
    from rerun_bindings import check_for_rrd_footer

    res["wall_s"] = time.perf_counter() - t0
    res["rrd_bytes"] = rrd.stat().st_size if rrd.exists() else 0
    res["footer_ok"] = bool(stats.rrd is not None and check_for_rrd_footer(rrd))
    res["write_error"] = stats.write_error
    res["cycles_sent"] = stats.cycles_sent
    res["events_sent"] = stats.events_sent
    return res


def _chunk_kw(mode: str, chunk_s: float | None) -> dict[str, Any]:
    """The writer's chunk span for a mode: old = every drain at once; new = the default (or --chunk-s)."""
    if mode == "old":
        return {"chunk_s": 0.0}
    return {} if chunk_s is None else {"chunk_s": chunk_s}


def run_writer(mode: str, n: int, batch: int, every: int, period_s: float, tmp: Path,
               chunk_s: float | None = None) -> dict[str, Any]:
    """The child's code path in this process: TelemetryWriter(threaded=False).write_drained."""
    from bridge.telemetry import CycleColumns, SinkSpec, TelemetryWriter
    from tools.bench.bench_telemetry import GEOMETRY

    rrd = tmp / f"{mode}.rrd"
    kw = _chunk_kw(mode, chunk_s)
    w = TelemetryWriter(GEOMETRY, SinkSpec(rrd=rrd), threaded=False, meta=META, **kw)
    chunks = [0]
    longest = {"send_ms": 0.0, "batch_ms": 0.0}
    send, send_held = w.stream.send_columns, w._send_held

    def counting(*a: Any, **k: Any) -> Any:   # one send_columns call = one Rerun chunk
        chunks[0] += 1
        t = time.perf_counter()
        out = send(*a, **k)
        longest["send_ms"] = max(longest["send_ms"], 1e3 * (time.perf_counter() - t))
        return out

    def timed_held() -> None:   # one held batch: its columns sent and written (settle)
        t = time.perf_counter()
        send_held()
        longest["batch_ms"] = max(longest["batch_ms"], 1e3 * (time.perf_counter() - t))

    w.stream.send_columns = counting  # type: ignore[method-assign]  # counted for this bench
    w._send_held = timed_held  # type: ignore[method-assign]  # timed for this bench
    feed = _Feed(batch, period_s)
    res: dict[str, Any] = {"mode": mode, "chunk_s": w.chunk_s, "rss": [], "max_held_rows": 0,
                           "max_pending_events": 0, "longest": longest}
    t0 = time.perf_counter()
    res["rss"].append((0, rss_mb(), 0))
    while feed.next_cycle < n:
        samples = feed.samples()
        k = feed.next_cycle
        events = [_event(k - 1, period_s)] if k % 1000 == 0 else []
        w.write_drained(CycleColumns.from_samples(samples, GEOMETRY.n_ropes, 16), events)
        res["max_held_rows"] = max(res["max_held_rows"], w._held.rows)
        res["max_pending_events"] = max(res["max_pending_events"], len(w._pending))
        if k % every == 0:
            res["rss"].append((k, rss_mb(), chunks[0]))
    res["cycle_memory"] = len(w.sender._cycle_time)
    stats = w.close()
    res["rss_closed"] = rss_mb()
    res["chunks"] = chunks[0]
    return _finish(res, rrd, stats, t0)


def run_process(mode: str, n: int, batch: int, every: int, period_s: float, tmp: Path,
                chunk_s: float | None = None) -> dict[str, Any]:
    """Through a real TelemetryProcess: the child's RSS (and the parent's) as cycles go down the pipe."""
    from bridge.telemetry import SinkSpec
    from bridge.telemetry.process import TelemetryProcess
    from tools.bench.bench_telemetry import GEOMETRY

    rrd = tmp / f"{mode}.rrd"
    kw = _chunk_kw(mode, chunk_s)
    p = TelemetryProcess(GEOMETRY, SinkSpec(rrd=rrd), meta=META, flush_period_s=0.002, **kw)
    feed = _Feed(batch, period_s)
    res: dict[str, Any] = {"mode": mode, "chunk_s": kw.get("chunk_s"), "rss": [], "parent_rss": []}
    t0 = time.perf_counter()
    while feed.next_cycle < n:
        for s in feed.samples():
            p.log_cycle(s)
        k = feed.next_cycle
        if k % 1000 == 0:
            p.log_event(_event(k - 1, period_s))
        while p._cycles:   # one drain per batch, and the pipe's back-pressure, not a full queue
            time.sleep(0.0005)
        if k % every == 0:
            res["rss"].append((k, rss_mb(p.pid or 0), 0))
            res["parent_rss"].append((k, rss_mb(), 0))
    stats = p.close()
    res["dropped"] = stats.cycles_dropped
    return _finish(res, rrd, stats, t0)


def _at(series: list[tuple[int, float, int]], k: int) -> tuple[float, int] | None:
    for c, r, ch in series:
        if c == k:
            return r, ch
    return None


def growth_per_10k(series: list[tuple[int, float, int]], warmup: int) -> tuple[float, float]:
    """(least-squares slope of RSS over the cycles after `warmup`, MB per 10k cycles; growth from
    `warmup` to the last sample, MB)."""
    pts = [(c, r) for c, r, _ in series if c >= warmup]
    if len(pts) < 2:
        return float("nan"), float("nan")
    x = np.array([c for c, _ in pts], dtype=float)
    y = np.array([r for _, r in pts])
    return float(np.polyfit(x, y, 1)[0] * 1e4), float(y[-1] - y[0])


def report(res: dict[str, Any], warmup: int, period_s: float) -> None:
    series = res["rss"]
    n = series[-1][0]
    slope, grown = growth_per_10k(series, warmup)
    marks = "  ".join(f"{k // 1000}k {_at(series, k)[0]:6.1f}"  # type: ignore[index]  # not None: filtered
                      for k in MARKS if _at(series, k))
    chunk = "every drain" if res["chunk_s"] == 0 else (f"{res['chunk_s']:g} s" if res["chunk_s"] else "default")
    print(f"[{res['mode']}] chunk span {chunk}: {n:,} cycles in {res['wall_s']:.1f} s")
    print(f"  RSS MB at  {marks}")
    minutes = (n - warmup) * period_s / 60.0
    per_10_min = slope * 600.0 / (period_s * 1e4)
    print(f"  growth after the first {warmup // 1000}k cycles: {slope:+.2f} MB per 10k cycles (fit) = "
          f"{per_10_min:+.1f} MB per 10 min of cycles (requirement: < 5 MB); "
          f"{grown:+.1f} MB measured over {minutes:.1f} min")
    if "chunks" in res:
        print(f"  chunks sent: {res['chunks']:,} ({res['chunks'] / n * 1e4:,.0f} per 10k cycles); "
              f"python side at most {res['max_held_rows']} cycles held, {res['max_pending_events']} events "
              f"waiting, {res['cycle_memory']} cycle times kept; RSS after close {res['rss_closed']:.1f} MB")
        print(f"  longest send_columns {res['longest']['send_ms']:.1f} ms; longest batch sent and written "
              f"{res['longest']['batch_ms']:.0f} ms")
    if "parent_rss" in res:
        ps, pg = growth_per_10k(res["parent_rss"], warmup)
        print(f"  parent process: {ps:+.2f} MB per 10k cycles (fit), {pg:+.1f} MB after {warmup // 1000}k; "
              f"dropped {res['dropped']}")
    print(f"  .rrd {res['rrd_bytes'] / 1e6:.1f} MB = {res['rrd_bytes'] / n:,.0f} B/cycle; "
          f"footer check {'passed' if res['footer_ok'] else 'FAILED'}"
          f"{'' if res['write_error'] is None else ': ' + str(res['write_error'])}; "
          f"sent {res['cycles_sent']:,} cycles, {res['events_sent']} events")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=60_000)
    ap.add_argument("--batch", type=int, default=10, help="cycles per drain (flush period / cycle period)")
    ap.add_argument("--period-ms", type=float, default=10.0)
    ap.add_argument("--every", type=int, default=1000, help="sample RSS every this many cycles")
    ap.add_argument("--warmup", type=int, default=20_000,
                    help="cycles before growth is counted (the first two 60 s batches, allocator pools)")
    ap.add_argument("--mode", choices=("both", "old", "new"), default="both")
    ap.add_argument("--process", action="store_true", help="through TelemetryProcess (the child's RSS)")
    ap.add_argument("--chunk-s", type=float, default=None, help="the new mode's chunk span (default: the writer's)")
    ap.add_argument("--one", choices=("old", "new"), help=argparse.SUPPRESS)   # a fresh interpreter's run
    args = ap.parse_args(argv)
    if args.every % args.batch:
        ap.error("--every must be a multiple of --batch")
    period = args.period_ms / 1e3
    if args.one:
        with tempfile.TemporaryDirectory() as tmp:
            run = run_process if args.process else run_writer
            res = run(args.one, args.cycles, args.batch, args.every, period, Path(tmp), args.chunk_s)
        print(json.dumps(res))
        return 0
    modes = ("old", "new") if args.mode == "both" else (args.mode,)
    path = "TelemetryProcess child" if args.process else "TelemetryWriter(threaded=False).write_drained"
    print(f"telemetry memory: {args.cycles:,} cycles of {args.period_ms:g} ms, {args.batch} per drain, "
          f"through {path}")
    results = {}
    for mode in modes:   # each in a fresh interpreter: RSS of one run does not carry into the other
        cmd = [sys.executable, "-m", "tools.bench.bench_telemetry_memory", "--one", mode,
               "--cycles", str(args.cycles), "--batch", str(args.batch), "--period-ms", str(args.period_ms),
               "--every", str(args.every)] + (["--process"] if args.process else []) \
            + ([] if args.chunk_s is None else ["--chunk-s", str(args.chunk_s)])
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        results[mode] = json.loads(out.strip().splitlines()[-1])
        report(results[mode], args.warmup, period)
    if len(results) == 2:
        so, _ = growth_per_10k(results["old"]["rss"], args.warmup)
        sn, _ = growth_per_10k(results["new"]["rss"], args.warmup)
        bo, bn = (results[m]["rrd_bytes"] / args.cycles for m in ("old", "new"))
        print(f"old vs new: {so:+.2f} vs {sn:+.2f} MB per 10k cycles; .rrd {bo:,.0f} vs {bn:,.0f} B/cycle")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
