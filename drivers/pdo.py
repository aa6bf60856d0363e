"""The default PDO layout (docs/design.md, Protocol use), the PDO maps a node actually runs on, and
the per-node configuration plan (remap + drive parameters) the master writes.

RPDO1 = 0x6040 u16 + 0x607A i32; TPDO1 = 0x6041 u16 + 0x6064 i32 (type 1); TPDO2 = 0x60F4 i32 +
0x6077 i16 (type 10); RPDO2 = 0x6085 u32 (the quick-stop deceleration, written every SYNC where
the drive maps it: `drives.quick_stop_decel: per_cycle`); all other PDOs disabled. Remap: COB-ID
bit 31 set, map sub0 = 0, entries, sub0 = n, COB-ID bit 31 cleared. A drive whose maps cannot be
changed (read-only in its EDS, or the remap refused) runs on its own maps: `layout_from_maps` finds
the cycle's objects in them, and `NodeLayout` holds the precompiled codecs the cyclic exchange uses.
Also the bus-load estimate.

TPDO2 spread over its cycles: where every drive of a bus has the SYNC counter (0x1019) and TPDO2's SYNC
start value (0x18xx:6), the master sends SYNC with a counter 1..N (N = 0x1019, written on every drive of
that bus) and gives the k-th drive of the bus the start value 1 + k mod type (`sync_starts`): the drive
counts its type-n SYNCs from the SYNC whose counter equals that value (CiA 301), so one drive in n sends
TPDO2 on any one SYNC instead of all of them on the same one.
"""
from __future__ import annotations

import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from drivers.protocol import (
    COB_ID_INVALID as PDO_DISABLED,
    RPDO1_STRUCT,
    RPDO_BASES,
    SYNC_COB_ID,
    TPDO1_STRUCT,
    TPDO2_STRUCT,
    TPDO_BASES,
)
from drivers.settings import MasterSettings

#: (index, sub, bits) of the default mappings.
RPDO1_MAP = ((0x6040, 0, 16), (0x607A, 0, 32))
RPDO2_MAP = ((0x6085, 0, 32),)
TPDO1_MAP = ((0x6041, 0, 16), (0x6064, 0, 32))
TPDO2_MAP = ((0x60F4, 0, 32), (0x6077, 0, 16))
TPDO1_TYPE = 1
TPDO2_TYPE = 10
RPDO_TYPE = 1
OBJ_SYNC_OVERFLOW = 0x1019      # synchronous counter overflow value: 0 = SYNC without a counter, 2..240
SYNC_START_SUB = 6              # TPDO communication parameter: SYNC start value

#: Hot-path codecs of the default layout (precompiled).
RPDO1 = RPDO1_STRUCT   # controlword u16, target position i32
TPDO1 = TPDO1_STRUCT   # statusword u16, position actual i32
TPDO2 = TPDO2_STRUCT   # following error actual i32, torque actual i16

OBJ_CONTROLWORD, OBJ_STATUSWORD, OBJ_POSITION, OBJ_TARGET = 0x6040, 0x6041, 0x6064, 0x607A
OBJ_FOLLOWING_ERROR, OBJ_TORQUE = 0x60F4, 0x6077
OBJ_QUICK_STOP_DECEL = 0x6085
#: what the cycle needs of the maps, and the type it handles each object in (struct code)
CYCLE_RPDO = {OBJ_CONTROLWORD: "H", OBJ_TARGET: "i"}
CYCLE_TPDO = {OBJ_STATUSWORD: "H", OBJ_POSITION: "i"}
AUX_OBJECTS = (OBJ_FOLLOWING_ERROR, OBJ_TORQUE)
DUMMY_INDICES = range(0x0001, 0x0008)   # CiA 301 dummy entries (a map's padding)
#: objects CiA 402 types signed (used where no EDS says otherwise)
CIA_SIGNED = frozenset({OBJ_POSITION, OBJ_TARGET, OBJ_FOLLOWING_ERROR, OBJ_TORQUE, 0x6062, 0x606C, 0x6071,
                        0x60FF, 0x607C})
_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h", (32, False): "I", (32, True): "i",
          (64, False): "Q", (64, True): "q"}

Entries = tuple[tuple[int, int, int], ...]


