"""`commission lss scan|assign|unconfigure`: LSS (CiA 305) for drives as they come from the factory,
unconfigured (node id 0xFF) or all at one node id, on one bus. The YAML's `drives.nodes` table (node →
serial number) says which drive is which carriage: Fastscan finds every unconfigured drive's LSS address
(0x1018:1-4), and `assign` gives each the node id its serial number has there, stores it, and checks the
new ids answer. Drives that share a node id N are made unconfigured first (`unconfigure --node N`,
volatile: a power cycle brings N back).

Nothing is written before everything found has been checked against the table: a serial number not in
it, two drives that would get one node id, an id already taken on the bus, or a vendor, product or
revision other than the YAML's refuse the whole assignment (exit 2) before the first configure.
"""
from __future__ import annotations

import argparse
import struct
import time
from collections.abc import Callable, Mapping, Sequence

from bridge.config import Config
from bridge.errors import UserError, num
from drivers.errors import BootError, SdoAbortError
from drivers.lss import CONFIGURATION_STATE, NODE_ID_UNCONFIGURED, WAITING_STATE, LssAddress, LssError
from drivers.master import Master
from drivers.nmt import NmtCommand
from drivers.protocol import node_span
from tools.commission.connect import Link, commission_settings
from tools.commission.table import hex32, show_table

FAST_SCAN_TIMEOUT_MS = 25.0   # a Fastscan question nobody answers costs this; every unanswered bit one
HEADER = ["vendor", "product", "revision", "serial", "node id", "result"]


def fast_scan_timeout_s(text: float | None) -> float:
    """--timeout-ms as seconds (default FAST_SCAN_TIMEOUT_MS); UserError exit 2 outside 1..1000 ms."""
    ms = FAST_SCAN_TIMEOUT_MS if text is None else float(text)
    if not 1.0 <= ms <= 1000.0:
        raise UserError(f"--timeout-ms {num(ms)}: expected 1 to 1000 ms", 2)
    return ms / 1000.0


def serial_table(cfg: Config) -> dict[int, int]:
    """serial number → node id, from `drives.nodes`; UserError exit 2 when two nodes give one serial or
    no node gives any (nothing to assign by)."""
    where = cfg.path.name
    table: dict[int, int] = {}
    for node, entry in sorted(cfg.drives.get("nodes", {}).items()):
        if "serial_number" not in entry:
            continue
        serial = int(entry["serial_number"])
        if serial in table:
            raise UserError(f"drives.nodes.{table[serial]} and drives.nodes.{node} in {where} both give serial "
                            f"number {serial}: one drive cannot have two node ids", 2)
        table[serial] = node
    if not table:
        raise UserError(f"drives.nodes in {where} gives no serial_number: LSS needs the serial number → node id "
                        "table (e.g. `nodes: {1: {serial_number: 24010001}}`)", 2)
    return table


def address_problems(cfg: Config, address: LssAddress, table: Mapping[int, int]) -> list[str]:
    """Why `address` cannot be given a node id by the YAML (empty: it can)."""
    ident = cfg.drives.get("expect_identity", {})
    where = cfg.path.name
    node = table.get(address.serial_number)
    out = []
    if node is None:
        out.append(f"serial {address.serial_number} is not in drives.nodes of {where}")
    for key, value in (("vendor_id", address.vendor_id), ("product_code", address.product_code)):
        if key in ident and value != ident[key]:
            out.append(f"serial {address.serial_number}: {key} {hex32(value)}, drives.expect_identity says "
                       f"{hex32(ident[key])}")
    want = cfg.drives.get("nodes", {}).get(node, {}).get("revision_number") if node is not None else None
    if want is not None and address.revision_number != want:
        out.append(f"serial {address.serial_number}: revision {hex32(address.revision_number)}, "
                   f"drives.nodes.{node}.revision_number says {hex32(want)}")
    return out


def scan(lk: Link, timeout_s: float) -> list[LssAddress]:
    """Fastscan every unconfigured drive (in address order), then switch them all back to waiting state:
    nothing about them changes. `drives.expect_identity` is tried first for vendor id and product code."""
    lss = lk.master.lss
    lss.fast_scan_timeout_s = timeout_s
    ident = lk.cfg.drives.get("expect_identity", {})
    lk.master.drain()
    try:
        return lss.fast_scan_all((ident.get("vendor_id"), ident.get("product_code"), None, None))
    finally:
        lss.switch_state_global(WAITING_STATE)


def _row(address: LssAddress, node: int | str, result: str) -> list[object]:
    return [hex32(address.vendor_id), hex32(address.product_code), hex32(address.revision_number),
            address.serial_number, node, result]


