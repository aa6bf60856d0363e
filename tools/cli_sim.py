"""`cdpr sim`: run simulated CiA 402 drives on a CAN bus until SIGINT/SIGTERM (exit 0)."""
from __future__ import annotations

import argparse
import signal
import sys
import time
from typing import Any

from bridge.canbus import add_bus_arguments
from drivers.protocol import node_span
from drivers.realtime import DEFAULT_RT_PRIORITY, fifo
from tools.cli_run import rt_priority_option


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `sim` sub-command."""
    ps = sub.add_parser("sim", help="run simulated CiA 402 drives on a CAN bus",
                        description="Simulated CiA 402 servo drives (one CANopen slave per node) on one bus; "
                                    "runs until SIGINT/SIGTERM.")
    ps.add_argument("--config", default=None, help="robot YAML (default: config/skatebot.yaml)")
    add_bus_arguments(ps)
    ps.add_argument("--nodes", default=None, help="node ids, e.g. 1-16 or 1,3,5-8 (default: every carriage, or "
                                                  "those of --bus)")
    ps.add_argument("--bus", type=int, default=None, metavar="N",
                    help="with buses: in the YAML, serve the N-th link only (1-based; its drives, its channel), "
                         "as one process per bus does; default: every link from this process")
    ps.add_argument("--fault", action="append", default=[], metavar="SPEC",
                    help="inject a fault, e.g. node=3,kind=emcy,code=0x8611,at=2.5 (repeatable); at= counts from the "
                         "simulator's start, or with from=motion from the node's first move in operation enabled")
    ps.add_argument("--dynamics", default=None, metavar="SPEC",
                    help="CSP response of the drives instead of the YAML's drive model: ';'-separated groups "
                         "[NODES:]KEY=VALUE,... with NODES = N or N-M (default: all) and tau_ms=X or X..Y (0..100, "
                         "X..Y spread over the group's nodes), delay=0|1|2 (SYNC periods), interp=none|linear, "
                         "vff=on|off; later groups win, e.g. 'tau_ms=8..25,delay=1;3:interp=none' "
                         "(docs/drive-model.md)")
    ps.add_argument("--heartbeat-ms", type=int, default=0, help="producer heartbeat after boot (0x1017; default 0)")
    ps.add_argument("--vendor", choices=("cdpr", "other"), default="cdpr",
                    help="drive type: cdpr (remappable PDOs, the identity of the YAML's drives.expect_identity) or "
                         "other (a second vendor: its own identity, fixed PDO maps in another field order, remap "
                         "refused with 0x06010002; its EDS: tests/data/other_vendor.eds); default %(default)s")
    ps.add_argument("--factory-node-id", type=int, default=None, metavar="ID",
                    help="start every drive at node id ID (1..127, or 255: unconfigured, LSS only), as from the "
                         "factory, each with the serial number drives.nodes gives its carriage (else the carriage's "
                         "node id): `cdpr commission lss assign` gives them their ids")
    ps.add_argument("--duration", type=float, default=None,
                    help="stop after this many seconds (default: run until signalled)")
    ps.add_argument("--verbose", "-v", action="store_true", help="print NMT, 402, EMCY and fault events")
    ps.add_argument("--rt-priority", type=int, default=DEFAULT_RT_PRIORITY, metavar="N",
                    help="SCHED_FIFO priority of the simulator loop, if permitted (the drives stand in for hardware "
                         "that answers every SYNC); 0 = off; default %(default)s")
    ps.set_defaults(func=run_sim)


def parse_nodes(text: str) -> list[int]:
    """'1-16' / '1,3,5-8' -> sorted node ids; ValueError naming the bad part (echoed cut to 40 characters)."""
    from bridge.errors import text as echo
    from drivers.protocol import node_range

    nodes: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            raise ValueError(f"--nodes {echo(text)}: empty item")
        try:
            lo, hi = node_range(part)
        except ValueError as exc:
            raise ValueError(f"--nodes {echo(text)}: {echo(part)} {exc}") from None
        nodes.update(range(lo, hi + 1))
    return sorted(nodes)


def _load(path: str | None) -> Any:
    from bridge.config import load_config

    return load_config(path)


def _params(cfg: Any, nodes: list[int], heartbeat_ms: int, dynamics: Any = None, vendor: str = "cdpr") -> dict:
    from bridge.homing import home_positions_mm
    from drivers.sim import drive_params_from_mm
    from drivers.sim.dynamics import apply_dynamics
    from drivers.sim.objects import scaling_defaults

    # the default drive takes the YAML's identity; another vendor's drive has its own
    ident = cfg.drives.get("expect_identity", {}) if vendor == "cdpr" else {}
    home = dict(zip(cfg.nodes, home_positions_mm(cfg).tolist()))   # the platform powers up at the home pose
    models = apply_dynamics(dynamics, {n: cfg.carriage(n).drive for n in nodes})
    out = {}
    for node in nodes:
        car = cfg.carriage(node)
        m = models[node]
        prm = drive_params_from_mm([node], counts_per_mm=car.counts_per_mm, max_speed_mm_s=car.max_speed_mm_s,
                                   max_accel_mm_s2=car.max_accel_mm_s2, lag_s=m.lag_s,
                                   delay_periods=m.delay_periods, interpolation=m.interpolation,
                                   velocity_feed_forward=m.velocity_feed_forward,
                                   travel_mm=tuple(car.travel_mm), initial_mm=home.get(node),
                                   vendor_id=ident.get("vendor_id"), product_code=ident.get("product_code"),
                                   vendor=vendor)[node]
        prm.heartbeat_ms = heartbeat_ms
        prm.extra_defaults.update(scaling_defaults(car.counts_per_rev, car.polarity))
        out[node] = prm
    return out


def _one_link(cfg: Any, bus: int | None) -> int | None:
    """--bus N checked against the YAML's `buses:` → its index, or None (serve every link)."""
    from bridge.errors import UserError

    if bus is None:
        return None
    if not cfg.buses:
        raise UserError(f"--bus {bus}: {cfg.path} has one bus (no buses: list)", 2)
    if not 1 <= bus <= len(cfg.buses):
        raise UserError(f"--bus {bus}: {cfg.path} lists {len(cfg.buses)} buses (1..{len(cfg.buses)})", 2)
    return bus - 1


