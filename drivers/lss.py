"""LSS master (CiA 305 layer setting services): give drives that all answer at one node id, or at none
(0xFF, unconfigured), each its own node id, found and selected by their 128-bit LSS address: the
identity 0x1018:1-4 (vendor id, product code, revision number, serial number).

canopen's `LssMaster` (canopen.lss) is not used: it reads its answers from a canopen `Network`
notifier thread, and no such thread may read this project's bus (drivers/master.py: one thread owns
it), and it sleeps 10-200 ms after every frame and waits 0.5 s for each Fastscan bit no slave answers.
Like drivers/sdo.py, `LssMaster` never reads the bus: its owner feeds it the slaves' frames (COB-ID
0x7E4) through `on_frame` and lends it its `wait`. Names follow canopen.lss; the frame codecs are pure
functions, shared with the simulated drive's slave (drivers/sim/lss_slave.py).
"""
from __future__ import annotations

import struct
from collections import deque
from collections.abc import Callable, Sequence
from typing import NamedTuple

from drivers.errors import DriverError
from drivers.protocol import LSS_MASTER_COB_ID, LSS_SLAVE_COB_ID, MAX_NODE_ID

__all__ = ["BIT_TIMING_TABLE", "CONFIGURATION_STATE",
           "LSS_MASTER_COB_ID", "LSS_SLAVE_COB_ID", "NODE_ID_UNCONFIGURED", "WAITING_STATE",
           "LssAddress", "LssError", "LssMaster"]

# command specifiers (canopen.lss names)
CS_SWITCH_STATE_GLOBAL = 0x04
CS_CONFIGURE_NODE_ID = 0x11
CS_CONFIGURE_BIT_TIMING = 0x13
CS_ACTIVATE_BIT_TIMING = 0x15
CS_STORE_CONFIGURATION = 0x17
CS_SWITCH_STATE_SELECTIVE_VENDOR_ID = 0x40
CS_SWITCH_STATE_SELECTIVE_PRODUCT_CODE = 0x41
CS_SWITCH_STATE_SELECTIVE_REVISION_NUMBER = 0x42
CS_SWITCH_STATE_SELECTIVE_SERIAL_NUMBER = 0x43
CS_SWITCH_STATE_SELECTIVE_RESPONSE = 0x44
CS_IDENTIFY_SLAVE = 0x4F
CS_FAST_SCAN = 0x51
CS_INQUIRE_VENDOR_ID = 0x5A
CS_INQUIRE_PRODUCT_CODE = 0x5B
CS_INQUIRE_REVISION_NUMBER = 0x5C
CS_INQUIRE_SERIAL_NUMBER = 0x5D
CS_INQUIRE_NODE_ID = 0x5E

WAITING_STATE = 0x00
CONFIGURATION_STATE = 0x01
NODE_ID_UNCONFIGURED = 0xFF     # "no node id": the slave answers LSS only
FASTSCAN_CONFIRM = 0x80         # Fastscan bit_checked that resets every slave's scan to the vendor id
ERROR_NONE = 0
CONFIGURE_ERRORS = {CS_CONFIGURE_NODE_ID: {1: "node id out of range"},
                    CS_CONFIGURE_BIT_TIMING: {1: "bit timing not supported"},
                    CS_STORE_CONFIGURATION: {1: "storing not supported", 2: "storage media access error"}}
#: CiA 305 bit timing table 0, the standard one: bit/s → table index (5: reserved, 9: auto)
BIT_TIMING_TABLE = {1_000_000: 0, 800_000: 1, 500_000: 2, 250_000: 3, 125_000: 4, 50_000: 6, 20_000: 7,
                    10_000: 8}
SELECTIVE_CS = (CS_SWITCH_STATE_SELECTIVE_VENDOR_ID, CS_SWITCH_STATE_SELECTIVE_PRODUCT_CODE,
                CS_SWITCH_STATE_SELECTIVE_REVISION_NUMBER, CS_SWITCH_STATE_SELECTIVE_SERIAL_NUMBER)
