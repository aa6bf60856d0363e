"""`check` and `write`: the drive configuration of the YAML (what `Master.configure` writes) read back
from every drive and compared object by object; `write` configures, verifies, optionally stores, and
with `--dcf-out DIR` writes one DCF per node. Both check the configuration against each node's EDS
first (drivers/od.py): a missing object, a wrong type or access, an unmappable object or PDO maps
without the cycle's objects are refused, naming node and object, before anything is written."""
from __future__ import annotations

import argparse
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from bridge.errors import UserError
from drivers import od as odlib
from drivers.errors import SdoTimeoutError
from drivers.master import Master
from drivers.pdo import NodePlan, ObjectWrite
from drivers.protocol import node_span
from tools.commission.connect import Link
from tools.commission.table import show_table

#: names of the configured objects (CiA 301 / 402) for the diff table
OBJECT_NAMES = {0x1005: "SYNC COB-ID", 0x1006: "cycle period (us)", 0x1016: "consumer heartbeat",
                0x1017: "producer heartbeat (ms)", 0x1018: "identity", 0x1000: "device type",
                0x60C2: "interpolation period", 0x607D: "software position limit",
                0x6065: "following error window", 0x6066: "following error timeout (ms)",
                0x605A: "quick stop option", 0x6098: "homing method", 0x607C: "home offset",
                0x6099: "homing speeds", 0x6085: "quick stop deceleration", 0x605B: "shutdown option",
                0x605C: "disable operation option", 0x605E: "fault reaction option",
                0x6007: "abort connection option", 0x1029: "error behaviour"}


def object_name(index: int, sub: int) -> str:
    """'TPDO2 mapping', 'RPDO1 communication', or the OBJECT_NAMES entry."""
    for base, what in ((0x1400, "RPDO{} communication"), (0x1600, "RPDO{} mapping"),
                       (0x1800, "TPDO{} communication"), (0x1A00, "TPDO{} mapping")):
        if base <= index < base + 4:
            return what.format(index - base + 1)
    return OBJECT_NAMES.get(index, "")


def node_plans(master: Master, nodes: Sequence[int]) -> dict[int, NodePlan]:
    """What `configure` writes on `nodes`: the plans of the last `configure` if it ran, else checked
    against each node's EDS now (EdsError names node and object; the maps of fixed-map drives are
    read back)."""
    if all(n in master.plans for n in nodes):
        return {n: master.plans[n] for n in nodes}
    return master.plan(nodes)


def wanted_objects(plan: NodePlan) -> list[ObjectWrite]:
    """The final value of every object the configuration writes on the plan's node (the last write
    wins: a remap's intermediate 'COB-ID invalid' and 'sub0 = 0' steps are not the configured state)."""
    return plan.wanted()


def fixed_note(plans: dict[int, NodePlan]) -> str | None:
    """One line naming the nodes that run on their own PDO maps and those maps, or None."""
    by: dict[str, list[int]] = {}
    for n, p in plans.items():
        if p.fixed:
            lay = p.layout
            pdos = [x for x in (lay.rpdo, lay.tpdo, lay.aux) if x is not None]
            text = "; ".join(f"{x.label} " + ", ".join(f"0x{i:04X}" for i, _, _ in x.entries) for x in pdos)
            by.setdefault(f"{text} (EDS {p.eds})", []).append(n)
    if not by:
        return None
    return "; ".join(f"node(s) {node_span(ns)} run on their own PDO maps: {text}" for text, ns in by.items())


def decel_note(plans: dict[int, NodePlan], per_cycle: bool) -> str | None:
    """With `drives.quick_stop_decel: per_cycle`: one line naming the nodes that take 0x6085 in RPDO2
    every SYNC and those that keep the fixed value (their EDS or fixed maps cannot carry it)."""
    if not per_cycle or not plans:
        return None
    on = sorted(n for n, p in plans.items() if p.layout.decel is not None)
    off = sorted(n for n in plans if n not in on)
    parts = [f"node(s) {node_span(on)} take it in RPDO2 every SYNC"] if on else []
    if off:
        parts.append(f"node(s) {node_span(off)} keep the fixed value (their EDS or PDO maps cannot carry it)")
    return "quick-stop deceleration 0x6085: " + "; ".join(parts)


@dataclass
class Diff:
    """One object whose drive value differs from the YAML's (or could not be read)."""

    node: int
    index: int
    sub: int
    drive: str
    wanted: str

    def row(self) -> list[object]:
        """Cells of the diff table."""
        return [self.node, f"0x{self.index:04X}:{self.sub}", object_name(self.index, self.sub), self.drive, self.wanted]


