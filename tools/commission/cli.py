"""`cdpr commission SUBCOMMAND`: field commissioning of the 16 drives — scan, check, write, home, jog,
enable, disable, fault-reset, verify, monitor, identify, and lss scan/assign for drives that come from
the factory without their node ids (docs/commissioning.md)."""
from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from bridge.canbus import add_bus_arguments
from tools.commission.table import run_reported

JSON_HELP = ("print the result as one JSON document on stdout when the command ends: its tables (a row per "
             "node or rope, keyed by column), its lines and exit code (every line also goes to stderr)")

#: sub-command -> (module, function, starts the SYNC cycle, takes --nodes, help)
COMMANDS: dict[str, tuple[str, str, bool, bool, str]] = {
    "scan": ("scan", "run_scan", False, True, "reset communication; who booted, identity and device type"),
    "check": ("objects", "run_check", False, True, "read back the configured objects; diff against the YAML"),
    "write": ("objects", "run_write", False, True, "configure the drives (PDO maps, heartbeats, limits) and verify"),
    "home": ("motion", "run_home", True, True, "homing with the YAML's method; per-node result and position"),
    "jog": ("motion", "run_jog", True, True, "move one carriage by D mm (CSP, smooth profile), then hold"),
    "enable": ("motion", "run_enable", True, True, "enable operation in parallel (disabled again on exit)"),
    "disable": ("motion", "run_disable", True, True, "disable (switch on disabled) in parallel"),
    "fault-reset": ("motion", "run_fault_reset", True, True, "reset drives in fault in parallel"),
    "verify": ("verify", "run_verify", False, False, "positions -> rope lengths -> cold FK: pose and residuals"),
    "monitor": ("monitor", "run_monitor", True, True, "live table of NMT/402 state, position, errors, heartbeats"),
    "identify": ("identify", "run_identify", True, True,
                 "measure each carriage's CSP response (ropes' pairs in antiphase), fit the drive model, "
                 "write it into a copy of the YAML"),
}


def register(sub: argparse._SubParsersAction) -> None:
    """Add `commission` and its sub-commands to the `cdpr` parser."""
    pc = sub.add_parser("commission", help="field commissioning of the drives (scan, check, write, home, jog, ...)",
                        description=__doc__)
    cs = pc.add_subparsers(dest="commission_command", metavar="SUBCOMMAND", parser_class=type(pc))
    pc.set_defaults(func=_no_subcommand(pc, [*COMMANDS, "bus-restart", "lss"]))
    for name, (_, _, _, has_nodes, text) in COMMANDS.items():
        p = cs.add_parser(name, help=text, description=text)
        p.add_argument("--config", default=None, help="robot YAML (default config/skatebot.yaml, or a name: paper)")
        add_bus_arguments(p)
        if has_nodes:
            p.add_argument("--nodes", default=None, help="node ids, e.g. 1-16 or 1,3,5-8 (default: every carriage)")
        _extra_args(name, p)
        p.add_argument("--json", action="store_true", help=JSON_HELP)
        p.set_defaults(func=_command(name))
    p = cs.add_parser("bus-restart", help=BUS_RESTART_HELP, description=BUS_RESTART_HELP)
    p.add_argument("--config", default=None, help="robot YAML (default config/skatebot.yaml, or a name: paper)")
    add_bus_arguments(p)
    p.add_argument("--json", action="store_true", help=JSON_HELP)
    p.set_defaults(func=_bus_restart)
    _register_lss(cs, type(pc))


#: `commission lss` sub-command -> (function in tools/commission/lss.py, help)
LSS_COMMANDS: dict[str, tuple[str, str]] = {
    "scan": ("run_lss_scan", "LSS Fastscan: every unconfigured drive's address (0x1018:1-4) and the node id "
                             "drives.nodes gives its serial number"),
    "assign": ("run_lss_assign", "LSS: give each unconfigured drive the node id drives.nodes gives its serial "
                                 "number, store it, and check the new ids answer"),
    "unconfigure": ("run_lss_unconfigure", "LSS: make every drive at node id N unconfigured (volatile), when "
                                           "no other node id is on the bus, so that `lss assign` can find them"),
    "bitrate": ("run_lss_bitrate", "LSS: every drive of the YAML and the master's link to --bitrate together, "
                                   "checked and stored, or nothing changed"),
}
LSS_HELP = ("LSS (CiA 305) for drives from the factory, unconfigured (node id 0xFF) or all at one node id: "
            "scan, assign, unconfigure")


