"""The simulated drive's object dictionary as one table: the EDS is generated from it and the
slave's SDO server dispatches on it (no canopen OD lookups at run time)."""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Any

from drivers import protocol as p

# CiA 301 data type codes
BOOLEAN, INTEGER8, INTEGER16, INTEGER32 = 0x01, 0x02, 0x03, 0x04
UNSIGNED8, UNSIGNED16, UNSIGNED32 = 0x05, 0x06, 0x07
VISIBLE_STRING, OCTET_STRING, DOMAIN = 0x09, 0x0A, 0x0F

STRUCTS: dict[int, struct.Struct] = {
    BOOLEAN: struct.Struct("<B"), INTEGER8: struct.Struct("<b"), INTEGER16: struct.Struct("<h"),
    INTEGER32: struct.Struct("<i"), UNSIGNED8: struct.Struct("<B"), UNSIGNED16: struct.Struct("<H"),
    UNSIGNED32: struct.Struct("<I"),
}
SIGNED = frozenset({INTEGER8, INTEGER16, INTEGER32})
TYPE_NAMES = {BOOLEAN: "BOOLEAN", INTEGER8: "INTEGER8", INTEGER16: "INTEGER16", INTEGER32: "INTEGER32",
              UNSIGNED8: "UNSIGNED8", UNSIGNED16: "UNSIGNED16", UNSIGNED32: "UNSIGNED32",
              VISIBLE_STRING: "VISIBLE_STRING", OCTET_STRING: "OCTET_STRING", DOMAIN: "DOMAIN"}


@dataclass(frozen=True)
class Entry:
    """One sub-object: name, data type, access (ro/rw/wo/const), default, PDO mappability and,
    for objects the drive's logic uses every cycle, the SimDrive attribute that holds the value."""

    index: int
    sub: int
    name: str
    dtype: int
    access: str = "rw"
    default: int | str = 0
    mappable: bool = False
    attr: str | None = None
    node_relative: bool = False  # default is `default + node id` ($NODEID+... in the EDS)
    low: int | None = None
    high: int | None = None

    @property
    def bits(self) -> int:
        """Length in bits (0 for strings/domains)."""
        s = STRUCTS.get(self.dtype)
        return s.size * 8 if s else 0


@dataclass(frozen=True)
class Obj:
    """One object: a VAR (one entry, sub 0) or an ARRAY/RECORD (sub 0 = highest sub-index)."""

    index: int
    name: str
    kind: str  # "VAR", "ARRAY", "RECORD"
    entries: tuple[Entry, ...] = field(default_factory=tuple)


def _var(index: int, name: str, dtype: int, access: str = "rw", default: int | str = 0, *,
         mappable: bool = False, attr: str | None = None, node_relative: bool = False,
         low: int | None = None, high: int | None = None) -> Obj:
    return Obj(index, name, "VAR", (Entry(index, 0, name, dtype, access, default, mappable, attr,
                                          node_relative, low, high),))


def _rec(index: int, name: str, kind: str, subs: list[tuple[Any, ...]], sub0_access: str = "ro") -> Obj:
    """subs: (sub, name, dtype, access, default[, attr[, mappable[, node_relative]]])."""
    entries = [Entry(index, 0, "Highest sub-index supported", UNSIGNED8, sub0_access, max(s[0] for s in subs))]
    for s in subs:
        sub, name, dtype, access, default = s[:5]
        attr = s[5] if len(s) > 5 else None
        mappable = s[6] if len(s) > 6 else False
        rel = s[7] if len(s) > 7 else False
        entries.append(Entry(index, sub, name, dtype, access, default, mappable, attr, rel))
    return Obj(index, name, kind, tuple(entries))