@dataclass(frozen=True, slots=True)
class ObjectWrite:
    """One SDO download of the configuration: object, struct format and value; `verify` = read back;
    `source` = the YAML key the value comes from ('' when the master itself needs it)."""

    index: int
    sub: int
    fmt: str
    value: int
    verify: bool = True
    source: str = ""

    def data(self) -> bytes:
        """Little-endian bytes of the value."""
        return struct.pack("<" + self.fmt, self.value)

    def decode(self, raw: bytes) -> int:
        """Value of read-back bytes in this object's type (raises struct.error if the length is wrong)."""
        value: int = struct.unpack("<" + self.fmt, raw[: struct.calcsize(self.fmt)])[0]
        return value

    @property
    def name(self) -> str:
        """0xIIII:s"""
        return f"0x{self.index:04X}:{self.sub}"


def map_entry(index: int, sub: int, bits: int) -> int:
    """PDO mapping entry `index<<16 | sub<<8 | bits`."""
    return (index << 16) | (sub << 8) | bits


def pdo_name(rx: bool, n: int) -> str:
    """'RPDO1 (0x1600)' / 'TPDO2 (0x1A01)': a PDO named with its mapping object."""
    return f"{'R' if rx else 'T'}PDO{n} (0x{(0x1600 if rx else 0x1A00) + n - 1:04X})"


# -- the maps a node runs on ---------------------------------------------------------------------
@dataclass(frozen=True)
class PdoMap:
    """One PDO of a node: RPDO or TPDO number n (1..4), its COB-ID, transmission type and entries."""

    rx: bool
    n: int
    cob_id: int
    trans_type: int
    entries: Entries
    sync_start: int = 0        # TPDO: the SYNC counter value it starts counting on (0x18xx:6), 0 = none

    @property
    def label(self) -> str:
        """'TPDO1 (0x1A00)'."""
        return pdo_name(self.rx, self.n)


def _pad(bits: int) -> str:
    return f"{bits // 8}x"


@dataclass(frozen=True)
class NodeLayout:
    """The PDOs one node's cyclic exchange uses: the RPDO with controlword and target, the TPDO with
    statusword and position actual (sent on every SYNC), optionally one with following error and
    torque, and one RPDO with the quick-stop deceleration 0x6085 alone (`decel`, written every SYNC);
    `signed` = the mapped objects the EDS types signed. The codecs are built once here: a
    struct.Struct per PDO in the map's field order (other fields as pad bytes) and the field order."""

    node: int
    rpdo: PdoMap
    tpdo: PdoMap
    aux: PdoMap | None = None
    decel: PdoMap | None = None
    signed: frozenset[tuple[int, int]] = frozenset()
    fixed: bool = False
    rpdo_codec: tuple[struct.Struct, bool] = field(init=False, repr=False, compare=False)
    tpdo_codec: tuple[struct.Struct, int] = field(init=False, repr=False, compare=False)
    aux_codec: tuple[struct.Struct, int, int] | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        rfmt = "".join(CYCLE_RPDO.get(i, _pad(b)) for i, _, b in self.rpdo.entries)
        order = [i for i, _, _ in self.rpdo.entries if i in CYCLE_RPDO]
        object.__setattr__(self, "rpdo_codec", (struct.Struct("<" + rfmt), order[0] == OBJ_CONTROLWORD))
        tfmt = "".join(CYCLE_TPDO.get(i, _pad(b)) for i, _, b in self.tpdo.entries)
        order = [i for i, _, _ in self.tpdo.entries if i in CYCLE_TPDO]
        object.__setattr__(self, "tpdo_codec", (struct.Struct("<" + tfmt), order.index(OBJ_STATUSWORD)))
        aux = None
        if self.aux is not None:
            afmt = ""
            at: dict[int, int] = {}
            for i, s, b in self.aux.entries:
                if i in AUX_OBJECTS and i not in at:
                    at[i] = len(at)
                    afmt += _CODES[(b, (i, s) in self.signed)]
                else:
                    afmt += _pad(b)
            aux = (struct.Struct("<" + afmt), at.get(OBJ_FOLLOWING_ERROR, -1), at.get(OBJ_TORQUE, -1))
        object.__setattr__(self, "aux_codec", aux)

    @property
    def maps(self) -> dict[tuple[bool, int], Entries]:
        """(rx, n) → entries of the PDOs this layout uses."""
        out = {(self.rpdo.rx, self.rpdo.n): self.rpdo.entries, (False, self.tpdo.n): self.tpdo.entries}
        if self.aux is not None:
            out[(False, self.aux.n)] = self.aux.entries
        if self.decel is not None:
            out[(True, self.decel.n)] = self.decel.entries
        return out


