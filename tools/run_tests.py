"""The README's test command: the fast suite on python-can `virtual`, then the vcan suite.

The vcan tests run on a real SocketCAN vcan0, natively where the kernel has vcan, otherwise
inside User-Mode Linux (tools/vcan). Exit code is non-zero if either part fails.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    """Run pytest without the vcan marker, then the vcan harness if it exists."""
    rc = subprocess.call([sys.executable, "-m", "pytest", "-q", "-m", "not vcan", *sys.argv[1:]], cwd=ROOT)
    if rc not in (0,):
        return rc
    harness = ROOT / "tools" / "vcan" / "run.py"
    if harness.exists():
        rc = subprocess.call([sys.executable, str(harness)], cwd=ROOT)
    return rc


if __name__ == "__main__":
    sys.exit(main())
