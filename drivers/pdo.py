"""PDO layout of DESIGN §7 and the per-node configuration plan (remap + drive parameters) the master writes.

RPDO1 = 0x6040 u16 + 0x607A i32; TPDO1 = 0x6041 u16 + 0x6064 i32 (type 1); TPDO2 = 0x60F4 i32 +
0x6077 i16 (type 10); all other PDOs disabled. Remap: COB-ID bit 31 set, map sub0 = 0, entries,
sub0 = n, COB-ID bit 31 cleared. Also the bus-load estimate of §7.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from drivers.protocol import COB_ID_INVALID as PDO_DISABLED
from drivers.protocol import RPDO1_STRUCT, RPDO_BASES, STORE_SIGNATURE, SYNC_COB_ID, TPDO1_STRUCT, TPDO2_STRUCT, TPDO_BASES
from drivers.settings import MasterSettings

#: (index, sub, bits) of the default mappings.
RPDO1_MAP = ((0x6040, 0, 16), (0x607A, 0, 32))
TPDO1_MAP = ((0x6041, 0, 16), (0x6064, 0, 32))
TPDO2_MAP = ((0x60F4, 0, 32), (0x6077, 0, 16))
TPDO1_TYPE = 1
TPDO2_TYPE = 10

#: Hot-path codecs (precompiled).
RPDO1 = RPDO1_STRUCT   # controlword u16, target position i32
TPDO1 = TPDO1_STRUCT   # statusword u16, position actual i32
TPDO2 = TPDO2_STRUCT   # following error actual i32, torque actual i16


@dataclass(frozen=True, slots=True)
class ObjectWrite:
    """One SDO download of the configuration: object, struct format and value; `verify` = read back."""

    index: int
    sub: int
    fmt: str
    value: int
    verify: bool = True

    def data(self) -> bytes:
        """Little-endian bytes of the value."""
        return struct.pack("<" + self.fmt, self.value)

    def decode(self, raw: bytes) -> int:
        """Value of read-back bytes in this object's type (raises struct.error if the length is wrong)."""
        return struct.unpack("<" + self.fmt, raw[: struct.calcsize(self.fmt)])[0]

    @property
    def name(self) -> str:
        """0xIIII:s"""
        return f"0x{self.index:04X}:{self.sub}"


def map_entry(index: int, sub: int, bits: int) -> int:
    """PDO mapping entry `index<<16 | sub<<8 | bits`."""
    return (index << 16) | (sub << 8) | bits


def _remap(comm: int, mapping: int, cob_id: int, entries: tuple[tuple[int, int, int], ...],
           trans_type: int) -> list[ObjectWrite]:
    w = [ObjectWrite(comm, 1, "I", PDO_DISABLED | cob_id, verify=False),
         ObjectWrite(mapping, 0, "B", 0, verify=False)]
    w += [ObjectWrite(mapping, i + 1, "I", map_entry(*e)) for i, e in enumerate(entries)]
    w += [ObjectWrite(mapping, 0, "B", len(entries)),
          ObjectWrite(comm, 2, "B", trans_type),
          ObjectWrite(comm, 1, "I", cob_id)]
    return w


def pdo_plan(node: int) -> list[ObjectWrite]:
    """The remap writes of DESIGN §7 for one node (RPDO1, TPDO1, TPDO2 mapped; the rest disabled)."""
    w = _remap(0x1400, 0x1600, RPDO_BASES[0] + node, RPDO1_MAP, 1)
    for k in (1, 2, 3):
        w.append(ObjectWrite(0x1400 + k, 1, "I", PDO_DISABLED | (RPDO_BASES[k] + node)))
    w += _remap(0x1800, 0x1A00, TPDO_BASES[0] + node, TPDO1_MAP, TPDO1_TYPE)
    w += _remap(0x1801, 0x1A01, TPDO_BASES[1] + node, TPDO2_MAP, TPDO2_TYPE)
    for k in (2, 3):
        w.append(ObjectWrite(0x1800 + k, 1, "I", PDO_DISABLED | (TPDO_BASES[k] + node)))
    return w


def parameter_plan(s: MasterSettings, node: int) -> list[ObjectWrite]:
    """Communication and drive parameters for one node: heartbeats, SYNC, limits, following error, homing."""
    lo, hi = s.soft_limits[node]
    ip_value, ip_exp = s.interpolation_period()
    return [
        ObjectWrite(0x1017, 0, "H", s.heartbeat_ms),
        ObjectWrite(0x1016, 1, "I", (s.master_node_id << 16) | s.master_consumer_ms),
        ObjectWrite(0x1005, 0, "I", SYNC_COB_ID),
        ObjectWrite(0x1006, 0, "I", int(round(s.sync_period_s * 1e6))),
        ObjectWrite(0x60C2, 1, "B", ip_value),
        ObjectWrite(0x60C2, 2, "b", ip_exp),
        ObjectWrite(0x607D, 1, "i", lo),
        ObjectWrite(0x607D, 2, "i", hi),
        ObjectWrite(0x6065, 0, "I", s.following_error_window),
        ObjectWrite(0x6066, 0, "H", s.following_error_timeout_ms),
        ObjectWrite(0x605A, 0, "h", s.quick_stop_option),
        ObjectWrite(0x6098, 0, "b", s.homing_method),
        ObjectWrite(0x607C, 0, "i", s.home_offsets.get(node, 0)),
        ObjectWrite(0x6099, 1, "I", s.homing_speeds[0]),
        ObjectWrite(0x6099, 2, "I", s.homing_speeds[1]),
    ]


def config_plan(s: MasterSettings, node: int) -> list[ObjectWrite]:
    """All configuration writes for one node, in the order they must be sent."""
    return pdo_plan(node) + parameter_plan(s, node)


def frame_bits(data_bytes: int, worst_case: bool = False) -> int:
    """Bits on the wire of one standard-id CAN frame (with stuffing in the worst case)."""
    base = 47 + 8 * data_bytes
    if not worst_case:
        return base
    return base + (34 + 8 * data_bytes - 1) // 4
