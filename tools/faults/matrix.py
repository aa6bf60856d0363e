"""The campaign's rows: every trigger of the safety list × where (a top rope carriage, a bottom rope
carriage, both carriages of one rope) × when (ramp-in, the fastest point of the stride, ramp-down).

A `Trigger` says how it is injected (on the rig, at the first cycle whose path time passes the
moment), which causes count as detecting it, how its detectable cycle is found and which reaction
is due: the synchronised ramp (`ramp`), the drives' own stop when the master cannot command them
(`drives`), none at all (`none`: a blocked stderr must cost nothing) or the master gone (`killed`).
"""
from __future__ import annotations

import fnmatch
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can

from bridge.supervisor import FaultCause as Cause
from drivers.canerror import CAN_ERR_BUSOFF
from drivers.sim import FaultSpec

#: node groups: (label, nodes). Rope 2 runs over nodes 3-4 (top layer), rope 7 over 13-14 (bottom),
#: rope 3 over 5-6 (the partner pair, both carriages of one top rope)
NODE_GROUPS: tuple[tuple[str, tuple[int, ...]], ...] = (("top", (3,)), ("bottom", (14,)), ("pair", (5, 6)))
MOMENTS = ("ramp-in", "fastest", "ramp-down")
SLIP_COUNTS = 13107          # 1 mm of carriage = 2 mm of rope
EMCY_CODES = (0x2310, 0x4310, 0x5530)   # continuous over-current, drive temperature, data storage


@dataclass
class Injection:
    """What an injector may touch when its moment comes (see `tools.faults.campaign`)."""

    rig: Any                       # bridge.demo.SimRig
    session: Any                   # bridge.session.Session
    nodes: tuple[int, ...]
    other_bus: Callable[[], can.BusABC]
    sick_log: Any = None           # the CAN log's file double (log failure rows)
    stream: Any = None             # the display's stream double (blocked stderr rows)
    kill: Callable[[], None] | None = None   # the master-killed row's afterlife


@dataclass(frozen=True)
class Trigger:
    """One trigger of the safety list and how the campaign treats it."""

    key: str
    title: str
    inject: Callable[[Injection], None]
    causes: tuple[str, ...] = ()
    per_node: bool = True
    detect: str = "now"        # now | heartbeat | tpdo_missing | sample (first sample off the fault-free run)
    reaction: str = "ramp"     # ramp | drives | none | killed
    specs: Callable[[int], list[FaultSpec]] | None = None   # per node: what the drives get (repaired before recovery)
    needs: str = ""            # "log" | "stream": the row gets a failing CAN log / a blocked stderr
    exit_code: int = 3         # the session's exit code when it is detected (130/143 for SIGINT/SIGTERM)


def _drive_fault(make: Callable[[int], list[FaultSpec]]) -> Callable[[Injection], None]:
    def inject(inj: Injection) -> None:
        for node in inj.nodes:
            for spec in make(node):
                inj.rig.net.inject(spec)
    return inject


def _spec(text: str) -> Callable[[int], list[FaultSpec]]:
    return lambda node: [FaultSpec.parse(f"node={node},{text}")]


def _send_failure(inj: Injection) -> None:
    inj.rig.flaky.failing = True


def _second_master(inj: Injection) -> None:
    inj.other_bus().send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))


def _bus_off(inj: Injection) -> None:
    # a SocketCAN error frame with the bus-off class, as the controller reports it (tests/test_can_error_tiers.py)
    inj.other_bus().send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))


def _disk_full(inj: Injection) -> None:
    inj.sick_log.full = True
    log = inj.rig.bus.log
    deadline = time.monotonic() + 5.0      # the writer thread meets ENOSPC now, in this cycle, with the
    while log.error is None and time.monotonic() < deadline:   # frames of the last one
        time.sleep(0.001)


def _signal(sig: int) -> Callable[[Injection], None]:
    def inject(inj: Injection) -> None:
        handler = signal.getsignal(sig)
        if threading.current_thread() is threading.main_thread() and getattr(handler, "__self__", None) is inj.session:
            signal.raise_signal(sig)         # the process gets it; the session's own handler takes it
        else:                                # not the main thread (a test's worker): the handler's call
            inj.session._on_signal(sig, None)
    return inject


def _block_stream(inj: Injection) -> None:
    inj.stream.release.clear()


def _kill_master(inj: Injection) -> None:
    assert inj.kill is not None
    inj.kill()


