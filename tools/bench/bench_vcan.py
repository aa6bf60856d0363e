"""Benchmark: the shortest SYNC period the master sustains against 16 `cdpr sim` drives on a real vcan0.

`python tools/bench/bench_vcan.py [--periods 20,15,10,8] [--cycles 500]` boots User-Mode Linux once (or
runs natively with `--inside` where vcan0 is up): master and drives in separate processes, CSP on a
gentle sinusoid for `--cycles` cycles per period, a fresh sim per period. Baseline in the same run: bare
python-can round trips between two processes. Prints numbers and ratios, asserts nothing.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools.vcan import harness  # noqa: E402


def trial(channel: str, period_ms: float, cycles: int, deadline_frac: float | None) -> dict[str, float | int]:
    """One fresh sim + master at `period_ms`: bring up, CSP `cycles` cycles; the CspStats summary plus faults."""
    import can

    from tools.vcan.csp_master import bring_up, make_master, master_settings, run_csp, start_sim, stop_process

    over: dict[str, Any] = {} if deadline_frac is None else {"tpdo_deadline_ms": deadline_frac * period_ms}
    sim = start_sim(channel)
    bus = can.Bus(interface="socketcan", channel=channel)
    master = make_master(bus, master_settings(period_ms, **over))
    try:
        try:
            bring_up(master)
        except Exception as exc:  # noqa: BLE001 - a drive faulting during bring-up is a result here, not a crash
            return {"period_ms": period_ms, "cycles": 0, "missing": -1, "late": -1, "faulted": 16,
                    "error": f"{type(exc).__name__}: {str(exc)[:120]}"}  # type: ignore[dict-item]  # the one text
        st = run_csp(master, cycles)
        out = st.summary()
        out["faulted"] = len(st.faulted)
        out["deadline_ms"] = round(master.settings.tpdo_deadline_s * 1000, 2)
        return out
    finally:
        master.close()
        bus.shutdown()
        stop_process(sim)


def inside(channel: str, periods: Sequence[float], cycles: int, frames: int, deadline_frac: float | None) -> int:
    """Baseline round trips, then one trial per period; print a line per trial and the summary with ratios."""
    from tools.vcan.bench import round_trips_python_can

    t0 = time.perf_counter()
    rate = round_trips_python_can(channel, frames)
    bare_cycle_s = 16 / rate  # 16 frames out and 16 back between two processes, one at a time
    print(f"bench vcan master: baseline python-can round trips/s = {rate:.0f} "
          f"(16 round trips = {bare_cycle_s * 1000:.2f} ms)", flush=True)
    results = []
    for p in periods:
        r = trial(channel, p, cycles, deadline_frac)
        results.append(r)
        if "error" in r:
            print(f"bench vcan master: {p:g} ms: bring-up failed: {r['error']}", flush=True)
            continue
        ok = r["missing"] == 0 and r["faulted"] == 0
        print(f"bench vcan master: {p:g} ms x {r['cycles']}: missing {r['missing']}, late {r['late']}, "
              f"drives faulted {r['faulted']}, deadline {r['deadline_ms']} ms; interval mean {r['interval_mean_ms']} "
              f"p99 {r['interval_p99_ms']} max {r['interval_max_ms']} ms; exchange median {r['exchange_median_ms']} "
              f"p99 {r['exchange_p99_ms']} ms; SYNC->last TPDO median {r['rx_median_ms']} ms"
              f" -> {'sustained' if ok else 'NOT sustained'}", flush=True)
    good = [r for r in results if "error" not in r and r["missing"] == 0 and r["faulted"] == 0]
    if good:
        best = min(good, key=lambda r: r["period_ms"])
        ex = float(best["exchange_median_ms"]) / 1000
        print(f"bench vcan master: shortest sustained period = {best['period_ms']:g} ms (target 10 ms); "
              f"= {best['period_ms'] / 1000 / bare_cycle_s:.1f}x the bare 16-round-trip time; "
              f"master exchange median {ex * 1000:.2f} ms = {ex / bare_cycle_s:.2f}x the bare 16 round trips")
    else:
        print(f"bench vcan master: no period in {list(periods)} sustained with 0 missing TPDOs")
    print(f"bench vcan master: wall {time.perf_counter() - t0:.1f} s in the guest")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Boot UML once and run the trials inside (or natively with --inside)."""
    ap = argparse.ArgumentParser(prog="tools/bench/bench_vcan.py", description=__doc__.splitlines()[0])
    ap.add_argument("--periods", default="20,15,10,8", help="SYNC periods to try, ms (default 20,15,10,8)")
    ap.add_argument("--cycles", type=int, default=500)
    ap.add_argument("--frames", type=int, default=2000, help="round trips for the baseline")
    ap.add_argument("--deadline-frac", type=float, default=None,
                    help="TPDO deadline as a fraction of the period (default: the config's, 0.8)")
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--mem", type=int, default=1024)
    ap.add_argument("--inside", action="store_true", help="run here (vcan0 must be up): inside the guest or natively")
    args = ap.parse_args(argv)
    try:
        periods = [float(x) for x in args.periods.split(",") if x.strip()]
    except ValueError:
        print(f"bench_vcan: --periods {args.periods!r}: expected numbers like 20,15,10,8", file=sys.stderr)
        return 2
    if not periods or any(p <= 0 for p in periods):
        print(f"bench_vcan: --periods {args.periods!r}: need periods > 0 ms", file=sys.stderr)
        return 2
    if args.inside:
        return inside(args.channel, periods, args.cycles, args.frames, args.deadline_frac)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--inside", "--periods", args.periods,
           "--cycles", str(args.cycles), "--frames", str(args.frames), "--channel", args.channel]
    if args.deadline_frac is not None:
        cmd += ["--deadline-frac", str(args.deadline_frac)]
    timeout = 60 + len(periods) * (args.cycles * max(periods) / 1000 + 30)
    try:
        r = harness.run_in_uml(cmd, cwd=ROOT, rw_dirs=[ROOT], mem_mb=args.mem, timeout_s=timeout,
                               env={"PYTHONDONTWRITEBYTECODE": "1"})
    except harness.HarnessError as exc:
        print(f"bench_vcan: {exc}", file=sys.stderr)
        return 1
    print(f"bench vcan master: UML boot {r.boot_s or float('nan'):.2f} s, wall {r.wall_s:.1f} s")
    return r.exit_code


if __name__ == "__main__":
    sys.exit(main())