def default_maps(decel: bool = False) -> dict[tuple[bool, int], Entries]:
    """The default maps by (rx, n); `decel` adds RPDO2 with the quick-stop deceleration."""
    maps: dict[tuple[bool, int], Entries] = {(True, 1): RPDO1_MAP, (False, 1): TPDO1_MAP, (False, 2): TPDO2_MAP}
    if decel:
        maps[(True, 2)] = RPDO2_MAP
    return maps


def layout_from_maps(node: int, maps: Mapping[tuple[bool, int], Entries], *, fixed: bool = False,
                     signed: Callable[[int, int], bool | None] | None = None,
                     name: Callable[[int, int], str] | None = None) -> tuple[NodeLayout | None, list[str]]:
    """The cycle's layout in a node's PDO maps {(rx, n): entries}: (layout, []) or (None, problems).
    Needed: controlword 0x6040 and target position 0x607A in one RPDO (nothing else in it but dummy
    entries), statusword 0x6041 and position actual 0x6064 in one TPDO (it is sent on every SYNC);
    following error 0x60F4 / torque 0x6077 are taken from another TPDO that maps them, if any, and the
    quick-stop deceleration from another RPDO that maps 0x6085 (32 bits) alone, if any."""
    nm = name or (lambda i, s: "")
    sign = signed or (lambda i, s: None)

    def obj(i: int, s: int = 0) -> str:
        return f"0x{i:04X}:{s} {nm(i, s)}".rstrip()

    def mapped(rx: bool) -> str:
        have = [f"{pdo_name(rx, n)} maps " + (", ".join(f"0x{i:04X}:{s}" for i, s, _ in e) or "nothing")
                for (r, n), e in sorted(maps.items()) if r == rx]
        return "; ".join(have) or f"no {'R' if rx else 'T'}PDO mapped"

    problems: list[str] = []
    found: dict[bool, tuple[int, Entries] | None] = {}
    for rx, need in ((True, CYCLE_RPDO), (False, CYCLE_TPDO)):
        pdos = sorted((n, e) for (r, n), e in maps.items() if r == rx)
        hit = next(((n, e) for n, e in pdos if set(need) <= {i for i, _, _ in e}), None)
        found[rx] = hit
        if hit is None:
            everywhere = {i for _, e in pdos for i, _, _ in e}
            lacking = [i for i in need if i not in everywhere] or list(need)
            what = "controlword 0x6040 and target position 0x607A in one RPDO" if rx else \
                "statusword 0x6041 and position actual 0x6064 in one TPDO synchronous to SYNC"
            problems.append(f"the PDO maps lack {', '.join(obj(i) for i in lacking)}: the cycle needs {what} "
                            f"({mapped(rx)})")
    if problems:
        return None, problems
    (rn, rent), (tn, tent) = found[True], found[False]  # type: ignore[misc]  # neither None: that is a problem above
    for i, s, _bits in rent:
        if i not in CYCLE_RPDO and i not in DUMMY_INDICES:
            problems.append(f"{pdo_name(True, rn)} also maps {obj(i, s)}: the master fills only controlword, "
                            f"target position and dummy entries")
    for rx, n, ent, need in ((True, rn, rent, CYCLE_RPDO), (False, tn, tent, CYCLE_TPDO)):
        for i, s, b in ent:
            if b % 8 or not 0 < b <= 64:
                problems.append(f"{pdo_name(rx, n)} maps {obj(i, s)} with {b} bits: not whole bytes")
            elif i in need:
                want = 16 if need[i] == "H" else 32
                sg = sign(i, s)
                if b != want or (sg is not None and sg != (need[i] == "i")):
                    problems.append(f"{pdo_name(rx, n)} maps {obj(i, s)} with {b} bits"
                                    f"{'' if sg is None else (' signed' if sg else ' unsigned')}: the cycle needs "
                                    f"{'UNSIGNED16' if need[i] == 'H' else 'INTEGER32'}")
        if sum(b for _, _, b in ent) > 64:
            problems.append(f"{pdo_name(rx, n)} maps {sum(b for _, _, b in ent)} bits, more than 64")
    aux = next(((n, e) for (r, n), e in sorted(maps.items())
                if not r and n != tn and any(i in AUX_OBJECTS for i, _, _ in e)), None)
    if aux is not None and any(b % 8 or (i in AUX_OBJECTS and (b, True) not in _CODES) for i, _, b in aux[1]):
        aux = None   # a following-error TPDO the master cannot decode: not used (reported as 0)
    if problems:
        return None, problems
    dec = next((n for (r, n), e in sorted(maps.items()) if r and n != rn and tuple(e) == RPDO2_MAP), None)
    sgn = frozenset((i, s) for e in maps.values() for i, s, _ in e
                    if (sign(i, s) if sign(i, s) is not None else i in CIA_SIGNED))
    lay = NodeLayout(node, PdoMap(True, rn, RPDO_BASES[rn - 1] + node, RPDO_TYPE, rent),
                     PdoMap(False, tn, TPDO_BASES[tn - 1] + node, TPDO1_TYPE, tent),
                     None if aux is None else PdoMap(False, aux[0], TPDO_BASES[aux[0] - 1] + node, TPDO2_TYPE, aux[1]),
                     None if dec is None else PdoMap(True, dec, RPDO_BASES[dec - 1] + node, RPDO_TYPE, RPDO2_MAP),
                     signed=sgn, fixed=fixed)
    return lay, []


