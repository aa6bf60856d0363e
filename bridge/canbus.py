"""Which CAN bus a command talks to, and opening it: the one way for `run`, `sim` and `commission`.

Each of interface, channel and bitrate is taken from the first source that gives it:
1. the command line (`--interface`, `--channel`, `--bitrate`);
2. the robot YAML's `bus` section, where it names an interface (a robot's own YAML may; the
   shipped ones do not, so that no default sends a command to hardware);
3. python-can's environment variables `CAN_INTERFACE`, `CAN_CHANNEL`, `CAN_BITRATE`.
The YAML's `bus.bitrate` is the robot's design bitrate and fills in last.

Drives on several buses (`buses:` in the YAML, bridge/buslinks.py): each link's interface, channel and
bitrate come from `buses:`, where `--interface` and `--bitrate` override every link's and `--channel`,
given once per link, the channels in order. The environment's `CAN_*` name one bus only and do not
count then. The choice holds every link (`BusChoice.links`), and opening it opens a BusGroup
(drivers/busgroup.py): the master's one bus object over all of them, so every command works across them.

python-can's configuration files (`~/.canrc`, `~/.can`, `/etc/can.conf`) never count: the bus is
opened with `ignore_config=True`, so a stray file cannot send a command, or the test suite, to a
real bus.  On socketcan the link's real bitrate is read back over netlink and compared with the
effective one before anything is sent; vcan has no bitrate.
"""
from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from bridge.errors import UserError, num, text as echo
from drivers.protocol import node_span

ENV_VARS = {"interface": "CAN_INTERFACE", "channel": "CAN_CHANNEL", "bitrate": "CAN_BITRATE"}
FLAGS = {"interface": "--interface", "channel": "--channel", "bitrate": "--bitrate"}
DEFAULT_BITRATE = 1_000_000
BITRATE_RANGE = (10_000, 1_000_000)
NO_BUS = ("no CAN bus given: pass --interface and --channel, name bus.interface and bus.channel in the "
          "robot YAML, or set CAN_INTERFACE and CAN_CHANNEL in the environment")


@dataclass(frozen=True)
class BusChoice:
    """The effective bus of a command, with where each of its three values came from."""

    interface: str
    channel: str
    bitrate: int
    sources: tuple[tuple[str, str], ...]   # (field, source), e.g. ("channel", "CAN_CHANNEL")
    link_note: str = ""                    # what the netlink check found (or why it was skipped)
    nodes: tuple[int, ...] = ()            # the drives on this bus where there are several (else every one)
    links: tuple[BusChoice, ...] = ()      # drives on several buses: each one's choice (this one stands for all)

    @property
    def virtual(self) -> bool:
        """python-can's in-process bus: no wire, so no bitrate and no real drives (of every link)."""
        if self.links:
            return all(x.virtual for x in self.links)
        return self.interface == "virtual"

    @property
    def name(self) -> str:
        """`interface:channel`, as progress lines and errors print it (`a+b` for several)."""
        if self.links:
            return "+".join(x.name for x in self.links)
        return f"{self.interface}:{self.channel}"

    def describe(self) -> str:
        """One line: the bus, its bitrate, and which source gave each value; each bus's for several."""
        if self.links:
            return f"{len(self.links)} buses: " + "; ".join(
                f"{x.describe()}, nodes {node_span(x.nodes)}" for x in self.links)
        src = dict(self.sources)
        if len(set(src.values())) == 1:
            origin = f"all from {src['interface']}"
        else:
            origin = ", ".join(f"{k} from {v}" for k, v in self.sources)
        note = f"; {self.link_note}" if self.link_note else ""
        return f"{self.name} at {self.bitrate} bit/s ({origin}){note}"


def _bitrate(text: Any, where: str) -> int:
    """A bitrate from a flag or the environment, checked against CAN's range; UserError exit 2."""
    try:
        value = int(str(text).strip())
    except ValueError:
        raise UserError(f"{where} {echo(text)}: expected a bitrate in bit/s, e.g. 500000", 2) from None
    lo, hi = BITRATE_RANGE
    if not lo <= value <= hi:
        raise UserError(f"{where} {num(value)}: expected a bitrate from {lo} to {hi} bit/s", 2)
    return value


def _sources(cfg: Any, interface: str | None, channel: str | None, bitrate: int | None,
             environ: Mapping[str, str]) -> list[dict[str, tuple[Any, str]]]:
    """The candidate values, highest precedence first, each as {field: (value, source)}."""
    flags = {k: (v, FLAGS[k]) for k, v in (("interface", interface), ("channel", channel),
                                              ("bitrate", bitrate)) if v not in (None, "")}
    yaml_name = f"bus.{{}} in {getattr(cfg.path, 'name', cfg.path)}"
    bus = cfg.bus
    yaml = {}
    if bus.get("interface"):
        yaml = {k: (bus[k], yaml_name.format(k)) for k in ("interface", "channel", "bitrate") if bus.get(k)}
    env = {k: (environ[v], v) for k, v in ENV_VARS.items() if environ.get(v, "").strip()}
    design = {"bitrate": (bus["bitrate"], yaml_name.format("bitrate"))} if bus.get("bitrate") else {}
    return [flags, yaml, env, design, {"bitrate": (DEFAULT_BITRATE, "the CAN default")}]