def _register_lss(cs: argparse._SubParsersAction, parser_class: type) -> None:
    """`commission lss scan|assign`."""
    pl = cs.add_parser("lss", help=LSS_HELP, description=LSS_HELP)
    ls = pl.add_subparsers(dest="lss_command", metavar="LSS_COMMAND", parser_class=parser_class)
    pl.set_defaults(func=_no_subcommand(pl, list(LSS_COMMANDS)))
    for name, (func, text) in LSS_COMMANDS.items():
        p = ls.add_parser(name, help=text, description=text)
        p.add_argument("--config", default=None, help="robot YAML (default config/skatebot.yaml, or a name: paper)")
        add_bus_arguments(p)
        p.add_argument("--timeout-ms", type=float, default=None, metavar="MS",
                       help="wait this long for a Fastscan answer before taking it as none (default 25 ms; "
                            "every bit no drive answers costs it)")
        if name == "unconfigure":
            p.add_argument("--node", type=int, required=True, metavar="N", help="the node id the drives share (1..127)")
        if name == "bitrate":
            p.add_argument("--to", dest="new_bitrate", type=int, required=True, metavar="BIT_S",
                           help="the new bitrate, bit/s (CiA 305 table: 1000000, 800000, 500000, 250000, 125000, "
                                "50000, 20000, 10000)")
            p.add_argument("--delay-ms", type=int, default=None, metavar="MS",
                           help="activate bit timing's switch delay (default 100 ms): silent this long before "
                                "and after the switch")
        p.add_argument("--json", action="store_true", help=JSON_HELP)
        p.set_defaults(func=_lss_command(name, func))


def _lss_command(name: str, func: str) -> Callable[[argparse.Namespace], int]:
    def fn(args: argparse.Namespace) -> int:
        return run_reported(f"lss {name}", args.json, lambda: _lss(name, func, args))
    return fn


def _lss(name: str, func: str, args: argparse.Namespace) -> int:
    """One `commission lss` sub-command: its arguments checked before the bus is opened, then run."""
    from bridge.canbus import resolve_bus
    from bridge.config import load_config
    from bridge.errors import UserError
    from tools.commission import lss
    from tools.commission.connect import link

    cfg = load_config(args.config)
    lss.fast_scan_timeout_s(args.timeout_ms)     # bad input: exit 2 before the bus is opened
    if name == "assign":
        lss.serial_table(cfg)
    if name == "unconfigure" and not 1 <= args.node <= 127:
        raise UserError(f"--node {args.node}: a node id is 1..127", 2)
    if name == "bitrate":
        lss.check_bitrate_arguments(args)
    cfg, choice = resolve_bus(cfg, args)
    print(f"bus: {choice.describe()}", flush=True)
    with link(cfg, choice, cfg.nodes, release=False) as lk:
        return int(getattr(lss, func)(args, lk))


BUS_RESTART_HELP = ("restart the CAN controller after bus-off (socketcan: ip link … restart, needs CAP_NET_ADMIN); "
                    "nothing restarts by itself")


def _bus_restart(args: argparse.Namespace) -> int:
    """`cdpr commission bus-restart`: the explicit restart after bus-off."""
    from bridge.canbus import choose_bus, restart_link
    from bridge.config import load_config

    def restart() -> int:
        cfg = load_config(args.config)
        print(restart_link(choose_bus(cfg, args.interface, args.channel, args.bitrate)))
        return 0
    return run_reported("bus-restart", args.json, restart)


