"""The README's test command: the fast suite on python-can `virtual`, then the vcan suite.

The fast suite runs in two parts. Tests marked `lockstep` depend on no wall-clock timing (they run
on a stepped clock, or compute), so they run on every CPU at once (pytest-xdist, up to 4 workers).
The rest run one at a time afterwards: their threaded simulators, subprocess demos and timing
bounds need the machine to themselves, as a run on the robot has it.

The vcan tests run on a real SocketCAN vcan0, natively where the kernel has vcan, otherwise
inside User-Mode Linux (tools/vcan). Exit code is non-zero if any part fails.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MAX_WORKERS = 4


def workers() -> int:
    """The lockstep part's worker count: the CPUs this process may use, at most MAX_WORKERS."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:   # not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(MAX_WORKERS, cpus))


def pytest(marks: str, *extra: str) -> int:
    """One pytest run of the tests selected by `marks`; 5 (none selected) counts as passed."""
    print(f"run_tests: pytest -m '{marks}' {' '.join(extra)}".rstrip(), flush=True)
    rc = subprocess.call([sys.executable, "-m", "pytest", "-q", "-m", marks, *extra, *sys.argv[1:]], cwd=ROOT)
    return 0 if rc == 5 else rc


def main() -> int:
    """The lockstep tests in parallel, the timed ones alone, then the vcan harness if it exists."""
    n = workers()
    # worksteal: an idle worker takes tests queued for a busy one (the long end-to-end cases clump)
    rc = pytest("lockstep and not vcan", *(["-n", str(n), "--dist", "worksteal"] if n > 1 else []))
    rc = pytest("not lockstep and not vcan") or rc
    if rc:
        return rc
    harness = ROOT / "tools" / "vcan" / "run.py"
    if harness.exists():
        rc = subprocess.call([sys.executable, str(harness)], cwd=ROOT)
    return rc


if __name__ == "__main__":
    sys.exit(main())