def _none_found(lk: Link) -> UserError:
    return UserError(f"no unconfigured drive answers LSS Fastscan on {lk.where} (drives at node id 0xFF answer; "
                     "drives that share a node id N: `cdpr commission lss unconfigure --node N` first)", 1)


def run_lss_scan(args: argparse.Namespace, lk: Link) -> int:
    """List every unconfigured drive's LSS address and the node id the YAML gives its serial number;
    exit 1 if none answers or one cannot be assigned (`assign` would refuse)."""
    table = {int(e["serial_number"]): n for n, e in lk.cfg.drives.get("nodes", {}).items() if "serial_number" in e}
    found = scan(lk, fast_scan_timeout_s(args.timeout_ms))
    if not found:
        raise _none_found(lk)
    rows, bad = [], 0
    for a in found:
        problems = address_problems(lk.cfg, a, table)
        bad += bool(problems)
        node = table.get(a.serial_number)
        rows.append(_row(a, "not in the table" if node is None else node, "; ".join(problems) or "ok"))
    show_table("unconfigured", HEADER, rows)
    print(f"{len(found)} unconfigured drive(s) on {lk.where}" + (f", {bad} not assignable by the YAML" if bad else ""))
    return 1 if bad else 0


def _taken(lk: Link, nodes: Sequence[int]) -> dict[int, int | None]:
    """node → serial (0x1018:4; None when its server refused the read) of the configured drives already
    answering SDO at `nodes`: an abort is an answer too, so a drive is there."""
    m = Master(lk.bus, commission_settings(lk.cfg, nodes))
    try:
        trs = m.sdo_batch(uploads=[(n, 0x1018, 4) for n in nodes])
    finally:
        m.close()
    return {t.node: (struct.unpack("<I", t.payload.ljust(4, b"\0")[:4])[0] if t.error is None else None)
            for t in trs if t.error is None or isinstance(t.error, SdoAbortError)}


def refusals(lk: Link, found: Sequence[LssAddress], table: Mapping[int, int]) -> list[str]:
    """Everything that stops the assignment: the addresses' own problems, two drives for one node id,
    node ids another drive answers at already."""
    out = [p for a in found for p in address_problems(lk.cfg, a, table)]
    by_node: dict[int, list[LssAddress]] = {}
    for a in found:
        if a.serial_number in table:
            by_node.setdefault(table[a.serial_number], []).append(a)
    for node, both in sorted(by_node.items()):
        if len(both) > 1:
            out.append(f"{len(both)} drives would get node id {node}: " + " and ".join(map(str, both)))
    for node, serial in sorted((_taken(lk, sorted(by_node)) if by_node else {}).items()):
        who = f"serial {serial}" if serial is not None else "its 0x1018:4 refused"
        out.append(f"node id {node} is taken: a drive ({who}) already answers there")
    return out


def assign_one(lk: Link, address: LssAddress, node: int) -> None:
    """Select one drive by its address, configure node id `node`, store it, switch back to waiting
    (where an unconfigured drive starts at its new id)."""
    lss = lk.master.lss
    if not lss.switch_state_selective(address):
        raise LssError(f"LSS: {address} did not answer switch state selective")
    try:
        lss.configure_node_id(node)
        lss.store_configuration()
    finally:
        lss.switch_state_global(WAITING_STATE)


def confirm(lk: Link, expected: Mapping[int, int]) -> dict[int, str]:
    """NMT reset communication to each new node id, then 0x1018:4 read back: node → what is wrong."""
    nodes = sorted(expected)
    m = Master(lk.bus, commission_settings(lk.cfg, nodes))
    wrong: dict[int, str] = {}
    try:
        try:
            m.reset_communication(addressed=True)
        except BootError as exc:
            wrong.update({n: "no boot-up after NMT reset communication" for n in exc.missing})
        for t in m.sdo_batch(uploads=[(n, 0x1018, 4) for n in nodes if n not in wrong]):
            serial = struct.unpack("<I", t.payload.ljust(4, b"\0")[:4])[0] if t.error is None else None
            if serial != expected[t.node]:
                wrong[t.node] = "0x1018:4 unreadable" if serial is None else f"serial {serial} answers there"
    finally:
        m.close()
    return wrong