def _pdo_comm(kind: str, n: int, cob: int, valid: bool, ttype: int) -> Obj:
    """The communication parameter record of RPDO n or TPDO n (`kind`); a TPDO's has the SYNC start
    value (sub-index 6) as well."""
    base = cob if valid else cob | p.COB_ID_INVALID
    index = p.rpdo_comm_index(n) if kind == "RPDO" else p.tpdo_comm_index(n)
    subs: list[tuple[Any, ...]] = [
        (1, f"COB-ID used by {kind}", UNSIGNED32, "rw", base, None, False, True),
        (2, "Transmission type", UNSIGNED8, "rw", ttype),
        (3, "Inhibit time", UNSIGNED16, "rw", 0),
        (5, "Event timer", UNSIGNED16, "rw", 0),
    ]
    if kind == "TPDO":
        subs.append((6, "SYNC start value", UNSIGNED8, "rw", 0))
    return _rec(index, f"{kind}{n} communication parameter", "RECORD", subs)


def _pdo_map(index: int, name: str, entries: list[int]) -> Obj:
    subs = [(i, f"Mapping entry {i}", UNSIGNED32, "rw", entries[i - 1] if i <= len(entries) else 0)
            for i in range(1, 9)]
    obj = _rec(index, name, "RECORD", subs, sub0_access="rw")
    sub0 = Entry(index, 0, "Number of mapped objects", UNSIGNED8, "rw", len(entries), low=0, high=8)
    return Obj(obj.index, obj.name, obj.kind, (sub0,) + obj.entries[1:])


SAVE = p.STORE_SIGNATURE
#: the factor group's default (0x608F increments per revolution, 0x6092 feed): one count is one increment;
#: a rig sets each drive's from its carriage's counts_per_rev (`scaling_defaults`)
SIM_COUNTS_PER_REV = 131072


def scaling_defaults(counts_per_rev: int, polarity: int = 0) -> dict[tuple[int, int], int]:
    """OD values that make a simulated drive's polarity and factor group what a YAML carriage expects
    (drivers/scaling.py): 0x607E, 0x608F = counts_per_rev/1, 0x6091 = 1/1, 0x6092 = counts_per_rev/1."""
    return {(0x607E, 0): polarity, (0x608F, 1): counts_per_rev, (0x608F, 2): 1, (0x6091, 1): 1, (0x6091, 2): 1,
            (0x6092, 1): counts_per_rev, (0x6092, 2): 1}
I8, I16, I32, U8, U16, U32, VS = INTEGER8, INTEGER16, INTEGER32, UNSIGNED8, UNSIGNED16, UNSIGNED32, VISIBLE_STRING

