"""A/B of `bench_cycle`'s cycle CPU against the bare frame-I/O floor: this tree against another
revision, interleaved, on the same host (run by hand; prints numbers, asserts nothing).

    python -m tools.bench.ab --rev 8231dd0 --runs 5 [--cycles 1000]

The other revision is checked out into a temporary git worktree; each run is a fresh interpreter
(`bench_cycle.cpu_cost`) in that tree or in this one, A B A B …, so that a drift of the shared host
hits both alike. Prints every run's ratio (bridge CPU per cycle / floor per cycle) and µs, the medians,
and the change of the median ratio in percent.
"""
from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROBE = "from tools.bench.bench_cycle import cpu_cost; cpu_cost({cycles})"
LINE = re.compile(r"bridge (\d+) us/cycle.*?floor: (\d+) us/cycle; ratio ([\d.]+)x", re.S)


def one_run(tree: Path, cycles: int) -> tuple[float, float, float]:
    """(ratio, bridge µs, floor µs) of one `cpu_cost` in a fresh interpreter with `tree` first on the path."""
    p = subprocess.run([sys.executable, "-c", PROBE.format(cycles=cycles)], cwd=tree, capture_output=True,
                       text=True, timeout=1800, env={**os.environ, "PYTHONPATH": str(tree)})
    m = LINE.search(p.stdout)
    if p.returncode != 0 or m is None:
        raise RuntimeError(f"{tree}: bench failed (exit {p.returncode}): {(p.stdout + p.stderr)[-800:]}")
    return float(m.group(3)), float(m.group(1)), float(m.group(2))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", required=True, help="the baseline revision (a commit or branch)")
    ap.add_argument("--runs", type=int, default=5, help="runs of each side (default 5)")
    ap.add_argument("--cycles", type=int, default=1000, help="cycles per run (default 1000)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base), args.rev], check=True,
                       capture_output=True)
        try:
            runs: dict[str, list[tuple[float, float, float]]] = {"A (base)": [], "B (this tree)": []}
            for i in range(args.runs):
                for name, tree in (("A (base)", base), ("B (this tree)", ROOT)):
                    r = one_run(tree, args.cycles)
                    runs[name].append(r)
                    print(f"run {i + 1} {name}: ratio {r[0]:.2f}x (bridge {r[1]:.0f} us, floor {r[2]:.0f} us)",
                          flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], capture_output=True)
    med = {k: statistics.median(r[0] for r in v) for k, v in runs.items()}
    us = {k: statistics.median(r[1] for r in v) for k, v in runs.items()}
    a, b = med["A (base)"], med["B (this tree)"]
    print(f"median ratio: A {a:.2f}x ({us['A (base)']:.0f} us), B {b:.2f}x ({us['B (this tree)']:.0f} us); "
          f"B against A {100 * (b / a - 1):+.1f} % (base {args.rev}, {args.runs} interleaved runs each)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
