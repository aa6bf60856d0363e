"""The cyclic exchange: per SYNC, RPDO1 ×n, SYNC, then TPDOs collected until all are in or a deadline passes.

It owns the bus while it runs (the only reader): frames that are not our TPDOs (EMCY, heartbeat,
SDO, someone else's SYNC/RPDO) go to the master's dispatcher in this same thread, without a copy.
Targets are validated (integer counts within each node's software limits) and never clamped.

A window ends at the deadline, but frames already received by then are still read, and a TPDO1 among
them whose bus timestamp lies inside the window counts as in time: if this thread was held up (a host
stall), the drives still answered in time. The first TPDO1 stamped after the deadline ends that drain.

A TPDO1 that misses its deadline is owed: the next TPDO1 of that node is taken as that late answer
(frames of one node keep their order; up to OWED_MAX SYNCs are remembered) and the one after all
owed ones as this cycle's. If the window ends with only owed answers, the last is used but flagged
`ambiguous` (a frame may have been lost instead); the caller, which can predict the positions of
this and the previous SYNCs, may `reclassify_stale` it. The SYNC's own send time (the master's
clock) and its gap to the previous SYNC are reported, so a late SYNC (host stall) is seen where it
happened.

"RPDO1", "TPDO1" and "TPDO2" name the roles of the default PDO layout (docs/design.md, Protocol
use; controlword + target; statusword + position actual; following error + torque); on a drive
with fixed maps they are whichever PDOs carry those objects, in the drive's field order
(`use_layouts`, drivers/pdo.py `NodeLayout`).
"""
from __future__ import annotations

import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from drivers.attribution import DUPLICATE, LATE, OWED_MAX, owe_missing, take_held, tpdo1_between, tpdo1_in_window
from drivers.busgroup import group_of
from drivers.cia402 import State, decode_statusword
from drivers.errors import TargetError
from drivers.events import Event, EventKind, EventStream
from drivers.pdo import NodeLayout, default_layout, phases
from drivers.protocol import SYNC_COB_ID

_FAULT_STATES = (State.FAULT, State.FAULT_REACTION_ACTIVE)
_U32_INTO = struct.Struct("<I").pack_into


def _packed(buf: bytearray, offset: int, x: int, y: int) -> None:
    """The pack step of RPDOs packed already (mixed layouts: `CyclicExchange._pack_each`)."""


@dataclass(slots=True)
class CycleResult:
    """What one SYNC cycle brought back, one entry per node in `nodes` order."""

    cycle: int
    time_s: float
    statuswords: np.ndarray       # uint16
    positions: np.ndarray         # int32, counts (last received if missing)
    following_errors: np.ndarray  # int32, counts (latest TPDO2)
    torques: np.ndarray           # int16, per mille of rated torque (latest TPDO2)
    missing_mask: np.ndarray      # bool: TPDO1 not in by the deadline
    states: list[State]
    events: list[Event] = field(default_factory=list)
    rx_s: float = 0.0             # real time from SYNC sent to the last TPDO1 (or the deadline)
    sync_s: float = 0.0           # clock time the SYNC was handed to the bus
    sync_gap_s: float = 0.0       # clock time since the previous SYNC (0 for the first)
    sync_skew_s: float = 0.0      # drives on several buses: the last bus's SYNC after the first's (0 on one bus)
    ambiguous_mask: np.ndarray | None = None  # bool: the only TPDO1 may answer the previous SYNC

    @property
    def all_in(self) -> bool:
        """True when every TPDO1 arrived in time."""
        return not self.missing_mask.any()


@dataclass
class TpdoCounters:
    """Per-node TPDO statistics of the exchange (index = slot in `nodes`)."""

    missing: list[int]
    late: list[int]
    in_a_row: list[int]
    duplicates: list[int]
    malformed: int = 0