OBJECTS: tuple[Obj, ...] = (
    _var(0x1000, "Device type", U32, "ro", p.DEVICE_TYPE_SERVO_402),
    _var(0x1001, "Error register", U8, "ro", 0, mappable=True, attr="error_register"),
    _rec(0x1003, "Pre-defined error field", "ARRAY",
         [(i, f"Standard error field {i}", U32, "ro", 0) for i in range(1, 9)], sub0_access="rw"),
    _var(0x1005, "COB-ID SYNC message", U32, "rw", p.SYNC_COB_ID),
    _var(0x1006, "Communication cycle period", U32, "rw", 0, attr="cycle_period_us"),
    _var(0x1008, "Manufacturer device name", VS, "const", "cdpr-sim servo"),
    _var(0x1009, "Manufacturer hardware version", VS, "const", "sim-1"),
    _var(0x100A, "Manufacturer software version", VS, "const", "cdpr-bridge sim 0.1"),
    _rec(0x1010, "Store parameters", "ARRAY", [(1, "Save all parameters", U32, "rw", 1)]),
    _rec(0x1011, "Restore default parameters", "ARRAY", [(1, "Restore all default parameters", U32, "rw", 1)]),
    _var(0x1014, "COB-ID EMCY", U32, "rw", p.EMCY_BASE, node_relative=True),
    _rec(0x1016, "Consumer heartbeat time", "ARRAY",
         [(i, f"Consumer heartbeat time {i}", U32, "rw", 0) for i in range(1, 5)]),
    _var(0x1017, "Producer heartbeat time", U16, "rw", 0, attr="heartbeat_ms"),
    _var(0x1019, "Synchronous counter overflow value", U8, "rw", 0, attr="sync_overflow", low=0, high=240),
    _rec(0x1018, "Identity object", "RECORD", [
        (1, "Vendor-ID", U32, "ro", 0x00000CDA),
        (2, "Product code", U32, "ro", 0x00402016),
        (3, "Revision number", U32, "ro", 0x00010000),
        (4, "Serial number", U32, "ro", 0),
    ]),
    _rec(0x1029, "Error behaviour", "ARRAY", [(1, "Communication error", U8, "rw", 1, "error_behaviour")]),
    _rec(0x1200, "SDO server parameter", "RECORD", [
        (1, "COB-ID client to server", U32, "ro", p.SDO_RX_BASE, None, False, True),
        (2, "COB-ID server to client", U32, "ro", p.SDO_TX_BASE, None, False, True),
    ]),
    _pdo_comm("RPDO", 1, p.RPDO_BASES[0], True, 1),
    _pdo_comm("RPDO", 2, p.RPDO_BASES[1], False, 1),
    _pdo_comm("RPDO", 3, p.RPDO_BASES[2], False, 1),
    _pdo_comm("RPDO", 4, p.RPDO_BASES[3], False, 1),
    _pdo_map(0x1600, "RPDO1 mapping parameter", [0x60400010, 0x607A0020]),
    _pdo_map(0x1601, "RPDO2 mapping parameter", []),
    _pdo_map(0x1602, "RPDO3 mapping parameter", []),
    _pdo_map(0x1603, "RPDO4 mapping parameter", []),
    _pdo_comm("TPDO", 1, p.TPDO_BASES[0], True, 1),
    _pdo_comm("TPDO", 2, p.TPDO_BASES[1], True, 10),
    _pdo_comm("TPDO", 3, p.TPDO_BASES[2], False, 255),
    _pdo_comm("TPDO", 4, p.TPDO_BASES[3], False, 255),
    _pdo_map(0x1A00, "TPDO1 mapping parameter", [0x60410010, 0x60640020]),
    _pdo_map(0x1A01, "TPDO2 mapping parameter", [0x60F40020, 0x60770010]),
    _pdo_map(0x1A02, "TPDO3 mapping parameter", []),
    _pdo_map(0x1A03, "TPDO4 mapping parameter", []),
    _var(0x2000, "SYNC loss periods", U8, "rw", 3, attr="sync_loss_periods"),
    _var(0x2F00, "Simulator fault injection", VS, "rw", ""),
    _var(0x6007, "Abort connection option code", I16, "rw", 1, attr="abort_connection_option", low=0, high=3),
    _var(0x603F, "Error code", U16, "ro", 0, mappable=True, attr="error_code"),
    _var(0x6040, "Controlword", U16, "rw", 0, mappable=True, attr="controlword"),
    _var(0x6041, "Statusword", U16, "ro", 0, mappable=True, attr="statusword"),
    _var(0x605A, "Quick stop option code", I16, "rw", 2, attr="quick_stop_option", low=0, high=8),
    _var(0x605B, "Shutdown option code", I16, "rw", 0, attr="shutdown_option", low=-1, high=1),
    _var(0x605C, "Disable operation option code", I16, "rw", 1, attr="disable_operation_option", low=-1, high=1),
    _var(0x605E, "Fault reaction option code", I16, "rw", 2, attr="fault_reaction_option", low=0, high=4),
    _var(0x6060, "Modes of operation", I8, "rw", 0, mappable=True, attr="mode"),
    _var(0x6061, "Modes of operation display", I8, "ro", 0, mappable=True, attr="mode_display"),
    _var(0x6062, "Position demand value", I32, "ro", 0, mappable=True, attr="position_demand"),
    _var(0x6064, "Position actual value", I32, "ro", 0, mappable=True, attr="position_actual"),
    _var(0x6065, "Following error window", U32, "rw", 131072, attr="following_error_window"),
    _var(0x6066, "Following error time out", U16, "rw", 10, attr="following_error_timeout_ms"),
    _var(0x6067, "Position window", U32, "rw", 100, attr="position_window"),
    _var(0x6068, "Position window time", U16, "rw", 0),
    _var(0x606C, "Velocity actual value", I32, "ro", 0, mappable=True, attr="velocity_actual"),
    _var(0x6077, "Torque actual value", I16, "ro", 0, mappable=True, attr="torque_actual"),
    _var(0x607A, "Target position", I32, "rw", 0, mappable=True, attr="target_position"),
    _var(0x607C, "Home offset", I32, "rw", 0, attr="home_offset"),
    _rec(0x607D, "Software position limit", "ARRAY", [
        (1, "Min position limit", I32, "rw", 0, "limit_min"),
        (2, "Max position limit", I32, "rw", 0, "limit_max"),
    ]),
    _var(0x607E, "Polarity", U8, "rw", 0),
    _var(0x607F, "Max profile velocity", U32, "rw", 3276800, attr="max_profile_velocity"),
    _var(0x6081, "Profile velocity", U32, "rw", 1310720, attr="profile_velocity", mappable=True),
    _var(0x6083, "Profile acceleration", U32, "rw", 13107200, attr="profile_acceleration"),
    _var(0x6084, "Profile deceleration", U32, "rw", 13107200, attr="profile_deceleration"),
    _var(0x6085, "Quick stop deceleration", U32, "rw", 65536000, mappable=True, attr="quick_stop_deceleration"),
    _rec(0x608F, "Position encoder resolution", "ARRAY", [
        (1, "Encoder increments", U32, "rw", SIM_COUNTS_PER_REV),
        (2, "Motor revolutions", U32, "rw", 1),
    ]),
    _rec(0x6091, "Gear ratio", "ARRAY", [
        (1, "Motor revolutions", U32, "rw", 1),
        (2, "Shaft revolutions", U32, "rw", 1),
    ]),
    _rec(0x6092, "Feed constant", "ARRAY", [
        (1, "Feed", U32, "rw", SIM_COUNTS_PER_REV),
        (2, "Shaft revolutions", U32, "rw", 1),
    ]),
    _var(0x6098, "Homing method", I8, "rw", 35, attr="homing_method"),
    _rec(0x6099, "Homing speeds", "ARRAY", [
        (1, "Speed during search for switch", U32, "rw", 131072, "homing_speed_switch"),
        (2, "Speed during search for zero", U32, "rw", 13107, "homing_speed_zero"),
    ]),
    _var(0x609A, "Homing acceleration", U32, "rw", 1310720, attr="homing_acceleration"),
    _rec(0x60C2, "Interpolation time period", "RECORD", [
        (1, "Interpolation time period value", U8, "rw", 10, "interp_mantissa"),
        (2, "Interpolation time index", I8, "rw", -3, "interp_exponent"),
    ]),
    _var(0x60F4, "Following error actual value", I32, "ro", 0, mappable=True, attr="following_error"),
    _var(0x60FD, "Digital inputs", U32, "ro", 0, mappable=True, attr="digital_inputs"),
    _var(0x6502, "Supported drive modes", U32, "ro", 0xA1),  # PP, homing, CSP
)



