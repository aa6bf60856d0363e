"""`python -m tools.bench`: run every benchmark module tools/bench/bench_*.py (or `--list` them, or name some)."""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import tools.bench


def benches() -> list[str]:
    """Names of the benchmark modules (bench_*) in this package."""
    return sorted(m.name for m in pkgutil.iter_modules(tools.bench.__path__) if m.name.startswith("bench_"))


def main(argv: list[str] | None = None) -> int:
    """Run the named benches (default all); each module has main(argv) -> int."""
    ap = argparse.ArgumentParser(prog="python -m tools.bench", description=__doc__)
    ap.add_argument("names", nargs="*", help="benches to run (default: all)")
    ap.add_argument("--list", action="store_true", help="list the benches and exit")
    args = ap.parse_args(argv)
    available = benches()
    if args.list:
        print("\n".join(available))
        return 0
    unknown = [n for n in args.names if n not in available]
    if unknown:
        print(f"python -m tools.bench: error: unknown bench {unknown[0]!r} (have: {', '.join(available)})",
              file=sys.stderr)
        return 2
    rc = 0
    for name in args.names or available:
        print(f"== {name}")
        rc |= int(importlib.import_module(f"tools.bench.{name}").main([]) or 0)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
