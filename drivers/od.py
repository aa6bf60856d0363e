"""The drives' object dictionaries, from their EDS or DCF (canopen's parser, `canopen.import_od`): data
types, access and PDO mappability of every object the master writes or maps, checked before anything
is written, and the DCF of a configured node (canopen's exporter, `canopen.export_od`).

Without an EDS of its own a node uses the simulated drive's (drivers/eds/cdpr_drive.eds). The CiA
301/402 types of the objects the master uses (`STANDARD`) are the fallback where an EDS does not say,
and what a refusal names as needed. An EDS type other than the standard one is used as long as it is
an integer type that holds the value (a vendor's UNSIGNED16 following-error window takes a value up
to 65535); the cycle's own objects need the types the cycle handles them in (drivers/pdo.py).
"""
from __future__ import annotations

import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import canopen
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable, datatypes as dt

from drivers.errors import EdsError
from drivers.pdo import (
    DUMMY_INDICES,
    Entries,
    NodePlan,
    ObjectWrite,
    config_plan,
    default_maps,
    layout_from_maps,
    pdo_name,
    sync_counter_objects,
)
from drivers.protocol import STORE_SIGNATURE, node_span
from drivers.reactions import OPTIONAL, reaction_problems
from drivers.settings import MasterSettings

REACTION_KEYS = frozenset((r.index, r.sub) for r in OPTIONAL)
DEFAULT_EDS = Path(__file__).resolve().parent / "eds" / "cdpr_drive.eds"

#: struct codes of the integer types the master writes and maps
FORMATS = {dt.BOOLEAN: "?", dt.INTEGER8: "b", dt.INTEGER16: "h", dt.INTEGER32: "i", dt.INTEGER64: "q",
           dt.UNSIGNED8: "B", dt.UNSIGNED16: "H", dt.UNSIGNED32: "I", dt.UNSIGNED64: "Q"}
TYPE_NAMES = {dt.BOOLEAN: "BOOLEAN", dt.INTEGER8: "INTEGER8", dt.INTEGER16: "INTEGER16", dt.INTEGER32: "INTEGER32",
              dt.INTEGER64: "INTEGER64", dt.UNSIGNED8: "UNSIGNED8", dt.UNSIGNED16: "UNSIGNED16",
              dt.UNSIGNED32: "UNSIGNED32", dt.UNSIGNED64: "UNSIGNED64", dt.REAL32: "REAL32", dt.REAL64: "REAL64",
              dt.VISIBLE_STRING: "VISIBLE_STRING", dt.OCTET_STRING: "OCTET_STRING", dt.DOMAIN: "DOMAIN",
              dt.INTEGER24: "INTEGER24", dt.UNSIGNED24: "UNSIGNED24"}
_TYPE_OF_FMT = {"b": dt.INTEGER8, "h": dt.INTEGER16, "i": dt.INTEGER32, "q": dt.INTEGER64, "B": dt.UNSIGNED8,
                "H": dt.UNSIGNED16, "I": dt.UNSIGNED32, "Q": dt.UNSIGNED64, "?": dt.BOOLEAN}
U8, U16, U32, I8, I16, I32 = dt.UNSIGNED8, dt.UNSIGNED16, dt.UNSIGNED32, dt.INTEGER8, dt.INTEGER16, dt.INTEGER32


