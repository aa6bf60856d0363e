"""Connect `cdpr commission` to the drives: open the CAN bus, build the Master from the YAML, bring the
drives up for cyclic work, and leave them safe on exit (disabled, pre-operational, master watch off).

`bridge/session.py` has no reusable "connect" helper (its Session does boot → run in one go), so this
module holds the commissioning one; the Master's settings come from `bridge.assembly.master_settings`
so that `check` compares against exactly what `cdpr run` writes.
"""
from __future__ import annotations

import dataclasses
import struct
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import can

from bridge.canbus import BusChoice, open_bus
from bridge.config import Config
from bridge.errors import UserError
from bridge.startup import StartUp, leave as leave_drives
from drivers.busproxy import ProxyBus
from drivers.errors import BootError, DriverError, StateError
from drivers.master import ConfigureReport, Master
from drivers.protocol import node_span
from drivers.settings import MasterSettings

#: 0x603F error codes worth a name in the one-line refusals (CiA 402 / 301).
ERROR_CODE_TEXT = {0x0000: "no error", 0x8130: "heartbeat/life guard", 0x8611: "following error",
                   0x8612: "reference limit", 0x5441: "limit switch", 0x8210: "PDO length"}


class WatchBus(ProxyBus):
    """A bus that notes every heartbeat/boot-up frame of any node id (1..127), so a scan can list nodes
    that are not in the YAML; the Master's own consumer watches only its nodes."""

    def __init__(self, inner: can.BusABC) -> None:
        super().__init__(inner)
        self.bootups: dict[int, int] = {}
        self.heard: dict[int, int] = {}  # node -> last NMT state byte

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """A frame from the inner bus, heartbeats noted."""
        msg = self.inner.recv(timeout)
        if msg is not None and 0x701 <= msg.arbitration_id <= 0x77F and not msg.is_extended_id and msg.data:
            node = msg.arbitration_id - 0x700
            self.heard[node] = msg.data[0] & 0x7F
            if msg.data[0] == 0:
                self.bootups[node] = self.bootups.get(node, 0) + 1
        return msg, True


@dataclass
class Link:
    """An open bus plus the Master on it; `where` names interface:channel for error messages."""

    cfg: Config
    bus: WatchBus
    master: Master
    interface: str
    channel: str
    period_s: float
    choice: BusChoice | None = None      # the bus as chosen (None: a bus object the caller opened)

    @property
    def bus_choice(self) -> BusChoice:
        """The bus as chosen, or (a bus the caller opened) its interface and channel at the YAML's bitrate."""
        return self.choice or BusChoice(self.interface, self.channel, int(self.cfg.bus["bitrate"]),
                                        (("bitrate", "bus.bitrate"),))

    @property
    def where(self) -> str:
        """'socketcan:can0' — named in every 'no drive answers' error."""
        return f"{self.interface}:{self.channel}"

    @property
    def selected(self) -> bool:
        """Only some of the YAML's drives (`--nodes`): NMT goes to each of them, not to the whole bus."""
        return not set(self.cfg.nodes) <= set(self.master.nodes)


def commission_settings(cfg: Config, nodes: Sequence[int], extra_nodes: Sequence[int] = ()) -> MasterSettings:
    """MasterSettings for `nodes` (the same values `cdpr run` writes) plus `extra_nodes` (unknown ids
    found by a scan: no limits of their own, so the full int32 range)."""
    from bridge.assembly import master_settings
    from bridge.homing import home_offsets_counts

    period = float(cfg.bus["sync_period_ms"]) / 1000.0
    s = master_settings(cfg, period, home_offsets_counts(cfg))
    limits = dict(s.soft_limits)
    for n in extra_nodes:
        limits[n] = (-2**31, 2**31 - 1)
    return dataclasses.replace(s, nodes=tuple(nodes) + tuple(extra_nodes), soft_limits=limits)


@contextmanager
def link(cfg: Config, choice: BusChoice, nodes: Sequence[int],
         extra_nodes: Sequence[int] = (), release: bool = True) -> Iterator[Link]:
    """Open the bus of `choice` and a Master for `nodes`; on exit leave the drives safe (see `leave`)
    and close. Driver errors become one-line UserErrors (SDO aborts keep node, object and abort text).
    A real bus without holding brakes (drives.holding_brake: false) is refused before it is opened."""
    from bridge.canbus import check_holding_brake

    check_holding_brake(cfg, not choice.virtual)
    raw = open_bus(choice)
    try:
        with link_on(cfg, raw, nodes, extra_nodes, release=release, interface=choice.interface,
                     channel=choice.channel) as lk:
            lk.choice = choice
            yield lk
    finally:
        raw.shutdown()


