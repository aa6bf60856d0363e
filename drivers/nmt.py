"""NMT master side (CiA 301): command frames and heartbeat state names, on top of drivers.protocol.

The master sends `[command, node]` on COB-ID 0x000 (node 0 = all nodes). States come back in the
heartbeat (0x700+n): 0x00 boot-up, 0x04 stopped, 0x05 operational, 0x7F pre-operational.
"""
from __future__ import annotations

from drivers.protocol import HEARTBEAT_BASE, NMT_COB_ID, NmtCommand, NmtState, encode_nmt

__all__ = ["HEARTBEAT_BASE", "NMT_COB_ID", "NmtCommand", "NmtState", "nmt_frame", "state_name"]


def nmt_frame(command: NmtCommand | int, node: int = 0) -> bytes:
    """Data of the NMT frame commanding `node` (0: broadcast); ValueError on bad command/node."""
    return encode_nmt(int(command), node)


def state_name(state: int | None) -> str:
    """Readable name of a heartbeat state byte (unknown values shown in hex)."""
    if state is None:
        return "unknown"
    try:
        return NmtState(state & 0x7F).name.lower()
    except ValueError:
        return f"unknown(0x{state:02X})"
