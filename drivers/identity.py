"""Which physical drive answers at a node id: its 0x1018 revision and serial number against the YAML's
`drives.nodes.N` table. Drives whose node ids were set wrong (or swapped) are found before motion;
swapped motor cables are not (that needs tension sensing)."""
from __future__ import annotations

from collections.abc import Mapping


def identity_problems(expected: Mapping[int, Mapping[str, int]],
                      found: Mapping[int, tuple[int | None, int | None]]) -> dict[int, str]:
    """node → what is wrong with the drive found there ((revision, serial) read from 0x1018:3/4),
    for the nodes the table names. A serial number the table gives another node names that node."""
    owner = {int(e["serial_number"]): n for n, e in expected.items() if "serial_number" in e}
    out: dict[int, str] = {}
    for n, e in sorted(expected.items()):
        rev, ser = found.get(n, (None, None))
        parts = []
        if "serial_number" in e and ser is not None and ser != e["serial_number"]:
            other = owner.get(ser)
            why = (f": the YAML gives serial number {ser} to node {other} (node ids swapped or set wrong)"
                   if other is not None else ": another drive than the YAML's at this node id")
            parts.append(f"0x1018:4 serial number {ser}, the YAML expects {e['serial_number']}{why}")
        if "revision_number" in e and rev is not None and rev != e["revision_number"]:
            parts.append(f"0x1018:3 revision 0x{rev:08X}, the YAML expects 0x{e['revision_number']:08X}")
        if parts:
            out[n] = "; ".join(parts)
    return out


__all__ = ["identity_problems"]