@contextmanager
def link_on(cfg: Config, raw_bus: Any, nodes: Sequence[int], extra_nodes: Sequence[int] = (), *,
            release: bool = True, clock: Any = None, interface: str = "virtual", channel: str = "") -> Iterator[Link]:
    """`link` on a bus object the caller opened and shuts down (the demo's in-process rig, a test's
    lockstep rig with its stepped `clock`); the Master is closed on exit, the bus is not."""
    bus = WatchBus(raw_bus)
    settings = commission_settings(cfg, nodes, extra_nodes)
    m = Master(bus, settings, clock=clock)
    lk = Link(cfg, bus, m, interface, channel, settings.sync_period_s)
    try:
        try:
            yield lk
        except BootError as exc:
            raise no_answer(lk, exc) from None
        except DriverError as exc:
            raise UserError(str(exc), 1) from None
        finally:
            if release:
                leave(lk)
    finally:
        m.close()


def no_answer(lk: Link, exc: BootError) -> UserError:
    """The one-line error for drives that did not boot: all silent names the bus and what was waited for."""
    t = lk.master.settings.boot_timeout_s
    if set(exc.missing) >= set(lk.master.nodes):
        return UserError(f"no drive answers on {lk.where}: no boot-up from nodes {node_span(exc.missing)} "
                         f"within {t:.1f} s after NMT reset communication (check wiring, power, bitrate "
                         f"{lk.cfg.bus.get('bitrate')} bit/s, node ids)", 1)
    return UserError(f"on {lk.where}: node(s) {node_span(exc.missing)} sent no boot-up within {t:.1f} s "
                     f"after NMT reset communication (others answered)", 1)


def bring_up(lk: Link, *, refuse_faults: bool = True) -> ConfigureReport:
    """Reset communication, configure (volatile), start SYNC, CSP (bridge/startup.py); refuse drives in
    FAULT (recovery is explicit: `cdpr commission fault-reset`) unless refuse_faults is False. Returns
    what `configure` found (the identities 0x1018, serial numbers included)."""
    su = StartUp(lk.master)
    try:
        su.boot(addressed=lk.selected)
        rep = su.configure(store=False)
        faulted = su.operational()
    finally:
        su.close()
    if refuse_faults and faulted:
        raise UserError(f"node(s) {node_span(faulted)} in FAULT ({fault_codes(lk.master, faulted)}): "
                        "run `cdpr commission fault-reset` first", 1)
    return rep


def fault_codes(m: Master, nodes: Sequence[int]) -> str:
    """'node 3: 0x8611 following error, …' from 0x603F (read in parallel; unreadable ones say so)."""
    trs = m.sdo_batch(uploads=[(n, 0x603F, 0) for n in nodes])
    parts = []
    for n, t in zip(nodes, trs):
        if t.error is not None:
            parts.append(f"node {n}: 0x603F unreadable")
            continue
        code = struct.unpack("<H", t.payload.ljust(2, b"\0")[:2])[0]
        parts.append(f"node {n}: 0x{code:04X} {ERROR_CODE_TEXT.get(code, 'error')}")
    return ", ".join(parts)


def leave(lk: Link) -> None:
    """Leave the drives safe when this program ends (bridge/startup.py `leave`): disable, NMT
    pre-operational, then clear their master-heartbeat watch (0x1016, `Master.release_heartbeat_watch`)
    so they do not fault when our heartbeat stops. Only for commands that started the cycle; best
    effort (the bus may be gone)."""
    m = lk.master
    if not m.cyclic:
        return
    leave_drives(m, lambda s: print(f"cdpr commission: warning: leaving the drives safe: {s}", file=sys.stderr))
    try:
        failed = m.release_heartbeat_watch()
    except (DriverError, StateError, can.CanError) as exc:
        print(f"cdpr commission: warning: leaving the drives safe failed: {exc}", file=sys.stderr)
        return
    if failed:
        print(f"cdpr commission: warning: heartbeat watch (0x1016) not cleared on node(s) {sorted(failed)}: "
              f"{next(iter(failed.values()))}", file=sys.stderr)
