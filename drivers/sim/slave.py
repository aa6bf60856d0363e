"""One simulated CiA 402 servo drive as a CANopen slave, stacked from its parts on one shared state
(drive_base.py): the 402 power machine, modes and motion with the following error (cia402_slave.py),
the PDOs latched and sent on SYNC (pdo_slave.py), NMT, heartbeat producer/consumer and the SYNC-loss
watch (nmt_slave.py). This module: the drive's parameters, `SimDrive` itself with its object
dictionary as the SDO server reads and writes it (drivers/sim/sdo_server.py), and fault injection."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from drivers import protocol as p
from drivers.drive_model import DriveModel
from drivers.sim import objects as ob
from drivers.sim.cia402_slave import HOMING_METHODS, SUPPORTED_MODES
from drivers.sim.drive_base import NODE_ID_UNCONFIGURED, EventFn, SendFn
from drivers.sim.lss_slave import LssSlave
from drivers.sim.motion import Axis, AxisLimits
from drivers.sim.nmt_slave import NmtSlave
from drivers.sim.pdo_slave import _Rpdo as _Rpdo, _Tpdo as _Tpdo
from drivers.sim.sdo_server import SdoServer

if TYPE_CHECKING:
    from drivers.sim.faults import FaultSpec

__all__ = ["HOMING_METHODS", "NODE_ID_UNCONFIGURED", "SUPPORTED_MODES", "EventFn", "SendFn", "SimDrive",
           "SimDriveParams", "drive_params_from_mm"]


@dataclass
class SimDriveParams:
    """Per-drive physics and identity in counts and seconds (no ropes): what the bridge fills
    from the YAML `carriages:` section via `drive_params_from_mm`. The CSP response structure
    (lag_s, delay_periods, interpolation, velocity_feed_forward) is drivers/drive_model.py's."""

    vmax: float  # counts/s
    amax: float  # counts/s²
    lag_s: float = 0.02
    delay_periods: int = 0              # SYNC periods before a latched target is interpolated
    interpolation: str = "linear"       # "linear" | "none"
    velocity_feed_forward: bool = False
    initial_position: int = 0  # counts, raw encoder (physical) frame
    travel: tuple[int, int] | None = None  # counts; limit switches sit just outside it by default
    neg_switch: int | None = None  # physical position of the negative limit switch, counts
    pos_switch: int | None = None
    vendor_id: int = 0x00000CDA
    product_code: int = 0x00402016
    revision: int = 0x00010000
    serial: int = 0  # 0: use the node id
    heartbeat_ms: int = 0  # 0x1017 after boot (the master normally configures it)
    extra_defaults: dict[tuple[int, int], int] = field(default_factory=dict)  # other OD values after boot
    vendor: str = "cdpr"   # the drive type (object table, PDO maps): drivers/sim/objects.py VENDORS
    bitrate: int = 1_000_000            # the bit timing it powers up with (LSS: stored)
    bitrates: tuple[int, ...] | None = None   # what LSS configure bit timing accepts (None: CiA 305's table)

    def __post_init__(self) -> None:
        self.model  # noqa: B018 - validates the structure (ValueError)

    @property
    def model(self) -> DriveModel:
        """The CSP response structure of this drive."""
        return DriveModel(lag_s=self.lag_s, delay_periods=self.delay_periods, interpolation=self.interpolation,
                          velocity_feed_forward=self.velocity_feed_forward)

    def with_model(self, model: DriveModel) -> None:
        """Take the structure of `model` (lag_s, delay_periods, interpolation, velocity_feed_forward)."""
        self.lag_s, self.delay_periods = model.lag_s, model.delay_periods
        self.interpolation, self.velocity_feed_forward = model.interpolation, model.velocity_feed_forward


