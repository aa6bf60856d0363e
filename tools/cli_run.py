"""`cdpr demo` and `cdpr run`: placeholder until the supervisor lands."""
from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the demo sub-command."""
    p = sub.add_parser("demo", help="the main job on 16 simulated drives (not yet built)")
    p.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    print("no demo yet: the supervisor is being built (issue 4)")
    return 0