def _fixed_map(index: int, name: str, entries: list[int]) -> Obj:
    """A PDO mapping the drive does not let be changed: sub0 and the entries read-only (a write aborts
    with 0x06010002), only the mapped entries present."""
    subs = [Entry(index, i, f"Mapped object {i}", UNSIGNED32, "ro", v) for i, v in enumerate(entries, 1)]
    return Obj(index, name, "RECORD", (Entry(index, 0, "Number of mapped objects", UNSIGNED8, "ro", len(entries)),
                                       *subs))


#: the other vendor's fixed maps, in another field order: TPDO1 = position actual, statusword;
#: RPDO1 = target position, controlword; TPDO2 = torque actual, following error actual
OTHER_MAPS: dict[int, list[int]] = {0x1600: [0x607A0020, 0x60400010], 0x1A00: [0x60640020, 0x60410010],
                                     0x1A01: [0x60770010, 0x60F40020]}
#: names the other vendor's EDS gives some objects (its own wording)
OTHER_NAMES = {0x6040: "Control word", 0x6041: "Status word", 0x6064: "Actual position",
               0x607A: "Position setpoint", 0x60F4: "Position deviation", 0x6077: "Actual torque"}


#: the second drive type has no error behaviour, no abort option, no SYNC counter
OTHER_LACKS = frozenset({0x1029, 0x6007, 0x1019})