def choose_bus(cfg: Any, interface: str | None = None, channel: str | Sequence[str] | None = None,
               bitrate: int | None = None, environ: Mapping[str, str] | None = None) -> BusChoice:
    """The bus a command opens (see the module doc for the precedence); UserError exit 2 when no
    source names an interface and a channel, or a bitrate is out of range. `channel`: one, or one per
    link of `buses:` (the repeated `--channel`)."""
    channels = [channel] if isinstance(channel, str) else list(channel or [])
    if cfg.buses:
        return _choose_links(cfg, interface, channels, bitrate)
    if len(channels) > 1:
        raise UserError(f"--channel given {len(channels)} times, and {_yaml(cfg)} has one bus (list the links "
                        f"in buses: to use more)", 2)
    channel = channels[0] if channels else None
    environ = os.environ if environ is None else environ
    picked: dict[str, tuple[Any, str]] = {}
    for layer in _sources(cfg, interface, channel, bitrate, environ):
        for k, v in layer.items():
            picked.setdefault(k, v)
    if "interface" not in picked:
        raise UserError(NO_BUS, 2)
    if "channel" not in picked:
        raise UserError(f"interface {picked['interface'][0]} (from {picked['interface'][1]}) has no channel: "
                        f"pass --channel, name bus.channel in the robot YAML, or set CAN_CHANNEL", 2)
    rate_value, rate_src = picked["bitrate"]
    rate = _bitrate(rate_value, rate_src)
    order = ("interface", "channel", "bitrate")
    return BusChoice(interface=str(picked["interface"][0]).strip(), channel=str(picked["channel"][0]).strip(),
                     bitrate=rate, sources=tuple((k, picked[k][1]) for k in order))


def _yaml(cfg: Any) -> str:
    return str(getattr(cfg.path, "name", cfg.path))


def _choose_links(cfg: Any, interface: str | None, channels: list[str], bitrate: int | None) -> BusChoice:
    """The choice of a robot on several buses: each link of `buses:`, with the flags over it."""
    links = cfg.buses
    if channels and len(channels) != len(links):
        raise UserError(f"--channel given {len(channels)} time{'s' if len(channels) > 1 else ''} for the "
                        f"{len(links)} buses in {_yaml(cfg)}: give one per bus, in the order of buses:", 2)
    out = []
    for i, b in enumerate(links):
        src = f"buses[{i}] in {_yaml(cfg)}"
        picked = {"interface": (interface, "--interface") if interface else (b["interface"], src),
                  "channel": (channels[i], "--channel") if channels else (b["channel"], src),
                  "bitrate": (bitrate, "--bitrate") if bitrate else (b["bitrate"], src)}
        rate = _bitrate(picked["bitrate"][0], picked["bitrate"][1])
        out.append(BusChoice(interface=str(picked["interface"][0]).strip(), channel=str(picked["channel"][0]).strip(),
                             bitrate=rate, sources=tuple((k, v[1]) for k, v in picked.items()),
                             nodes=tuple(b["nodes"])))
    first = out[0]
    return replace(first, channel="+".join(x.channel for x in out), nodes=(), links=tuple(out))


# --------------------------------------------------------------------------- the link's bitrate

def ip_link_details(channel: str) -> dict[str, Any]:
    """`ip -details -json link show dev CHANNEL` as a dict; UserError when it cannot be read."""
    try:
        proc = subprocess.run(["ip", "-details", "-json", "link", "show", "dev", channel],
                              capture_output=True, text=True, timeout=5.0)
    except FileNotFoundError:
        raise UserError(f"socketcan:{channel}: cannot read the link's bitrate: `ip` (iproute2) is not installed",
                        2) from None
    except subprocess.TimeoutExpired:
        raise UserError(f"socketcan:{channel}: cannot read the link's bitrate: `ip link show` timed out", 2) from None
    if proc.returncode != 0:
        why = (proc.stderr.strip().splitlines() or ["no such device"])[-1]
        raise UserError(f"socketcan:{channel}: cannot open the CAN bus: {why}", 2)
    try:
        data = json.loads(proc.stdout)
        return dict(data[0])
    except (ValueError, IndexError, KeyError, TypeError):
        raise UserError(f"socketcan:{channel}: `ip -details -json link show` gave no readable answer", 2) from None