def _standard() -> dict[tuple[int, int], tuple[int, str]]:
    """(index, sub) → (CiA 301/402 data type, name) of every object the master writes, maps or reads."""
    s: dict[tuple[int, int], tuple[int, str]] = {
        (0x1000, 0): (U32, "Device type"), (0x1005, 0): (U32, "COB-ID SYNC message"),
        (0x1006, 0): (U32, "Communication cycle period"), (0x1010, 1): (U32, "Save all parameters"),
        (0x1017, 0): (U16, "Producer heartbeat time"),
        (0x6040, 0): (U16, "Controlword"), (0x6041, 0): (U16, "Statusword"),
        (0x605A, 0): (I16, "Quick stop option code"), (0x6060, 0): (I8, "Modes of operation"),
        (0x6061, 0): (I8, "Modes of operation display"), (0x6064, 0): (I32, "Position actual value"),
        (0x6065, 0): (U32, "Following error window"), (0x6066, 0): (U16, "Following error time out"),
        (0x6077, 0): (I16, "Torque actual value"), (0x607A, 0): (I32, "Target position"),
        (0x607C, 0): (I32, "Home offset"), (0x607D, 1): (I32, "Min position limit"),
        (0x607D, 2): (I32, "Max position limit"), (0x6098, 0): (I8, "Homing method"),
        (0x6099, 1): (U32, "Speed during search for switch"), (0x6099, 2): (U32, "Speed during search for zero"),
        (0x60C2, 1): (U8, "Interpolation time period value"), (0x60C2, 2): (I8, "Interpolation time index"),
        (0x60F4, 0): (I32, "Following error actual value"),
    }
    for k in range(1, 5):
        s[(0x1016, k)] = (U32, f"Consumer heartbeat time {k}")
        s[(0x1018, k)] = (U32, ("Vendor-ID", "Product code", "Revision number", "Serial number")[k - 1])
    for k in range(4):
        for comm, mp, what in ((0x1400, 0x1600, "RPDO"), (0x1800, 0x1A00, "TPDO")):
            s[(comm + k, 1)] = (U32, f"{what}{k + 1} COB-ID")
            s[(comm + k, 2)] = (U8, f"{what}{k + 1} transmission type")
            s[(mp + k, 0)] = (U8, f"{what}{k + 1} number of mapped objects")
            for e in range(1, 9):
                s[(mp + k, e)] = (U32, f"{what}{k + 1} mapping entry {e}")
    return s


#: the CiA 301/402 type and name of each object the master uses
STANDARD = _standard()
#: the mapping objects the master's remap writes: read-only in the EDS = the node runs on its own maps
REMAPPED = (0x1600, 0x1A00, 0x1A01)
#: aborts with which a drive refuses a remap (its maps are fixed): read only, not mappable, too long
REMAP_REFUSALS = frozenset({0x06010002, 0x06040041, 0x06040042})


def _fits(value: int, data_type: int) -> bool:
    try:
        struct.pack("<" + FORMATS[data_type], value)
    except (struct.error, KeyError):
        return False
    return True


def _range(data_type: int) -> str:
    if data_type not in FORMATS or data_type == dt.BOOLEAN:
        return ""
    bits = 8 * struct.calcsize(FORMATS[data_type])
    if data_type in dt.SIGNED_TYPES:
        return f" ({-(1 << (bits - 1))}..{(1 << (bits - 1)) - 1})"
    return f" (0..{(1 << bits) - 1})"


