"""The machine's floor for a periodic real-time loop (run by hand; prints numbers, asserts nothing).

Compiles tools/bench/floor.c (a C loop: sleep to each absolute deadline, then a fixed amount of
arithmetic) and runs it at the demo's SYNC period. No interpreter, no lock, no bus: whatever it
misses, the machine misses, and any Python cycle on this machine misses at least as often.
Prints late wake-ups (> T/2: a late SYNC in the bridge's terms), cycles whose fixed work ran
more than 5x slow (the CPU itself was slowed, e.g. by the hypervisor), the episodes they form
(events within 0.5 s), their rate, and the chance that a run as long as `cdpr demo` sees none.
Usage: .venv/bin/python tools/bench/bench_machine.py [--seconds 120] [--period-ms 10] [--work-ms 1]
       [--rt-priority 20] [--run-seconds 24]
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SOURCE = Path(__file__).with_name("floor.c")
EPISODE_GAP_S = 0.5   # events closer than this are one episode


def compiler() -> str | None:
    """A C compiler on PATH (cc, gcc or clang), or None."""
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path:
            return path
    return None


def build(out_dir: Path) -> Path:
    """Compile floor.c into out_dir; returns the executable (CalledProcessError on a build failure)."""
    cc = compiler()
    if cc is None:
        raise FileNotFoundError("no C compiler (cc, gcc or clang) on PATH")
    exe = out_dir / "floor"
    subprocess.run([cc, "-O1", "-o", str(exe), str(SOURCE)], check=True, capture_output=True, text=True)
    return exe


def run_floor(exe: Path, period_ms: float, seconds: float, work_ms: float, rt_priority: int) -> dict:
    """One run of the compiled floor; its JSON result."""
    out = subprocess.run([str(exe), f"{period_ms:g}", f"{seconds:g}", f"{work_ms:g}", str(rt_priority)],
                         check=True, capture_output=True, text=True, timeout=seconds + 60).stdout
    return json.loads(out.strip().splitlines()[-1])


def episodes(times_s: list[float], gap_s: float = EPISODE_GAP_S) -> list[tuple[float, float]]:
    """Group event times into episodes (start, end): events less than `gap_s` apart are one."""
    out: list[tuple[float, float]] = []
    for t in sorted(times_s):
        if out and t - out[-1][1] < gap_s:
            out[-1] = (out[-1][0], t)
        else:
            out.append((t, t))
    return out


def p_clean(rate_per_s: float, run_s: float) -> float:
    """Poisson chance of no episode in a run of `run_s` seconds: exp(−rate·run_s)."""
    return math.exp(-rate_per_s * run_s)


def report(res: dict, seconds: float, run_s: float) -> list[str]:
    """The printed lines for one floor result."""
    late = [(float(t), float(v)) for t, v in res["late"]]
    slow = [(float(t), float(w), float(c)) for t, w, c in res["slow"]]
    eps = episodes([t for t, _ in late] + [t for t, _, _ in slow])
    rate = len(eps) / seconds
    sched = "SCHED_FIFO" if res["fifo"] else "normal scheduling"
    lines = [f"C loop, T = {res['period_ms']:g} ms, work {res['work_ms']:.2f} ms, {sched}, {res['cycles']} cycles "
             f"over {seconds:g} s:",
             f"  late wake-ups (> T/2)      {len(late)} (max lateness {res['max_late_ms']:.1f} ms)",
             f"  work > 5x its time         {len(slow)}"
             + (f" (worst {max(w for _, w, _ in slow):.1f} ms wall, {max(c for _, _, c in slow):.1f} ms CPU, "
                f"for {res['work_ms']:.2f} ms of work)" if slow else ""),
             f"  episodes                   {len(eps)} ({rate * 60:.2f} per minute)"
             + (f" at {', '.join(f'{a:.1f} s' for a, _ in eps[:8])}{' …' if len(eps) > 8 else ''}" if eps else ""),
             f"  a {run_s:g} s run with no episode: {100 * p_clean(rate, run_s):.0f} % of runs "
             f"(exp(-rate x {run_s:g} s))"]
    return lines


def main(argv: list[str] | None = None) -> int:
    """Build and run the C floor; print its numbers."""
    ap = argparse.ArgumentParser(prog="bench_machine", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0, help="run length (default 120)")
    ap.add_argument("--period-ms", type=float, default=10.0, help="period, ms (default 10: the demo's SYNC)")
    ap.add_argument("--work-ms", type=float, default=1.0,
                    help="fixed work per cycle, ms (default 1: about the bridge's)")
    ap.add_argument("--rt-priority", type=int, default=20, help="SCHED_FIFO priority, 0 = normal (default 20)")
    ap.add_argument("--run-seconds", type=float, default=24.0,
                    help="run length for the clean-run chance (default 24: `cdpr demo`'s cyclic phase)")
    args = ap.parse_args(argv)
    for name in ("seconds", "period_ms", "run_seconds"):
        if getattr(args, name) <= 0:
            print(f"bench_machine: error: --{name.replace('_', '-')} must be > 0", file=sys.stderr)
            return 2
    if not 0 <= args.work_ms < args.period_ms:
        print("bench_machine: error: --work-ms must be >= 0 and below --period-ms", file=sys.stderr)
        return 2
    if not 0 <= args.rt_priority <= 99:
        print("bench_machine: error: --rt-priority must be 0..99", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="cdpr-floor-") as tmp:
        try:
            exe = build(Path(tmp))
        except FileNotFoundError as exc:
            print(f"bench_machine: skipped: {exc}")
            return 0
        except subprocess.CalledProcessError as exc:
            print(f"bench_machine: error: {SOURCE.name} did not compile: {exc.stderr.strip().splitlines()[-1:]}",
                  file=sys.stderr)
            return 1
        res = run_floor(exe, args.period_ms, args.seconds, args.work_ms, args.rt_priority)
    print("\n".join(report(res, args.seconds, args.run_seconds)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