def _other_objects() -> tuple[Obj, ...]:
    """The object table of the second simulated drive type: the same drive, fixed PDO maps (OTHER_MAPS),
    without the objects OTHER_LACKS (the master reports what such a drive does on its own as unknown)."""
    out = []
    for o in OBJECTS:
        if o.index in OTHER_LACKS:
            continue
        if 0x1600 <= o.index <= 0x1603 or 0x1A00 <= o.index <= 0x1A03:
            what = "Receive" if o.index < 0x1A00 else "Transmit"
            n = (o.index & 0x3) + 1
            out.append(_fixed_map(o.index, f"{what} PDO {n} mapping (fixed)", OTHER_MAPS.get(o.index, [])))
        elif o.index in OTHER_NAMES:
            e = o.entries[0]
            name = OTHER_NAMES[o.index]
            out.append(Obj(o.index, name, o.kind, (Entry(e.index, e.sub, name, e.dtype, e.access, e.default,
                                                         e.mappable, e.attr, e.node_relative, e.low, e.high),)))
        else:
            out.append(o)
    return tuple(out)


@dataclass(frozen=True)
class Vendor:
    """A simulated drive type: identity, EDS header and object table (what the SDO server serves)."""

    name: str
    vendor_id: int
    product_code: int
    vendor_name: str
    product_name: str
    eds_file: str
    generator: str                  # what regenerates its EDS (named in the file's header)
    objects: tuple[Obj, ...]
    fixed_maps: bool = False

    def __post_init__(self) -> None:
        entries = {(e.index, e.sub): e for o in self.objects for e in o.entries}
        object.__setattr__(self, "entries", entries)
        object.__setattr__(self, "object_index", {o.index: o for o in self.objects})
        object.__setattr__(self, "attr_entries", {k: e.attr for k, e in entries.items() if e.attr})

    entries: dict[tuple[int, int], Entry] = field(init=False, repr=False, compare=False)
    object_index: dict[int, Obj] = field(init=False, repr=False, compare=False)
    attr_entries: dict[tuple[int, int], str] = field(init=False, repr=False, compare=False)


CDPR = Vendor("cdpr", 0x00000CDA, 0x00402016, "cdpr-bridge", "cdpr-sim servo", "cdpr_drive.eds",
              "`python -m drivers.sim.objects` from drivers/sim/objects.py", OBJECTS)
OTHER = Vendor("other", 0x00000A5E, 0x00020402, "Other Motion (simulated)", "OM-402 servo", "other_vendor.eds",
               "tests/data/make_other_vendor_eds.py from drivers/sim/objects.py", _other_objects(), fixed_maps=True)
VENDORS: dict[str, Vendor] = {v.name: v for v in (CDPR, OTHER)}

ENTRIES: dict[tuple[int, int], Entry] = CDPR.entries
OBJECT_INDEX: dict[int, Obj] = CDPR.object_index
ATTR_ENTRIES: dict[tuple[int, int], str] = CDPR.attr_entries


def vendor(name: str) -> Vendor:
    """The simulated drive type `name` ('cdpr', 'other'); ValueError naming the known ones."""
    try:
        return VENDORS[name]
    except KeyError:
        raise ValueError(f"unknown simulated drive vendor {name!r} (known: {', '.join(VENDORS)})") from None


def default_value(entry: Entry, node: int) -> int | str:
    """Value of `entry` after reset for node `node` ($NODEID-relative defaults resolved)."""
    if entry.node_relative:
        return int(entry.default) + node
    return entry.default


# --- EDS generation -------------------------------------------------------------------------
def _eds_default(e: Entry) -> str:
    if e.dtype in (VISIBLE_STRING, OCTET_STRING, DOMAIN):
        return str(e.default)
    value = int(e.default)
    if e.node_relative:
        return f"$NODEID+0x{value:X}"
    if value < 0:
        return str(value)
    return f"0x{value:X}"