class DriveOd:
    """One EDS/DCF as canopen parsed it (node id not applied: `$NODEID` defaults stay unresolved)."""

    def __init__(self, path: Path, od: ObjectDictionary) -> None:
        self.path = path
        self.od = od

    @property
    def file(self) -> str:
        """The file's name, as messages give it."""
        return self.path.name

    def has(self, index: int) -> bool:
        """True when the EDS has the object."""
        return index in self.od.indices

    def var(self, index: int, sub: int = 0) -> ODVariable | None:
        """The EDS entry of index:sub, or None (arrays are not padded out with made-up subs)."""
        obj = self.od.indices.get(index)
        if isinstance(obj, ODVariable):
            return obj if sub == 0 else None
        if isinstance(obj, (ODRecord, ODArray)):
            return obj.subindices.get(sub)
        return None

    def name(self, index: int, sub: int = 0) -> str:
        """The EDS's ParameterName (with its record's), else the standard one."""
        v = self.var(index, sub)
        if v is None:
            return STANDARD.get((index, sub), (0, ""))[1]
        parent = v.parent if isinstance(v.parent, (ODRecord, ODArray)) else None
        return f"{parent.name}: {v.name}" if parent is not None and sub else v.name

    def data_type(self, index: int, sub: int = 0) -> int | None:
        """The EDS's DataType of index:sub, None if it has no such entry."""
        v = self.var(index, sub)
        return None if v is None else v.data_type

    def fmt(self, index: int, sub: int = 0) -> str | None:
        """struct code of index:sub's integer type in the EDS (None: not there or not an integer)."""
        return FORMATS.get(self.data_type(index, sub) or 0)

    def signed(self, index: int, sub: int = 0) -> bool | None:
        """True/False for an integer type in the EDS, None if the EDS does not say."""
        t = self.data_type(index, sub)
        return None if t not in FORMATS else t in dt.SIGNED_TYPES

    def typed(self, w: ObjectWrite) -> ObjectWrite:
        """`w` in the EDS's integer type of its object (unchanged where the EDS has none)."""
        f = self.fmt(w.index, w.sub)
        return w if f is None or f == w.fmt else ObjectWrite(w.index, w.sub, f, w.value, w.verify, w.source)

    @property
    def maps_fixed(self) -> bool:
        """True when the EDS gives the mapping objects the master remaps as not writable."""
        for index in REMAPPED:
            v = self.var(index, 0)
            if v is None or not v.writable:
                return True
        return False

    def default_maps(self) -> dict[tuple[bool, int], Entries]:
        """(rx, n) → entries of the EDS's default PDO maps (those with a number of mapped objects > 0)."""
        out: dict[tuple[bool, int], Entries] = {}
        for rx, base in ((True, 0x1600), (False, 0x1A00)):
            for k in range(4):
                n0 = self.var(base + k, 0)
                count = n0.default if n0 is not None and isinstance(n0.default, int) else 0
                vals = [self.var(base + k, e) for e in range(1, count + 1)]
                words = [v.default for v in vals if v is not None and isinstance(v.default, int)]
                if count and len(words) == len(vals):
                    out[(rx, k + 1)] = tuple(((w >> 16) & 0xFFFF, (w >> 8) & 0xFF, w & 0xFF) for w in words)
        return out

    @property
    def identity(self) -> tuple[int | None, int | None]:
        """(vendor id, product code) the EDS is for ([DeviceInfo], else 0x1018 defaults)."""
        info = self.od.device_information
        out = []
        for attr, sub in (("vendor_number", 1), ("product_number", 2)):
            v = getattr(info, attr, None)
            if v is None:
                var = self.var(0x1018, sub)
                v = var.default if var is not None and isinstance(var.default, int) else None
            out.append(v)
        return out[0], out[1]


_CACHE: dict[tuple[str, int, int], DriveOd] = {}


def load_od(path: str | Path | None = None) -> DriveOd:
    """The EDS/DCF at `path` (None or '': the simulated drive's), parsed once per file version;
    EdsError (one line) if it cannot be read or parsed."""
    p = Path(path) if path else DEFAULT_EDS
    try:
        st = p.stat()
        key = (str(p.resolve()), st.st_mtime_ns, st.st_size)
    except OSError as exc:
        raise EdsError([f"{p}: {exc.strerror}"], "cannot load the EDS") from None
    hit = _CACHE.get(key)
    if hit is None:
        try:
            od = canopen.import_od(str(p))
        except Exception as exc:  # noqa: BLE001 - configparser, KeyError, ValueError: a broken file
            raise EdsError([f"{p}: not an EDS/DCF canopen can parse ({type(exc).__name__}: {exc})"],
                           "cannot load the EDS") from None
        hit = _CACHE[key] = DriveOd(p, od)
    return hit


# -- the checks ------------------------------------------------------------------------------------
def _obj(od: DriveOd, index: int, sub: int) -> str:
    name = od.name(index, sub)
    return f"0x{index:04X}:{sub} {name}".rstrip()


def _need(w: ObjectWrite, std: int | None) -> str:
    who = f"the YAML ({w.source})" if w.source else "the master"
    shown = f"0x{w.value:08X}" if w.fmt == "I" and not w.source else str(w.value)   # COB-IDs, map entries in hex
    return f"{who} needs {shown} as {TYPE_NAMES.get(std or 0, '?')}" if std else f"{who} needs {shown}"