def run_lss_assign(args: argparse.Namespace, lk: Link) -> int:
    """Fastscan, check everything found against the table (refuse: exit 2, nothing written), then give
    each drive its node id, store, and confirm the ids answer; exit 1 if one does not."""
    table = serial_table(lk.cfg)
    found = scan(lk, fast_scan_timeout_s(args.timeout_ms))
    if not found:
        raise _none_found(lk)
    problems = refusals(lk, found, table)
    if problems:
        raise UserError(f"lss assign on {lk.where}: refused before any write: " + "; ".join(problems), 2)
    for a in found:
        assign_one(lk, a, table[a.serial_number])
        print(f"serial {a.serial_number}: node id {table[a.serial_number]} configured and stored", flush=True)
    expected = {table[a.serial_number]: a.serial_number for a in found}
    left = scan(lk, fast_scan_timeout_s(args.timeout_ms))    # none may be left unconfigured
    wrong = confirm(lk, expected)
    rows = [_row(a, table[a.serial_number], wrong.get(table[a.serial_number], "ok")) for a in found]
    show_table("assigned", HEADER, rows)
    where = lk.cfg.path.name
    ok = [n for n in expected if n not in wrong]
    print(f"{len(ok)} of {len(found)} drive(s) answer at the node id drives.nodes of {where} gives their serial "
          f"(nodes {node_span(ok)})" + (f"; {len(wrong)} do not: {node_span(sorted(wrong))}" if wrong else ""))
    for a in left:
        print(f"still unconfigured after the assignment: {a} (run `lss assign` again)")
    missing = sorted(n for s, n in table.items() if s not in {a.serial_number for a in found} and n not in ok)
    if missing:
        print(f"not found on the bus, in the table: node(s) {node_span(missing)} (their serials did not answer "
              f"Fastscan: configured already, or not powered)")
    return 1 if wrong or left else 0


def run_lss_unconfigure(args: argparse.Namespace, lk: Link) -> int:
    """Every drive at node id `args.node` to unconfigured, not stored: reset communication (all), refuse
    (exit 2) if any other node id boots (the global configure would reach it too), then LSS configure
    node id 0xFF to all, and reset communication of that node id. `lss assign` gives them their ids."""
    node, m, bus = int(args.node), lk.master, lk.bus
    bus.bootups.clear()
    m.drain()
    m.nmt(NmtCommand.RESET_COMMUNICATION)
    m.wait(lambda: node in bus.bootups, m.settings.boot_timeout_s)
    m.wait(lambda: False, 0.2)                       # later boot-ups of other nodes
    others = sorted(n for n in bus.bootups if n != node)
    if others:
        raise UserError(f"lss unconfigure on {lk.where}: refused: node(s) {node_span(others)} booted too, and "
                        f"LSS configure node id reaches every drive on the bus (unplug them, or give the drives at "
                        f"{node} their ids one by one)", 2)
    if node not in bus.bootups:
        raise UserError(f"no drive answers at node id {node} on {lk.where}: no boot-up within "
                        f"{m.settings.boot_timeout_s:.1f} s after NMT reset communication", 1)
    m.lss.switch_state_global(CONFIGURATION_STATE)
    try:
        m.lss.configure_node_id(NODE_ID_UNCONFIGURED)
    finally:
        m.lss.switch_state_global(WAITING_STATE)
    m.nmt(NmtCommand.RESET_COMMUNICATION, node)
    found = scan(lk, fast_scan_timeout_s(args.timeout_ms))
    print(f"{len(found)} drive(s) that were at node id {node} are unconfigured now (not stored: a power cycle "
          f"brings {node} back); `cdpr commission lss assign` gives them their ids")
    return 0 if found else 1


# -- bitrate ------------------------------------------------------------------------------------------
SWITCH_DELAY_MS = 100     # activate bit timing: silent this long before and after the switch


def _each(lk: Link, addresses: Mapping[int, LssAddress], service: Callable[[], None]) -> None:
    """`service` to each drive alone, selected by its address (its answer is its own); LssError names the
    node that did not answer or refused. Every drive is back in waiting state afterwards."""
    lss = lk.master.lss
    try:
        for node, address in addresses.items():
            lss.switch_state_global(WAITING_STATE)
            if not lss.switch_state_selective(address):
                raise LssError(f"node {node} ({address}) did not answer switch state selective")
            try:
                service()
            except LssError as exc:
                raise LssError(f"node {node}: {exc}") from None
    finally:
        lss.switch_state_global(WAITING_STATE)


def _quiet(lk: Link) -> None:
    """Before a bit timing switch: no drive watches the master's heartbeat (each 0x1016 entry of the
    master := 0, whoever wrote it; `cdpr run` and `commission write` write it again) and the master
    sends none, so that nothing is sent while the rates differ and no drive times out meanwhile."""
    bad = lk.master.release_heartbeat_watch(every=True)
    if bad:
        node, why = min(bad.items())
        raise LssError(f"node {node}: its heartbeat watch of the master (0x1016) could not be cleared "
                       f"before the switch: {why}")