def _access(a: str) -> str:
    return {"ro": "ro", "rw": "rw", "wo": "wo", "const": "const"}[a]


def eds_text(v: Vendor = CDPR) -> str:
    """The full EDS text of a simulated drive type (drivers/eds/cdpr_drive.eds holds CDPR's)."""
    desc = ("Simulated CiA 402 servo drive for the cdpr-bridge 8-rope robot" if v is CDPR else
            f"{v.product_name}: simulated CiA 402 servo drive with fixed PDO maps (cdpr-bridge tests)")
    head = ("; EDS of the cdpr-bridge simulated CiA 402 servo drive." if v is CDPR else
            f"; EDS of {v.vendor_name} {v.product_name}, the cdpr-bridge simulator's second drive type.")
    lines = [
        head,
        f"; Generated by {v.generator}; do not edit by hand.",
        "[FileInfo]", f"FileName={v.eds_file}", "FileVersion=1", "FileRevision=0", "EDSVersion=4.0",
        f"Description={desc}",
        "CreatedBy=cdpr-bridge", "",
        "[DeviceInfo]", f"VendorName={v.vendor_name}", f"VendorNumber=0x{v.vendor_id:08X}",
        f"ProductName={v.product_name}", f"ProductNumber=0x{v.product_code:08X}", "RevisionNumber=0x00010000",
        "OrderCode=sim", "BaudRate_125=1", "BaudRate_250=1", "BaudRate_500=1", "BaudRate_1000=1",
        "SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8", "DynamicChannelsSupported=0",
        "GroupMessaging=0", "NrOfRXPDO=4", "NrOfTXPDO=4", "LSS_Supported=1", "",
        "[DummyUsage]", "Dummy0001=0", "Dummy0002=1", "Dummy0003=1", "Dummy0004=1", "Dummy0005=1",
        "Dummy0006=1", "Dummy0007=1", "",
    ]
    objects = v.objects
    mandatory = [o.index for o in objects if o.index in (0x1000, 0x1001, 0x1018)]
    manufacturer = [o.index for o in objects if 0x2000 <= o.index < 0x6000]
    optional = [o.index for o in objects if o.index not in mandatory and o.index not in manufacturer]
    for title, idx in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                       ("ManufacturerObjects", manufacturer)):
        lines.append(f"[{title}]")
        lines.append(f"SupportedObjects={len(idx)}")
        lines += [f"{i + 1}=0x{x:04X}" for i, x in enumerate(idx)]
        lines.append("")
    for o in objects:
        if o.kind == "VAR":
            lines += _eds_var(f"{o.index:04X}", o.entries[0], v.vendor_id, v.product_code)
            continue
        lines += [f"[{o.index:04X}]", f"ParameterName={o.name}",
                  f"ObjectType=0x{8 if o.kind == 'ARRAY' else 9}", f"SubNumber=0x{len(o.entries):X}", ""]
        for e in o.entries:
            lines += _eds_var(f"{o.index:04X}sub{e.sub:X}", e, v.vendor_id, v.product_code)
    return "\n".join(lines) + "\n"


def _eds_var(section: str, e: Entry, vendor_id: int, product_code: int) -> list[str]:
    default = _eds_default(e)
    if (e.index, e.sub) == (0x1018, 1):
        default = f"0x{vendor_id:08X}"
    elif (e.index, e.sub) == (0x1018, 2):
        default = f"0x{product_code:08X}"
    out = [f"[{section}]", f"ParameterName={e.name}", "ObjectType=0x7", f"DataType=0x{e.dtype:04X}",
           f"AccessType={_access(e.access)}", f"DefaultValue={default}", f"PDOMapping={int(e.mappable)}"]
    if e.low is not None:
        out.append(f"LowLimit={e.low}")
    if e.high is not None:
        out.append(f"HighLimit={e.high}")
    return out + [""]


def main() -> int:
    """Write drivers/eds/cdpr_drive.eds from the table (run after editing OBJECTS)."""
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "eds" / "cdpr_drive.eds"
    path.write_text(eds_text())
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