def check_writes(od: DriveOd, node: int, writes: Iterable[ObjectWrite]) -> list[tuple[int, str]]:
    """(node, problem) for every object of `writes` the EDS lacks, types so that its values do not fit,
    or gives an access that refuses the write (rw, wo, rww, rwr are writable); one per object."""
    out: list[tuple[int, str]] = []
    seen: set[tuple[int, int]] = set()
    for w in writes:
        key = (w.index, w.sub)
        std = STANDARD.get(key, (_TYPE_OF_FMT.get(w.fmt), ""))[0]
        v = od.var(*key)
        if v is None:
            if key not in seen:
                what = "no such sub-index in" if od.has(w.index) else "not in"
                out.append((node, f"{_obj(od, *key)}: {what} the EDS {od.file}; {_need(w, std)}"))
                seen.add(key)
            continue
        if key in seen:
            continue
        if v.data_type not in FORMATS or not _fits(w.value, v.data_type):
            t = TYPE_NAMES.get(v.data_type or 0, f"type 0x{v.data_type or 0:04X}")
            out.append((node, f"{_obj(od, *key)}: the EDS {od.file} types it {t}{_range(v.data_type or 0)}; "
                              f"{_need(w, std)}"))
            seen.add(key)
        elif not v.writable:
            who = f"the YAML ({w.source})" if w.source else "the master"
            out.append((node, f"{_obj(od, *key)}: the EDS {od.file} gives access {v.access_type}; {who} writes it "
                              f"(needs rw, wo, rww or rwr)"))
            seen.add(key)
    return out


def check_maps(od: DriveOd, node: int, maps: Mapping[tuple[bool, int], Entries]) -> list[tuple[int, str]]:
    """(node, problem) for every mapped object the EDS lacks, does not allow in a PDO, types with
    another length than the map's, or (in an RPDO) does not let be written."""
    out: list[tuple[int, str]] = []
    for (rx, n), entries in sorted(maps.items()):
        for index, sub, bits in entries:
            if index in DUMMY_INDICES:
                continue
            where = f"{pdo_name(rx, n)} maps {_obj(od, index, sub)}"
            v = od.var(index, sub)
            if v is None:
                out.append((node, f"{where}: not in the EDS {od.file}; the cycle needs it mapped"))
            elif not v.pdo_mappable:
                out.append((node, f"{where}: the EDS {od.file} says it is not PDO-mappable (PDOMapping=0)"))
            elif v.data_type in FORMATS and len(v) != bits:
                out.append((node, f"{where} with {bits} bits: the EDS {od.file} types it "
                                  f"{TYPE_NAMES[v.data_type]} ({len(v)} bits)"))
            elif rx and not v.writable:
                out.append((node, f"{where}: the EDS {od.file} gives access {v.access_type}; an RPDO writes it"))
            elif not rx and not v.readable:
                out.append((node, f"{where}: the EDS {od.file} gives access {v.access_type}; a TPDO reads it"))
    return out


def group(problems: Iterable[tuple[int, str]]) -> list[str]:
    """One line per problem, the nodes that share it named together ('nodes 1-16: 0x6065:0 …')."""
    by: dict[str, list[int]] = {}
    for node, text in problems:
        by.setdefault(text, []).append(node)
    return [f"node{'s' if len(ns) > 1 else ''} {node_span(ns)}: {text}" for text, ns in by.items()]


def _read_only_reaction(od: DriveOd, w: ObjectWrite) -> bool:
    """An optional reaction (drivers/reactions.py) the EDS has read-only: not written, its value checked."""
    v = od.var(w.index, w.sub)
    return (w.index, w.sub) in REACTION_KEYS and v is not None and not v.writable


def decel_mappable(od: DriveOd) -> bool:
    """Whether the remap can put the quick-stop deceleration 0x6085 in RPDO2: the EDS lets RPDO2 be
    remapped (0x1401:1, 0x1601:0 and :1 writable) and 0x6085 (32 bits, writable) be mapped."""
    v = od.var(0x6085, 0)
    remap = ((0x1401, 1), (0x1601, 0), (0x1601, 1))
    writable = all((w := od.var(i, sub)) is not None and w.writable for i, sub in remap)
    return writable and v is not None and bool(v.pdo_mappable) and v.writable and len(v) == 32


