"""The PDOs of a simulated drive: their communication and mapping parameters (0x1400-0x1A03) as SDO
writes check them, the codecs built from the maps, RPDOs latched until SYNC or applied at once, and on
SYNC one interpolation period of motion and the due synchronous TPDOs; event-driven TPDOs from `tick`."""
from __future__ import annotations

from collections.abc import Callable
from operator import attrgetter
from typing import TYPE_CHECKING, Any

from drivers import protocol as p
from drivers.cia402 import State
from drivers.sim import objects as ob
from drivers.sim.cia402_slave import SUPPORTED_MODES, Cia402Slave

# constants of the SYNC fast path (on_sync's RPDO latch)
_OE = State.OPERATION_ENABLED
_NMT_OPERATIONAL = p.NmtState.OPERATIONAL
_TT_SYNC_MAX = p.TT_SYNC_MAX


class _Pdo:
    """What every PDO of the drive has: its number, communication parameter and codec."""

    __slots__ = ("n", "cob_id", "valid", "ttype", "codec")

    def __init__(self, n: int) -> None:
        self.n = n
        self.cob_id = 0
        self.valid = False
        self.ttype = 1
        self.codec: p.PdoCodec | None = None


class _Rpdo(_Pdo):
    """One RPDO as the drive uses it, rebuilt from 0x1400+n-1 and 0x1600+n-1 (`_rebuild_rpdo`)."""

    __slots__ = ("attrs", "pending", "cw_at", "plain", "has_mode")

    def __init__(self, n: int) -> None:
        super().__init__(n)
        self.attrs: tuple[str, ...] = ()
        self.pending: bytes | None = None
        # fast-path view of attrs (set with them in _rebuild_rpdo)
        self.cw_at = -1  # index of the first "controlword" in attrs, -1 if not mapped
        self.plain: tuple[tuple[int, str], ...] = ()  # (index, attr) of the others except "mode"
        self.has_mode = False


class _Tpdo(_Pdo):
    """One TPDO as the drive uses it, rebuilt from 0x1800+n-1 and 0x1A00+n-1 (`_rebuild_tpdo`)."""

    __slots__ = ("getter", "count", "last", "event_ms", "last_sent", "start", "armed")

    def __init__(self, n: int) -> None:
        super().__init__(n)
        self.getter: Callable[[object], tuple[Any, ...]] | None = None
        self.count = 0
        self.last: bytes | None = None
        self.event_ms = 0
        self.last_sent = 0.0
        self.start = 0          # SYNC start value (0x18xx:6): with a counter, count from the SYNC carrying it
        self.armed = True       # not yet counting since it became valid or the node operational


class PdoSlave(Cia402Slave):
    """The drive's process data: RPDOs into its 402 objects, TPDOs out of them, both on SYNC (or on
    arrival / on change). `on_sync` is the cyclic hot path."""

    fast_sync = True  # False: every SYNC takes the general path (benchmark baseline, cross-checks)

    rpdos: list[_Rpdo]
    tpdos: list[_Tpdo]
    last_sync: float | None         # clock time of the last SYNC in OPERATIONAL (the SYNC-loss watch)
    sync_lost: bool
    last_motion_wall: float         # clock time up to which the motion has been integrated

    if TYPE_CHECKING:
        def on_sdo(self, data: bytes) -> None: ...   # SimDrive's (slave.py): the SDO server's route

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

    def _restart_sync(self) -> None:
        """On entering OPERATIONAL: the SYNC-loss watch waits for a first SYNC, and the synchronous TPDOs
        count their SYNCs (and wait for a start value, 0x18xx:6) afresh."""
        self.last_sync = None
        self.sync_lost = False
        for t in self.tpdos:
            t.armed, t.count = True, 0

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

    # --- maps and codecs -------------------------------------------------------------------------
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

    def _read_comm(self, slot: _Pdo, comm: int) -> None:
        """A PDO's communication parameter (`comm`:1 COB-ID and its valid bit, :2 transmission type)."""
        cob = int(self.od[(comm, 1)])
        slot.cob_id = cob & p.COB_ID_MASK
        slot.valid = not cob & p.COB_ID_INVALID
        slot.ttype = int(self.od[(comm, 2)])

    def _rebuild_rpdo(self, n: int) -> None:
        slot = self.rpdos[n - 1]
        self._read_comm(slot, p.rpdo_comm_index(n))
        slot.codec, slot.attrs = self._codec_for(self._mapping(p.rpdo_map_index(n)))
        slot.cw_at = slot.attrs.index("controlword") if "controlword" in slot.attrs else -1
        slot.plain = tuple((i, a) for i, a in enumerate(slot.attrs) if a not in ("controlword", "mode"))
        slot.has_mode = "mode" in slot.attrs
        slot.pending = None

    def _rebuild_tpdo(self, n: int) -> None:
        slot = self.tpdos[n - 1]
        comm = p.tpdo_comm_index(n)
        self._read_comm(slot, comm)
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

    # --- SDO writes of the communication and mapping parameters ----------------------------------------
    def _write_comm_param(self, entry: ob.Entry, value: int | str) -> int:
        return self._write_pdo_comm(entry, int(value))

    def _write_map_param(self, entry: ob.Entry, value: int | str) -> int:
        return self._write_pdo_map(entry, int(value))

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