def check_link_bitrate(choice: BusChoice,
                       read_link: Callable[[str], dict[str, Any]] = ip_link_details,
                       allow_auto_restart: bool = False) -> BusChoice:
    """On socketcan, compare the link's bitrate (netlink) with the effective one: a mismatch, or a
    CAN link that reports none, refuses with both values named (exit 2). A link that restarts
    itself after bus-off (`restart-ms` > 0) is refused too, unless `bus.restart_after_bus_off`
    allows it: after bus-off the master must find its drives stopped, not a bus that came back by
    itself. vcan has no bitrate: the check is skipped and the returned choice says so. Other
    interfaces are left to their driver, which is opened with the bitrate. Several buses: each link."""
    if choice.links:
        return replace(choice, links=tuple(check_link_bitrate(x, read_link, allow_auto_restart)
                                           for x in choice.links))
    if choice.interface != "socketcan":
        return choice
    info = read_link(choice.channel).get("linkinfo") or {}
    kind = info.get("info_kind", "")
    if kind == "vcan":
        return replace(choice, link_note="vcan link: no bitrate to check")
    if kind != "can":
        raise UserError(f"socketcan:{choice.channel}: not a CAN link (kind {kind or 'unknown'!r})", 2)
    restart_ms = int((info.get("info_data") or {}).get("restart_ms") or 0)
    if restart_ms and not allow_auto_restart:
        raise UserError(f"socketcan:{choice.channel}: the link restarts itself {restart_ms} ms after bus-off "
                        f"(restart-ms); set `ip link set {choice.channel} type can restart-ms 0` (needs "
                        f"CAP_NET_ADMIN) or allow it with bus.restart_after_bus_off: true", 2)
    timing = (info.get("info_data") or {}).get("bittiming") or {}
    actual = timing.get("bitrate")
    if actual is None:
        raise UserError(f"socketcan:{choice.channel}: the link reports no bitrate (is it configured and up?); "
                        f"expected {choice.bitrate} bit/s", 2)
    if int(actual) != choice.bitrate:
        src = dict(choice.sources)["bitrate"]
        raise UserError(f"socketcan:{choice.channel}: the link runs at {int(actual)} bit/s but {src} says "
                        f"{choice.bitrate} bit/s; set the link (ip link set {choice.channel} type can bitrate "
                        f"{choice.bitrate}) or pass --bitrate {int(actual)}", 2)
    return replace(choice, link_note=f"link bitrate {int(actual)} bit/s confirmed over netlink")


# --------------------------------------------------------------------------- opening

def open_bus(choice: BusChoice, **kwargs: Any) -> Any:
    """The python-can bus of `choice`, never reading python-can's configuration files; UserError
    exit 2 naming the bus when it cannot be opened. Several buses: a BusGroup over every link, named by
    its channels (a link that cannot be opened closes those opened before it)."""
    import can

    if choice.links:
        from drivers.busgroup import BusGroup

        opened: list[Any] = []
        try:
            for x in choice.links:
                opened.append(open_bus(x, **kwargs))
        except BaseException:
            for b in opened:
                b.shutdown()
            raise
        return BusGroup(opened, [x.channel for x in choice.links], [x.nodes for x in choice.links])

    if not choice.virtual:
        kwargs.setdefault("bitrate", choice.bitrate)
    try:
        return can.Bus(interface=choice.interface, channel=choice.channel, ignore_config=True, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError, TypeError) as exc:
        raise UserError(f"--interface {choice.interface} --channel {choice.channel}: cannot open the CAN bus: "
                        f"{exc}", 2) from None


def config_for_bus(cfg: Any, choice: BusChoice) -> Any:
    """`cfg` with its bus section set to the effective bus (the bus-load gate and the logs read it);
    several buses: each link of `buses:` set to its effective one."""
    if choice.links:
        buses = tuple({**b, "interface": x.interface, "channel": x.channel, "bitrate": x.bitrate}
                      for b, x in zip(cfg.buses, choice.links, strict=True))
        return replace(cfg, buses=buses)
    bus = {**cfg.bus, "interface": choice.interface, "channel": choice.channel, "bitrate": choice.bitrate}
    return replace(cfg, bus=bus)


def add_bus_arguments(parser: Any) -> None:
    """--interface/--channel/--bitrate, with the precedence in their help."""
    parser.add_argument("--interface", default=None,
                        help="python-can interface, e.g. socketcan (else bus.interface in the YAML, "
                             "else CAN_INTERFACE)")
    parser.add_argument("--channel", default=None, action="append",
                        help="CAN channel, e.g. can0 (else bus.channel in the YAML, else CAN_CHANNEL); with buses: "
                             "in the YAML, once per bus in its order")
    parser.add_argument("--bitrate", default=None, type=int, metavar="BIT_S",
                        help="bit/s (else the YAML's bus.bitrate); on socketcan checked against the link")