def default_layout(node: int, decel: bool = False) -> NodeLayout:
    """The default layout of `node` (what the remap writes)."""
    lay, problems = layout_from_maps(node, default_maps(decel))
    assert lay is not None, problems
    return lay


# -- the configuration plan -----------------------------------------------------------------------
def _comm(comm: int, p: PdoMap) -> list[ObjectWrite]:
    """Transmission type and, where the PDO has one, its SYNC start value (written while it is invalid)."""
    w = [ObjectWrite(comm, 2, "B", p.trans_type)]
    if p.sync_start:
        w.append(ObjectWrite(comm, SYNC_START_SUB, "B", p.sync_start, source="TPDO2 spread over its cycles"))
    return w


def _remap(comm: int, mapping: int, p: PdoMap) -> list[ObjectWrite]:
    w = [ObjectWrite(comm, 1, "I", PDO_DISABLED | p.cob_id, verify=False),
         ObjectWrite(mapping, 0, "B", 0, verify=False)]
    w += [ObjectWrite(mapping, i + 1, "I", map_entry(*e)) for i, e in enumerate(p.entries)]
    w += [ObjectWrite(mapping, 0, "B", len(p.entries)), *_comm(comm, p), ObjectWrite(comm, 1, "I", p.cob_id)]
    return w


def _enable(comm: int, p: PdoMap) -> list[ObjectWrite]:
    """A fixed-map PDO switched on: COB-ID invalid, transmission type, COB-ID valid (no map writes)."""
    return [ObjectWrite(comm, 1, "I", PDO_DISABLED | p.cob_id, verify=False), *_comm(comm, p),
            ObjectWrite(comm, 1, "I", p.cob_id)]


def pdo_plan(node: int, layout: NodeLayout | None = None,
             present: Callable[[int], bool] | None = None) -> list[ObjectWrite]:
    """The PDO writes for one node: the default remap (RPDO1, TPDO1, TPDO2 mapped; the rest disabled),
    or for a `layout.fixed` node its own maps switched on (no map writes) and the rest disabled.
    `present(index)` leaves out PDOs whose communication object the drive does not have."""
    has = present or (lambda index: True)
    lay = layout or default_layout(node)
    w: list[ObjectWrite] = []
    for rx, bases, comm0, map0 in ((True, RPDO_BASES, 0x1400, 0x1600), (False, TPDO_BASES, 0x1800, 0x1A00)):
        used = {p.n: p for p in ((lay.rpdo, lay.decel) if rx else (lay.tpdo, lay.aux)) if p is not None}
        for k in range(1, 5):
            comm, cob = comm0 + k - 1, bases[k - 1] + node
            p = used.get(k)
            if p is None:
                if has(comm):
                    w.append(ObjectWrite(comm, 1, "I", PDO_DISABLED | cob))
            elif lay.fixed:
                w += _enable(comm, p)
            else:
                w += _remap(comm, map0 + k - 1, p)
    return w


