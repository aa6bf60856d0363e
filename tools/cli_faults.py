"""`cdpr faults`: the reliability campaign — every trigger of the safety list injected on the lockstep rig
at three moments of a stride, one table (docs/reliability.md); `cdpr faults fuzz`: random and mutated
frames through every frame decoder and a cycling master, random lines through every CAN-log reader;
`cdpr faults soak`: the threaded demo rig in real time for minutes, memory sampled every second.

Exit 0 only when every row passes (fuzz: no exception escaped; soak: memory flat); 1 otherwise."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add `faults` and its `fuzz` and `soak` sub-commands."""
    from drivers.realtime import DEFAULT_RT_PRIORITY

    p = sub.add_parser("faults", help="reliability campaign: every safety trigger x node x moment, one table",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--rows", default=None, metavar="PATTERN",
                   help="rows to run: comma-separated globs on `trigger/where/moment` ids (`*/pair/*`) or "
                        "substrings (`heartbeat`); default all")
    p.add_argument("--list", action="store_true", help="list the row ids and exit")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the table as JSON to FILE")
    p.add_argument("--out", default=None, metavar="DIR", help="keep every row's CAN log and .rrd in DIR "
                                                             "(default: a temporary folder, removed)")
    p.add_argument("--rrd", default="all", choices=("all", "fastest", "none"),
                   help="which rows write and verify a .rrd: all (default; not the master-killed rows, whose "
                        "telemetry dies with the master), the rows at the fastest moment, none")
    p.add_argument("--no-recovery", action="store_true", help="skip the fault-reset and re-enable after each row")
    p.set_defaults(func=_campaign)
    fs = p.add_subparsers(dest="faults_command", metavar="{fuzz,soak}")
    pf = fs.add_parser("fuzz", help="random and mutated frames and log lines through every decoder and reader")
    pf.add_argument("--frames", type=int, default=1_000_000, metavar="N", help="frames per decoder (default 1,000,000)")
    pf.add_argument("--master-frames", type=int, default=None, metavar="N",
                    help="frames fed to a cycling master (default: --frames)")
    pf.add_argument("--lines", type=int, default=1_000_000, metavar="N",
                    help="log lines per reader (default 1,000,000)")
    pf.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    pf.add_argument("--rate", type=float, default=9000.0, metavar="FPS",
                    help="frames/s fed to the cycling master (default 9000: a 1 Mbit/s bus)")
    pf.add_argument("--json", default=None, metavar="FILE", help="also write the counts as JSON")
    pf.set_defaults(func=_fuzz)
    ps = fs.add_parser("soak", help="the demo rig (threaded, real time) for minutes: missed cycles, cycle work, memory")
    ps.add_argument("--minutes", type=float, default=10.0, metavar="M", help="soak length (default 10)")
    ps.add_argument("--sync-ms", type=float, default=10.0, metavar="MS", help="SYNC period (default 10)")
    ps.add_argument("--out", default=None, metavar="DIR",
                    help="folder for the .rrd and the CAN log (default: temporary)")
    ps.add_argument("--warm-up", type=float, default=60.0, metavar="S",
                    help="memory growth is counted after this many seconds (default 60)")
    ps.add_argument("--rt-priority", type=int, default=DEFAULT_RT_PRIORITY, metavar="N",
                    help="SCHED_FIFO priority of the cycle and simulator threads, as `cdpr demo` "
                         "(default %(default)s; 0 = off)")
    ps.add_argument("--json", default=None, metavar="FILE", help="also write the samples as JSON")
    ps.set_defaults(func=_soak)


def _campaign(args: argparse.Namespace) -> int:
    import shutil

    from bridge.errors import UserError
    from tools.faults.campaign import Env
    from tools.faults.matrix import select_rows
    from tools.faults.report import definitions, markdown, notes, progress_line, run_campaign, write_json

    rows = select_rows(args.rows)
    if args.list:
        print("\n".join(r.id for r in rows))
        return 0
    if not rows:
        raise UserError(f"--rows {args.rows}: no row matches (see `cdpr faults --list`)", 2)
    out = Path(args.out) if args.out else None
    env = Env.create(out, args.rrd)
    t0 = time.monotonic()
    try:
        results, ref = run_campaign(rows, env, on_row=progress_line(len(rows), t0), recovery=not args.no_recovery)
    finally:
        if out is None:
            shutil.rmtree(env.out, ignore_errors=True)
    wall = time.monotonic() - t0
    failed = [r for r in results if not r.ok]
    print(definitions(env, ref))
    print()
    print(markdown(results))
    extra = notes(results)
    if extra:
        print("\nNotes:\n" + "\n".join(extra))
    print(f"\n{len(results)} rows, {len(results) - len(failed)} pass, {len(failed)} fail; {wall:.0f} s wall"
          + (f"; files in {env.out}" if out is not None else ""))
    if args.json:
        write_json(Path(args.json), results, ref, env, wall)
    return 1 if failed else 0


def _fuzz(args: argparse.Namespace) -> int:
    from tools.faults.fuzz import main

    return main(args)


def _soak(args: argparse.Namespace) -> int:
    from tools.faults.soak import main

    return main(args)


if __name__ == "__main__":
    from tools.cli import main as cli_main

    sys.exit(cli_main(["faults", *sys.argv[1:]]))