HOLDING_BRAKE_REFUSAL = ("drives.holding_brake: false: every drive state other than operation enabled removes the "
                         "motor's torque, and a ball screw back-drives under rope tension, so the platform and the "
                         "athlete would drop: refused on a real bus (fit holding brakes, then set it true)")


def check_holding_brake(cfg: Any, real_bus: bool) -> None:
    """Refuse a real bus without holding brakes (drives.holding_brake), before any frame."""
    if real_bus and not cfg.drives.get("holding_brake", True):
        raise UserError(HOLDING_BRAKE_REFUSAL, 2)


def resolve_bus(cfg: Any, args: Any, read_link: Callable[[str], dict[str, Any]] = ip_link_details,
                environ: Mapping[str, str] | None = None) -> tuple[Any, BusChoice]:
    """choose_bus from a command's arguments, the holding-brake fact, then the link check; returns (cfg
    for that bus, choice)."""
    choice = choose_bus(cfg, getattr(args, "interface", None), getattr(args, "channel", None),
                        getattr(args, "bitrate", None), environ)
    check_holding_brake(cfg, not choice.virtual)
    choice = check_link_bitrate(choice, read_link, bool(cfg.bus.get("restart_after_bus_off", False)))
    return config_for_bus(cfg, choice), choice


def restart_link(choice: BusChoice, run: Callable[..., Any] = subprocess.run) -> str:
    """Restart a CAN controller after bus-off, explicitly (nothing restarts by itself): on socketcan
    `ip link set CHANNEL type can restart`, which needs CAP_NET_ADMIN. Returns what was done; UserError
    (exit 2) where it cannot be done, naming why. Several buses: each one, a line each."""
    if choice.links:
        return "\n".join(restart_link(x, run) for x in choice.links)
    if choice.virtual:
        return f"{choice.name}: a virtual bus has no controller to restart"
    if choice.interface != "socketcan":
        raise UserError(f"{choice.name}: python-can has no restart for interface {choice.interface}: "
                        f"restart the adapter with its vendor's tool or power-cycle it", 2)
    try:
        proc = run(["ip", "link", "set", "dev", choice.channel, "type", "can", "restart"],
                   capture_output=True, text=True, timeout=5.0)
    except FileNotFoundError:
        raise UserError(f"{choice.name}: cannot restart: `ip` (iproute2) is not installed", 2) from None
    if proc.returncode != 0:
        why = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
        hint = " (restarting a CAN link needs CAP_NET_ADMIN: run as root or grant it)" \
            if "not permitted" in why.lower() or "permission" in why.lower() else ""
        raise UserError(f"{choice.name}: restart refused: {why}{hint}", 2)
    return f"{choice.name}: controller restarted (ip link set {choice.channel} type can restart)"


def set_link_bitrate(choice: BusChoice, bitrate: int, run: Callable[..., Any] = subprocess.run,
                     read_link: Callable[[str], dict[str, Any]] = ip_link_details) -> str:
    """The master's own link to `bitrate` (an LSS bit timing change: the drives switch at once). On a
    socketcan CAN link `ip link set CHANNEL down; … type can bitrate B; … up` (CAP_NET_ADMIN); a
    virtual bus or a vcan link has no bitrate, which the line says. UserError (exit 1) if refused.
    Several buses: each link, a line each."""
    if choice.links:
        return "\n".join(set_link_bitrate(x, bitrate, run, read_link) for x in choice.links)
    if choice.virtual:
        return f"{choice.name}: a virtual bus has no bitrate to set"
    if choice.interface != "socketcan":
        raise UserError(f"{choice.name}: python-can cannot set the bitrate of interface {choice.interface}: set it "
                        f"with the adapter's own tool", 1)
    if (read_link(choice.channel).get("linkinfo") or {}).get("info_kind") == "vcan":
        return f"{choice.name}: a vcan link has no bitrate to set"
    ch = choice.channel
    for cmd in (["ip", "link", "set", "dev", ch, "down"],
                ["ip", "link", "set", "dev", ch, "type", "can", "bitrate", str(bitrate)],
                ["ip", "link", "set", "dev", ch, "up"]):
        try:
            proc = run(cmd, capture_output=True, text=True, timeout=5.0)
        except FileNotFoundError:
            raise UserError(f"{choice.name}: cannot set the bitrate: `ip` (iproute2) is not installed", 1) from None
        if proc.returncode != 0:
            why = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
            raise UserError(f"{choice.name}: `{' '.join(cmd)}` refused: {why} (needs CAP_NET_ADMIN)", 1)
    return f"{choice.name}: link set to {bitrate} bit/s (ip link … type can bitrate {bitrate})"

