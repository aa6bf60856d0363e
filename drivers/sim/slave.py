"""One simulated CiA 402 servo drive as a CANopen slave: NMT, heartbeat producer/consumer, SYNC-loss
watch, PDOs latched/sent on SYNC, the 402 power machine, CSP/PP/homing motion, following error."""
from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from operator import attrgetter
from typing import TYPE_CHECKING, Any

from drivers import cia402 as c, protocol as p
from drivers.cia402 import State
from drivers.drive_model import DriveModel
from drivers.sim import objects as ob
from drivers.sim.lss_slave import LssSlave
from drivers.sim.motion import Axis, AxisLimits
from drivers.sim.sdo_server import SdoServer

if TYPE_CHECKING:
    from drivers.sim.faults import FaultSpec

SendFn = Callable[[int, bytes], None]
EventFn = Callable[[int, str, str], None]  # (node, kind, text)

SUPPORTED_MODES = frozenset({int(c.Mode.PROFILE_POSITION), int(c.Mode.HOMING), int(c.Mode.CYCLIC_SYNC_POSITION)})
HOMING_METHODS = frozenset({17, 18, 35, 37})
_ENABLED_LIKE = frozenset({State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE})

# constants of the SYNC fast path (on_sync's RPDO latch, _csp_step, _csp_statusword)
_OE = State.OPERATION_ENABLED
_NMT_OPERATIONAL = p.NmtState.OPERATIONAL
_TT_SYNC_MAX = p.TT_SYNC_MAX
_DI_NEG = p.DIGITAL_INPUT_NEG_LIMIT
_DI_POS = p.DIGITAL_INPUT_POS_LIMIT
_NOT_GENERIC = ~p.ERR_REG_GENERIC
_CSP_EXTRA = c.SW_VOLTAGE_ENABLED | c.SW_REMOTE | c.SW_CSP_FOLLOWS_COMMAND
_SW_WARNING = c.SW_WARNING
_SW_INTERNAL_LIMIT = c.SW_INTERNAL_LIMIT
_SW_CSP_FE = c.SW_CSP_FOLLOWING_ERROR
_SW_TARGET_REACHED = c.SW_TARGET_REACHED
_OE_STATUSWORD: dict[int, int] = {}  # extra bits -> encode_statusword(OPERATION_ENABLED, extra)
NODE_ID_UNCONFIGURED = 0xFF  # drivers.lss: no node id, LSS only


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


class _Rpdo:
    __slots__ = ("n", "cob_id", "valid", "ttype", "codec", "attrs", "pending", "cw_at", "plain", "has_mode")

    def __init__(self, n: int) -> None:
        self.n = n
        self.cob_id = 0
        self.valid = False
        self.ttype = 1
        self.codec: p.PdoCodec | None = None
        self.attrs: tuple[str, ...] = ()
        self.pending: bytes | None = None
        # fast-path view of attrs (set with them in _rebuild_rpdo)
        self.cw_at = -1  # index of the first "controlword" in attrs, -1 if not mapped
        self.plain: tuple[tuple[int, str], ...] = ()  # (index, attr) of the others except "mode"
        self.has_mode = False


class _Tpdo:
    __slots__ = ("n", "cob_id", "valid", "ttype", "codec", "getter", "count", "last", "event_ms", "last_sent",
                 "start", "armed")

    def __init__(self, n: int) -> None:
        self.n = n
        self.cob_id = 0
        self.valid = False
        self.ttype = 1
        self.codec: p.PdoCodec | None = None
        self.getter: Callable[[object], tuple[Any, ...]] | None = None
        self.count = 0
        self.last: bytes | None = None
        self.event_ms = 0
        self.last_sent = 0.0
        self.start = 0          # SYNC start value (0x18xx:6): with a counter, count from the SYNC carrying it
        self.armed = True       # not yet counting since it became valid or the node operational