def run_sim(args: argparse.Namespace) -> int:
    """Open the bus, boot the drives, serve until a signal (or --duration), close cleanly."""
    from bridge.canbus import open_bus, resolve_bus
    from bridge.errors import UserError
    from drivers.sim import FaultSpec, SimNetwork

    cfg = _load(args.config)
    one = _one_link(cfg, args.bus)
    if one is not None and args.channel and len(args.channel) == 1:   # --bus N --channel X: that link's channel
        args.channel = [args.channel[0] if i == one else str(b["channel"]) for i, b in enumerate(cfg.buses)]
    known = list(cfg.nodes) if one is None else list(cfg.buses[one]["nodes"])
    try:
        nodes = parse_nodes(args.nodes) if args.nodes else known
    except ValueError as exc:
        raise UserError(str(exc), 2) from None
    missing = [n for n in nodes if n not in known]
    if missing:
        where = f"carriages in {cfg.path}" if one is None else f"on bus {args.bus} ({cfg.buses[one]['channel']})"
        raise UserError(f"--nodes: {missing} not {where} (nodes {node_span(known)})", 2)
    faults = []
    for text in args.fault:
        try:
            spec = FaultSpec.parse(text)
        except ValueError as exc:
            raise UserError(f"--fault: {exc}", 2) from None
        if spec.node is not None and spec.node not in nodes:
            raise UserError(f"--fault {text!r}: node {spec.node} is not simulated (--nodes {nodes[0]}-{nodes[-1]})", 2)
        faults.append(spec)
    dynamics = None
    if args.dynamics is not None:
        from drivers.sim.dynamics import DynamicsSpec
        try:
            dynamics = DynamicsSpec.parse(args.dynamics)
            dynamics.check_nodes(nodes)
        except ValueError as exc:
            raise UserError(f"--dynamics {args.dynamics!r}: {exc}", 2) from None
    rt = rt_priority_option(args.rt_priority)
    if args.heartbeat_ms < 0 or args.heartbeat_ms > 0xFFFF:
        raise UserError(f"--heartbeat-ms {args.heartbeat_ms}: must be 0..65535", 2)
    if args.duration is not None and not args.duration >= 0:
        raise UserError(f"--duration {args.duration}: must be >= 0 seconds", 2)
    if args.factory_node_id is not None and not (1 <= args.factory_node_id <= 127 or args.factory_node_id == 255):
        raise UserError(f"--factory-node-id {args.factory_node_id}: must be 1..127, or 255 (unconfigured)", 2)
    cfg, choice = resolve_bus(cfg, args)
    if one is not None:   # this process serves that link alone
        choice = choice.links[one]
    bus = open_bus(choice)

    stop = {"flag": False}

    def _on_signal(signum: int, frame: object) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def _print_event(node: int, kind: str, text: str) -> None:
        print(f"[node {node:3d}] {kind}: {text}", file=sys.stderr, flush=True)

    try:
        params = _params(cfg, nodes, args.heartbeat_ms, dynamics, args.vendor)
        try:
            fleet = params if args.factory_node_id is None else factory_fleet(cfg, params, args.factory_node_id)
        except ValueError as exc:
            raise UserError(f"--factory-node-id: {exc}", 2) from None
        segments = {x.channel: x.nodes for x in choice.links} or None   # several buses from one process
        net = SimNetwork(bus, fleet, on_event=_print_event if args.verbose else None, segments=segments)
        for spec in faults:
            net.schedule(spec)
        kind = "" if args.vendor == "cdpr" else f" of vendor {args.vendor} (fixed PDO maps)"
        if args.factory_node_id is not None:
            kind += f", all at node id {args.factory_node_id}{' (unconfigured)' if args.factory_node_id == 255 else ''}"
        print(f"cdpr sim: {len(nodes)} drives{kind} (nodes {node_span(nodes)}) on {choice.describe()}; "
              f"{len(faults)} fault(s) scheduled; SIGINT/SIGTERM to stop", file=sys.stderr, flush=True)
        if dynamics is not None or args.verbose:
            print(f"cdpr sim: drive model {_models_text(params)}", file=sys.stderr, flush=True)
        t_end = None if args.duration is None else time.monotonic() + args.duration
        with fifo(rt) as st:
            if args.verbose or (rt and not st.granted):
                print(f"cdpr sim: {st.note}", file=sys.stderr, flush=True)
            net.run(lambda: stop["flag"] or (t_end is not None and time.monotonic() >= t_end))
        s = net.stats
        print(f"cdpr sim: stopped; rx {s['rx']} frames ({s['sync']} SYNC), tx {s['tx']}, "
              f"send errors {net.send_errors}", file=sys.stderr, flush=True)
    finally:
        for s_, h in old.items():
            signal.signal(s_, h)
        bus.shutdown()
    return 0


def factory_fleet(cfg: Any, params: dict, node_id: int) -> list:
    """The drives of `params` (carriage node → params) all at `node_id`, each with the serial and revision
    number drives.nodes gives its carriage (drivers/sim/lss_slave.py `at_one_node_id`)."""
    from drivers.sim.lss_slave import at_one_node_id

    table = cfg.drives.get("nodes", {})
    serials = {n: table[n]["serial_number"] for n in params if "serial_number" in table.get(n, {})}
    revisions = {n: table[n]["revision_number"] for n in params if "revision_number" in table.get(n, {})}
    return at_one_node_id(params, node_id, serials, revisions)


def _models_text(params: dict) -> str:
    """The drives' CSP structures, runs of equal ones together: '1-8 τ 20 ms, delay 0, linear, vff off; …'."""
    runs: list[tuple[list[int], str]] = []
    for node in sorted(params):
        text = params[node].model.describe()
        if runs and runs[-1][1] == text and runs[-1][0][-1] == node - 1:
            runs[-1][0].append(node)
        else:
            runs.append(([node], text))
    return "; ".join(f"{node_span(ns)} {t}" for ns, t in runs)