def drive_params_from_mm(nodes: list[int] | range, *, counts_per_mm: float, max_speed_mm_s: float,
                         max_accel_mm_s2: float, lag_s: float, travel_mm: tuple[float, float] = (0.0, 400.0),
                         initial_mm: float | None = None, switch_margin_mm: float = 2.0,
                         vendor_id: int | None = None, product_code: int | None = None, vendor: str = "cdpr",
                         delay_periods: int = 0, interpolation: str = "linear", velocity_feed_forward: bool = False,
                         overrides: dict[int, dict[str, object]] | None = None) -> dict[int, SimDriveParams]:
    """Build SimDriveParams for `nodes` from carriage numbers in mm (the YAML's units).

    The carriage starts at `initial_mm` (default: mid-travel); limit switches sit `switch_margin_mm`
    outside the travel. `overrides[node]` may replace travel_mm, max_speed_mm_s, max_accel_mm_s2,
    lag_s, delay_periods, interpolation, velocity_feed_forward, initial_mm or counts_per_mm for one node.
    `vendor` picks the drive type ('cdpr', 'other'); the identity is its own unless vendor_id /
    product_code are given.
    """
    kind = ob.vendor(vendor)
    vendor_id = kind.vendor_id if vendor_id is None else vendor_id
    product_code = kind.product_code if product_code is None else product_code
    out: dict[int, SimDriveParams] = {}
    for node in nodes:
        o: dict[str, Any] = dict((overrides or {}).get(node, {}))   # values checked by float()/int() below
        cpm = float(o.pop("counts_per_mm", counts_per_mm))
        travel = o.pop("travel_mm", travel_mm)
        lo, hi = float(travel[0]), float(travel[1])
        init = o.pop("initial_mm", initial_mm)
        init_mm = (lo + hi) / 2.0 if init is None else float(init)
        vmax = float(o.pop("max_speed_mm_s", max_speed_mm_s)) * cpm
        amax = float(o.pop("max_accel_mm_s2", max_accel_mm_s2)) * cpm
        lag = float(o.pop("lag_s", lag_s))
        structure: dict[str, Any] = {"delay_periods": int(o.pop("delay_periods", delay_periods)),
                     "interpolation": str(o.pop("interpolation", interpolation)),
                     "velocity_feed_forward": bool(o.pop("velocity_feed_forward", velocity_feed_forward))}
        if o:
            raise ValueError(f"drive params override for node {node}: unknown keys {sorted(o)}")
        if not lo < hi:
            raise ValueError(f"node {node}: travel_mm {travel} must be [min, max] with min < max")
        out[node] = SimDriveParams(
            vmax=vmax, amax=amax, lag_s=lag, **structure, initial_position=round(init_mm * cpm),
            travel=(round(lo * cpm), round(hi * cpm)),
            neg_switch=round((lo - switch_margin_mm) * cpm), pos_switch=round((hi + switch_margin_mm) * cpm),
            vendor_id=vendor_id, product_code=product_code, vendor=vendor)
    return out


