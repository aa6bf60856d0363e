"""Write tests/data/other_vendor.eds: the EDS of the simulator's second drive type (`cdpr sim --vendor
other`, drivers/sim/objects.py OTHER): its own identity, fixed PDO maps in another field order.

Usage: .venv/bin/python tests/data/make_other_vendor_eds.py   (tests/test_vendor_eds.py checks the
shipped file is what this writes)
"""
from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from drivers.sim.objects import OTHER, eds_text  # noqa: E402

EDS = HERE / OTHER.eds_file


def text() -> str:
    """The EDS text of the other vendor's drive."""
    return eds_text(OTHER)


def main() -> int:
    """Write the file."""
    EDS.write_text(text())
    print(f"wrote {EDS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