def _switch_all(lk: Link, bitrate: int, delay_ms: int) -> tuple[str, list[int]]:
    """Every drive (all have `bitrate` pending) and the master's link to `bitrate` at once: activate bit
    timing to all in configuration state, the link set within the first delay, the master silent until
    the second is over, then the nodes that do not answer SDO 0x1000. Returns (what the link did, the
    silent nodes)."""
    from bridge.canbus import set_link_bitrate

    m, lss = lk.master, lk.master.lss
    lss.switch_state_global(CONFIGURATION_STATE)
    lss.activate_bit_timing(delay_ms)
    note = set_link_bitrate(lk.bus_choice, bitrate)
    time.sleep(2.5 * delay_ms / 1000.0)       # silent: nothing may be sent while the rates differ
    m.drain()                                 # what came in meanwhile (nothing, on a wire switching rates)
    lss.switch_state_global(WAITING_STATE)
    trs = m.sdo_batch(uploads=[(n, 0x1000, 0) for n in m.nodes])
    return note, sorted(t.node for t in trs if t.error is not None and not isinstance(t.error, SdoAbortError))


def _back(lk: Link, addresses: Mapping[int, LssAddress], old: int, delay_ms: int) -> str:
    """All drives that answer at the new rate and the link back to `old`: configured, activated, checked;
    returns what it says of the drives that are silent at `old` too ('' if none)."""
    lss = lk.master.lss
    _each(lk, addresses, lambda: lss.configure_bit_timing(old))
    _, still = _switch_all(lk, old, delay_ms)
    return f", node(s) {node_span(still)} silent at {old} too" if still else ""


def check_bitrate_arguments(args: argparse.Namespace) -> None:
    """--to and --delay-ms, before the bus is opened: UserError exit 2 naming the bad one."""
    from drivers.lss import BIT_TIMING_TABLE

    if args.new_bitrate not in BIT_TIMING_TABLE:
        raise UserError(f"--to {args.new_bitrate}: not a bitrate of the CiA 305 table "
                        f"({', '.join(str(b) for b in BIT_TIMING_TABLE)})", 2)
    if args.delay_ms is None:
        args.delay_ms = SWITCH_DELAY_MS
    if not 1 <= args.delay_ms <= 10_000:
        raise UserError(f"--delay-ms {args.delay_ms}: expected 1 to 10000 ms", 2)


def run_lss_bitrate(args: argparse.Namespace, lk: Link) -> int:
    """Every drive of the YAML and the master's link to `--bitrate`, together or not at all: configure bit
    timing on each drive alone (one that refuses: the others get the old one back, nothing changed, exit
    1), activate it on all and switch the link, check every drive answers at the new rate (one that does
    not: all and the link back to the old one, exit 1), then store it on each. `bus.bitrate` in the YAML
    is the user's to change (the line says so)."""
    new, old = int(args.new_bitrate), int(lk.bus_choice.bitrate)
    delay = int(args.delay_ms)
    if new == old:
        print(f"{lk.where} runs at {new} bit/s already: nothing to change")
        return 0
    ids = lk.master.check_identity()
    addresses = {n: LssAddress(*ids[n]) for n in lk.master.nodes}
    lss = lk.master.lss
    where = f"lss bitrate {new} on {lk.where}"
    done: dict[int, LssAddress] = {}
    try:
        for n, a in addresses.items():
            _each(lk, {n: a}, lambda: lss.configure_bit_timing(new))
            done[n] = a
        _quiet(lk)
    except LssError as exc:
        _each(lk, done, lambda: lss.configure_bit_timing(old))
        raise UserError(f"{where}: {exc}; nothing changed (the {len(done)} drive(s) that had taken it have "
                        f"{old} bit/s pending again)", 1) from None
    note, silent = _switch_all(lk, new, delay)
    print(note, flush=True)
    if silent:
        still = _back(lk, {n: a for n, a in addresses.items() if n not in silent}, old, delay)
        raise UserError(f"{where}: node(s) {node_span(silent)} did not answer at {new} bit/s; all switched "
                        f"back to {old} bit/s{still}; nothing stored", 1)
    stored: dict[int, LssAddress] = {}
    try:
        for n, a in addresses.items():
            _each(lk, {n: a}, lss.store_configuration)
            stored[n] = a
    except LssError as exc:   # all back to the old rate, and the old one stored where the new one was
        still = _back(lk, addresses, old, delay)
        _each(lk, stored, lss.store_configuration)
        raise UserError(f"{where}: {exc}; all switched back to {old} bit/s{still}, and {old} stored again in "
                        f"the {len(stored)} drive(s) that had stored {new}", 1) from None
    print(f"{len(addresses)} drive(s) at node(s) {node_span(sorted(addresses))} and the link run at {new} "
          f"bit/s, stored in each drive (0x17); set bus.bitrate: {new} in {lk.cfg.path.name}; their heartbeat "
          f"watch of the master (0x1016) is cleared until `cdpr run` or `commission write` writes it")
    return 0