INQUIRE_CS = (CS_INQUIRE_VENDOR_ID, CS_INQUIRE_PRODUCT_CODE, CS_INQUIRE_REVISION_NUMBER, CS_INQUIRE_SERIAL_NUMBER)

_U32 = struct.Struct("<BI3x")       # cs, one 32-bit part of the address
_BYTES = struct.Struct("<BBB5x")    # cs, two bytes (node id / error code, spec error)
_FAST_SCAN = struct.Struct("<BIBBB")  # cs, id_number, bit_checked, lss_sub, lss_next
_ACTIVATE = struct.Struct("<BH5x")      # cs, switch delay (ms)


class LssError(DriverError):
    """An LSS service got no answer, or an answer with an error code."""


class LssAddress(NamedTuple):
    """The 128-bit LSS address of a slave: its identity 0x1018:1-4. Tuples sort in Fastscan order."""

    vendor_id: int
    product_code: int
    revision_number: int
    serial_number: int

    def __str__(self) -> str:
        return (f"vendor 0x{self.vendor_id:08X} product 0x{self.product_code:08X} "
                f"revision 0x{self.revision_number:08X} serial {self.serial_number}")


# --- frame codecs (pure) --------------------------------------------------------------------------
def _check_u32(value: int, what: str) -> None:
    if not 0 <= value <= 0xFFFFFFFF:
        raise ValueError(f"LSS {what} {value} does not fit 32 bits")


def check_node_id(node_id: int) -> None:
    """ValueError unless `node_id` is one LSS can configure: 1..127, or 0xFF (unconfigured)."""
    if not (1 <= node_id <= MAX_NODE_ID or node_id == NODE_ID_UNCONFIGURED):
        raise ValueError(f"LSS node id {node_id} is outside 1..127 (and not 0xFF, unconfigured)")


def encode_u32(cs: int, value: int) -> bytes:
    """`[cs][u32][3 zero bytes]`: switch state selective, inquire responses."""
    _check_u32(value, f"0x{cs:02X} value")
    return _U32.pack(cs, value)


def decode_u32(data: bytes) -> tuple[int, int]:
    """`(cs, value)` of a frame carrying one 32-bit part of an address."""
    if len(data) < 5:
        raise ValueError(f"LSS frame needs 5 bytes, got {len(data)}")
    return _U32.unpack(bytes(data[:5]).ljust(8, b"\0"))


def encode_bytes(cs: int, first: int = 0, second: int = 0) -> bytes:
    """`[cs][b1][b2][5 zero bytes]`: switch state global, configure and store requests and responses."""
    return _BYTES.pack(cs, first, second)


def decode_bytes(data: bytes) -> tuple[int, int, int]:
    """`(cs, b1, b2)` of a short LSS frame (missing bytes read as 0)."""
    if not data:
        raise ValueError("LSS frame is empty")
    return _BYTES.unpack(bytes(data[:3]).ljust(8, b"\0"))


def encode_switch_state_global(mode: int) -> bytes:
    """Every slave to WAITING_STATE (0) or CONFIGURATION_STATE (1); not answered."""
    if mode not in (WAITING_STATE, CONFIGURATION_STATE):
        raise ValueError(f"LSS switch state global: mode {mode} is not 0 (waiting) or 1 (configuration)")
    return encode_bytes(CS_SWITCH_STATE_GLOBAL, mode)


def encode_switch_state_selective(address: LssAddress) -> tuple[bytes, bytes, bytes, bytes]:
    """The four frames (0x40-0x43) that put the one slave with `address` in configuration state."""
    a, b, c, d = (encode_u32(cs, v) for cs, v in zip(SELECTIVE_CS, address))
    return a, b, c, d


def encode_configure_node_id(node_id: int) -> bytes:
    """Configure node id (0x11): the pending node id of the slaves in configuration state."""
    check_node_id(node_id)
    return encode_bytes(CS_CONFIGURE_NODE_ID, node_id)


