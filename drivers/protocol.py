"""CANopen CiA 301/402 wire protocol: COB-IDs, object indices, SDO specifiers, abort codes, frame codecs.

Shared by the master and the simulated drive; everything on the 100 Hz path uses precompiled
`struct.Struct` objects and table lookups (no per-frame allocation beyond the bytes themselves).
"""
from __future__ import annotations

import enum
import struct
from collections.abc import Iterable, Sequence
from typing import NamedTuple

# --- COB-ID bases (CiA 301) -----------------------------------------------------------------
NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
TIME_COB_ID = 0x100
TPDO_BASES = (0x180, 0x280, 0x380, 0x480)  # TPDO1..4 (drive -> master)
RPDO_BASES = (0x200, 0x300, 0x400, 0x500)  # RPDO1..4 (master -> drive)
SDO_TX_BASE = 0x580  # server (drive) -> client (master)
SDO_RX_BASE = 0x600  # client (master) -> server (drive)
HEARTBEAT_BASE = 0x700
LSS_MASTER_COB_ID = 0x7E5
LSS_SLAVE_COB_ID = 0x7E4

MAX_NODE_ID = 127

# PDO COB-ID entry flags (sub1 of 0x1400.. / 0x1800..)
COB_ID_INVALID = 0x80000000  # bit 31: PDO does not exist / is disabled (set while remapping)
COB_ID_NO_RTR = 0x40000000  # bit 30: no RTR allowed on this PDO
COB_ID_EXTENDED = 0x20000000  # bit 29: 29-bit identifier
COB_ID_MASK = 0x7FF

# PDO transmission types (sub2 of the comm parameter)
TT_SYNC_ACYCLIC = 0  # on SYNC, but only when the data changed
TT_SYNC_MAX = 240  # 1..240: every n-th SYNC
TT_RTR_SYNC = 252
TT_RTR_EVENT = 253
TT_EVENT_MANUFACTURER = 254
TT_EVENT_PROFILE = 255


def emcy_cob_id(node: int) -> int:
    """EMCY producer id of `node` (0x080 + n)."""
    return EMCY_BASE + node


def tpdo_cob_id(n: int, node: int) -> int:
    """Default COB-ID of TPDO `n` (1..4) of `node`."""
    return TPDO_BASES[n - 1] + node


def rpdo_cob_id(n: int, node: int) -> int:
    """Default COB-ID of RPDO `n` (1..4) of `node`."""
    return RPDO_BASES[n - 1] + node


def sdo_tx_cob_id(node: int) -> int:
    """SDO server -> client id of `node` (0x580 + n): the drive's responses."""
    return SDO_TX_BASE + node


def sdo_rx_cob_id(node: int) -> int:
    """SDO client -> server id of `node` (0x600 + n): the master's requests."""
    return SDO_RX_BASE + node


def heartbeat_cob_id(node: int) -> int:
    """Heartbeat / boot-up id of `node` (0x700 + n)."""
    return HEARTBEAT_BASE + node