class CyclicExchange:
    """One bus, n drives: `exchange(controlwords, targets, now)` does one SYNC cycle and returns a CycleResult."""

    def __init__(self, bus: can.BusABC, nodes: Sequence[int], soft_limits: dict[int, tuple[int, int]],
                 dispatch: Callable[[can.Message, float], None], events: EventStream, *,
                 deadline_s: float = 0.008, missing_limit: int = 3,
                 on_cycle_end: Callable[[float], None] | None = None,
                 clock: Callable[[], float] | None = None) -> None:
        self.bus = bus
        self.nodes = tuple(nodes)
        n = len(self.nodes)
        self.n = n
        self._dispatch = dispatch
        self._events = events
        self.deadline_s = deadline_s
        self.missing_limit = missing_limit
        self._on_cycle_end = on_cycle_end
        self._clock = clock or time.perf_counter
        self._last_sync_s: float | None = None
        self._owed = [0] * n            # TPDO1s of earlier SYNCs still on their way
        self._deferred: list[Event] = []
        self._amb_run: dict[int, int] = {}   # missing-in-a-row before an ambiguous answer was accepted
        self._no_amb = np.zeros(n, dtype=bool)
        self.lo = np.array([soft_limits[x][0] for x in self.nodes], dtype=np.int64)
        self.hi = np.array([soft_limits[x][1] for x in self.nodes], dtype=np.int64)
        self._sync_msg = can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)
        self.sync_overflow = 0          # the SYNC counter's 1..N (0x1019), 0: SYNC without (use_sync_counter)
        self.decel_every = 1            # each deceleration RPDO on one SYNC in this many (set_decel_every)
        self.group = group_of(bus)      # drives on several buses: the master's BusGroup (drivers/busgroup.py)
        #: drives on several buses: the nodes on a bus after the first, whose SYNC goes out later (the skew)
        self.skewed = np.array([self.group is not None and (self.group.bus_of(x) or 0) > 0 for x in self.nodes],
                               dtype=bool)
        self.use_layouts({x: default_layout(x) for x in self.nodes})
        self.statuswords = [0] * n
        self.positions = [0] * n
        self.following_errors = [0] * n
        self.torques = [0] * n
        self.states = [State.UNKNOWN] * n
        self.counters = TpdoCounters([0] * n, [0] * n, [0] * n, [0] * n)
        self.cycle = 0
        self.send_failures = 0
        self.silent = False              # bus-off: nothing is sent (drivers/canerror.py), frames still read
        self.last_controlwords = [0] * n
        self._cycle_events: list[Event] | None = None
        self._carry: can.Message | None = None   # a TPDO1 received after a window, stamped after it
        self._unsub = events.subscribe(self._collect)

    def use_layouts(self, layouts: Mapping[int, NodeLayout]) -> None:
        """Encode and decode each node's PDOs by its layout (drivers/pdo.py), built here once: the
        cycle only looks them up. When every node has the same layout (one vendor) the cycle runs one
        codec with a fixed field order, as for the default layout; mixed layouts go node by node."""
        self.layouts = {x: layouts[x] for x in self.nodes}
        lays = [self.layouts[x] for x in self.nodes]
        self._rpdo_msgs = [can.Message(arbitration_id=lay.rpdo.cob_id, data=bytes(lay.rpdo_codec[0].size),
                                       is_extended_id=False) for lay in lays]
        self._rpdo_codecs = [(lay.rpdo_codec[0].pack_into, lay.rpdo_codec[1]) for lay in lays]
        # the quick-stop deceleration RPDO (0x6085 alone, u32) of the nodes that map one: (slot, frame)
        self._decel_msgs = [(i, can.Message(arbitration_id=lay.decel.cob_id, data=bytes(4), is_extended_id=False))
                            for i, lay in enumerate(lays) if lay.decel is not None]
        self.set_decel_every(self.decel_every)
        self._tp1 = {lay.tpdo.cob_id: i for i, lay in enumerate(lays)}                 # cob_id → slot
        self._tp1_sizes = [lay.tpdo_codec[0].size for lay in lays]
        self._tp1_codecs = [(lay.tpdo_codec[0].unpack_from, lay.tpdo_codec[1]) for lay in lays]
        self._tp2 = {lay.aux.cob_id: (i, lay.aux_codec[0].unpack_from, lay.aux_codec[0].size) + lay.aux_codec[1:]
                     for i, lay in enumerate(lays) if lay.aux is not None and lay.aux_codec is not None}
        same_r = len({(lay.rpdo_codec[0].format, lay.rpdo_codec[1]) for lay in lays}) == 1
        same_t = len({(lay.tpdo_codec[0].format, lay.tpdo_codec[1]) for lay in lays}) == 1
        # (pack_into, controlword first) / (unpack_from, position first) shared by all nodes, or None
        self._rpdo_uniform = (lays[0].rpdo_codec[0].pack_into, lays[0].rpdo_codec[1]) if same_r and lays else None
        self._tp1_uniform = (lays[0].tpdo_codec[0].unpack_from, lays[0].tpdo_codec[1] == 1) if same_t and lays else None

    def set_decel_every(self, every: int) -> None:
        """Send each deceleration RPDO on one SYNC in `every` (1: all on every SYNC): the k-th of a bus
        on the cycles where cycle mod every = k mod every, so a bus carries 1/every of them a SYNC."""
        self.decel_every = every = max(1, int(every))
        g = self.group
        bus = {self.nodes[i]: (0 if g is None else g.bus_of(self.nodes[i]) or 0) for i, _ in self._decel_msgs}
        of: dict[int, int] = {}
        for b in set(bus.values()):
            of.update(phases([x for x in bus if bus[x] == b], every))
        phase: list[list[tuple[int, can.Message]]] = [[] for _ in range(every)]
        for i, m in self._decel_msgs:   # in node order, as every SYNC's RPDO2s went before
            phase[of[self.nodes[i]]].append((i, m))
        self._decel_phase = phase
        self._rpdo_phase = [self._rpdo_msgs + [m for _, m in ph] for ph in phase]

    def use_sync_counter(self, overflow: int, counted: Sequence[bool]) -> None:
        """SYNC with a counter 1..`overflow` (0x1019) on the buses `counted` says (per member of the
        group, or the one bus), without one on the others; overflow < 2 or none counted: no counter."""
        on = overflow >= 2 and any(counted)
        self.sync_overflow = overflow if on else 0
        self._sync_msg = can.Message(arbitration_id=SYNC_COB_ID, data=bytearray(1 if on else 0), is_extended_id=False)
        if self.group is not None:
            self.group.plain_sync = {i for i, ok in enumerate(counted) if not ok} if on else set()

    def _pack_each(self, cws: list[int], tgs: list[int]) -> None:
        """RPDOs of nodes with different layouts: each packed by its own codec."""
        for m, (pack, cw_first), cw, tg in zip(self._rpdo_msgs, self._rpdo_codecs, cws, tgs):
            if cw_first:
                pack(m.data, 0, cw, tg)
            else:
                pack(m.data, 0, tg, cw)

    def _decode1(self, i: int, data: bytearray) -> tuple[int, int]:
        """(statusword, position actual) of slot i's TPDO1 by its own codec."""
        unpack, isw = self._tp1_codecs[i]
        v = unpack(data)
        return v[isw], v[1 - isw]

    def _collect(self, ev: Event) -> None:
        if self._cycle_events is not None:
            self._cycle_events.append(ev)

    def close(self) -> None:
        """Stop collecting events (the exchange is finished with)."""
        self._unsub()

    def seed(self, statuswords: Sequence[int], positions: Sequence[int]) -> None:
        """Start values (e.g. read by SDO before the first cycle), so 'hold position' is known at once."""
        self.statuswords = [int(v) for v in statuswords]
        self.positions = [int(v) for v in positions]
        self.states = [decode_statusword(v) for v in self.statuswords]

    # -- validation ---------------------------------------------------------------------------
    def validate(self, controlwords: Sequence[int] | np.ndarray,
                 targets: Sequence[int] | np.ndarray) -> tuple[list[int], list[int]]:
        """Controlwords (u16) and targets (integer counts within software limits) as lists; TargetError if not."""
        cw = np.asarray(controlwords)
        tg = np.asarray(targets)
        if cw.shape != (self.n,) or tg.shape != (self.n,):
            raise TargetError(f"exchange: need {self.n} controlwords and targets, got shapes {cw.shape} and {tg.shape}")
        if tg.dtype.kind not in "iu":
            raise TargetError(f"exchange: targets must be integer counts, got dtype {tg.dtype}")
        if cw.dtype.kind not in "iu":
            raise TargetError(f"exchange: controlwords must be integers, got dtype {cw.dtype}")
        bad = (tg < self.lo) | (tg > self.hi)
        if bad.any():
            i = int(np.argmax(bad))
            raise TargetError(f"node {self.nodes[i]}: target {int(tg[i])} counts outside software limits "
                              f"[{int(self.lo[i])}, {int(self.hi[i])}]")
        badc = (cw < 0) | (cw > 0xFFFF)
        if badc.any():
            i = int(np.argmax(badc))
            raise TargetError(f"node {self.nodes[i]}: controlword {int(cw[i])} is not a u16")
        return cw.tolist(), tg.tolist()

    # -- the cycle ---------------------------------------------------------------------------
    def _send(self, msg: can.Message, now: float) -> bool:
        if self.silent:
            return False
        try:
            self.bus.send(msg)
            return True
        except can.CanError as e:
            self.send_failures += 1
            self._events.publish(Event(now, None, EventKind.CAN_SEND_FAILED,
                                       f"send of 0x{msg.arbitration_id:03X} failed: {type(e).__name__}: {e}",
                                       {"cob_id": msg.arbitration_id, "error": type(e).__name__}))
            return False

    @property
    def decel_nodes(self) -> list[int]:
        """The nodes whose quick-stop deceleration 0x6085 goes in an RPDO every cycle."""
        return [self.nodes[i] for i, _ in self._decel_msgs]

    def validate_decels(self, decels: Sequence[int] | np.ndarray) -> list[int]:
        """Quick-stop decelerations (0x6085, counts/s², one per node) as a list; TargetError unless each is
        a whole number in 1 … 0xFFFFFFFF (0 would stop at once, a NaN is no integer)."""
        d = np.asarray(decels)
        if d.shape != (self.n,) or d.dtype.kind not in "iu":
            raise TargetError(f"exchange: need {self.n} integer decelerations, got shape {d.shape}, dtype {d.dtype}")
        bad = (d < 1) | (d > 0xFFFFFFFF)
        if bad.any():
            i = int(np.argmax(bad))
            raise TargetError(f"node {self.nodes[i]}: quick-stop deceleration {int(d[i])} is not a u32 > 0")
        out: list[int] = d.tolist()
        return out

    def exchange(self, controlwords: Sequence[int] | np.ndarray, targets: Sequence[int] | np.ndarray,
                 now: float, decels: Sequence[int] | np.ndarray | None = None) -> CycleResult:
        """One SYNC cycle at clock time `now`: validate, send RPDO1s (and the quick-stop decelerations
        `decels` where nodes map them) + SYNC, collect TPDOs until the deadline."""
        cws, tgs = self.validate(controlwords, targets)
        dec = self.validate_decels(decels) if decels is not None and self._decel_msgs else None
        events: list[Event] = []
        self._cycle_events = events
        try:
            return self._exchange(cws, tgs, now, events, dec)
        finally:
            self._cycle_events = None

    def _exchange(self, cws: list[int], tgs: list[int], now: float, events: list[Event],
                  decels: list[int] | None = None) -> CycleResult:
        """One cycle on the bus: what came in since the last one, the RPDOs and the SYNC, the TPDO1
        window, then the missing ones and the state changes (the steps below, in that order)."""
        if self._deferred:
            for ev in self._deferred:
                self._events.publish(ev)
            self._deferred = []
        self._drain_between(now)
        self._send_rpdos(cws, tgs, now, decels)
        self.last_controlwords = cws
        sync_s = self._clock()
        if self.sync_overflow:
            self._sync_msg.data[0] = self.cycle % self.sync_overflow + 1
        self._send(self._sync_msg, now)
        skew = self._sync_skew()
        t0 = time.perf_counter()
        gap = 0.0 if self._last_sync_s is None else sync_s - self._last_sync_s
        self._last_sync_s = sync_s
        got = [False] * self.n
        held = self._gather(t0, got, now)
        rx_s = time.perf_counter() - t0
        amb = self._take_held(held, got) if held else self._no_amb
        missing = self._bookkeeping(got, now)
        if self._on_cycle_end is not None:
            self._on_cycle_end(now)
        self.cycle += 1
        return CycleResult(
            cycle=self.cycle, time_s=now,
            statuswords=np.array(self.statuswords, dtype=np.uint16), positions=np.array(self.positions, dtype=np.int32),
            following_errors=np.array(self.following_errors, dtype=np.int32),
            torques=np.array(self.torques, dtype=np.int16), missing_mask=missing,
            states=list(self.states), events=events, rx_s=rx_s, sync_s=sync_s, sync_gap_s=gap,
            sync_skew_s=skew, ambiguous_mask=amb)

    def _sync_skew(self) -> float:
        """Drives on several buses: how much later the last bus took the SYNC than the first (the group
        stamps each member's send; one after the other, so never negative), else 0."""
        g = self.group
        if g is None:
            return 0.0
        t = g.sent_at
        return max(0.0, t[-1] - t[0])

    def _drain_between(self, now: float) -> None:
        """Frames that came in since the last cycle: late TPDO1s (an owed answer paid), TPDO2s, and
        everything else to the master's dispatch; a frame the last window stopped at comes first."""
        recv, dispatch, tp1, tp2 = self.bus.recv, self._dispatch, self._tp1, self._tp2
        c, owed = self.counters, self._owed
        carry, self._carry = self._carry, None
        msg: can.Message | None
        while True:
            if carry is not None:
                msg, carry = carry, None
            else:
                msg = recv(0.0)
            if msg is None:
                return
            aid = msg.arbitration_id
            if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                dispatch(msg, now)
            elif aid in tp1:
                i = tp1[aid]
                c.late[i] += 1
                tpdo1_between(i, owed)
            elif aid in tp2:
                self._tpdo2(tp2[aid], msg.data)
            else:
                dispatch(msg, now)

    def _send_rpdos(self, cws: list[int], tgs: list[int], now: float, decels: list[int] | None = None) -> None:
        """Pack and send every node's RPDO, then the deceleration RPDOs (none while silent, bus-off); a
        failed send is one event."""
        bus = self.bus
        uni = self._rpdo_uniform
        pack: Callable[[bytearray, int, int, int], None]
        if uni is not None:
            pack, cw_first = uni
            first, second = (cws, tgs) if cw_first else (tgs, cws)
        else:   # layouts differ between nodes: packed one by one, sent as they are
            self._pack_each(cws, tgs)
            pack, first, second = _packed, cws, tgs
        if self.silent:
            return
        for m, x, y in zip(self._rpdo_msgs, first, second):
            pack(m.data, 0, x, y)
        msgs = self._rpdo_msgs
        if decels is not None:
            k = self.cycle % self.decel_every
            due, msgs = self._decel_phase[k], self._rpdo_phase[k]
            for i, m in due:
                _U32_INTO(m.data, 0, decels[i])
        failed = False
        for m in msgs:
            try:
                bus.send(m)
            except can.CanError as e:
                failed = True
                self.send_failures += 1
                err = e
                bad_id = m.arbitration_id
        if failed:
            self._events.publish(Event(now, None, EventKind.CAN_SEND_FAILED,
                                       f"RPDO send 0x{bad_id:03X} failed: {type(err).__name__}: {err}",
                                       {"cob_id": bad_id, "error": type(err).__name__}))

    def _gather(self, t0: float, got: list[bool], now: float) -> dict[int, tuple[int, int]] | None:
        """The TPDO1 window after the SYNC sent at `t0`: each node's first TPDO1 taken (`got`), a late
        answer to an earlier SYNC held (returned), duplicates and short frames counted, TPDO2 and other
        frames handled; once the deadline passed, what was received in time still counts (the first
        frame stamped later is carried to the next cycle)."""
        recv, dispatch, tp1, tp2 = self.bus.recv, self._dispatch, self._tp1, self._tp2
        sizes1 = self._tp1_sizes
        unpack1, pos_first = self._tp1_uniform or (None, False)
        sw, pos, c, owed = self.statuswords, self.positions, self.counters, self._owed
        deadline = t0 + self.deadline_s
        held: dict[int, tuple[int, int]] | None = None   # late TPDO1s seen this window
        remaining = self.n
        in_time: tuple[float, float] | None = None   # set once the window is over: see _window_stamps
        msg: can.Message | None
        while remaining:
            if in_time is None:
                t = deadline - time.perf_counter()
                msg = recv(t) if t > 0 else None
                if msg is None:   # the window is over; what is already received may still count
                    in_time = self._window_stamps(t0, deadline)
                    continue
            else:
                msg = recv(0.0)
                if msg is None:
                    break
            aid = msg.arbitration_id
            i = tp1.get(aid)
            if i is not None and not (msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame):
                if in_time is not None and not in_time[0] <= msg.timestamp <= in_time[1]:
                    self._carry = msg   # sent after the deadline: the next exchange takes it first, as late
                    break
                if len(msg.data) < sizes1[i]:
                    c.malformed += 1
                    continue
                verdict = tpdo1_in_window(i, got, owed)
                if verdict == DUPLICATE:
                    c.duplicates[i] += 1
                elif verdict == LATE:
                    c.late[i] += 1
                    if held is None:
                        held = {}
                    held[i] = self._decode1(i, msg.data)
                else:
                    remaining -= 1
                    if unpack1 is None:
                        sw[i], pos[i] = self._decode1(i, msg.data)
                    elif pos_first:
                        pos[i], sw[i] = unpack1(msg.data)
                    else:
                        sw[i], pos[i] = unpack1(msg.data)
                continue
            if aid in tp2 and not (msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame):
                self._tpdo2(tp2[aid], msg.data)
                continue
            dispatch(msg, now)
        return held

    def _take_held(self, held: dict[int, tuple[int, int]], got: list[bool]) -> np.ndarray:
        """A late TPDO1 and nothing after it: used as this cycle's (the caller may reclassify it as
        stale); returns which nodes' values are such (the ambiguous mask)."""
        amb = np.zeros(self.n, dtype=bool)
        for i in take_held(got, self._owed, held):
            amb[i] = True
            self._amb_run[i] = self.counters.in_a_row[i]
            self.statuswords[i], self.positions[i] = held[i]
        return amb

    def _bookkeeping(self, got: list[bool], now: float) -> np.ndarray:
        """Missing TPDO1s (an owed answer more, counts, the event at the limit) and CiA 402 state
        changes; returns the missing mask."""
        c, sw, limit = self.counters, self.statuswords, self.missing_limit
        owe_missing(got, self._owed)
        missing = np.zeros(self.n, dtype=bool)
        for i in range(self.n):
            if got[i]:
                c.in_a_row[i] = 0
                s = decode_statusword(sw[i])
                if s is not self.states[i]:
                    self._state_changed(i, s, now)
            else:
                missing[i] = True
                c.missing[i] += 1
                c.in_a_row[i] += 1
                if c.in_a_row[i] == limit:
                    self._events.publish(Event(now, self.nodes[i], EventKind.TPDO_MISSING,
                                               f"{limit} TPDO1 in a row missing "
                                               f"(deadline {self.deadline_s * 1000:.1f} ms)",
                                               {"in_a_row": limit}))
        return missing

    @staticmethod
    def _window_stamps(t0: float, deadline: float) -> tuple[float, float]:
        """The window [SYNC sent, deadline] in bus timestamps (the wall clock python-can stamps frames with).

        Checked only after the window, on frames already received: one stamped inside it was on the bus in
        time, and only this thread came late to it (a master stall must not make a drive look silent).
        2 ms of slack before the SYNC covers the two clocks' reads; a stamp of 0 (none) is never inside."""
        offset = time.time() - time.perf_counter()
        return t0 + offset - 0.002, deadline + offset

    def reclassify_stale(self, i: int, now: float, behind: int = 1) -> None:
        """The caller found slot i's ambiguous TPDO1 to answer the SYNC `behind` cycles before this
        one: count this cycle's as missing (the answers to the `behind` SYNCs since are still owed);
        a TPDO_MISSING event that follows from it is published at the next exchange."""
        c = self.counters
        c.missing[i] += 1
        c.in_a_row[i] = self._amb_run.pop(i, c.in_a_row[i]) + 1
        self._owed[i] = min(max(int(behind), 1), OWED_MAX)
        if c.in_a_row[i] == self.missing_limit:
            self._deferred.append(Event(now, self.nodes[i], EventKind.TPDO_MISSING,
                                        f"{self.missing_limit} TPDO1 in a row missing (one answered the "
                                        f"previous SYNC)", {"in_a_row": self.missing_limit}))

    def _tpdo2(self, ent: tuple[int, Callable[[bytearray], tuple[Any, ...]], int, int, int], data: bytearray) -> None:
        i, unpack, size, ife, itq = ent
        if len(data) < size:
            self.counters.malformed += 1
            return
        v = unpack(data)
        if ife >= 0:
            self.following_errors[i] = v[ife]
        if itq >= 0:
            self.torques[i] = v[itq]

    def _state_changed(self, i: int, s: State, now: float) -> None:
        prev = self.states[i]
        self.states[i] = s
        node = self.nodes[i]
        self._events.publish(Event(now, node, EventKind.STATE_402, f"{prev.value} -> {s.value}",
                                   {"from": prev.name, "to": s.name, "statusword": self.statuswords[i]}))
        if s in _FAULT_STATES and prev not in _FAULT_STATES:
            self._events.publish(Event(now, node, EventKind.DRIVE_FAULT,
                                       f"statusword 0x{self.statuswords[i]:04X}: {s.value}",
                                       {"statusword": self.statuswords[i]}))
