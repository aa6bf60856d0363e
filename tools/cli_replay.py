"""`cdpr replay LOG`: any recorded CAN log into the same Rerun view as a live run, poses rebuilt by FK.

Exit 0 when something was decoded (skipped lines/frames are counted on stderr), 1 when nothing
could be decoded or the recording could not be written whole (its FILE.part is kept), 2 for bad
arguments or config (an output that is the input log or the config, through any link, among them).
"""
from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `replay` sub-command."""
    from bridge.telemetry.sinks import add_sink_arguments

    p = sub.add_parser("replay", help="turn a CAN log (.log candump, .asc, .blf, .mf4) into a Rerun recording",
                       description=__doc__)
    p.add_argument("log", metavar="LOG", help="CAN log file: candump -l .log, .asc, .blf or .mf4")
    p.add_argument("--config", default=None, help="robot YAML (default config/skatebot.yaml, or a name like 'paper')")
    add_sink_arguments(p, short_o=True)
    p.add_argument("--from", dest="t_from", type=float, default=None, metavar="S",
                   help="first second to replay, counted from the log's first frame")
    p.add_argument("--to", dest="t_to", type=float, default=None, metavar="S",
                   help="last second to replay, counted from the log's first frame")
    p.add_argument("--summary", action="store_true", help="print per-drive statistics; write no recording")
    p.add_argument("--no-progress", action="store_true", help="no progress line even on a terminal")
    p.set_defaults(func=_replay)


def _replay(args: argparse.Namespace) -> int:
    from bridge.config import load_config
    from bridge.errors import UserError
    from bridge.replay import iter_summary, replay_log
    from bridge.telemetry import SinkSpec

    if args.t_from is not None and args.t_to is not None and args.t_to < args.t_from:
        raise UserError(f"--to {args.t_to} is before --from {args.t_from}", 2)
    cfg = load_config(args.config)
    sinks = SinkSpec.from_args(args)
    if not args.summary and not sinks.enabled:
        raise UserError("nothing to write: give --rrd FILE (or -o), --spawn or --connect URL, or use --summary", 2)
    res = replay_log(args.log, cfg, None if args.summary else sinks, t_from=args.t_from, t_to=args.t_to,
                     progress=False if args.no_progress else None, write=not args.summary)
    if args.summary:
        for line in iter_summary(res):
            print(line)
    print(res.report(), file=sys.stderr)
    if res.rrd is not None:
        print(f"wrote {res.rrd} (open it with: rerun {res.rrd})", file=sys.stderr)
    if res.decoded == 0:
        print(f"cdpr replay: error: nothing could be decoded from {args.log}", file=sys.stderr)
        return 1
    if res.rrd_error is not None:
        print(f"cdpr replay: error: no recording written: {res.rrd_error}; kept {sinks.part_path}", file=sys.stderr)
        return 1
    return 0