def encode_configure_bit_timing(bitrate: int) -> bytes:
    """Configure bit timing (0x13): table 0, the index of `bitrate`; ValueError if the table lacks it."""
    if bitrate not in BIT_TIMING_TABLE:
        raise ValueError(f"LSS bit timing: {bitrate} bit/s is not in the CiA 305 table "
                         f"({', '.join(str(b) for b in BIT_TIMING_TABLE)})")
    return encode_bytes(CS_CONFIGURE_BIT_TIMING, 0, BIT_TIMING_TABLE[bitrate])


def decode_configure_bit_timing(data: bytes) -> int | None:
    """The bit/s a configure bit timing request asks for (None: another table, or an index it lacks)."""
    _, table, index = decode_bytes(data)
    return next((b for b, i in BIT_TIMING_TABLE.items() if i == index), None) if table == 0 else None


def encode_activate_bit_timing(delay_ms: int) -> bytes:
    """Activate bit timing (0x15), not answered: every slave in configuration state waits `delay_ms`,
    switches to its pending bit timing and waits `delay_ms` again before it sends."""
    if not 1 <= delay_ms <= 0xFFFF:
        raise ValueError(f"LSS activate bit timing: switch delay {delay_ms} ms outside 1..65535")
    return _ACTIVATE.pack(CS_ACTIVATE_BIT_TIMING, delay_ms)


def decode_activate_bit_timing(data: bytes) -> int:
    """The switch delay (ms) of an activate bit timing request."""
    if len(data) < 3:
        raise ValueError(f"LSS activate bit timing needs 3 bytes, got {len(data)}")
    return int(_ACTIVATE.unpack(bytes(data[:8]).ljust(8, b"\0"))[1])


def encode_fast_scan(id_number: int, bit_checked: int, lss_sub: int, lss_next: int) -> bytes:
    """Fastscan (0x51): slaves whose address part `lss_sub` equals `id_number` in bits 31..bit_checked answer;
    bit_checked 0x80 resets the scan, bit_checked 0 moves the matching slaves on to part `lss_next`."""
    _check_u32(id_number, "Fastscan id number")
    if not (0 <= bit_checked <= 31 or bit_checked == FASTSCAN_CONFIRM):
        raise ValueError(f"LSS Fastscan bit_checked {bit_checked} is not 0..31 or 0x80")
    if not (0 <= lss_sub <= 3 and 0 <= lss_next <= 3):
        raise ValueError(f"LSS Fastscan lss_sub {lss_sub} / lss_next {lss_next} outside 0..3")
    return _FAST_SCAN.pack(CS_FAST_SCAN, id_number, bit_checked, lss_sub, lss_next)


def decode_fast_scan(data: bytes) -> tuple[int, int, int, int]:
    """`(id_number, bit_checked, lss_sub, lss_next)` of a Fastscan request."""
    if len(data) < 8 or data[0] != CS_FAST_SCAN:
        raise ValueError(f"not an 8-byte LSS Fastscan frame: {bytes(data).hex()}")
    _, id_number, bit_checked, lss_sub, lss_next = _FAST_SCAN.unpack(bytes(data[:8]))
    return id_number, bit_checked, lss_sub, lss_next


def fast_scan_matches(address: LssAddress, id_number: int, bit_checked: int, lss_sub: int) -> bool:
    """True when part `lss_sub` of `address` equals `id_number` in bits 31..bit_checked (the slave's test)."""
    mask = (0xFFFFFFFF << bit_checked) & 0xFFFFFFFF
    return (address[lss_sub] ^ id_number) & mask == 0