def sync_counter_objects(tpdo: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """(index, sub) of what the SYNC counter needs on a drive to spread TPDO `tpdo` (1..4): the
    overflow value 0x1019 and that TPDO's SYNC start value 0x18xx:6."""
    return (OBJ_SYNC_OVERFLOW, 0), (0x1800 + tpdo - 1, SYNC_START_SUB)


def sync_counter_writes(overflow: int) -> list[ObjectWrite]:
    """The SYNC counter's overflow value 0x1019 (0: none): written while 0x1006 is 0, as CiA 301 asks
    (the parameter writes set the period again)."""
    return [ObjectWrite(0x1006, 0, "I", 0, verify=False),
            ObjectWrite(OBJ_SYNC_OVERFLOW, 0, "B", overflow, source="TPDO2 spread over its cycles")]


def phases(nodes: Sequence[int], every: int) -> dict[int, int]:
    """A frame each of `nodes` (one bus's) sent on one SYNC in `every`: the k-th in id order on the
    SYNCs where the cycle count mod every is k mod every."""
    return {x: k % every for k, x in enumerate(sorted(nodes))}


def sync_starts(nodes: Sequence[int], trans_type: int) -> dict[int, int]:
    """SYNC start values (0x18xx:6) that spread one TPDO of type `trans_type` over its cycles: the k-th
    node of the bus (in id order) starts on SYNC counter 1 + k mod type."""
    return {x: 1 + k for x, k in phases(nodes, trans_type).items()}


def parameter_plan(s: MasterSettings, node: int) -> list[ObjectWrite]:
    """Communication and drive parameters for one node: heartbeats, SYNC, limits, following error, homing."""
    lo, hi = s.soft_limits[node]
    ip_value, ip_exp = s.interpolation_period()
    return [
        ObjectWrite(0x1017, 0, "H", s.heartbeat_ms, source="drives.heartbeat_ms"),
        ObjectWrite(0x1016, 1, "I", (s.master_node_id << 16) | s.master_consumer_ms,
                    source="drives.master_consumer_ms"),
        ObjectWrite(0x1005, 0, "I", SYNC_COB_ID),
        ObjectWrite(0x1006, 0, "I", int(round(s.sync_period_s * 1e6)), source="bus.sync_period_ms"),
        ObjectWrite(0x60C2, 1, "B", ip_value, source="bus.sync_period_ms"),
        ObjectWrite(0x60C2, 2, "b", ip_exp, source="bus.sync_period_ms"),
        ObjectWrite(0x607D, 1, "i", lo, source="carriages travel_mm"),
        ObjectWrite(0x607D, 2, "i", hi, source="carriages travel_mm"),
        ObjectWrite(0x6065, 0, "I", s.following_error_window, source="drives.following_error_window_counts"),
        ObjectWrite(0x6066, 0, "H", s.following_error_timeout_ms, source="drives.following_error_timeout_ms"),
        ObjectWrite(0x605A, 0, "h", s.quick_stop_option, source="drives.quick_stop_option"),
        *([ObjectWrite(0x6085, 0, "I", s.quick_stop_decel[node], source="carriages max_accel_mm_s2 (one stop time)")]
          if node in s.quick_stop_decel else []),
        ObjectWrite(0x6098, 0, "b", s.homing_method, source="drives.homing.method"),
        ObjectWrite(0x607C, 0, "i", s.home_offsets.get(node, 0), source="carriages.home_pose"),
        ObjectWrite(0x6099, 1, "I", s.homing_speeds[0], source="drives.homing.speeds_counts_s"),
        ObjectWrite(0x6099, 2, "I", s.homing_speeds[1], source="drives.homing.speeds_counts_s"),
    ]


def config_plan(s: MasterSettings, node: int, layout: NodeLayout | None = None,
                present: Callable[[int], bool] | None = None, sync_overflow: int | None = None) -> list[ObjectWrite]:
    """All configuration writes for one node, in the order they must be sent (types as CiA 301/402
    give them; `drivers.od.plan_node` retypes them from the node's EDS), with the reactions of
    drivers/reactions.py the EDS has; with `sync_overflow`, the SYNC counter's 0x1019 first."""
    from drivers.reactions import reaction_writes

    head = [] if sync_overflow is None else sync_counter_writes(sync_overflow)
    return head + pdo_plan(node, layout, present) + parameter_plan(s, node) + reaction_writes(present)


@dataclass
class NodePlan:
    """What `configure` writes on one node and the PDO layout the cycle then runs on."""

    node: int
    writes: list[ObjectWrite]
    layout: NodeLayout
    eds: str = ""          # the EDS file the plan was checked against (a name for messages)

    @property
    def fixed(self) -> bool:
        """True when the node runs on its own (unchangeable) PDO maps."""
        return self.layout.fixed

    def wanted(self) -> list[ObjectWrite]:
        """The final value of every object written (the last write wins: a remap's intermediate
        'COB-ID invalid' and 'sub0 = 0' steps are not the configured state)."""
        last: dict[tuple[int, int], ObjectWrite] = {}
        for w in self.writes:
            last.pop((w.index, w.sub), None)
            last[(w.index, w.sub)] = w
        return list(last.values())


def frame_bits(data_bytes: int, worst_case: bool = False) -> int:
    """Bits on the wire of one standard-id CAN frame (with stuffing in the worst case)."""
    base = 47 + 8 * data_bytes
    if not worst_case:
        return base
    return base + (34 + 8 * data_bytes - 1) // 4