# --- NMT ------------------------------------------------------------------------------------
class NmtCommand(enum.IntEnum):
    """NMT command specifiers sent on COB-ID 0x000 as `[cs, node]` (node 0 = all)."""

    START = 0x01
    STOP = 0x02
    ENTER_PREOPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """NMT states as carried in the heartbeat byte (bit 7, the toggle of node guarding, masked off)."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PREOPERATIONAL = 0x7F


_NMT = struct.Struct("<BB")
_NMT_COMMANDS = frozenset(int(c) for c in NmtCommand)
_NMT_STATES = {int(s): s for s in NmtState}


def encode_nmt(command: int, node: int = 0) -> bytes:
    """NMT frame payload `[cs, node]`; node 0 addresses every node."""
    if command not in _NMT_COMMANDS:
        raise ValueError(f"NMT command 0x{command:02X} is not one of start/stop/pre-op/reset")
    if not 0 <= node <= MAX_NODE_ID:
        raise ValueError(f"NMT node {node} is outside 0..127")
    return _NMT.pack(command, node)


def decode_nmt(data: bytes) -> tuple[int, int]:
    """`(command, node)` from an NMT payload; raises ValueError on a short or unknown frame."""
    if len(data) < 2:
        raise ValueError(f"NMT frame needs 2 bytes, got {len(data)}")
    cs, node = _NMT.unpack_from(data)
    if cs not in _NMT_COMMANDS:
        raise ValueError(f"NMT command 0x{cs:02X} unknown")
    return cs, node


_HB_FRAMES = {s: bytes([int(s)]) for s in NmtState}


def encode_heartbeat(state: int) -> bytes:
    """One-byte heartbeat payload for NMT `state` (0x00 boot-up, 0x04, 0x05, 0x7F)."""
    try:
        return _HB_FRAMES[NmtState(state)]
    except ValueError:
        raise ValueError(f"heartbeat state 0x{state:02X} is not an NMT state") from None


def decode_heartbeat(data: bytes) -> NmtState:
    """NMT state from a heartbeat payload (toggle bit 7 ignored); ValueError if unknown."""
    if len(data) < 1:
        raise ValueError("heartbeat frame is empty")
    state = _NMT_STATES.get(data[0] & 0x7F)
    if state is None:
        raise ValueError(f"heartbeat state 0x{data[0]:02X} unknown")
    return state


# --- EMCY -----------------------------------------------------------------------------------
EMCY_NO_ERROR = 0x0000  # error reset / no error
EMCY_GENERIC = 0x1000
EMCY_CURRENT = 0x2000
EMCY_VOLTAGE = 0x3000
EMCY_TEMPERATURE = 0x4000
EMCY_DEVICE_HARDWARE = 0x5000
EMCY_SOFTWARE = 0x6000
EMCY_COMMUNICATION = 0x8100
EMCY_CAN_OVERRUN = 0x8110
EMCY_CAN_ERROR_PASSIVE = 0x8120
EMCY_HEARTBEAT = 0x8130  # life guard / heartbeat error (also used here for SYNC loss)
EMCY_BUS_OFF_RECOVERED = 0x8140
EMCY_PDO_LENGTH = 0x8210
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_REFERENCE_LIMIT = 0x8612  # software position limit
EMCY_POSITION_SENSOR = 0x7305

EMCY_TEXT = {
    EMCY_NO_ERROR: "error reset / no error",
    EMCY_GENERIC: "generic error",
    EMCY_CURRENT: "current",
    EMCY_VOLTAGE: "voltage",
    EMCY_TEMPERATURE: "temperature",
    EMCY_DEVICE_HARDWARE: "device hardware",
    EMCY_SOFTWARE: "device software",
    EMCY_COMMUNICATION: "communication",
    EMCY_CAN_OVERRUN: "CAN overrun (objects lost)",
    EMCY_CAN_ERROR_PASSIVE: "CAN in error passive mode",
    EMCY_HEARTBEAT: "life guard or heartbeat error",
    EMCY_BUS_OFF_RECOVERED: "recovered from bus off",
    EMCY_PDO_LENGTH: "PDO not processed due to length error",
    EMCY_FOLLOWING_ERROR: "following error",
    EMCY_REFERENCE_LIMIT: "reference limit (software position limit)",
    EMCY_POSITION_SENSOR: "position sensor (encoder) fault",
}

# error register 0x1001 bits
ERR_REG_GENERIC = 0x01
ERR_REG_CURRENT = 0x02
ERR_REG_VOLTAGE = 0x04
ERR_REG_TEMPERATURE = 0x08
ERR_REG_COMMUNICATION = 0x10
ERR_REG_DEVICE_PROFILE = 0x20
ERR_REG_MANUFACTURER = 0x80


class Emcy(NamedTuple):
    """A decoded EMCY frame: error code, error register 0x1001 and 5 manufacturer bytes."""

    code: int
    register: int
    data: bytes

    @property
    def text(self) -> str:
        """Human text of the error code (class text for codes not in the table)."""
        return emcy_text(self.code)


_EMCY = struct.Struct("<HB5s")


def emcy_text(code: int) -> str:
    """Text for an EMCY error code: exact entry, else the CiA 301 class of the high byte."""
    text = EMCY_TEXT.get(code)
    if text is not None:
        return text
    text = EMCY_TEXT.get(code & 0xFF00) or EMCY_TEXT.get(code & 0xF000)
    return f"{text} (0x{code:04X})" if text else f"error 0x{code:04X}"


def encode_emcy(code: int, register: int = ERR_REG_GENERIC, data: bytes = b"") -> bytes:
    """8-byte EMCY payload `[code u16][register u8][5 bytes]` (data padded/truncated to 5)."""
    if not 0 <= code <= 0xFFFF:
        raise ValueError(f"EMCY code {code:#x} does not fit 16 bits")
    if not 0 <= register <= 0xFF:
        raise ValueError(f"EMCY error register {register:#x} does not fit 8 bits")
    return _EMCY.pack(code, register, bytes(data[:5]))


def decode_emcy(data: bytes) -> Emcy:
    """Decode an EMCY payload; shorter frames than 8 bytes are zero-padded (some drives send 3+)."""
    if len(data) < 3:
        raise ValueError(f"EMCY frame needs at least 3 bytes, got {len(data)}")
    if len(data) < 8:
        data = bytes(data) + bytes(8 - len(data))
    return Emcy(*_EMCY.unpack_from(data))


# --- fixed PDO codecs of the default mapping -------------------------------------------------
RPDO1_STRUCT = struct.Struct("<Hi")  # controlword u16 + target position i32
TPDO1_STRUCT = struct.Struct("<Hi")  # statusword u16 + position actual i32
TPDO2_STRUCT = struct.Struct("<ih")  # following error actual i32 + torque actual i16

pack_rpdo1 = RPDO1_STRUCT.pack  # (controlword, target) -> 6 bytes
unpack_rpdo1 = RPDO1_STRUCT.unpack  # 6 bytes -> (controlword, target)
pack_tpdo1 = TPDO1_STRUCT.pack  # (statusword, position) -> 6 bytes
unpack_tpdo1 = TPDO1_STRUCT.unpack  # 6 bytes -> (statusword, position)
pack_tpdo2 = TPDO2_STRUCT.pack  # (following error, torque) -> 6 bytes
unpack_tpdo2 = TPDO2_STRUCT.unpack  # 6 bytes -> (following error, torque)


# --- generic PDO mapping ---------------------------------------------------------------------
class MapEntry(NamedTuple):
    """One PDO mapping entry: object index, sub-index, length in bits, signedness."""

    index: int  # type: ignore[assignment]  # the CANopen name; shadows tuple.index(), which nothing calls
    sub: int
    bits: int
    signed: bool = False


_FMT = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h", (32, False): "I",
        (32, True): "i", (64, False): "Q", (64, True): "q"}


def encode_map_entry(index: int, sub: int, bits: int) -> int:
    """The u32 written to 0x16xx/0x1Axx sub n: `index << 16 | sub << 8 | bits`."""
    if not (0 <= index <= 0xFFFF and 0 <= sub <= 0xFF and 0 < bits <= 64):
        raise ValueError(f"PDO map entry 0x{index:04X}:{sub} with {bits} bits is out of range")
    return (index << 16) | (sub << 8) | bits


def decode_map_entry(value: int) -> tuple[int, int, int]:
    """`(index, sub, bits)` from a mapping u32."""
    return (value >> 16) & 0xFFFF, (value >> 8) & 0xFF, value & 0xFF


class PdoCodec:
    """Packs/unpacks one PDO from a mapping list [(index, sub, bits, signed)] with one precompiled Struct."""

    __slots__ = ("entries", "struct", "size", "pack", "unpack")

    def __init__(self, mapping: Sequence[tuple[int, int, int, bool] | tuple[int, int, int]]) -> None:
        entries = [MapEntry(*m) for m in mapping]
        fmt = "<"
        for e in entries:
            code = _FMT.get((e.bits, bool(e.signed)))
            if code is None:
                raise ValueError(f"PDO entry 0x{e.index:04X}:{e.sub}: {e.bits} bits is not 8/16/32/64")
            fmt += code
        self.entries: tuple[MapEntry, ...] = tuple(entries)
        self.struct = struct.Struct(fmt)
        self.size: int = self.struct.size
        if self.size > 8:
            raise ValueError(f"PDO mapping is {self.size * 8} bits, more than 64")
        self.pack = self.struct.pack
        self.unpack = self.struct.unpack

    def decode(self, data: bytes) -> dict[tuple[int, int], int]:
        """`{(index, sub): value}` of a received PDO; ValueError if its length is wrong."""
        if len(data) != self.size:
            raise ValueError(f"PDO is {len(data)} bytes, mapping needs {self.size}")
        return {(e.index, e.sub): v for e, v in zip(self.entries, self.unpack(data))}

    def __repr__(self) -> str:
        inner = ", ".join(f"0x{e.index:04X}:{e.sub}/{e.bits}{'s' if e.signed else 'u'}" for e in self.entries)
        return f"PdoCodec([{inner}])"


def pack_pdo(mapping: Sequence[tuple[int, int, int, bool]], values: Sequence[int]) -> bytes:
    """One-shot pack of `values` by `mapping` (use PdoCodec on the hot path)."""
    return PdoCodec(mapping).pack(*values)


def unpack_pdo(mapping: Sequence[tuple[int, int, int, bool]], data: bytes) -> tuple[int, ...]:
    """One-shot unpack of `data` by `mapping` (use PdoCodec on the hot path)."""
    codec = PdoCodec(mapping)
    if len(data) != codec.size:
        raise ValueError(f"PDO is {len(data)} bytes, mapping needs {codec.size}")
    return codec.unpack(data)


# --- object indices (CiA 301): the PDO parameter bases; other objects are named where they are used
# (drivers/pdo.py OBJ_*, drivers/reactions.py) or written as the standard's hex index with its name
OD_RPDO_COMM = 0x1400  # + n - 1
OD_RPDO_MAP = 0x1600
OD_TPDO_COMM = 0x1800
OD_TPDO_MAP = 0x1A00

STORE_SIGNATURE = 0x65766173  # "save" little-endian, written to 0x1010 sub n
RESTORE_SIGNATURE = 0x64616F6C  # "load", written to 0x1011 sub n

DEVICE_TYPE_SERVO_402 = 0x00020192  # CiA 402, servo drive

DIGITAL_INPUT_NEG_LIMIT = 0x01
DIGITAL_INPUT_POS_LIMIT = 0x02
DIGITAL_INPUT_HOME = 0x04


def rpdo_comm_index(n: int) -> int:
    """Comm parameter index of RPDO n (1..4): 0x1400 + n - 1."""
    return OD_RPDO_COMM + n - 1


def rpdo_map_index(n: int) -> int:
    """Mapping parameter index of RPDO n: 0x1600 + n - 1."""
    return OD_RPDO_MAP + n - 1


def tpdo_comm_index(n: int) -> int:
    """Comm parameter index of TPDO n: 0x1800 + n - 1."""
    return OD_TPDO_COMM + n - 1


def tpdo_map_index(n: int) -> int:
    """Mapping parameter index of TPDO n: 0x1A00 + n - 1."""
    return OD_TPDO_MAP + n - 1


def encode_consumer_heartbeat(node: int, ms: int) -> int:
    """0x1016 sub entry: `node << 16 | ms` (ms 0 disables the entry)."""
    if not (0 <= node <= MAX_NODE_ID and 0 <= ms <= 0xFFFF):
        raise ValueError(f"consumer heartbeat node {node} / {ms} ms out of range")
    return (node << 16) | ms


def decode_consumer_heartbeat(value: int) -> tuple[int, int]:
    """`(node, ms)` of a 0x1016 entry."""
    return (value >> 16) & 0xFF, value & 0xFFFF


# --- SDO abort codes (frames: drivers/sdo_codec.py) ------------------------------------------
SDO_ABORT_TOGGLE = 0x05030000
SDO_ABORT_TIMEOUT = 0x05040000
SDO_ABORT_COMMAND = 0x05040001
SDO_ABORT_BLOCK_SIZE = 0x05040002
SDO_ABORT_SEQUENCE = 0x05040003
SDO_ABORT_CRC = 0x05040004
SDO_ABORT_OUT_OF_MEMORY = 0x05040005
SDO_ABORT_UNSUPPORTED_ACCESS = 0x06010000
SDO_ABORT_WRITE_ONLY = 0x06010001
SDO_ABORT_READ_ONLY = 0x06010002
SDO_ABORT_NO_OBJECT = 0x06020000
SDO_ABORT_NOT_MAPPABLE = 0x06040041
SDO_ABORT_PDO_LENGTH = 0x06040042
SDO_ABORT_PARAM_INCOMPATIBLE = 0x06040043
SDO_ABORT_INTERNAL_INCOMPATIBLE = 0x06040047
SDO_ABORT_HARDWARE = 0x06060000
SDO_ABORT_LENGTH_MISMATCH = 0x06070010
SDO_ABORT_LENGTH_HIGH = 0x06070012
SDO_ABORT_LENGTH_LOW = 0x06070013
SDO_ABORT_NO_SUBINDEX = 0x06090011
SDO_ABORT_INVALID_VALUE = 0x06090030
SDO_ABORT_VALUE_HIGH = 0x06090031
SDO_ABORT_VALUE_LOW = 0x06090032
SDO_ABORT_MAX_LESS_MIN = 0x06090036
SDO_ABORT_RESOURCE = 0x060A0023
SDO_ABORT_GENERAL = 0x08000000
SDO_ABORT_DATA_TRANSFER = 0x08000020
SDO_ABORT_LOCAL_CONTROL = 0x08000021
SDO_ABORT_DEVICE_STATE = 0x08000022
SDO_ABORT_NO_OD = 0x08000023
SDO_ABORT_NO_DATA = 0x08000024

SDO_ABORT_TEXT: dict[int, str] = {
    SDO_ABORT_TOGGLE: "toggle bit not alternated",
    SDO_ABORT_TIMEOUT: "SDO protocol timed out",
    SDO_ABORT_COMMAND: "client/server command specifier not valid or unknown",
    SDO_ABORT_BLOCK_SIZE: "invalid block size",
    SDO_ABORT_SEQUENCE: "invalid sequence number",
    SDO_ABORT_CRC: "CRC error",
    SDO_ABORT_OUT_OF_MEMORY: "out of memory",
    SDO_ABORT_UNSUPPORTED_ACCESS: "unsupported access to an object",
    SDO_ABORT_WRITE_ONLY: "attempt to read a write only object",
    SDO_ABORT_READ_ONLY: "attempt to write a read only object",
    SDO_ABORT_NO_OBJECT: "object does not exist in the object dictionary",
    SDO_ABORT_NOT_MAPPABLE: "object cannot be mapped to the PDO",
    SDO_ABORT_PDO_LENGTH: "the number and length of the objects to be mapped would exceed PDO length",
    SDO_ABORT_PARAM_INCOMPATIBLE: "general parameter incompatibility reason",
    SDO_ABORT_INTERNAL_INCOMPATIBLE: "general internal incompatibility in the device",
    SDO_ABORT_HARDWARE: "access failed due to a hardware error",
    SDO_ABORT_LENGTH_MISMATCH: "data type does not match, length of service parameter does not match",
    SDO_ABORT_LENGTH_HIGH: "data type does not match, length of service parameter too high",
    SDO_ABORT_LENGTH_LOW: "data type does not match, length of service parameter too low",
    SDO_ABORT_NO_SUBINDEX: "sub-index does not exist",
    SDO_ABORT_INVALID_VALUE: "invalid value for parameter (download only)",
    SDO_ABORT_VALUE_HIGH: "value of parameter written too high (download only)",
    SDO_ABORT_VALUE_LOW: "value of parameter written too low (download only)",
    SDO_ABORT_MAX_LESS_MIN: "maximum value is less than minimum value",
    SDO_ABORT_RESOURCE: "resource not available: SDO connection",
    SDO_ABORT_GENERAL: "general error",
    SDO_ABORT_DATA_TRANSFER: "data cannot be transferred or stored to the application",
    SDO_ABORT_LOCAL_CONTROL: "data cannot be transferred or stored to the application because of local control",
    SDO_ABORT_DEVICE_STATE: "data cannot be transferred or stored to the application because of the present "
                            "device state",
    SDO_ABORT_NO_OD: "object dictionary dynamic generation fails or no object dictionary is present",
    SDO_ABORT_NO_DATA: "no data available",
}


def abort_text(code: int) -> str:
    """CiA 301 text of an SDO abort code, e.g. 0x06020000 -> 'object does not exist ...'."""
    return SDO_ABORT_TEXT.get(code, f"unknown abort code 0x{code:08X}")


# --- classification of received ids ---------------------------------------------------------
class Kind(enum.StrEnum):
    """What a COB-ID is in the predefined connection set (compares equal to its string value)."""

    NMT = "nmt"
    SYNC = "sync"
    EMCY = "emcy"
    TIME = "time"
    TPDO1 = "tpdo1"
    TPDO2 = "tpdo2"
    TPDO3 = "tpdo3"
    TPDO4 = "tpdo4"
    RPDO1 = "rpdo1"
    RPDO2 = "rpdo2"
    RPDO3 = "rpdo3"
    RPDO4 = "rpdo4"
    SDO_TX = "sdo_tx"  # server -> client (0x580 + n)
    SDO_RX = "sdo_rx"  # client -> server (0x600 + n)
    HEARTBEAT = "heartbeat"
    LSS = "lss"
    UNKNOWN = "unknown"


TPDO_KINDS = (Kind.TPDO1, Kind.TPDO2, Kind.TPDO3, Kind.TPDO4)
RPDO_KINDS = (Kind.RPDO1, Kind.RPDO2, Kind.RPDO3, Kind.RPDO4)


def _build_classify_table() -> tuple[tuple[Kind, int], ...]:
    table: list[tuple[Kind, int]] = [(Kind.UNKNOWN, 0)] * 0x800
    bases = [(EMCY_BASE, Kind.EMCY), (SDO_TX_BASE, Kind.SDO_TX), (SDO_RX_BASE, Kind.SDO_RX),
             (HEARTBEAT_BASE, Kind.HEARTBEAT)]
    bases += list(zip(TPDO_BASES, TPDO_KINDS)) + list(zip(RPDO_BASES, RPDO_KINDS))
    for base, kind in bases:
        for node in range(1, MAX_NODE_ID + 1):
            table[base + node] = (kind, node)
    table[NMT_COB_ID] = (Kind.NMT, 0)
    table[SYNC_COB_ID] = (Kind.SYNC, 0)
    table[TIME_COB_ID] = (Kind.TIME, 0)
    table[LSS_MASTER_COB_ID] = (Kind.LSS, 0)
    table[LSS_SLAVE_COB_ID] = (Kind.LSS, 0)
    return tuple(table)


_CLASSIFY = _build_classify_table()
_UNKNOWN = (Kind.UNKNOWN, 0)


def classify(cob_id: int) -> tuple[Kind, int]:
    """`(kind, node)` of an 11-bit COB-ID in the predefined connection set; (UNKNOWN, 0) otherwise."""
    if 0 <= cob_id < 0x800:
        return _CLASSIFY[cob_id]
    return _UNKNOWN


def node_range(part: str) -> tuple[int, int]:
    """'5' or '9-16' → (low, high) node ids, 1 ≤ low ≤ high ≤ 127; ValueError saying what it is not
    (for the caller to put after what it names)."""
    lo_s, sep, hi_s = part.strip().partition("-")
    try:
        lo = int(lo_s)
        hi = int(hi_s) if sep else lo
    except ValueError:
        raise ValueError("is not a node id or range like 1-16") from None
    if not 1 <= lo <= hi <= MAX_NODE_ID:
        raise ValueError(f"must lie within 1..{MAX_NODE_ID}, low to high")
    return lo, hi


def node_span(nodes: Iterable[int]) -> str:
    """Node ids in runs, for one-line messages: [1, 2, 3, 5] → '1-3,5' (sorted, each once; 'none' for none)."""
    out: list[str] = []
    for n in sorted(set(nodes)):
        if out and int(out[-1].split("-")[-1]) == n - 1:
            out[-1] = f"{out[-1].split('-')[0]}-{n}"
        else:
            out.append(str(n))
    return ",".join(out) or "none"