def sync_countable(od: DriveOd, tpdo: int) -> bool:
    """Whether the EDS lets the SYNC counter spread TPDO `tpdo` (1..4) over its cycles: the counter's
    overflow value 0x1019 and the TPDO's SYNC start value 0x18xx:6, both writable UNSIGNED8."""
    return all((v := od.var(i, sub)) is not None and v.writable and len(v) == 8
               for i, sub in sync_counter_objects(tpdo))


def plan_node(s: MasterSettings, node: int, od: DriveOd, maps: Mapping[tuple[bool, int], Entries] | None = None,
              *, store: bool = False,
              sync: tuple[int, int] | None = None) -> tuple[NodePlan | None, list[tuple[int, str]]]:
    """The configuration of one node, checked against its EDS: (plan, []) or (None, problems).
    `maps` = the node's own PDO maps (read back from a drive that cannot be remapped): the plan then
    switches them on instead of remapping. `sync` = (0x1019, TPDO2's SYNC start value) where the bus
    runs the SYNC counter (drivers/pdo.py). Writes take the EDS's types."""
    fixed = maps is not None
    own = maps if maps is not None else default_maps(s.quick_stop_per_cycle and decel_mappable(od))
    layout, lp = layout_from_maps(node, own, fixed=fixed, signed=od.signed, name=od.name)
    problems = [(node, t) for t in lp]
    if layout is None:
        return None, problems
    if sync is not None and sync[1] and layout.aux is not None:
        layout = replace(layout, aux=replace(layout.aux, sync_start=sync[1]))
    problems += check_maps(od, node, layout.maps)
    plan = config_plan(s, node, layout, present=od.has, sync_overflow=None if sync is None else sync[0])
    writes = [od.typed(w) for w in plan if not _read_only_reaction(od, w)]
    extra = [ObjectWrite(0x1010, 1, "I", STORE_SIGNATURE)] if store else []
    problems += check_writes(od, node, writes + extra)
    problems += reaction_problems(od, node)
    return (None if problems else NodePlan(node, writes, layout, od.file)), problems


def check_identity(od: DriveOd, node: int, vendor: int, product: int) -> list[tuple[int, str]]:
    """(node, problem) when the drive's 0x1018 identity is not the one its EDS is for."""
    ev, ep = od.identity
    out = []
    if ev is not None and vendor != ev:
        out.append((node, f"0x1018:1 vendor 0x{vendor:08X}, but its EDS {od.file} is for vendor 0x{ev:08X}"))
    elif ep is not None and product != ep:
        out.append((node, f"0x1018:2 product 0x{product:08X}, but its EDS {od.file} is for product 0x{ep:08X}"))
    return out


def raise_problems(problems: Sequence[tuple[int, str]], head: str = "refused before any write") -> None:
    """EdsError with one line per problem (nodes sharing one named together), if there are any."""
    if problems:
        raise EdsError(group(problems), head)


# -- DCF out -----------------------------------------------------------------------------------------
def write_dcf(od: DriveOd, node: int, values: Mapping[tuple[int, int], int], dest: str | Path,
              bitrate: int | None = None) -> Path:
    """A DCF of `node`: its EDS with ParameterValue = the configured `values` {(index, sub): value},
    node id and bitrate in [DeviceComissioning]; written by canopen's exporter. Returns the path."""
    dcf = canopen.import_od(str(od.path), node)
    for (index, sub), value in values.items():
        obj = dcf.indices.get(index)
        v = obj if isinstance(obj, ODVariable) and sub == 0 else (
            obj.subindices.get(sub) if isinstance(obj, (ODRecord, ODArray)) else None)
        if v is None:
            continue
        v.value = int(value)
        v.value_raw = f"0x{value:X}" if value >= 0 else str(value)  # type: ignore[union-attr]  # canopen's own undeclared attribute: its exporter writes value_raw as it is
    dcf.node_id = node
    dcf.bitrate = bitrate
    out = Path(dest)
    canopen.export_od(dcf, str(out), doc_type="dcf")
    return out