def _show(v: int, fmt: str) -> str:
    return f"{v} (0x{v & 0xFFFFFFFF:08X})" if fmt == "I" else str(v)


def probe(lk: Link, nodes: Sequence[int]) -> list[int]:
    """Read 0x1000 from `nodes` in parallel; returns the silent ones; all silent is a one-line UserError."""
    m = lk.master
    trs = m.sdo_batch(uploads=[(n, 0x1000, 0) for n in nodes])
    silent = [t.node for t in trs if isinstance(t.error, SdoTimeoutError)]
    if nodes and len(silent) == len(nodes):
        s = m.settings
        raise UserError(f"no drive answers on {lk.where}: SDO upload of 0x1000 from nodes {node_span(silent)} "
                        f"timed out ({s.sdo_retries + 1} attempts of {s.sdo_timeout_s * 1000:.0f} ms each)", 1)
    return silent


def config_diff(lk: Link, nodes: Sequence[int],
                plans: dict[int, NodePlan] | None = None) -> tuple[list[Diff], int]:
    """Read back every configured object (and the expected identity) of `nodes`; (diffs, objects read)."""
    m = lk.master
    s = m.settings
    planned = node_plans(m, nodes) if plans is None else plans
    plans_w = {n: wanted_objects(planned[n]) for n in nodes}
    ident: list[tuple[int, int, str, int]] = []
    if s.vendor_id is not None:
        ident.append((0x1018, 1, "I", s.vendor_id))
    if s.product_code is not None:
        ident.append((0x1018, 2, "I", s.product_code))
    keys = [(n, i, k, f, v) for n in nodes for i, k, f, v in ident]
    keys += [(n, w.index, w.sub, w.fmt, w.value) for n in nodes for w in plans_w[n]]
    trs = m.sdo_batch(uploads=[(n, i, k) for n, i, k, _, _ in keys])
    diffs = []
    for (n, i, k, fmt, want), t in zip(keys, trs):
        if t.error is not None:
            text = getattr(t.error, "text", None) or str(t.error).split(": ", 2)[-1]
            diffs.append(Diff(n, i, k, f"unreadable: {text}", _show(want, fmt)))
            continue
        size = struct.calcsize(fmt)
        if len(t.payload) < size:
            diffs.append(Diff(n, i, k, f"{len(t.payload)} bytes: {t.payload.hex()}", _show(want, fmt)))
            continue
        got = struct.unpack("<" + fmt, t.payload[:size])[0]
        if got != want:
            diffs.append(Diff(n, i, k, _show(got, fmt), _show(want, fmt)))
    return diffs, len(keys)


def print_diff(diffs: list[Diff], count: int, nodes: Sequence[int]) -> None:
    """The diff table, or one line saying everything matches."""
    if not diffs:
        print(f"configuration matches the YAML: {count} objects on {len(nodes)} drive(s) "
              f"(nodes {node_span(nodes)})")
        return
    show_table("differences", ["node", "object", "name", "drive value", "wanted (YAML)"], [d.row() for d in diffs])
    print(f"{len(diffs)} of {count} objects differ on node(s) {node_span(sorted({d.node for d in diffs}))}; "
          "`cdpr commission write` sets them")


def reaction_lines(lk: Link, nodes: Sequence[int]) -> list[str]:
    """What each drive does on its own as configured (drivers/reactions.py), nodes alike together, and
    what holds the carriage once torque is off."""
    from drivers.reactions import reaction_table

    s = lk.master.settings
    by: dict[tuple, list[int]] = {}
    for n in nodes:
        by.setdefault(tuple(reaction_table(odlib.load_od(s.eds_file(n)), s.quick_stop_option)), []).append(n)
    brake = ("the holding brake (drives.holding_brake: true)" if s.holding_brake
             else "nothing: drives.holding_brake is false (refused on a real bus)")
    out = []
    for rows, ns in by.items():
        out.append(f"what node{'s' if len(ns) > 1 else ''} {node_span(ns)} do on their own; once torque is off, "
                   f"the carriage is held by {brake}:")
        out += [f"  {when:<28} {what}" for when, what in rows]
    return out