class SimDrive:
    """A CiA 402 drive on node `node`: feed it frames (`on_nmt`, `on_sync`, `on_rpdo`, `on_sdo`,
    `on_heartbeat`) and call `tick(now)`; it answers through `send(cob_id, data)`."""

    fast_sync = True  # False: every SYNC takes the general path (benchmark baseline, cross-checks)

    # objects of the table that only `_boot_defaults` (setattr from `attr_entries`) and SDO writes set
    abort_connection_option: int
    cycle_period_us: int
    disable_operation_option: int
    error_behaviour: int
    fault_reaction_option: int
    following_error_timeout_ms: int
    following_error_window: int
    heartbeat_ms: int
    home_offset: int
    homing_acceleration: int
    homing_method: int
    homing_speed_switch: int
    homing_speed_zero: int
    interp_exponent: int
    interp_mantissa: int
    limit_max: int
    limit_min: int
    max_profile_velocity: int
    mode: int
    position_window: int
    profile_acceleration: int
    profile_deceleration: int
    profile_velocity: int
    quick_stop_deceleration: int
    quick_stop_option: int
    shutdown_option: int
    sync_loss_periods: int
    sync_overflow: int = 0   # 0x1019 (a drive type without it: SYNC without a counter)

    def __init__(self, node: int, params: SimDriveParams, send: SendFn, clock: Callable[[], float],
                 on_event: EventFn | None = None, on_reroute: Callable[[], None] | None = None) -> None:
        if not (1 <= node <= p.MAX_NODE_ID or node == NODE_ID_UNCONFIGURED):
            raise ValueError(f"node id {node} outside 1..127 (and not 0xFF, unconfigured)")
        self.node = node
        self.params = params
        self.lss = LssSlave(self, node)      # LSS (CiA 305): the stored and pending node ids and bit timing
        self.default_serial = node           # 0x1018:4 when params.serial is 0: the first node id, kept
        kind = ob.vendor(params.vendor)
        self.vendor = kind
        self.entries = kind.entries          # the object table the SDO server serves
        self.object_index = kind.object_index
        self.attr_entries = kind.attr_entries
        self.send = send
        self.clock = clock
        self.on_event = on_event
        self.on_reroute = on_reroute
        self.axis = Axis(AxisLimits(params.vmax, params.amax, params.lag_s), params.initial_position,
                         delay_periods=params.delay_periods, linear=params.interpolation == "linear",
                         vff=params.velocity_feed_forward)
        self.encoder_offset: float = 0  # position actual = physical + offset (homing, glitches)
        self.stored: dict[tuple[int, int], int | str] | None = None  # 0x1010 "save"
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

    # --- boot and reset ------------------------------------------------------------------------
    def _boot_defaults(self, comm_only: bool = False) -> None:
        node = self.node
        prm = self.params
        values: dict[tuple[int, int], int | str] = {}
        for key, e in self.entries.items():
            if comm_only and not 0x1000 <= key[0] < 0x2000:
                continue
            values[key] = ob.default_value(e, node)
        values[(0x1018, 1)] = prm.vendor_id
        values[(0x1018, 2)] = prm.product_code
        values[(0x1018, 3)] = prm.revision
        values[(0x1018, 4)] = prm.serial or self.default_serial
        if not comm_only:
            values[(0x1017, 0)] = prm.heartbeat_ms
            values[(0x607F, 0)] = int(prm.vmax)
            values[(0x6085, 0)] = int(prm.amax)
            values[(0x6083, 0)] = int(min(prm.amax, 13107200))
            values[(0x6084, 0)] = int(min(prm.amax, 13107200))
            values[(0x609A, 0)] = int(min(prm.amax, 1310720))
            values[(0x6081, 0)] = int(min(prm.vmax, 1310720))
            values.update(prm.extra_defaults)
        else:
            values[(0x1017, 0)] = prm.heartbeat_ms
        if self.stored:
            values.update({k: v for k, v in self.stored.items() if not comm_only or 0x1000 <= k[0] < 0x2000})
        if not comm_only:
            self.od: dict[tuple[int, int], int | str] = {}
        for key, v in values.items():
            attr = self.attr_entries.get(key)
            if attr:
                setattr(self, attr, v)
            else:
                self.od[key] = v
        if comm_only:
            return
        # process data and drive-internal state
        self.statusword = 0
        self.controlword = 0
        self.prev_controlword = 0
        self.error_code = 0
        self.error_register = 0
        self.mode_display = 0
        self.position_actual = 0
        self.position_demand = 0
        self.velocity_actual = 0
        self.torque_actual = 0
        self.following_error = 0
        self.target_position = 0
        self.digital_inputs = 0
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.encoder_offset = 0
        self.axis.freeze()
        self.motion_time = 0.0
        self.fe_since: float | None = None
        self.slow_down: tuple[State, int] | None = None   # a shutdown/disable operation waiting for its ramp
        self.limit_active = False
        self.pp_active = False
        self.pp_target = 0.0
        self.pp_ack = False
        self.pp_reached = True
        self.homing_phase = ""  # "", "search", "release", "done", "error"
        self.homing_attained = False
        self.homing_error = False

    @property
    def configured(self) -> bool:
        """False at node id 0xFF: the drive waits for LSS and sends nothing."""
        return self.node != NODE_ID_UNCONFIGURED

    def boot(self, comm_only: bool = False) -> None:
        """Power-up / reset node (or reset communication): the node id LSS says (drivers/sim/lss_slave.py),
        defaults (plus stored values), 402 transitions 0 and 1, NMT pre-operational, boot-up frame
        0x700+n [0x00] (none while unconfigured)."""
        self.node = self.lss.reset(power_up=not comm_only)
        self._boot_defaults(comm_only=comm_only)
        if not comm_only:
            self.state, t0 = c.on_power_up()
            self._event("402", c.transition_text(t0))
            self.state, t1 = c.on_init_complete(self.state)
            if t1 is not None:
                self._event("402", c.transition_text(t1))
        self.nmt = p.NmtState.PREOPERATIONAL
        self.rpdos = [_Rpdo(n) for n in range(1, 5)]
        self.tpdos = [_Tpdo(n) for n in range(1, 5)]
        for n in range(1, 5):
            self._rebuild_rpdo(n)
            self._rebuild_tpdo(n)
        now = self.clock()
        self.last_sync: float | None = None
        self.sync_lost = False
        self.last_motion_wall = now
        self.consumers: list[list[Any]] = []  # [node, timeout_s, last_seen|None, expired]
        self._rebuild_consumers()
        self.hb_next = now + self.heartbeat_ms / 1000.0
        self.sdo.reset()
        self._update_outputs()
        if self.configured:
            self.send(p.heartbeat_cob_id(self.node), b"\x00")
            self._event("nmt", "boot-up")
        else:
            self._event("nmt", "unconfigured (node id 0xFF): LSS only")
        if self.on_reroute:
            self.on_reroute()

    def _event(self, kind: str, text: str) -> None:
        if self.on_event:
            self.on_event(self.node, kind, text)

    # --- NMT ------------------------------------------------------------------------------------
    def on_nmt(self, command: int) -> None:
        """Apply an NMT command addressed to this node (or to all)."""
        if command == p.NMT_RESET_NODE:
            self.boot()
            return
        if command == p.NMT_RESET_COMM:
            self.boot(comm_only=True)
            return
        if not self.configured:
            return
        states: dict[int, p.NmtState] = {p.NMT_START: p.NmtState.OPERATIONAL, p.NMT_STOP: p.NmtState.STOPPED,
                                         p.NMT_PREOP: p.NmtState.PREOPERATIONAL}
        new = states.get(command)
        if new is None or new == self.nmt:
            return
        old = self.nmt
        self.nmt = new
        self._event("nmt", f"{old.name.lower()} -> {new.name.lower()}")
        if old == p.NmtState.OPERATIONAL and self.state is State.OPERATION_ENABLED:
            self._take(State.QUICK_STOP_ACTIVE, 11)  # lost its cyclic master: stop on the ramp
        if new == p.NmtState.OPERATIONAL:
            self.last_sync = None
            self.sync_lost = False
            for t in self.tpdos:
                t.armed, t.count = True, 0

    # --- heartbeat -------------------------------------------------------------------------------
    def _rebuild_consumers(self) -> None:
        old = {entry[0]: entry for entry in getattr(self, "consumers", [])}
        out = []
        for sub in range(1, 5):
            node, ms = p.decode_consumer_heartbeat(int(self.od.get((0x1016, sub), 0)))
            if node and ms:
                prev = old.get(node)
                out.append([node, ms / 1000.0, prev[2] if prev else None, False])
        self.consumers = out

    def consumer_nodes(self) -> list[int]:
        """Nodes whose heartbeat this drive watches (0x1016)."""
        return [entry[0] for entry in self.consumers]

    def on_heartbeat(self, node: int, data: bytes) -> None:
        """A heartbeat of `node` seen on the bus: re-arm its 0x1016 consumer entry."""
        now = self.clock()
        for entry in self.consumers:
            if entry[0] == node:
                entry[2] = now
                entry[3] = False

    # --- SYNC / PDO -------------------------------------------------------------------------------
    @property
    def interpolation_period_s(self) -> float:
        """0x60C2 (mantissa·10^exponent s); 0x1006 if that is zero; 10 ms if both are."""
        t = self.interp_mantissa * 10.0 ** self.interp_exponent
        if t > 0:
            return t
        if self.cycle_period_us > 0:
            return self.cycle_period_us / 1e6
        return 0.01

    def on_rpdo(self, n: int, data: bytes) -> None:
        """An RPDO on this drive's COB-ID: latched for the next SYNC (types 0–240) or applied now."""
        if self.nmt != p.NmtState.OPERATIONAL:
            return
        slot = self.rpdos[n - 1]
        if slot.codec is None or len(data) != slot.codec.size:
            self._emcy(p.EMCY_PDO_LENGTH, p.ERR_REG_COMMUNICATION, fault=False)
            return
        if slot.ttype <= p.TT_SYNC_MAX:
            slot.pending = data
        else:
            self._apply_rpdo(slot, data)

    def _apply_rpdo(self, slot: _Rpdo, data: bytes) -> None:
        values = slot.codec.unpack(data)  # type: ignore[union-attr]  # a valid RPDO has its codec
        cw_seen = False
        for attr, v in zip(slot.attrs, values):
            if attr == "controlword":
                cw_seen = True
            elif attr == "mode":
                if v not in SUPPORTED_MODES:
                    continue
                self._set_mode(v)
                continue
            setattr(self, attr, v)
        if cw_seen:
            self.write_controlword(values[slot.attrs.index("controlword")])

    def on_sync(self, out: list[tuple[int, bytes]], counter: int = 0) -> None:
        """SYNC (`counter`: its counter byte, 0 without): latch RPDOs, run one interpolation period of
        motion, append due TPDOs to `out` (a synchronous TPDO with a start value waits, where 0x1019 > 1,
        for the SYNC whose counter equals it and counts its type-n SYNCs from that one, CiA 301).

        Fast path for the cyclic case (operation enabled in CSP, controlword keeps it there): the
        RPDO latch skips the generic bookkeeping, with the same result bit for bit; the motion step is
        one code path either way (`_integrate` → `_csp_step`)."""
        if self.nmt != _NMT_OPERATIONAL or not self.powered:
            return
        now = self.clock()
        self.last_sync = now
        self.sync_lost = False
        fast = self.fast_sync and self.slow_down is None   # a slow-down ramp is the general path's
        for slot in self.rpdos:
            data = slot.pending
            if data is not None:
                slot.pending = None
                if fast and self.state is _OE and self.mode_display == 8 and not slot.has_mode:
                    values = slot.codec.unpack(data)  # type: ignore[union-attr]  # a valid RPDO has its codec
                    cw_at = slot.cw_at
                    if cw_at < 0 or values[cw_at] & 0x0F == 0x0F:
                        # enable operation kept in CSP: no transition, no mode bits (see write_controlword);
                        # the outputs are recomputed after the motion step below
                        for i, attr in slot.plain:
                            setattr(self, attr, values[i])
                        if cw_at >= 0:
                            cw = values[cw_at]
                            self.controlword = cw
                            self.prev_controlword = cw
                        continue
                self._apply_rpdo(slot, data)
        # interpolation_period_s, inlined
        dt = self.interp_mantissa * 10.0 ** self.interp_exponent
        if not dt > 0:
            dt = self.cycle_period_us / 1e6 if self.cycle_period_us > 0 else 0.01
        self._integrate(dt)
        self.last_motion_wall = now
        if self.tpdo_silent:
            return
        for t in self.tpdos:
            if not t.valid:
                continue
            tt = t.ttype
            if 1 <= tt <= _TT_SYNC_MAX:
                if t.armed:
                    if t.start and self.sync_overflow > 1 and counter != t.start:
                        continue
                    t.armed = False
                t.count += 1
                if t.count < tt:
                    continue
                t.count = 0
                data = t.codec.pack(*t.getter(self))  # type: ignore[union-attr,misc]  # a valid TPDO has both
            else:
                data = t.codec.pack(*t.getter(self))  # type: ignore[union-attr,misc]  # a valid TPDO has both
                if data == t.last:
                    continue
            t.last = data
            t.last_sent = now
            out.append((t.cob_id, data))

    def _csp_step(self, dt: float) -> None:
        """One interpolation period in OPERATION ENABLED, CSP: the target clamped to the software limits,
        the axis's CSP step, the following-error watch and the outputs. The one code path of every
        SYNC in CSP, whichever way the RPDOs were latched."""
        self.motion_time += dt
        self.axis.csp_step(self._clamp(float(self.target_position)), dt)
        self._check_following_error()
        self._update_outputs()

    def _event_tpdos(self, now: float) -> None:
        if self.nmt != p.NmtState.OPERATIONAL or self.tpdo_silent:
            return
        for t in self.tpdos:
            if not t.valid or t.ttype < 254:
                continue
            data = t.codec.pack(*t.getter(self))  # type: ignore[union-attr,misc]  # a valid TPDO has both
            timer_due = t.event_ms and now - t.last_sent >= t.event_ms / 1000.0
            if data != t.last or timer_due:
                t.last = data
                t.last_sent = now
                self.send(t.cob_id, data)

    def _mapping(self, map_index: int) -> list[tuple[int, int, int]]:
        n = int(self.od[(map_index, 0)])
        return [p.decode_map_entry(int(self.od[(map_index, s)])) for s in range(1, n + 1)]

    def _codec_for(self, mapping: list[tuple[int, int, int]]) -> tuple[p.PdoCodec, tuple[str, ...]]:
        entries = []
        attrs = []
        for index, sub, bits in mapping:
            e = self.entries[(index, sub)]
            entries.append((index, sub, bits, e.dtype in ob.SIGNED))
            attrs.append(e.attr or "")
        return p.PdoCodec(entries), tuple(attrs)

    def _rebuild_rpdo(self, n: int) -> None:
        slot = self.rpdos[n - 1]
        comm = p.rpdo_comm_index(n)
        cob = int(self.od[(comm, 1)])
        slot.cob_id = cob & p.COB_ID_MASK
        slot.valid = not cob & p.COB_ID_INVALID
        slot.ttype = int(self.od[(comm, 2)])
        slot.codec, slot.attrs = self._codec_for(self._mapping(p.rpdo_map_index(n)))
        slot.cw_at = slot.attrs.index("controlword") if "controlword" in slot.attrs else -1
        slot.plain = tuple((i, a) for i, a in enumerate(slot.attrs) if a not in ("controlword", "mode"))
        slot.has_mode = "mode" in slot.attrs
        slot.pending = None

    def _rebuild_tpdo(self, n: int) -> None:
        slot = self.tpdos[n - 1]
        comm = p.tpdo_comm_index(n)
        cob = int(self.od[(comm, 1)])
        slot.cob_id = cob & p.COB_ID_MASK
        slot.valid = not cob & p.COB_ID_INVALID
        slot.ttype = int(self.od[(comm, 2)])
        slot.event_ms = int(self.od[(comm, 5)])
        slot.start = int(self.od.get((comm, 6), 0))
        slot.armed = True
        slot.codec, attrs = self._codec_for(self._mapping(p.tpdo_map_index(n)))
        if len(attrs) > 1:
            slot.getter = attrgetter(*attrs)
        elif attrs:
            first = attrgetter(attrs[0])
            slot.getter = lambda obj: (first(obj),)
        else:
            slot.getter = lambda obj: ()
        slot.valid = slot.valid and bool(attrs)
        slot.count = 0
        slot.last = None

    def rx_cob_ids(self) -> dict[int, Callable[[bytes], None]]:
        """COB-IDs this drive consumes (valid RPDOs and its SDO request id) with their handlers; none while
        unconfigured (LSS frames reach every drive through the network)."""
        if not self.configured:
            return {}
        routes: dict[int, Callable[[bytes], None]] = {p.sdo_rx_cob_id(self.node): self.on_sdo}
        for slot in self.rpdos:
            if slot.valid:
                def route(data: bytes, n: int = slot.n) -> None:
                    self.on_rpdo(n, data)
                routes[slot.cob_id] = route
        return routes

    def on_sdo(self, data: bytes) -> None:
        """An SDO request (0x600+n); answered now, or later under the slow-SDO fault."""
        if self.nmt == p.NmtState.STOPPED or not self.powered:
            return
        self.sdo.on_request(data)

    # --- the 402 machine ---------------------------------------------------------------------------
    def write_controlword(self, cw: int) -> None:
        """New controlword (from RPDO or SDO): take up to two transitions (0x0F from READY TO SWITCH ON
        is 'switch on + enable operation': 3 then 4), then the mode-specific bits."""
        prev = self.prev_controlword
        self.controlword = cw
        self.slow_down = None          # a new command ends a slow-down in progress (enable again: it goes on)
        for _ in range(2):
            new, number = c.apply_controlword(self.state, cw, prev, quick_stop_option=self.quick_stop_option)
            if number is None:
                break
            if self._slows_down(number):
                self.slow_down = (new, number)
                self._event("402", f"{c.transition_text(number)}: after the slow-down ramp (0x6084)")
                break
            self._take(new, number)
            prev = cw  # the fault-reset edge is consumed
        if self.state is State.OPERATION_ENABLED:
            self._mode_bits(cw, self.prev_controlword)
        self.prev_controlword = cw
        self._update_outputs()

    def _slows_down(self, number: int) -> bool:
        """Transition 8 (shutdown, 0x605B) or 5 (disable operation, 0x605C) from a moving axis with
        option 1: the slow-down ramp (0x6084) first, then the transition (`_integrate`); 0 takes it at
        once, torque off."""
        option = {8: self.shutdown_option, 5: self.disable_operation_option}.get(number)
        return option is not None and int(option) == 1 and self.axis.velocity != 0.0

    def _take(self, new: State, number: int) -> None:
        old = self.state
        self.state = new
        self._event("402", c.transition_text(number))
        if new is State.OPERATION_ENABLED:
            # no jump on enable: the demand and the target are where the axis is
            self.axis.freeze()
            if self.mode_display != int(c.Mode.PROFILE_POSITION):
                self.target_position = self._pos_now()
            self.fe_since = None
            self.pp_active = False
            self.pp_reached = True
            self.homing_phase = ""
            self.limit_active = False
        elif (old is State.OPERATION_ENABLED and new is not State.QUICK_STOP_ACTIVE
              and new is not State.FAULT_REACTION_ACTIVE):
            self.axis.freeze()
        elif new is State.SWITCH_ON_DISABLED and number == 15:
            self.error_code = 0
            self.error_register = 0
            self._emcy(p.EMCY_NO_ERROR, 0, fault=False)
        if new is State.QUICK_STOP_ACTIVE and c.quick_stop_ramp(self.quick_stop_option) == "none":
            self.axis.freeze()
            done, t12 = c.on_quick_stop_complete(new, self.quick_stop_option)
            if t12 is not None:
                self.state = done
                self._event("402", c.transition_text(t12))

    def fault(self, code: int, register_bits: int = 0, data: bytes = b"") -> None:
        """A drive fault: EMCY `code`, error code 0x603F, transition 13 and the fault reaction (stop on
        the quick-stop ramp), then FAULT (14). Ignored while already in fault."""
        if self.state is State.FAULT or self.state is State.FAULT_REACTION_ACTIVE:
            return
        self.error_code = code
        self._emcy(code, register_bits, data=data, fault=True)
        moving = self.state in _ENABLED_LIKE and self.axis.velocity != 0.0
        self.state, n13 = c.on_fault(self.state)
        self._event("402", c.transition_text(n13))  # type: ignore[arg-type]  # not in fault yet: a transition
        self._event("fault", f"0x{code:04X} {p.emcy_text(code)}")
        if not moving:
            self.axis.freeze()
            self.state, n14 = c.on_fault_reaction_complete(self.state)
            self._event("402", c.transition_text(n14))  # type: ignore[arg-type]  # from FAULT_REACTION_ACTIVE: one
        self._update_outputs()

    def abort_connection(self, data: bytes) -> None:
        """A communication error (a 0x1016 consumer timed out): EMCY 0x8130, then what 0x6007 (abort
        connection option) says: 0 nothing, 1 fault (the fault reaction), 2 disable voltage, 3 quick stop;
        and what 0x1029:1 (error behaviour) says of the NMT state: 0 pre-operational, 1 none, 2 stopped."""
        option = int(self.abort_connection_option)
        if option:
            self.error_code = p.EMCY_HEARTBEAT
        if option == 1:
            self.fault(p.EMCY_HEARTBEAT, p.ERR_REG_COMMUNICATION, data=data)
        else:
            self._emcy(p.EMCY_HEARTBEAT, p.ERR_REG_COMMUNICATION, data=data, fault=False)
            if option == 2 and self.state in _ENABLED_LIKE:
                self._take(State.SWITCH_ON_DISABLED, 9)       # torque off at once
            elif option == 3 and self.state is State.OPERATION_ENABLED:
                self._take(State.QUICK_STOP_ACTIVE, 11)
            self._update_outputs()
        if self.nmt == p.NmtState.OPERATIONAL and int(self.error_behaviour) in (0, 2):
            self.on_nmt(p.NMT_PREOP if int(self.error_behaviour) == 0 else p.NMT_STOP)

    def _emcy(self, code: int, register_bits: int, *, data: bytes = b"", fault: bool) -> None:
        if fault or code:
            self.error_register |= register_bits | p.ERR_REG_GENERIC
            hist = [int(self.od.get((0x1003, s), 0)) for s in range(1, 9)]
            hist = [code] + hist[:7]
            for s, v in enumerate(hist, 1):
                self.od[(0x1003, s)] = v
            self.od[(0x1003, 0)] = min(8, int(self.od.get((0x1003, 0), 0)) + 1)
        cob = int(self.od.get((0x1014, 0), p.emcy_cob_id(self.node)))
        if not cob & p.COB_ID_INVALID and self.nmt != p.NmtState.STOPPED:
            self.send(cob & p.COB_ID_MASK, p.encode_emcy(code, self.error_register, data))
        self._event("emcy", f"0x{code:04X} reg 0x{self.error_register:02X} {p.emcy_text(code)}")

    def _set_mode(self, mode: int) -> None:
        if mode == self.mode and mode == self.mode_display:
            return
        self.mode = mode
        self.mode_display = mode
        self.pp_active = False
        self.homing_phase = ""
        if self.state is State.OPERATION_ENABLED:
            self.axis.velocity = 0.0
            self.target_position = self._pos_now() if mode == int(c.Mode.CYCLIC_SYNC_POSITION) else self.target_position

    def _mode_bits(self, cw: int, prev: int) -> None:
        rising = cw & 0x10 and not prev & 0x10
        if self.mode_display == int(c.Mode.PROFILE_POSITION):
            if rising:
                target = float(self.target_position)
                if cw & c.CW_PP_RELATIVE:
                    target += self.pp_target if self.pp_active else float(self._pos_now())
                self.pp_target = self._clamp(target)
                self.pp_active = True
                self.pp_reached = False
                self.pp_ack = True
            elif not cw & 0x10:
                self.pp_ack = False
        elif self.mode_display == int(c.Mode.HOMING) and rising:
            self._start_homing()

    # --- homing ----------------------------------------------------------------------------------
    def _start_homing(self) -> None:
        method = self.homing_method
        self.homing_attained = False
        self.homing_error = False
        if method not in HOMING_METHODS:
            self.homing_phase = "error"
            self.homing_error = True
            self._event("homing", f"method {method} not supported")
            return
        if method in (35, 37):
            self._set_home_here()
            return
        switch = self.params.neg_switch if method == 17 else self.params.pos_switch
        if switch is None:
            self.homing_phase = "error"
            self.homing_error = True
            self._event("homing", f"method {method}: no limit switch on this axis")
            return
        self.homing_phase = "search"

    def _set_home_here(self) -> None:
        shift = self.home_offset - self.axis.actual
        self.axis.shift(shift)
        self.encoder_offset += shift
        self.homing_phase = "done"
        self.homing_attained = True
        self._event("homing", f"homed: position actual = {self.home_offset}")

    def _homing_step(self, dt: float) -> None:
        method = self.homing_method
        sign = -1.0 if method == 17 else 1.0
        acc = float(self.homing_acceleration) or self.params.amax
        if self.homing_phase == "search":
            self.axis.velocity_step(sign * self.homing_speed_switch, acc, dt)
            if self._switch_active(method):
                self.homing_phase = "release"
        elif self.homing_phase == "release":
            self.axis.velocity_step(-sign * self.homing_speed_zero, acc, dt)
            if not self._switch_active(method):
                self.axis.velocity = 0.0
                self.axis.demand = self.axis.actual
                self._set_home_here()
        else:
            self.axis.hold(dt)

    def _physical(self) -> float:
        return self.axis.actual - self.encoder_offset

    def _switch_active(self, method: int) -> bool:
        x = self._physical()
        if method == 17:
            return self.params.neg_switch is not None and x <= self.params.neg_switch
        return self.params.pos_switch is not None and x >= self.params.pos_switch

    # --- motion ----------------------------------------------------------------------------------
    def _pos_now(self) -> int:
        return int(round(self.axis.actual))

    def _clamp(self, target: float) -> float:
        lo, hi = self.limit_min, self.limit_max
        if lo < hi:
            if target < lo:
                self.limit_active = True
                return float(lo)
            if target > hi:
                self.limit_active = True
                return float(hi)
        self.limit_active = False
        return target

    def _integrate(self, dt: float) -> None:
        state = self.state
        if state is _OE and self.slow_down is None and self.mode_display == 8:
            self._csp_step(dt)
            return
        axis = self.axis
        self.motion_time += dt
        if state is State.OPERATION_ENABLED and self.slow_down is not None:
            if axis.stop_step(float(self.profile_deceleration), dt):
                self._take(*self.slow_down)
                self.slow_down = None
        elif state is State.OPERATION_ENABLED:
            mode = self.mode_display
            if mode == 1:
                if self.pp_active and not self.controlword & c.CW_BIT_HALT:
                    if axis.profile_step(self.pp_target, float(self.profile_velocity),
                                         float(self.profile_acceleration), float(self.profile_deceleration), dt):
                        self.pp_active = False
                        self.pp_reached = True
                elif self.controlword & c.CW_BIT_HALT:
                    axis.stop_step(float(self.profile_deceleration), dt)
                else:
                    axis.hold(dt)
            elif mode == 6:
                self._homing_step(dt)
            else:
                axis.hold(dt)
            self._check_following_error()
        elif state is State.QUICK_STOP_ACTIVE:
            ramp = c.quick_stop_ramp(self.quick_stop_option)
            decel = {"profile": float(self.profile_deceleration), "none": 0.0}.get(
                ramp, float(self.quick_stop_deceleration))
            if axis.stop_step(decel, dt) and not c.quick_stop_stays(self.quick_stop_option):
                self.state, t12 = c.on_quick_stop_complete(state, self.quick_stop_option)
                if t12 is not None:
                    self._event("402", c.transition_text(t12))
                    axis.freeze()
        elif state is State.FAULT_REACTION_ACTIVE:
            # 0x605E: 0 torque off at once, 1 the slow-down ramp (0x6084), 2-4 the quick-stop ramp (0x6085)
            option = int(self.fault_reaction_option)
            decel = 0.0 if option == 0 else float(
                self.profile_deceleration if option == 1 else self.quick_stop_deceleration)
            if axis.stop_step(decel, dt):
                self.state, t14 = c.on_fault_reaction_complete(state)
                self._event("402", c.transition_text(t14))  # type: ignore[arg-type]  # from FAULT_REACTION_ACTIVE: one
                axis.freeze()
        else:
            axis.freeze()
        self._update_outputs()

    def _check_following_error(self) -> None:
        window = self.following_error_window
        fe = self.axis.demand - self.axis.actual
        if window != 0xFFFFFFFF and abs(fe) > window:
            if self.fe_since is None:
                self.fe_since = self.motion_time
            elif self.motion_time - self.fe_since >= self.following_error_timeout_ms / 1000.0 - 1e-9:
                self.fault(p.EMCY_FOLLOWING_ERROR, p.ERR_REG_MANUFACTURER,
                           data=struct.pack("<i", int(fe))[:4])
        else:
            self.fe_since = None

    def _update_outputs(self) -> None:
        """The objects the drive reports (positions, velocity, following error, torque, digital inputs,
        statusword) from its axis and state; in CSP the statusword of the few bit sets it takes, memoised."""
        axis = self.axis
        pos = int(round(axis.actual))
        demand = int(round(axis.demand))
        self.position_actual = pos
        self.position_demand = demand
        self.velocity_actual = int(axis.velocity)
        self.following_error = demand - pos
        amax = self.params.amax
        if amax:
            tq = int(1000.0 * axis.accel / amax)
            self.torque_actual = -3000 if tq < -3000 else (3000 if tq > 3000 else tq)
        else:
            self.torque_actual = 0
        x = axis.actual - self.encoder_offset
        prm = self.params
        di = 0
        if prm.neg_switch is not None and x <= prm.neg_switch:
            di |= _DI_NEG
        if prm.pos_switch is not None and x >= prm.pos_switch:
            di |= _DI_POS
        self.digital_inputs = di
        if self.state is _OE and self.mode_display == 8:
            self.statusword = self._csp_statusword(pos)
            return
        extra = c.SW_VOLTAGE_ENABLED | c.SW_REMOTE
        state = self.state
        if self.error_register & ~p.ERR_REG_GENERIC and state is not State.FAULT:
            extra |= c.SW_WARNING
        if self.limit_active:
            extra |= c.SW_INTERNAL_LIMIT
        if state is State.OPERATION_ENABLED:   # CSP (mode 8): `_csp_statusword`
            mode = self.mode_display
            if mode == 1:
                if self.pp_ack:
                    extra |= c.SW_PP_SETPOINT_ACK
                if (self.pp_reached and abs(self.pp_target - pos) <= self.position_window
                        or not self.pp_active and self.pp_reached):
                    extra |= c.SW_TARGET_REACHED
                if self.fe_since is not None:
                    extra |= c.SW_PP_FOLLOWING_ERROR
            elif mode == 6:
                if self.homing_attained:
                    extra |= c.SW_HOMING_ATTAINED | c.SW_HOMING_TARGET_REACHED
                if self.homing_error:
                    extra |= c.SW_HOMING_ERROR | c.SW_HOMING_TARGET_REACHED
        elif state is State.QUICK_STOP_ACTIVE and axis.velocity == 0.0:
            extra |= c.SW_TARGET_REACHED
        self.statusword = c.encode_statusword(state, extra)

    def _csp_statusword(self, pos: int) -> int:
        """The statusword in OPERATION ENABLED, CSP: memoised per set of extra bits (a handful)."""
        extra = _CSP_EXTRA
        if self.error_register & _NOT_GENERIC:
            extra |= _SW_WARNING
        if self.limit_active:
            extra |= _SW_INTERNAL_LIMIT
        if self.fe_since is not None:
            extra |= _SW_CSP_FE
        if abs(self.target_position - pos) <= self.position_window:
            extra |= _SW_TARGET_REACHED
        word = _OE_STATUSWORD.get(extra)
        if word is None:
            word = _OE_STATUSWORD[extra] = c.encode_statusword(_OE, extra)
        return word

    # --- timers ----------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Timers at clock time `now`: heartbeat producer, 0x1016 consumers, SYNC-loss watch,
        motion between SYNCs (PP, homing, stop ramps without a SYNC), event TPDOs, delayed SDO."""
        if not self.powered or not self.configured:
            return
        if self.heartbeat_ms and now >= self.hb_next:
            period = self.heartbeat_ms / 1000.0
            self.hb_next = self.hb_next + period if now - self.hb_next < period else now + period
            if not self.heartbeat_silent:
                self.send(p.heartbeat_cob_id(self.node), p.encode_heartbeat(self.nmt))
        for entry in self.consumers:
            seen = entry[2]
            if seen is not None and not entry[3] and now - seen > entry[1]:
                entry[3] = True
                self._event("heartbeat", f"consumer timeout: node {entry[0]} silent for > {entry[1] * 1000:.0f} ms")
                self.abort_connection(bytes([entry[0]]))
        if (self.nmt == p.NmtState.OPERATIONAL and self.last_sync is not None and not self.sync_lost
                and self.sync_loss_periods and self.cycle_period_us
                and self.state is State.OPERATION_ENABLED
                and now - self.last_sync > self.sync_loss_periods * self.cycle_period_us / 1e6):
            self.sync_lost = True
            self._event("sync", f"SYNC lost: none for > {self.sync_loss_periods} x {self.cycle_period_us} us")
            self.fault(p.EMCY_HEARTBEAT, p.ERR_REG_COMMUNICATION, data=b"SYNC")
        dt = self.interpolation_period_s
        if now - self.last_motion_wall > 2.0 * dt:
            steps = min(int((now - self.last_motion_wall) / dt), 1000)
            moving = self.state in _ENABLED_LIKE
            for _ in range(steps if moving else 0):
                self._integrate(dt)
            self.last_motion_wall += steps * dt
            if now - self.last_motion_wall > 2.0 * dt:
                self.last_motion_wall = now
        self._event_tpdos(now)
        self.sdo.tick(now)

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

    def _write_comm_param(self, entry: ob.Entry, value: int | str) -> int:
        return self._write_pdo_comm(entry, int(value))

    def _write_map_param(self, entry: ob.Entry, value: int | str) -> int:
        return self._write_pdo_map(entry, int(value))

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

    def _write_controlword_sdo(self, entry: ob.Entry, value: int | str) -> int:
        self.write_controlword(int(value))
        return 0

    def _write_pdo_comm(self, entry: ob.Entry, value: int) -> int:
        index, sub = entry.index, entry.sub
        rx = index < 0x1800
        n = index - (0x1400 if rx else 0x1800) + 1
        cur = int(self.od[(index, 1)])
        valid_now = not cur & p.COB_ID_INVALID
        if sub == 1:
            if value & p.COB_ID_EXTENDED or (value & p.COB_ID_MASK) == 0:
                return p.SDO_ABORT_INVALID_VALUE
            if valid_now and not value & p.COB_ID_INVALID and (value & p.COB_ID_MASK) != (cur & p.COB_ID_MASK):
                return p.SDO_ABORT_INVALID_VALUE  # CiA 301: change the id only while the PDO is invalid
            mapped = int(self.od[((0x1600 if rx else 0x1A00) + n - 1, 0)])
            if not value & p.COB_ID_INVALID and mapped == 0:
                return p.SDO_ABORT_PARAM_INCOMPATIBLE
        elif sub == 2:
            ok = value <= p.TT_SYNC_MAX or value in (254, 255)
            if not ok:
                return p.SDO_ABORT_INVALID_VALUE
        self.od[(index, sub)] = value
        (self._rebuild_rpdo if rx else self._rebuild_tpdo)(n)
        if self.on_reroute and sub == 1:
            self.on_reroute()
        return 0

    def _write_pdo_map(self, entry: ob.Entry, value: int) -> int:
        index, sub = entry.index, entry.sub
        rx = index < 0x1A00
        n = index - (0x1600 if rx else 0x1A00) + 1
        comm = (0x1400 if rx else 0x1800) + n - 1
        if not int(self.od[(comm, 1)]) & p.COB_ID_INVALID:
            return p.SDO_ABORT_UNSUPPORTED_ACCESS  # remap only while the PDO is invalid (bit 31 set)
        if sub == 0:
            if value > 8:
                return p.SDO_ABORT_VALUE_HIGH
            total = 0
            for s in range(1, value + 1):
                raw = int(self.od[(index, s)])
                if raw == 0:
                    return p.SDO_ABORT_PARAM_INCOMPATIBLE
                total += raw & 0xFF
            if total > 64:
                return p.SDO_ABORT_PDO_LENGTH
            self.od[(index, 0)] = value
            (self._rebuild_rpdo if rx else self._rebuild_tpdo)(n)
            return 0
        if int(self.od[(index, 0)]) != 0:
            return p.SDO_ABORT_UNSUPPORTED_ACCESS  # entries only while sub0 = 0
        if value:
            obj_index, obj_sub, bits = p.decode_map_entry(value)
            target = self.entries.get((obj_index, obj_sub))
            if target is None:
                return p.SDO_ABORT_NO_OBJECT if obj_index not in self.object_index else p.SDO_ABORT_NO_SUBINDEX
            if not target.mappable or not target.attr:
                return p.SDO_ABORT_NOT_MAPPABLE
            if rx and target.access not in ("rw", "wo"):
                return p.SDO_ABORT_NOT_MAPPABLE
            if bits != target.bits:
                return p.SDO_ABORT_PARAM_INCOMPATIBLE
        self.od[(index, sub)] = value
        return 0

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