def _extra_args(name: str, p: argparse.ArgumentParser) -> None:
    if name == "scan":
        p.add_argument("--write-config", default=None, metavar="FILE",
                       help="write a copy of the config with each node's serial and revision number (0x1018:4/3) in "
                            "drives.nodes, when every drive is there and right (FILE must not exist)")
    elif name == "write":
        p.add_argument("--store", action="store_true", help="also save to non-volatile memory (0x1010:1 'save')")
        p.add_argument("--dcf-out", default=None, metavar="DIR",
                       help="also write one DCF per node to DIR (node_NN.dcf: the EDS with the values configured)")
    elif name == "jog":
        p.add_argument("--node", type=int, required=True, help="the carriage (node id) to move")
        p.add_argument("--mm", type=float, required=True, metavar="D", help="distance in mm (+ or -)")
        p.add_argument("--speed", type=float, default=None, metavar="MM_S",
                       help="peak carriage speed in mm/s (default 10, at most the carriage/rope limit)")
        p.add_argument("--hold", type=float, default=None, metavar="S", help="hold after the move (default 0.5 s)")
        p.add_argument("--yes", action="store_true", help="do not ask: the platform will move")
    elif name == "enable":
        p.add_argument("--hold", type=float, default=0.0, metavar="S",
                       help="stay enabled holding position for S s (Ctrl-C ends), then disable (default 0)")
    elif name == "monitor":
        p.add_argument("--seconds", type=float, default=None, metavar="S", help="end after S s (default: Ctrl-C)")
    elif name == "identify":
        p.add_argument("--sync-ms", type=float, default=None, metavar="MS",
                       help="SYNC period to identify at (default: bus.sync_period_ms; the model depends on it)")
        p.add_argument("--yes", action="store_true", help="do not ask: the carriages will move")
        p.add_argument("--write-config", default=None, metavar="FILE",
                       help="write a copy of the config with the identified models (FILE must not exist)")
        p.add_argument("--in-place", action="store_true", help="rewrite the input config instead (not a shipped one)")


def _no_subcommand(parser: argparse.ArgumentParser, names: list[str]) -> Callable[[argparse.Namespace], int]:
    def fn(args: argparse.Namespace) -> int:
        parser.print_usage()
        from bridge.errors import UserError

        raise UserError(f"a sub-command is needed: {', '.join(names)}", 2)
    return fn


def select_nodes(text: str | None, known: list[int]) -> list[int]:
    """--nodes parsed and checked against the YAML's carriages; UserError exit 2 naming the bad part."""
    from bridge.errors import UserError
    from tools.cli_sim import parse_nodes

    if text is None:
        return list(known)
    try:
        nodes = parse_nodes(text)
    except ValueError as exc:
        raise UserError(str(exc), 2) from None
    bad = [n for n in nodes if n not in known]
    if bad:
        raise UserError(f"--nodes {text}: {bad} not carriages of the YAML (nodes {known[0]}-{known[-1]})", 2)
    return nodes


def with_sync_period(cfg: Any, sync_ms: float) -> Any:
    """`cfg` running its SYNC at --sync-ms (checked: 1..100 ms, whole µs; exit 2 otherwise)."""
    import dataclasses

    from tools.cli_run import _period

    return dataclasses.replace(cfg, bus={**cfg.bus, "sync_period_ms": _period(sync_ms, 0.0) * 1000.0})


def _command(name: str) -> Callable[[argparse.Namespace], int]:
    def fn(args: argparse.Namespace) -> int:
        return run_reported(name, args.json, lambda: _run_command(name, args))
    return fn


def _run_command(name: str, args: argparse.Namespace) -> int:
    """One commissioning sub-command: the YAML, the nodes and the bus resolved, then run on its link."""
    import importlib

    from bridge.canbus import resolve_bus
    from bridge.config import load_config
    from tools.commission.connect import link

    module, func, cyclic, _, _ = COMMANDS[name]
    run: Any = getattr(importlib.import_module(f"tools.commission.{module}"), func)
    cfg = load_config(args.config)
    nodes = select_nodes(getattr(args, "nodes", None), cfg.nodes)
    if getattr(args, "sync_ms", None) is not None:
        cfg = with_sync_period(cfg, args.sync_ms)
    cfg, choice = resolve_bus(cfg, args)
    print(f"bus: {choice.describe()}", flush=True)
    with link(cfg, choice, nodes, release=cyclic) as lk:
        return int(run(args, lk, nodes))