def scaling_lines(lk: Link, nodes: Sequence[int]) -> tuple[list[str], bool]:
    """What each drive makes of a count (drivers/scaling.py), nodes alike together, and whether any is
    refused: polarity and factor group as read, the mismatches, and what the EDS does not let us check."""
    from drivers.scaling import describe, missing_scaling

    values, problems = lk.master.read_scaling(nodes)
    by: dict[str, list[int]] = {}
    for n, v in values.items():
        by.setdefault(describe(v), []).append(n)
    out = [f"position scaling of node{'s' if len(ns) > 1 else ''} {node_span(ns)}: {what}" for what, ns in by.items()]
    s = lk.master.settings
    unknown = [(n, t) for n in nodes for t in missing_scaling(odlib.load_od(s.eds_file(n)))]
    out += odlib.group(unknown)
    return out + [f"refused: {p}" for p in problems], bool(problems)


def run_check(args: argparse.Namespace, lk: Link, nodes: list[int]) -> int:
    """`check`: diff of drive values against the YAML; exit 1 if any differ or a node is silent."""
    silent = probe(lk, nodes)
    live = [n for n in nodes if n not in silent]
    plans = node_plans(lk.master, live)
    diffs, count = config_diff(lk, live, plans)
    print_diff(diffs, count, live)
    for note in (fixed_note(plans), decel_note(plans, lk.master.settings.quick_stop_per_cycle)):
        if note:
            print(note)
    for line in reaction_lines(lk, live):
        print(line)
    lines, refused = scaling_lines(lk, live)
    for line in lines:
        print(line)
    if silent:
        print(f"no answer from node(s) {node_span(silent)} on {lk.where} (SDO 0x1000 timed out)")
    return 1 if diffs or silent or refused else 0


def run_write(args: argparse.Namespace, lk: Link, nodes: list[int]) -> int:
    """`write [--store]`: configure (remap, heartbeats, limits, …), verify by read-back, store if asked."""
    silent = probe(lk, nodes)
    if silent:
        raise UserError(f"no answer from node(s) {node_span(silent)} on {lk.where} (SDO 0x1000 timed out); "
                        "nothing written", 1)
    out_dir = _dcf_dir(args)
    rep = lk.master.configure(store=args.store)
    diffs, count = config_diff(lk, nodes)
    print_diff(diffs, count, nodes)
    for note in (fixed_note(lk.master.plans), decel_note(lk.master.plans, lk.master.settings.quick_stop_per_cycle)):
        if note:
            print(note)
    if diffs:
        return 1
    if out_dir is not None:
        files = write_dcfs(lk, nodes, out_dir)
        print(f"wrote {len(files)} DCF file(s) to {out_dir} ({files[0].name} … {files[-1].name}): the EDS with "
              f"the values configured (ParameterValue), node id and bitrate")
    where = ("stored to non-volatile memory (0x1010:1 'save')" if rep.stored
             else "not stored: volatile until power-off or reset (add --store to keep it)")
    print(f"wrote {rep.writes} SDO objects in {rep.duration_s * 1e3:.0f} ms, read back and verified; {where}")
    print("note: the drives now watch the master heartbeat (0x1016); when this program ends they report "
          "EMCY 0x8130 and fault. `cdpr commission fault-reset` clears it; other commissioning commands "
          "switch the watch off when they end.")
    return 0


def _dcf_dir(args: argparse.Namespace) -> Path | None:
    """--dcf-out DIR (created if missing), or None; UserError exit 2 if it cannot be a folder."""
    if getattr(args, "dcf_out", None) is None:
        return None
    d = Path(args.dcf_out).expanduser()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--dcf-out {d}: cannot create the folder: {exc.strerror}", 2) from None
    return d


def dcf_values(plan: NodePlan) -> dict[tuple[int, int], int]:
    """(index, sub) → value of everything configured on the plan's node: the objects written and,
    on a fixed-map drive, its own PDO maps (read back)."""
    values = {(w.index, w.sub): w.value for w in plan.wanted()}
    if plan.fixed:
        for (rx, n), entries in plan.layout.maps.items():
            base = (0x1600 if rx else 0x1A00) + n - 1
            values[(base, 0)] = len(entries)
            values.update({(base, k): (i << 16) | (s << 8) | b for k, (i, s, b) in enumerate(entries, 1)})
    return values


def write_dcfs(lk: Link, nodes: Sequence[int], out_dir: Path) -> list[Path]:
    """One DCF per node (canopen's exporter): `node_NN.dcf` in `out_dir`."""
    bitrate = lk.cfg.bus.get("bitrate")
    files = []
    for n in nodes:
        plan = lk.master.plans[n]
        od = odlib.load_od(lk.master.settings.eds_file(n))
        files.append(odlib.write_dcf(od, n, dcf_values(plan), out_dir / f"node_{n:02d}.dcf",
                                     int(bitrate) if bitrate else None))
    return files
