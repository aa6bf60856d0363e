"""`scan`: NMT reset communication, who booted (expected and unexpected node ids), and each node's
identity 0x1018 (vendor, product, revision, serial) and device type 0x1000 against the YAML.
`--write-config FILE`: the serial and revision numbers found, in a copy of the YAML's drives.nodes."""
from __future__ import annotations

import argparse
import datetime
import struct
from pathlib import Path

from bridge.errors import UserError
from drivers.errors import BootError
from drivers.identity import identity_problems
from drivers.master import Master
from drivers.protocol import node_span
from tools.commission.connect import Link, commission_settings
from tools.commission.table import hex32, show_table

IDENTITY_OBJECTS = ((0x1000, 0), (0x1018, 1), (0x1018, 2), (0x1018, 3), (0x1018, 4))
LATE_BOOT_S = 0.2  # after the expected nodes booted, listen this long for unexpected ones


def _boot(lk: Link) -> list[int]:
    """Reset communication (on the whole bus; a `--nodes` selection: on those nodes only) and wait for
    boot-ups; returns the expected nodes missing."""
    m = lk.master
    lk.bus.bootups.clear()
    try:
        m.reset_communication(addressed=lk.selected)
        missing: list[int] = []
    except BootError as exc:
        missing = list(exc.missing)
    m.wait(lambda: False, LATE_BOOT_S)
    return missing


def _identities(lk: Link, nodes: list[int], extra: list[int]) -> dict[int, list[int | None]]:
    """0x1000, 0x1018:1-4 of every node in parallel (None where unreadable)."""
    m2 = Master(lk.bus, commission_settings(lk.cfg, nodes, extra))
    try:
        ups = [(n, i, s) for n in nodes + extra for i, s in IDENTITY_OBJECTS]
        trs = m2.sdo_batch(uploads=ups)
    finally:
        m2.close()
    out: dict[int, list[int | None]] = {n: [] for n in nodes + extra}
    for t in trs:
        ok = t.error is None and len(t.payload) >= 1
        out[t.node].append(struct.unpack("<I", t.payload.ljust(4, b"\0")[:4])[0] if ok else None)
    return out


def output_config(args: argparse.Namespace, cfg_path: Path) -> Path | None:
    """--write-config FILE checked before any frame: UserError exit 2 if it is the config itself, exists,
    or cannot be created."""
    from bridge.outfiles import check_creatable, same_file

    name = getattr(args, "write_config", None)
    if name is None:
        return None
    dst = check_creatable("--write-config", name)
    if same_file(dst, cfg_path):
        raise UserError(f"--write-config {dst} is the input config: refusing to rewrite it (write a copy)", 2)
    if dst.exists():
        raise UserError(f"--write-config {dst} exists: refusing to overwrite it (choose a new name)", 2)
    return dst


def write_node_table(lk: Link, dst: Path, ids: dict[int, list[int | None]], nodes: list[int]) -> None:
    """The copy of the config with `drives.nodes.N` serial_number/revision_number as read; UserError exit 1
    when two nodes report one serial number (nothing written)."""
    from tools.commission.configfile import node_table_text, write_text

    table = {n: {"serial_number": int(ids[n][4] or 0), "revision_number": int(ids[n][3] or 0)} for n in nodes}
    seen: dict[int, int] = {}
    for n, e in table.items():
        if e["serial_number"] in seen:
            raise UserError(f"--write-config {dst}: not written: nodes {seen[e['serial_number']]} and {n} both report "
                            f"serial number {e['serial_number']}", 1)
        seen[e["serial_number"]] = n
    src = lk.cfg.path
    stamp = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    text, kept = node_table_text(src.read_text(), src, dst, table,
                                 f"0x1018:4/3 read by `cdpr commission scan` on {lk.where}, {stamp}")
    write_text(dst, text)
    print(f"wrote {dst}: drives.nodes {node_span(nodes)} with serial and revision numbers"
          + ("" if kept else " (comments of the input not kept)"))


def run_scan(args: argparse.Namespace, lk: Link, nodes: list[int]) -> int:
    """Print the scan table; exit 1 if an expected node is missing or has the wrong identity. With
    --write-config, a copy of the config with the identities found (only when nothing is wrong)."""
    s = lk.master.settings
    dst = output_config(args, lk.cfg.path)
    missing = _boot(lk)
    booted = [n for n in nodes if n not in missing]
    extra = sorted(n for n in lk.bus.bootups if n not in lk.cfg.nodes and n != s.master_node_id)
    if not booted and not extra:
        raise UserError(f"no drive answers on {lk.where}: no boot-up from nodes {node_span(nodes)} within "
                        f"{s.boot_timeout_s:.1f} s after NMT reset communication (check wiring, power, bitrate "
                        f"{lk.cfg.bus.get('bitrate')} bit/s, node ids)", 1)
    ids = _identities(lk, booted, extra)
    wrong = identity_problems(s.node_identity, {n: (v[3], v[4]) for n, v in ids.items()})
    rows, bad = [], 0
    for n in sorted(nodes + extra):
        if n in missing:
            rows.append([n, "no", "-", "-", "-", "-", "-", "MISSING: no boot-up"])
            bad += 1
            continue
        dev, ven, prod, rev, ser = ids[n]
        problems = []
        if n in extra:
            problems.append("UNEXPECTED: not a node of the YAML")
        else:
            if dev is None or ven is None or prod is None:
                problems.append("identity unreadable")
            if dev is not None and s.device_type is not None and dev & 0xFFFF != s.device_type & 0xFFFF:
                problems.append(f"device type, expected {hex32(s.device_type)}")
            if ven is not None and s.vendor_id is not None and ven != s.vendor_id:
                problems.append(f"WRONG vendor, expected {hex32(s.vendor_id)}")
            if prod is not None and s.product_code is not None and prod != s.product_code:
                problems.append(f"WRONG product, expected {hex32(s.product_code)}")
            if n in wrong:
                problems.append("WRONG drive: " + wrong[n])
            bad += bool(problems)
        rows.append([n, "yes", hex32(ven), hex32(prod), hex32(rev), "-" if ser is None else ser, hex32(dev),
                     "; ".join(problems) or "ok"])
    show_table("drives", ["node", "booted", "vendor", "product", "revision", "serial", "device type", "result"], rows)
    ok = len(nodes) - bad
    tail = f"; {len(extra)} unexpected node(s) {node_span(extra)}" if extra else ""
    worse = f", {bad} missing or wrong" if bad else ""
    print(f"{ok} of {len(nodes)} expected drives ok on {lk.where}{worse}{tail}")
    if dst is not None:
        if bad or extra:
            raise UserError(f"--write-config {dst}: not written: the node ids are not right yet "
                            f"({bad} missing or wrong, {len(extra)} unexpected)", 1)
        write_node_table(lk, dst, ids, nodes)
    return 1 if bad else 0