class SimDrive(NmtSlave):
    """A CiA 402 drive on node `node`: feed it frames (`on_nmt`, `on_sync`, `on_rpdo`, `on_sdo`,
    `on_heartbeat`) and call `tick(now)`; it answers through `send(cob_id, data)`.

    Its parts, each building on the ones before: `Cia402Slave` → `PdoSlave` → `NmtSlave` → this class."""

    def __init__(self, node: int, params: SimDriveParams, send: SendFn, clock: Callable[[], float],
                 on_event: EventFn | None = None, on_reroute: Callable[[], None] | None = None) -> None:
        if not (1 <= node <= p.MAX_NODE_ID or node == NODE_ID_UNCONFIGURED):
            raise ValueError(f"node id {node} outside 1..127 (and not 0xFF, unconfigured)")
        self.node = node
        self.params = params
        self.lss = LssSlave(self, node)
        self.default_serial = node
        kind = ob.vendor(params.vendor)
        self.vendor = kind
        self.entries = kind.entries
        self.object_index = kind.object_index
        self.attr_entries = kind.attr_entries
        self.send = send
        self.clock = clock
        self.on_event = on_event
        self.on_reroute = on_reroute
        self.axis = Axis(AxisLimits(params.vmax, params.amax, params.lag_s), params.initial_position,
                         delay_periods=params.delay_periods, linear=params.interpolation == "linear",
                         vff=params.velocity_feed_forward)
        self.encoder_offset = 0
        self.stored = None
        self.sdo = SdoServer(self)
        # fault-injection flags
        self.heartbeat_silent = False
        self.tpdo_silent = False
        self.sdo_delay_s = 0.0
        self.powered = True
        self._boot_defaults()

    def set_model(self, model: DriveModel) -> None:
        """Change the CSP response structure now (the queue of pending targets starts afresh)."""
        self.params.with_model(model)
        self.axis.set_structure(model.lag_s, model.delay_periods, model.linear, model.velocity_feed_forward)

    def on_sdo(self, data: bytes) -> None:
        """An SDO request (0x600+n); answered now, or later under the slow-SDO fault."""
        if self.nmt == p.NmtState.STOPPED or not self.powered:
            return
        self.sdo.on_request(data)

    # --- OD access for the SDO server -------------------------------------------------------------
    def read_value(self, key: tuple[int, int]) -> int | str:
        """Current value of OD entry `key` (attribute-backed entries read live)."""
        attr = self.attr_entries.get(key)
        if attr:
            value: int | str = getattr(self, attr)
            return value
        return self.od[key]

    def write_value(self, entry: ob.Entry, value: int | str) -> int:
        """Write a decoded value to an entry through its side effects; 0 or a CiA 301 abort code. The
        objects with side effects have a handler (`_WRITES`, by index): it returns an abort code, 0 when
        it has done the write, or None to store the value as any other object's."""
        if entry.low is not None and isinstance(value, int) and value < entry.low:
            return p.SDO_ABORT_VALUE_LOW
        if entry.high is not None and isinstance(value, int) and value > entry.high:
            return p.SDO_ABORT_VALUE_HIGH
        name = _WRITES.get(entry.index)
        if name is not None:
            code = getattr(self, name)(entry, value)
            if code is not None:
                return int(code)
        self._store_value(entry, value)
        return 0

    def _store_value(self, entry: ob.Entry, value: int | str) -> None:
        """A plain write: the attribute the entry stands for, or the object dictionary; then the outputs."""
        if entry.attr:
            setattr(self, entry.attr, value)
        else:
            self.od[(entry.index, entry.sub)] = value
        self._update_outputs()

    def _clear_error_field(self, entry: ob.Entry, value: int | str) -> int:
        """0x1003: writing 0 clears the pre-defined error field."""
        if value != 0:
            return p.SDO_ABORT_INVALID_VALUE
        for s in range(0, 9):
            self.od[(0x1003, s)] = 0
        return 0

    def _store_parameters(self, entry: ob.Entry, value: int | str) -> int:
        """0x1010: the 'save' signature keeps the writable parameters for the next boot."""
        if value != p.STORE_SIGNATURE:
            return p.SDO_ABORT_DATA_TRANSFER
        self.stored = {k: self.read_value(k) for k, e in self.entries.items()
                       if e.access == "rw" and not e.mappable and k[0] not in (0x2F00, 0x1010, 0x1011, 0x1003)}
        self._event("store", "parameters saved")
        return 0

    def _restore_defaults(self, entry: ob.Entry, value: int | str) -> int:
        """0x1011: the 'load' signature drops the saved parameters."""
        if value != p.RESTORE_SIGNATURE:
            return p.SDO_ABORT_DATA_TRANSFER
        self.stored = None
        return 0

    def _write_consumer(self, entry: ob.Entry, value: int | str) -> int:
        """0x1016: a heartbeat consumer entry (one node watched once), the watch rebuilt."""
        node, ms = p.decode_consumer_heartbeat(int(value))
        for s in range(1, 5):
            other = p.decode_consumer_heartbeat(int(self.od.get((0x1016, s), 0)))
            if s != entry.sub and node and ms and other[0] == node and other[1]:
                return p.SDO_ABORT_PARAM_INCOMPATIBLE
        self.od[(entry.index, entry.sub)] = value
        self._rebuild_consumers()
        if self.on_reroute:
            self.on_reroute()
        return 0

    def _write_producer(self, entry: ob.Entry, value: int | str) -> int:
        """0x1017: the heartbeat producer time, the next beat from now."""
        self._store_value(entry, value)
        self.hb_next = self.clock() + int(value) / 1000.0
        return 0

    def _check_sync_cob(self, entry: ob.Entry, value: int | str) -> int | None:
        """0x1005: only the standard SYNC COB-ID."""
        return p.SDO_ABORT_INVALID_VALUE if int(value) & 0x7FF != p.SYNC_COB_ID else None

    def _write_mode(self, entry: ob.Entry, value: int | str) -> int:
        """0x6060: a supported mode of operation."""
        if value not in SUPPORTED_MODES:
            return p.SDO_ABORT_INVALID_VALUE
        self._set_mode(int(value))
        self._update_outputs()
        return 0

    def _check_homing_method(self, entry: ob.Entry, value: int | str) -> int | None:
        """0x6098: a homing method the simulator has."""
        return p.SDO_ABORT_INVALID_VALUE if value not in HOMING_METHODS else None

    def _write_controlword_sdo(self, entry: ob.Entry, value: int | str) -> int:
        self.write_controlword(int(value))
        return 0

    def _write_fault(self, entry: ob.Entry, value: int | str) -> int:
        """0x2F00: the simulator's fault injection (drivers/sim/faults.py)."""
        from drivers.sim.faults import FaultSpec

        try:
            spec = FaultSpec.parse(str(value))
        except ValueError:
            return p.SDO_ABORT_INVALID_VALUE
        self.od[(entry.index, entry.sub)] = value
        self.inject(spec)
        return 0

    # --- fault injection (drivers/sim/faults.py's specs) --------------------------------------------
    def inject(self, spec: FaultSpec) -> None:
        """Make the fault `spec` happen now: its kind says what the drive does (drivers/sim/faults.py)."""
        kind = spec.kind
        self._event("inject", str(spec))
        if kind == "heartbeat_stop":
            self.heartbeat_silent = True
        elif kind == "emcy":
            if spec.code == p.EMCY_NO_ERROR:
                self._emcy(p.EMCY_NO_ERROR, 0, fault=False)
            else:
                self.fault(spec.code, p.ERR_REG_MANUFACTURER)
        elif kind == "stuck":
            self.axis.stuck = True
        elif kind == "jump":
            # encoder glitch: the measured position jumps; the position loop then sees the error
            self.axis.actual += spec.counts
            self.encoder_offset += spec.counts
            self._update_outputs()
        elif kind == "reboot":
            self.boot()
        elif kind == "silence":
            self.tpdo_silent = True
        elif kind == "slow_sdo":
            self.sdo_delay_s = spec.ms / 1000.0
        elif kind == "power_off":
            self.powered = False

    def end_fault(self, spec: FaultSpec) -> None:
        """End a lasting fault `spec` (its `for=` time is over)."""
        kind = spec.kind
        self._event("inject", f"end of {spec}")
        if kind == "heartbeat_stop":
            self.heartbeat_silent = False
        elif kind == "stuck":
            self.axis.stuck = False
        elif kind == "silence":
            self.tpdo_silent = False
        elif kind == "slow_sdo":
            self.sdo_delay_s = 0.0
        elif kind == "power_off":
            self.powered = True
            self.boot()

    def __repr__(self) -> str:
        return f"SimDrive(node={self.node}, nmt={self.nmt.name}, state={self.state.value}, pos={self.position_actual})"


#: the objects whose write has a side effect: index → the SimDrive method that handles it (`write_value`)
_WRITES: dict[int, str] = {
    **{i: "_write_comm_param" for i in (*range(0x1400, 0x1404), *range(0x1800, 0x1804))},
    **{i: "_write_map_param" for i in (*range(0x1600, 0x1604), *range(0x1A00, 0x1A04))},
    0x1003: "_clear_error_field", 0x1005: "_check_sync_cob", 0x1010: "_store_parameters",
    0x1011: "_restore_defaults", 0x1016: "_write_consumer", 0x1017: "_write_producer", 0x2F00: "_write_fault",
    0x6040: "_write_controlword_sdo", 0x6060: "_write_mode", 0x6098: "_check_homing_method",
}
