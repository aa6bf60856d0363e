"""The master's settings, built from the YAML `bus` and `drives` sections (plain dicts) and per-node limits.

`bridge/config` validates the file; this re-checks what the master itself relies on, so a bad dict
from any caller gives one line naming the key (`drives.timeouts_ms.sdo: expected a number > 0`).
Optional keys added here (defaults in brackets): `drives.sdo_retries` [2],
`drives.homing.speeds_counts_s` [[131072, 26214]], `drives.master_consumer_ms` [2.5 × bus.master_heartbeat_ms],
`bus.tpdo_deadline_ms` [0.8 × sync_period_ms], `drives.eds` and `drives.nodes.N.eds` [the simulated
drive's EDS] (paths; bridge/config resolves them against the YAML's folder).
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from drivers.errors import SettingsError


def _get(d: Mapping[str, Any], path: str, default: Any = ...) -> Any:
    cur: Any = d
    for part in path.split("."):
        if not isinstance(cur, Mapping) or part not in cur:
            if default is ...:
                raise SettingsError(f"{path}: missing")
            return default
        cur = cur[part]
    return cur


def _node_identity(drives: Mapping[str, Any], nodes: tuple[int, ...]) -> dict[int, dict[str, int]]:
    """drives.nodes.N.{serial_number, revision_number}: the one drive each node id belongs to."""
    out: dict[int, dict[str, int]] = {}
    for n, entry in (_get(drives, "nodes", None) or {}).items():
        got = {k: int(entry[k]) for k in ("serial_number", "revision_number")
               if isinstance(entry, Mapping) and k in entry}
        if got and int(n) in nodes:
            out[int(n)] = got
    return out


def _decels(decels: Mapping[int, int] | None, nodes: tuple[int, ...]) -> dict[int, int]:
    """{node: 0x6085 counts/s²} for the nodes given, each a u32 > 0."""
    out: dict[int, int] = {}
    for n, v in (decels or {}).items():
        if int(n) not in nodes:
            continue
        if isinstance(v, bool) or not isinstance(v, int) or not 0 < v <= 0xFFFFFFFF:
            raise SettingsError(f"quick_stop_decel[{n}]: expected counts/s² as a u32 > 0, got {v!r}")
        out[int(n)] = v
    return out


def _num(section: Mapping[str, Any], name: str, key: str, default: Any = ..., *, integer: bool = False,
         lo: float | None = None, hi: float | None = None, strict_lo: bool = False) -> Any:
    v = _get(section, key, default)
    full = f"{name}.{key}"
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, float) and not math.isfinite(v)):
        raise SettingsError(f"{full}: expected a {'whole ' if integer else ''}number, got {v!r}")
    if integer and (not float(v).is_integer()):
        raise SettingsError(f"{full}: expected a whole number, got {v!r}")
    if lo is not None and (v <= lo if strict_lo else v < lo):
        raise SettingsError(f"{full}: expected {'>' if strict_lo else '>='} {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise SettingsError(f"{full}: expected <= {hi}, got {v!r}")
    return int(v) if integer else float(v)


def eds_files(drives: Mapping[str, Any], nodes: Sequence[int]) -> dict[int, str]:
    """node → EDS path: `drives.nodes.N.eds`, else `drives.eds`, else '' (the default)."""
    default = _get(drives, "eds", "") or ""
    per = _get(drives, "nodes", {}) or {}
    if not isinstance(default, str) or not isinstance(per, Mapping):
        raise SettingsError(f"drives.eds / drives.nodes: expected a path and a mapping, got {default!r}, {per!r}")
    out = {}
    for n in nodes:
        entry = per.get(n, per.get(str(n))) or {}
        path = entry.get("eds", default) if isinstance(entry, Mapping) else default
        if not isinstance(path, str):
            raise SettingsError(f"drives.nodes.{n}.eds: expected a path, got {path!r}")
        out[n] = path
    return out


@dataclass(frozen=True)
class MasterSettings:
    """Everything the master needs, in seconds and counts; build with `from_sections`."""

    nodes: tuple[int, ...]
    soft_limits: dict[int, tuple[int, int]]
    sync_period_s: float = 0.01
    bitrate: int | None = 1_000_000
    master_node_id: int = 127
    master_heartbeat_s: float = 0.1
    missing_tpdo_limit: int = 3
    tpdo_deadline_s: float = 0.008
    vendor_id: int | None = None
    product_code: int | None = None
    device_type: int | None = 0x00020192
    heartbeat_ms: int = 100
    heartbeat_timeout_s: float = 0.25
    master_consumer_ms: int = 250
    sdo_timeout_s: float = 0.1
    sdo_retries: int = 2
    boot_timeout_s: float = 3.0
    enable_timeout_s: float = 1.0
    homing_timeout_s: float = 30.0
    homing_method: int = 35
    home_offsets: dict[int, int] = field(default_factory=dict)
    homing_speeds: tuple[int, int] = (131072, 26214)
    following_error_window: int = 13107
    following_error_timeout_ms: int = 20
    quick_stop_option: int = 6
    quick_stop_decel: dict[int, int] = field(default_factory=dict)   # node → 0x6085 counts/s² (none: not written)
    #: drives.quick_stop_decel: per_cycle: 0x6085 in RPDO2, written every SYNC where the drive maps it
    quick_stop_per_cycle: bool = False
    #: the k-th RPDO2 of a bus goes out on SYNCs where the cycle count mod this is k mod this (1: every SYNC)
    decel_every: int = 1
    #: spread TPDO2 over its cycles with the SYNC counter on every bus whose drives all have it (drivers/pdo.py)
    sync_counter: bool = True
    holding_brake: bool = True            # drives.holding_brake: the carriages hold by brakes without torque
    node_identity: dict[int, dict[str, int]] = field(default_factory=dict)  # node → serial_number/revision_number
    error_passive_limit_s: float = 0.5    # error-passive lasting longer is a fault (drivers/canerror.py)
    socketcan_errors: bool = True         # error frames carry SocketCAN's meanings (socketcan, virtual)
    eds: dict[int, str] = field(default_factory=dict)   # node → EDS/DCF path ('' or absent: drivers/od.DEFAULT_EDS)
    #: node → (counts_per_rev, polarity) the YAML's carriage expects of the drive (drivers/scaling.py; none: unchecked)
    position_units: dict[int, tuple[int, int]] = field(default_factory=dict)

    @classmethod
    def from_sections(cls, bus: Mapping[str, Any], drives: Mapping[str, Any], nodes: Sequence[int],
                      soft_limits: Mapping[int, Sequence[int]],
                      home_offsets: Mapping[int, int] | None = None,
                      quick_stop_decel: Mapping[int, int] | None = None) -> MasterSettings:
        """Validate the YAML `bus`/`drives` dicts, the node list and {node: (min, max) counts}."""
        ns = tuple(int(n) for n in nodes)
        if not ns:
            raise SettingsError("nodes: empty node list")
        for n in ns:
            if not 1 <= n <= 127:
                raise SettingsError(f"nodes: node id must be 1..127, got {n}")
        if len(set(ns)) != len(ns):
            raise SettingsError(f"nodes: duplicate node ids in {list(ns)}")
        limits: dict[int, tuple[int, int]] = {}
        for n in ns:
            if n not in soft_limits:
                raise SettingsError(f"soft_limits: no software limits for node {n}")
            lo, hi = (int(x) for x in soft_limits[n])
            if not (-2**31 <= lo < hi <= 2**31 - 1):
                raise SettingsError(f"soft_limits[{n}]: need int32 min < max, got ({lo}, {hi})")
            limits[n] = (lo, hi)
        sync_ms = _num(bus, "bus", "sync_period_ms", lo=0, strict_lo=True)
        bitrate = _get(bus, "bitrate", None)
        hb_ms = _num(drives, "drives", "heartbeat_ms", integer=True, lo=1, hi=65535)
        mhb_ms = _num(bus, "bus", "master_heartbeat_ms", integer=True, lo=1, hi=65535)
        vendor = _get(drives, "expect_identity.vendor_id", None)
        product = _get(drives, "expect_identity.product_code", None)
        for key, v in (("vendor_id", vendor), ("product_code", product)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 0xFFFFFFFF):
                raise SettingsError(f"drives.expect_identity.{key}: expected a u32, got {v!r}")
        offsets = {int(k): int(v) for k, v in (home_offsets or {}).items()}
        off_mm = _get(drives, "homing.offset_mm", 0.0)
        if not offsets and off_mm not in (0, 0.0):
            raise SettingsError("drives.homing.offset_mm: non-zero offset needs home_offsets in counts per node")
        speeds = _get(drives, "homing.speeds_counts_s", [131072, 26214])
        if (not isinstance(speeds, (list, tuple)) or len(speeds) != 2
                or not all(isinstance(s, int) and 0 < s <= 0xFFFFFFFF for s in speeds)):
            raise SettingsError(f"drives.homing.speeds_counts_s: expected 2 whole numbers > 0, got {speeds!r}")
        return cls(
            nodes=ns, soft_limits=limits,
            sync_period_s=sync_ms / 1000.0,
            bitrate=int(bitrate) if bitrate else None,
            master_node_id=_num(bus, "bus", "master_node_id", 127, integer=True, lo=1, hi=127),
            master_heartbeat_s=mhb_ms / 1000.0,
            missing_tpdo_limit=_num(bus, "bus", "missing_tpdo_limit", 3, integer=True, lo=1),
            tpdo_deadline_s=_num(bus, "bus", "tpdo_deadline_ms", 0.8 * sync_ms, lo=0, strict_lo=True) / 1000.0,
            vendor_id=vendor, product_code=product,
            heartbeat_ms=hb_ms, heartbeat_timeout_s=2.5 * hb_ms / 1000.0,
            master_consumer_ms=_num(drives, "drives", "master_consumer_ms", int(2.5 * mhb_ms), integer=True,
                                    lo=1, hi=65535),
            sdo_timeout_s=_num(drives, "drives", "timeouts_ms.sdo", lo=0, strict_lo=True) / 1000.0,
            sdo_retries=_num(drives, "drives", "sdo_retries", 2, integer=True, lo=0, hi=10),
            boot_timeout_s=_num(drives, "drives", "timeouts_ms.boot", lo=0, strict_lo=True) / 1000.0,
            enable_timeout_s=_num(drives, "drives", "timeouts_ms.enable", lo=0, strict_lo=True) / 1000.0,
            homing_timeout_s=_num(drives, "drives", "timeouts_ms.homing", lo=0, strict_lo=True) / 1000.0,
            homing_method=_num(drives, "drives", "homing.method", 35, integer=True, lo=-128, hi=127),
            home_offsets=offsets,
            homing_speeds=(int(speeds[0]), int(speeds[1])),
            following_error_window=_num(drives, "drives", "following_error_window_counts", integer=True, lo=0,
                                        hi=0xFFFFFFFF),
            following_error_timeout_ms=_num(drives, "drives", "following_error_timeout_ms", 20, integer=True, lo=0,
                                            hi=65535),
            quick_stop_option=_num(drives, "drives", "quick_stop_option", 6, integer=True, lo=-32768, hi=32767),
            quick_stop_decel=_decels(quick_stop_decel, ns),
            quick_stop_per_cycle=str(_get(drives, "quick_stop_decel", "fixed")) == "per_cycle",
            holding_brake=bool(_get(drives, "holding_brake", True)),
            node_identity=_node_identity(drives, ns),
            error_passive_limit_s=_num(bus, "bus", "error_passive_limit_ms", 500, lo=0, hi=10_000) / 1000.0,
            socketcan_errors=str(_get(bus, "interface", "virtual")) in ("socketcan", "virtual"),
            eds=eds_files(drives, ns),
        )

    def eds_file(self, node: int) -> str:
        """The EDS/DCF of `node` ('' = the simulated drive's)."""
        return self.eds.get(node, "")

    def interpolation_period(self) -> tuple[int, int]:
        """0x60C2 (value u8, exponent i8) with value·10^exponent s = the SYNC period."""
        for exp in range(-3, -7, -1):
            v = self.sync_period_s / 10.0 ** exp
            if abs(v - round(v)) < 1e-6 and 1 <= round(v) <= 255:
                return int(round(v)), exp
        raise SettingsError(f"bus.sync_period_ms: {self.sync_period_s * 1000} ms has no 0x60C2 representation")