def _slip(node: int) -> list[FaultSpec]:
    return [FaultSpec.parse(f"node={node},kind=jump,counts={SLIP_COUNTS}")]


def _triggers() -> tuple[Trigger, ...]:
    out = [Trigger("heartbeat", "heartbeat loss", _drive_fault(_spec("kind=heartbeat_stop")), (Cause.HEARTBEAT_LOST,),
                   detect="heartbeat", specs=_spec("kind=heartbeat_stop"))]
    for code in EMCY_CODES:
        make = _spec(f"kind=emcy,code=0x{code:04X}")
        out.append(Trigger(f"emcy-{code:04x}", f"EMCY 0x{code:04X}", _drive_fault(make), (Cause.EMCY,), specs=make))
    stuck = _spec("kind=stuck")
    fe = _spec("kind=emcy,code=0x8611")
    out += [
        Trigger("following-stuck", "following error (stuck axis)", _drive_fault(stuck),
                (Cause.FK_RESIDUAL, Cause.FOLLOWING_ERROR), detect="sample", specs=stuck),
        Trigger("following-emcy", "following error (drive, EMCY 0x8611)", _drive_fault(fe), (Cause.FOLLOWING_ERROR,),
                specs=fe),
        Trigger("reboot", "node reboot", _drive_fault(_spec("kind=reboot")), (Cause.NODE_REBOOT,),
                specs=_spec("kind=reboot")),
        Trigger("tpdo-silence", "TPDO silence", _drive_fault(_spec("kind=silence")), (Cause.TPDO_MISSING,),
                detect="tpdo_missing", specs=_spec("kind=silence")),
        Trigger("slip", "1 mm slip (encoder jump 13107)", _drive_fault(_slip), (Cause.FK_RESIDUAL,), detect="sample",
                specs=_slip),
        Trigger("send-failure", "CAN send failure", _send_failure, (Cause.CAN_SEND_FAILED,), per_node=False,
                reaction="drives"),
        Trigger("second-master", "a second master (its SYNC)", _second_master, (Cause.SECOND_MASTER,), per_node=False),
        Trigger("bus-off", "bus-off (error frame)", _bus_off, (Cause.BUS_OFF,), per_node=False, reaction="drives"),
        Trigger("log-failure", "CAN log write failure (ENOSPC)", _disk_full, (Cause.LOG_WRITE_FAILED,), per_node=False,
                needs="log"),
        Trigger("sigint", "SIGINT", _signal(signal.SIGINT), (Cause.INTERRUPTED,), per_node=False, exit_code=130),
        Trigger("sigterm", "SIGTERM", _signal(signal.SIGTERM), (Cause.INTERRUPTED,), per_node=False, exit_code=143),
        Trigger("blocked-stderr", "a blocked stderr (display)", _block_stream, (), per_node=False, reaction="none",
                needs="stream"),
        Trigger("master-killed", "master killed (0x1016 on the drives)", _kill_master, ("0x1016",), per_node=False,
                reaction="killed"),
    ]
    return tuple(out)


TRIGGERS = _triggers()


@dataclass(frozen=True)
class Row:
    """One row of the table: a trigger, its nodes (empty when it names none) and the moment."""

    trigger: Trigger
    where: str
    nodes: tuple[int, ...]
    moment: str

    @property
    def id(self) -> str:
        """`trigger/where/moment`, e.g. `heartbeat/pair/fastest`, `sigint/-/ramp-in`."""
        return f"{self.trigger.key}/{self.where}/{self.moment}"


def all_rows() -> list[Row]:
    """Every row, in table order."""
    rows = []
    for trig in TRIGGERS:
        groups = NODE_GROUPS if trig.per_node else (("-", ()),)
        for where, nodes in groups:
            for moment in MOMENTS:
                rows.append(Row(trig, where, nodes, moment))
    return rows


def select_rows(pattern: str | None) -> list[Row]:
    """Rows whose id matches any comma-separated pattern: a glob (`*/pair/*`) or, without wildcards,
    a substring (`heartbeat`, `ramp-in`)."""
    rows = all_rows()
    if not pattern:
        return rows
    pats = [p.strip() for p in pattern.split(",") if p.strip()]

    def hit(row: Row, pat: str) -> bool:
        return fnmatch.fnmatchcase(row.id, pat) if any(c in pat for c in "*?[") else pat in row.id
    return [r for r in rows if any(hit(r, p) for p in pats)]
