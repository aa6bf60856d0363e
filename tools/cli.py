"""The `cdpr` command: one entry point, one module per group of sub-commands.

Each module in SUBCOMMAND_MODULES has `register(subparsers)` adding its parsers with
`set_defaults(func=callable(args) -> int)`. Heavy imports stay inside the command functions so
that `cdpr --help` and simple commands start fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

SUBCOMMAND_MODULES = (
    "tools.cli_kin",      # ik, fk, workspace
    "tools.cli_sim",      # sim
    "tools.cli_run",      # run, demo
    "tools.cli_replay",   # replay
    "tools.commission.cli",  # commission
    "tools.cli_faults",   # faults (campaign, fuzz, soak)
)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2 (argparse's own convention)."""

    def error(self, message: str) -> None:  # type: ignore[override]  # never returns (self.exit), as the NoReturn base
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The full parser: every sub-command module registers itself."""
    parser = _Parser(prog="cdpr", description="cdpr-bridge: kinematics, CANopen drives and motion supervision for "
                                              "the 8-rope skating robot")
    from tools import __version__

    parser.add_argument("--version", action="version", version=f"cdpr-bridge {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one sub-command; user mistakes print one line on stderr and return non-zero."""
    from bridge.display import err_line
    from bridge.errors import UserError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        err_line(f"cdpr {args.command}: error: {exc}")
        return exc.exit_code
    except KeyboardInterrupt as exc:   # 143 for a SIGTERM that `cdpr run`/`demo` turned into one
        err_line(f"cdpr {args.command}: interrupted")
        return int(getattr(exc, "exit_code", 130))
    except BrokenPipeError:
        return 1


if __name__ == "__main__":
    sys.exit(main())