# --- the master ---------------------------------------------------------------------------------
class LssMaster:
    """CiA 305 master services on a bus someone else owns: `send(cob_id, data)` sends a frame,
    `wait(done, timeout_s)` pumps the bus until done() or the timeout, feeding `on_frame`. Slaves
    answer in `timeout_s`; a Fastscan question nobody answers costs `fast_scan_timeout_s`."""

    def __init__(self, send: Callable[[int, bytes], object], wait: Callable[[Callable[[], bool], float], bool], *,
                 timeout_s: float = 0.5, fast_scan_timeout_s: float = 0.025) -> None:
        self._send = send
        self._wait = wait
        self.timeout_s = timeout_s
        self.fast_scan_timeout_s = fast_scan_timeout_s
        self._rx: deque[bytes] = deque(maxlen=256)
        self.frames_sent = 0

    def on_frame(self, data: bytes | bytearray) -> None:
        """One slave frame (COB-ID 0x7E4), from the bus owner."""
        self._rx.append(bytes(data))

    def _request(self, data: bytes, answer_cs: int | None = None, timeout_s: float | None = None) -> bytes | None:
        """Send one request; with `answer_cs`, the first answer with that command specifier (None if none
        within the timeout). Earlier, unread answers are dropped first: they belong to older requests."""
        self._rx.clear()
        self.frames_sent += 1
        if self._send(LSS_MASTER_COB_ID, data) is False:
            raise LssError(f"LSS: sending 0x{data[0]:02X} on 0x{LSS_MASTER_COB_ID:03X} failed")
        if answer_cs is None:
            return None

        def answer() -> bytes | None:
            return next((r for r in self._rx if r and r[0] == answer_cs), None)
        self._wait(lambda: answer() is not None, self.timeout_s if timeout_s is None else timeout_s)
        return answer()

    def _confirmed(self, data: bytes, what: str) -> bytes:
        """`_request` that must be answered with the request's own command specifier."""
        got = self._request(data, data[0])
        if got is None:
            raise LssError(f"LSS {what}: no answer on 0x{LSS_SLAVE_COB_ID:03X} within {self.timeout_s * 1000:.0f} ms "
                           "(no slave in configuration state?)")
        return got

    # -- switching state ---------------------------------------------------------------------------
    def switch_state_global(self, mode: int) -> None:
        """Every slave to WAITING_STATE or CONFIGURATION_STATE (0x04, not answered). To waiting, an
        unconfigured slave that was given a node id starts with it (its boot-up follows)."""
        self._request(encode_switch_state_global(mode))

    def switch_state_selective(self, address: LssAddress) -> bool:
        """Only the slave with `address` to configuration state (0x40-0x43); True if it answered (0x44)."""
        *first, last = encode_switch_state_selective(address)
        for frame in first:
            self._request(frame)
        return self._request(last, CS_SWITCH_STATE_SELECTIVE_RESPONSE) is not None

    # -- configuring ----------------------------------------------------------------------------------
    def _configure(self, data: bytes, what: str) -> None:
        cs, error, spec = decode_bytes(self._confirmed(data, what))
        if error != ERROR_NONE:
            text = CONFIGURE_ERRORS.get(cs, {}).get(error, f"vendor error {spec}" if error == 0xFF else "error")
            raise LssError(f"LSS {what}: refused by the slave with error {error} ({text})")

    def configure_node_id(self, node_id: int) -> None:
        """Pending node id of the slave in configuration state (0x11); it takes effect at the next NMT
        reset communication (an unconfigured slave: when switched to waiting)."""
        self._configure(encode_configure_node_id(node_id), f"configure node id {node_id}")

    def configure_bit_timing(self, bitrate: int) -> None:
        """Pending bit timing of the slave in configuration state (0x13, table 0): it takes effect at
        `activate_bit_timing`, for every slave in configuration state at once."""
        self._configure(encode_configure_bit_timing(bitrate), f"configure bit timing {bitrate} bit/s")

    def activate_bit_timing(self, delay_ms: int) -> None:
        """Every slave in configuration state switches to its pending bit timing (0x15, not answered):
        silent for `delay_ms`, switched, silent for `delay_ms` again. The master's own link must switch
        within the first delay."""
        self._request(encode_activate_bit_timing(delay_ms))

    def store_configuration(self) -> None:
        """The slave in configuration state saves its pending node id (0x17): it keeps it across resets."""
        self._configure(encode_bytes(CS_STORE_CONFIGURATION), "store configuration")

    # -- inquiring ------------------------------------------------------------------------------------
    def inquire_lss_address(self, req_cs: int) -> int:
        """One part of the address (0x5A vendor id .. 0x5D serial) of the slave in configuration state."""
        if req_cs not in INQUIRE_CS:
            raise ValueError(f"LSS inquire: 0x{req_cs:02X} is not 0x5A..0x5D")
        return decode_u32(self._confirmed(encode_bytes(req_cs), f"inquire 0x{req_cs:02X}"))[1]

    def inquire_address(self) -> LssAddress:
        """The whole address of the slave in configuration state (0x5A-0x5D)."""
        a, b, c, d = (self.inquire_lss_address(cs) for cs in INQUIRE_CS)
        return LssAddress(a, b, c, d)

    def inquire_node_id(self) -> int:
        """The active node id of the slave in configuration state (0x5E); 0xFF: unconfigured."""
        return decode_bytes(self._confirmed(encode_bytes(CS_INQUIRE_NODE_ID), "inquire node id"))[1]

    # -- Fastscan -------------------------------------------------------------------------------------
    def _fast_scan(self, id_number: int, bit_checked: int, lss_sub: int, lss_next: int) -> bool:
        frame = encode_fast_scan(id_number, bit_checked, lss_sub, lss_next)
        return self._request(frame, CS_IDENTIFY_SLAVE, self.fast_scan_timeout_s) is not None

    def _scan_bits(self, lss_sub: int) -> int:
        """Part `lss_sub` of the lowest address still in the scan, bit by bit from bit 31: a 0 where
        some slave answers, else a 1."""
        value = 0
        for bit in range(31, -1, -1):
            if not self._fast_scan(value, bit, lss_sub, lss_sub):
                value |= 1 << bit
        return value

    def _scan_once(self, match: Sequence[int | None]) -> LssAddress | None:
        """One Fastscan after the reset; None when a part was not confirmed (a frame lost or late)."""
        parts: list[int] = []
        for sub in range(4):
            nxt = (sub + 1) % 4
            hint = match[sub]
            if hint is not None and self._fast_scan(hint, 0, sub, nxt):
                parts.append(hint)
                continue
            value = self._scan_bits(sub)
            if not self._fast_scan(value, 0, sub, nxt):
                return None
            parts.append(value)
        return LssAddress(*parts)

    def fast_scan(self, match: Sequence[int | None] = (None, None, None, None), attempts: int = 3
                  ) -> LssAddress | None:
        """Fastscan (0x51): the lowest address among the unconfigured slaves in waiting state, which is
        left in configuration state; None if no slave answers. `match` gives parts to try whole first
        (e.g. the expected vendor id and product code: one frame instead of 33); where no slave has
        that value the part is scanned bit by bit. LssError if no scan is consistent in `attempts`."""
        for _ in range(attempts):
            if not self._fast_scan(0, FASTSCAN_CONFIRM, 0, 0):
                return None
            found = self._scan_once(match)
            if found is not None:
                return found
        raise LssError(f"LSS Fastscan: no consistent answer in {attempts} attempts (answers lost or later than "
                       f"{self.fast_scan_timeout_s * 1000:.0f} ms)")

    def fast_scan_all(self, match: Sequence[int | None] = (None, None, None, None), limit: int = 127
                      ) -> list[LssAddress]:
        """Every unconfigured slave, in address order. Each one found stays in configuration state, so
        the next scan finds the next; `switch_state_global(WAITING_STATE)` afterwards releases them all."""
        found: list[LssAddress] = []
        while len(found) < limit:
            hint = list(match)
            if found and hint[2] is None:
                hint[2] = found[-1].revision_number     # drives of one batch: one revision
            address = self.fast_scan(hint)
            if address is None:
                break
            if address in found:
                raise LssError(f"LSS Fastscan: {address} answered again after it was selected (it does not "
                               "stay in configuration state)")
            found.append(address)
        return sorted(found)
