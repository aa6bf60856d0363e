"""The CANopen master for many CiA 402 drives on one python-can bus: NMT, SDO, heartbeat, EMCY, configuration,
enable/homing/quick stop in parallel, and the SYNC cycle (docs/design.md).

One thread owns the bus: whoever calls into the master. There is no reader thread (and no canopen
Network notifier may run on this bus): waits either pump the bus (before the drives are started) or
run SYNC cycles holding position (after `start()`, since the drives watch SYNC and the master's
heartbeat). All timeouts use the injectable clock; only the TPDO receive deadline is real time.
"""
from __future__ import annotations

import struct
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import can
import numpy as np

from drivers import cia402, od as odlib
from drivers.busgroup import group_of
from drivers.canerror import BusErrorState, Tier, TierChange
from drivers.cia402 import Mode, State
from drivers.cycle import CycleResult, CyclicExchange
from drivers.emcy import EmcyConsumer
from drivers.errors import (
    BootError,
    ConfigMismatchError,
    DriverError,
    EdsError,
    IdentityError,
    SdoAbortError,
    StateError,
)
from drivers.events import Clock, Event, EventKind, EventStream, MonotonicClock
from drivers.heartbeat import HeartbeatConsumer, HeartbeatProducer
from drivers.identity import identity_problems
from drivers.lss import LssMaster
from drivers.nmt import NmtCommand, NmtState, nmt_frame
from drivers.pdo import Entries, NodePlan, ObjectWrite, config_plan
from drivers.protocol import LSS_SLAVE_COB_ID, STORE_SIGNATURE, Kind, classify
from drivers.sdo import SdoEngine, SdoTransfer
from drivers.settings import MasterSettings
from drivers.synccounter import countable_buses, sync_plan

_U32 = struct.Struct("<I")
_OE = State.OPERATION_ENABLED



@dataclass
class RxStats:
    """Counts of every frame the master received, by kind; `foreign` = ids of nodes that are not ours."""

    received: int = 0
    by_kind: Counter[str] = field(default_factory=Counter)
    foreign: int = 0
    second_master: int = 0
    error_frames: int = 0
    other: int = 0  # extended / remote frames


@dataclass
class ConfigureReport:
    """Outcome of `configure`: identities read, SDO transfers done, and how long it took (real s)."""

    identities: dict[int, tuple[int, int, int, int]]
    writes: int
    reads: int
    duration_s: float
    stored: bool
    fixed: dict[int, str] = field(default_factory=dict)   # nodes on their own PDO maps → why


@dataclass
class StateReport:
    """Outcome of a parallel state change: nodes that made it, nodes that failed with their state."""

    ok: list[int]
    failed: dict[int, str]
    cycles: int
    duration_s: float

    def check(self, what: str) -> StateReport:
        """Raise StateError naming every failed node and its state, else return self."""
        if self.failed:
            raise StateError(what, self.failed)
        return self


class Master:
    """CANopen master for `settings.nodes` on `bus`; see the module docstring for the threading model."""

    def __init__(self, bus: can.BusABC, settings: MasterSettings, *, clock: Clock | None = None,
                 events: EventStream | None = None, poll_slice_s: float = 0.002) -> None:
        self.bus = bus
        self.settings = settings
        self.clock: Clock = clock or MonotonicClock()
        self.events = events or EventStream()
        self.nodes = settings.nodes
        self._nodeset = frozenset(self.nodes)
        self._slot = {n: i for i, n in enumerate(self.nodes)}
        self.poll_slice_s = poll_slice_s
        self.stats = RxStats()
        self.sdo = SdoEngine(self._send_raw, self.clock, settings.sdo_timeout_s, settings.sdo_retries)
        self.heartbeat = HeartbeatConsumer(self.nodes, settings.heartbeat_timeout_s, self.events)
        self.emcy = EmcyConsumer(self.nodes, self.events)
        self.lss = LssMaster(self._send_raw, self.wait)   # CiA 305, fed the slaves' 0x7E4 frames below
        self.producer = HeartbeatProducer(settings.master_node_id, settings.master_heartbeat_s, self._send_raw,
                                          NmtState.PREOPERATIONAL)
        self.cycle = CyclicExchange(bus, self.nodes, settings.soft_limits, self._dispatch, self.events,
                                    deadline_s=settings.tpdo_deadline_s, missing_limit=settings.missing_tpdo_limit,
                                    on_cycle_end=self._service, clock=self.clock.now)
        self.cycle.set_decel_every(settings.decel_every)
        self.cyclic = False            # True after start(): waits run SYNC cycles
        self.watching: set[int] = set()   # drives whose 0x1016 entry for us `configure` wrote (not yet released)
        self.controlwords = [0] * len(self.nodes)
        self.hold = [0] * len(self.nodes)
        self._track = [True] * len(self.nodes)  # hold target follows the actual position
        self._next_sync: float | None = None
        self._sm_last: dict[int, float] = {}
        self.last_result: CycleResult | None = None
        self._lo = [settings.soft_limits[n][0] for n in self.nodes]
        self._hi = [settings.soft_limits[n][1] for n in self.nodes]
        #: drives on several buses: the master's BusGroup (drivers/busgroup.py), whose members each have a tier
        self.group = group_of(bus)
        names = self.group.names if self.group is not None else [""]
        self.bus_errors = {name: BusErrorState(settings.error_passive_limit_s, socketcan=settings.socketcan_errors)
                           for name in names}
        self.errors = self.bus_errors[names[0]]   # the only one on one bus
        self._next_state_poll = -float("inf")
        self.plans: dict[int, NodePlan] = {}     # what the last `configure` wrote, per node
        #: the SYNC counter (drivers/synccounter.py): its overflow value (0: none), whether each bus runs
        #: it, and each counted node's (0x1019, TPDO2 start value)
        self.sync_overflow = 0
        self.counted_buses: list[bool] = []
        self.sync_starts: dict[int, tuple[int, int]] = {}

    # -- sending and dispatch ------------------------------------------------------------------
    @property
    def silent(self) -> bool:
        """True after bus-off: the master sends nothing on this bus until `resume_after_restart` (several
        buses: nothing on the one that went bus-off, see `_tier_changes`)."""
        return self.cycle.silent

    def bus_error_text(self) -> str:
        """The error tiers' counts for the summary: the bus's, or each bus's by its channel."""
        if self.group is None:
            return self.errors.health.text()
        return "; ".join(f"{name}: {t.health.text()}" for name, t in self.bus_errors.items())

    def _send_raw(self, cob_id: int, data: bytes) -> bool:
        if self.cycle.silent:
            return False
        try:
            self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
            return True
        except can.CanError as e:
            self.cycle.send_failures += 1
            self.events.publish(Event(self.clock.now(), None, EventKind.CAN_SEND_FAILED,
                                      f"send of 0x{cob_id:03X} failed: {type(e).__name__}: {e}",
                                      {"cob_id": cob_id, "error": type(e).__name__}))
            return False

    def _second_master(self, msg: can.Message, what: str, now: float) -> None:
        self.stats.second_master += 1
        aid = msg.arbitration_id
        last = self._sm_last.get(aid)
        if last is not None and now - last < 1.0:
            return  # one event per id and second; all are counted
        self._sm_last[aid] = now
        self.events.publish(Event(now, None, EventKind.SECOND_MASTER,
                                  f"another master sends {what} (0x{aid:03X} {bytes(msg.data).hex()})",
                                  {"cob_id": aid}))

    def _dispatch(self, msg: can.Message, now: float) -> None:
        """Route one received frame that the cycle did not consume (runs on the bus owner's thread)."""
        st = self.stats
        st.received += 1
        if msg.is_error_frame:
            st.error_frames += 1
            st.by_kind["error"] += 1
            name = "" if self.group is None else str(msg.channel)
            tracker = self.bus_errors.get(name, self.errors)
            self._tier_changes(tracker.on_error_frame(msg, now), now, msg.arbitration_id, name)
            return
        if msg.is_extended_id or msg.is_remote_frame:
            st.other += 1
            st.by_kind["other"] += 1
            return
        kind, node = classify(msg.arbitration_id)
        st.by_kind[kind.value] += 1
        ours = node in self._nodeset
        data = msg.data
        if kind is Kind.HEARTBEAT:
            if ours:
                self.heartbeat.on_frame(node, data, now)
            elif node == self.settings.master_node_id:
                self._second_master(msg, "our master heartbeat", now)
            else:
                st.foreign += 1
        elif kind is Kind.SDO_TX:
            if ours:
                self.sdo.on_frame(node, data)
            else:
                st.foreign += 1
        elif kind is Kind.EMCY:
            if ours:
                self.emcy.on_frame(node, data, now)
            else:
                st.foreign += 1
        elif kind is Kind.LSS and msg.arbitration_id == LSS_SLAVE_COB_ID:
            self.lss.on_frame(data)
        elif kind is Kind.NMT:
            self._second_master(msg, "NMT commands", now)
        elif kind is Kind.SYNC:
            self._second_master(msg, "SYNC", now)
        elif ours and kind in (Kind.RPDO1, Kind.RPDO2, Kind.RPDO3, Kind.RPDO4):
            self._second_master(msg, f"{kind.value.upper()} to node {node}", now)
        elif ours and kind is Kind.SDO_RX:
            self._second_master(msg, f"SDO requests to node {node}", now)
        elif not ours:
            st.foreign += 1

    def _tier_changes(self, changes: list[TierChange], now: float, err_class: int | None = None,
                      name: str = "") -> None:
        """Publish the error-tier changes of bus `name` ("" on one bus): BUS_STATE (counted), BUS_ERROR /
        BUS_OFF (faults). On bus-off nothing more is sent on that bus: on one bus the exchange goes
        silent; on several, that member of the group (the others still carry the quick stop)."""
        kinds = {None: EventKind.BUS_STATE, "bus_error": EventKind.BUS_ERROR, "bus_off": EventKind.BUS_OFF}
        tracker = self.bus_errors.get(name, self.errors)
        for ch in changes:
            if ch.fault == "bus_off":
                if self.group is None or not self.group.silence(name):
                    self.cycle.silent = True
            h = tracker.health
            data: dict[str, object] = {"tier": ch.tier.name.lower(), "error_frames": h.error_frames,
                                       "warnings": h.warnings, "passive": h.passive, "bus_off": h.bus_off}
            if err_class is not None:
                data["class"] = err_class
            if name:
                data["bus"] = name
            text = f"{name + ': ' if name else ''}{ch.text} [tier {ch.tier.name.lower()}; {h.brief()}]"
            self.events.publish(Event(now, None, kinds[ch.fault], text, data))

    def _poll_bus_state(self, now: float) -> None:
        """python-can's `bus.state`, 10 times a second, where the interface reports one."""
        if now < self._next_state_poll:
            return
        self._next_state_poll = now + 0.1
        members = [("", self.bus)] if self.group is None else list(zip(self.group.names, self.group.buses,
                                                                        strict=True))
        for name, bus in members:
            try:
                state = getattr(bus, "state", None)
            except (can.CanError, OSError, NotImplementedError):
                continue
            if state is not None:
                self._tier_changes(self.bus_errors[name].on_bus_state(state, now), now, None, name)

    def resume_after_restart(self) -> None:
        """After an explicit restart of the link (`cdpr commission bus-restart`): the tier is
        error-active again and the master may send. Nothing restarts by itself."""
        self.cycle.silent = False
        if self.group is not None:
            self.group.unsilence()
        now = self.clock.now()
        for name, tracker in self.bus_errors.items():   # several buses: the ones that were off
            if self.group is None or tracker.tier == Tier.BUS_OFF:
                self._tier_changes(tracker.restarted("link restarted by command", now), now, None, name)

    def _service(self, now: float, *, consumer: bool = True) -> None:
        """Timers: heartbeat consumer, SDO timeouts, our heartbeat producer, the CAN error tier. Between
        the frames of a burst (`consumer=False`) the drives' heartbeats are not judged: one may be
        waiting behind the burst in the receive queue, so the watch runs once the queue is empty."""
        if consumer:
            self.heartbeat.check(now)
        self.sdo.service(now)
        self.producer.service(now)
        self._poll_bus_state(now)
        for name, tracker in self.bus_errors.items():
            if tracker.passive_since is not None:
                self._tier_changes(tracker.check(now), now, None, name)

    # -- waiting ---------------------------------------------------------------------------------
    def pump(self, timeout_s: float) -> int:
        """Receive and dispatch frames for up to timeout_s of real time (not while cyclic); returns frames read."""
        n = 0
        end = time.perf_counter() + timeout_s
        while True:
            left = end - time.perf_counter()
            msg = self.bus.recv(max(left, 0.0))
            if msg is None:
                self.clock.idle(max(left, 0.0))
                self._service(self.clock.now())
                return n
            n += 1
            self._dispatch(msg, self.clock.now())
            self._service(self.clock.now(), consumer=False)

    def drain(self, max_frames: int = 100_000) -> int:
        """Dispatch every frame already waiting in the receive queue (not while cyclic); returns how many."""
        n = 0
        while n < max_frames and (msg := self.bus.recv(0.0)) is not None:
            now = self.clock.now()
            self._dispatch(msg, now)
            self._service(now, consumer=False)
            n += 1
        self._service(self.clock.now())
        return n

    def wait(self, done: Callable[[], bool], timeout_s: float) -> bool:
        """Pump the bus (or run hold cycles when cyclic) until done() or timeout_s of clock time."""
        deadline = self.clock.now() + timeout_s
        while True:
            if done():
                return True
            now = self.clock.now()
            if now >= deadline:
                return done()
            if self.cyclic:
                self.hold_cycle()
            else:
                self._service(now)
                wait = min(self.poll_slice_s, deadline - now)
                msg = self.bus.recv(wait)
                if msg is None:
                    self.clock.idle(wait)
                else:
                    self._dispatch(msg, self.clock.now())
                    # drain the burst, servicing the timers (our heartbeat, SDO timeouts) as we go: a long
                    # SDO burst must not starve the master heartbeat the drives' 0x1016 watches
                    while (msg := self.bus.recv(0.0)) is not None:
                        now = self.clock.now()
                        self._dispatch(msg, now)
                        self._service(now, consumer=False)
                    self._service(self.clock.now())   # the burst drained: the drives' heartbeats judged now

    # -- SDO -------------------------------------------------------------------------------------
    def _sdo_wait(self, transfers: Sequence[SdoTransfer]) -> None:
        per_node = Counter(t.node for t in transfers)
        worst = max(per_node.values(), default=0)
        bound = worst * (self.settings.sdo_retries + 1) * self.settings.sdo_timeout_s * 3 + 1.0
        if not self.wait(lambda: all(t.done for t in transfers), bound):
            raise DriverError(f"SDO engine stalled: {sum(not t.done for t in transfers)} transfers unfinished")

    def sdo_batch(self, uploads: Iterable[tuple[int, int, int]] = (),
                  downloads: Iterable[tuple[int, int, int, bytes]] = ()) -> list[SdoTransfer]:
        """Run many transfers at once (serial per node, parallel across nodes); returns them, errors inside."""
        trs = [self.sdo.download(n, i, s, d) for n, i, s, d in downloads]
        trs += [self.sdo.upload(n, i, s) for n, i, s in uploads]
        self._sdo_wait(trs)
        return trs

    def read(self, node: int, index: int, sub: int = 0, fmt: str | None = None) -> int | bytes:
        """Blocking SDO upload; decoded with struct `fmt` ('H', 'i', …) if given, else raw bytes."""
        tr = self.sdo.upload(node, index, sub)
        self._sdo_wait([tr])
        raw = tr.result()
        return struct.unpack("<" + fmt, raw[: struct.calcsize(fmt)])[0] if fmt else raw

    def write(self, node: int, index: int, sub: int, value: int | bytes, fmt: str | None = None) -> None:
        """Blocking SDO download of bytes, or of `value` packed with struct `fmt`."""
        data = struct.pack("<" + fmt, value) if fmt else bytes(value)
        tr = self.sdo.download(node, index, sub, data)
        self._sdo_wait([tr])
        tr.result()

    def read_all(self, index: int, sub: int, fmt: str, nodes: Sequence[int] | None = None) -> dict[int, int]:
        """One object from many nodes in parallel, decoded; raises the first SdoError (naming node/object)."""
        ns = list(nodes or self.nodes)
        trs = self.sdo_batch(uploads=[(n, index, sub) for n in ns])
        out = {}
        for n, t in zip(ns, trs):
            raw = t.result()
            out[n] = struct.unpack("<" + fmt, raw[: struct.calcsize(fmt)])[0]
        return out

    @staticmethod
    def _raise_first(trs: Sequence[SdoTransfer]) -> None:
        errs = [t.error for t in trs if t.error is not None]
        if len(errs) == 1:
            raise errs[0]
        if errs:
            nodes = sorted({e.node for e in errs})
            raise DriverError(f"SDO failed on node(s) {nodes}: {errs[0]}")

    # -- NMT -------------------------------------------------------------------------------------
    def nmt(self, command: NmtCommand | int, node: int = 0) -> None:
        """Send one NMT command (node 0 = all our nodes)."""
        self._send_raw(0x000, nmt_frame(command, node))
        targets = self.nodes if node == 0 else (node,)
        if command == NmtCommand.START:
            self.heartbeat.running.update(n for n in targets if n in self._nodeset)
        elif command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION, NmtCommand.ENTER_PREOPERATIONAL,
                         NmtCommand.STOP):
            self.heartbeat.running.difference_update(targets)

    def wait_boot(self, timeout_s: float | None = None, nodes: Sequence[int] | None = None) -> set[int]:
        """Wait until every node has sent a boot-up or heartbeat; BootError lists those that did not."""
        ns = set(nodes or self.nodes)
        t = self.settings.boot_timeout_s if timeout_s is None else timeout_s
        self.wait(lambda: ns <= self.heartbeat.seen(), t)
        missing = sorted(ns - self.heartbeat.seen())
        if missing:
            raise BootError(missing, t)
        return ns

    def reset_communication(self, timeout_s: float | None = None, *, addressed: bool = False) -> set[int]:
        """NMT reset communication to all (`addressed`: to each of our nodes, so that the other drives of
        the bus go on undisturbed), then wait for every boot-up."""
        # The bus may have been open but unread for a while (pre-flight): the drives' heartbeats then
        # fill the socket's receive queue and the kernel would drop the boot-ups that follow the reset.
        self.drain()
        before = dict(self.heartbeat.bootups)
        for n in self.nodes:
            self.heartbeat.forget(n)
        for n in (self.nodes if addressed else (0,)):
            self.nmt(NmtCommand.RESET_COMMUNICATION, n)
        t = self.settings.boot_timeout_s if timeout_s is None else timeout_s
        self.wait(lambda: all(self.heartbeat.bootups[n] > before[n] for n in self.nodes), t)
        missing = [n for n in self.nodes if self.heartbeat.bootups[n] <= before[n]]
        if missing:
            raise BootError(missing, t)
        return set(self.nodes)

    def _wait_nmt_state(self, state: int, timeout_s: float) -> None:
        ok = self.wait(lambda: all(self.heartbeat.state[n] == state for n in self.nodes), timeout_s)
        if not ok:
            bad = {n: str(self.heartbeat.state[n]) for n in self.nodes if self.heartbeat.state[n] != state}
            raise StateError(f"NMT state 0x{state:02X}", bad)

    # -- configuration ------------------------------------------------------------------------------
    def check_identity(self) -> dict[int, tuple[int, int, int, int]]:
        """Read 0x1000 and 0x1018:1–4 from all nodes in parallel; IdentityError names every mismatch."""
        s = self.settings
        ups = [(n, 0x1000, 0) for n in self.nodes] + [(n, 0x1018, k) for n in self.nodes for k in (1, 2, 3, 4)]
        trs = self.sdo_batch(uploads=ups)
        by = {(t.node, t.index, t.sub): t for t in trs}
        self._raise_first([t for t in trs if not (t.index == 0x1018 and t.sub in (3, 4))])
        ids: dict[int, tuple[int, int, int, int]] = {}
        problems = []

        def val(n: int, i: int, k: int) -> int:
            t = by[(n, i, k)]
            return _U32.unpack(t.payload.ljust(4, b"\0")[:4])[0] if t.error is None else 0

        for n in self.nodes:
            dev, ven, prod = val(n, 0x1000, 0), val(n, 0x1018, 1), val(n, 0x1018, 2)
            rev, ser = val(n, 0x1018, 3), val(n, 0x1018, 4)
            ids[n] = (ven, prod, rev, ser)
            if s.device_type is not None and dev & 0xFFFF != s.device_type & 0xFFFF:
                problems.append(f"node {n}: 0x1000 device type 0x{dev:08X}, expected 0x{s.device_type:08X}")
            if s.vendor_id is not None and ven != s.vendor_id:
                problems.append(f"node {n}: 0x1018:1 vendor 0x{ven:08X}, expected 0x{s.vendor_id:08X}")
            if s.product_code is not None and prod != s.product_code:
                problems.append(f"node {n}: 0x1018:2 product 0x{prod:08X}, expected 0x{s.product_code:08X}")
        found = {n: (ids[n][2], ids[n][3]) for n in ids}
        problems += [f"node {n}: {t}" for n, t in identity_problems(s.node_identity, found).items()]
        if problems:
            raise IdentityError("identity check failed: " + "; ".join(problems))
        return ids

    def read_scaling(self, nodes: Sequence[int] | None = None
                     ) -> tuple[dict[int, dict[tuple[int, int], int]], list[str]]:
        """Each drive's polarity and factor group where its EDS has them (drivers/scaling.py), read in
        parallel: (node → {(index, sub): value}, one line per mismatch with `settings.position_units`).
        Nodes without an expectation there are not read."""
        from drivers.scaling import Expected, scaling_objects, scaling_problems

        want = self.settings.position_units
        ns = [n for n in (self.nodes if nodes is None else nodes) if n in want]
        keys = [(n, i, k) for n in ns for i, k in scaling_objects(odlib.load_od(self.settings.eds_file(n)))]
        trs = self.sdo_batch(uploads=keys)
        self._raise_first(trs)
        values: dict[int, dict[tuple[int, int], int]] = {n: {} for n in ns}
        for (n, i, k), t in zip(keys, trs):
            values[n][(i, k)] = int.from_bytes(t.payload[:4], "little")
        return values, [line for n in ns for line in scaling_problems(n, values[n], Expected(*want[n]))]

    def check_scaling(self) -> dict[int, dict[tuple[int, int], int]]:
        """`read_scaling`, and EdsError naming every mismatch (before anything is written)."""
        values, problems = self.read_scaling()
        if problems:
            raise EdsError(problems, "refused the drives' position scaling before any write")
        return values

    def read_maps(self, nodes: Sequence[int]) -> dict[int, dict[tuple[bool, int], Entries]]:
        """The PDO maps of `nodes` read back by SDO (0x1600–0x1603, 0x1A00–0x1A03: sub0, then the
        entries): node → {(rx, n): entries}; a map the drive does not have counts as empty."""
        maps = [(n, rx, k, (0x1600 if rx else 0x1A00) + k - 1) for n in nodes for rx in (True, False)
                for k in range(1, 5)]
        counts: dict[tuple[int, bool, int, int], int] = {}
        for m, t in zip(maps, self.sdo_batch(uploads=[(n, i, 0) for n, _, _, i in maps])):
            if t.error is None and t.payload:
                counts[m] = t.payload[0]
            elif not isinstance(t.error, SdoAbortError):
                self._raise_first([t])
        trs = self.sdo_batch(uploads=[(n, i, e) for (n, _, _, i), c in counts.items() for e in range(1, c + 1)])
        self._raise_first(trs)
        got = {(t.node, t.index, t.sub): _U32.unpack(t.payload.ljust(4, b"\0")[:4])[0] for t in trs}
        out: dict[int, dict[tuple[bool, int], Entries]] = {n: {} for n in nodes}
        for (n, rx, k, i), c in counts.items():
            if c:
                out[n][(rx, k)] = tuple(((v >> 16) & 0xFFFF, (v >> 8) & 0xFF, v & 0xFF)
                                        for v in (got[(n, i, e)] for e in range(1, c + 1)))
        return out

    def plan(self, nodes: Sequence[int] | None = None, *, store: bool = False,
             identities: dict[int, tuple[int, int, int, int]] | None = None) -> dict[int, NodePlan]:
        """The configuration of each node checked against its EDS before anything is written: every
        object written exists, its type holds the value and its access allows the write; every mapped
        object exists, is PDO-mappable and of the map's length; the maps hold what the cycle needs.
        A node whose EDS gives the mapping objects as read-only runs on its own maps (read back here).
        EdsError names node, object, what the EDS says and what is needed (nodes sharing it together)."""
        ns = list(self.nodes if nodes is None else nodes)
        ods = {n: odlib.load_od(self.settings.eds_file(n)) for n in ns}
        problems: list[tuple[int, str]] = []
        for n, ident in (identities or {}).items():
            if n in ods:
                problems += odlib.check_identity(ods[n], n, ident[0], ident[1])
        odlib.raise_problems(problems)
        fixed = [n for n in ns if ods[n].maps_fixed]
        maps = self.read_maps(fixed) if fixed else {}
        plans: dict[int, NodePlan] = {}
        for n in ns:
            p, probs = odlib.plan_node(self.settings, n, ods[n], maps.get(n), store=store)
            problems += probs
            if p is not None:
                plans[n] = p
        odlib.raise_problems(problems)
        if self.settings.sync_counter and set(ns) == set(self.nodes):
            self._plan_sync_counter(plans, ods, maps, store)
        return plans

    def _bus_nodes(self) -> list[list[int]]:
        """The node ids on each bus (one list where the drives are on one bus)."""
        g = self.group
        if g is None:
            return [list(self.nodes)]
        return [[n for n in self.nodes if g.bus_of(n) == i] for i in range(len(g.buses))]

    def _answered(self, keys: Sequence[tuple[int, int, int]]) -> set[tuple[int, int, int]]:
        """The (node, index, sub) uploads the drives answered with a value (an abort: not there)."""
        return {k for k, t in zip(keys, self.sdo_batch(uploads=keys)) if t.error is None}

    def _plan_sync_counter(self, plans: dict[int, NodePlan], ods: dict[int, odlib.DriveOd],
                           maps: dict[int, dict[tuple[bool, int], Entries]], store: bool) -> None:
        """Plan the SYNC counter on every bus whose drives all take it (drivers/synccounter.py): those
        nodes' plans write 0x1019 and TPDO2's start value."""
        buses = self._bus_nodes()
        self.counted_buses = countable_buses(buses, plans, ods, self._answered)
        self.sync_overflow, self.sync_starts = sync_plan(buses, plans, self.counted_buses)
        for n, sy in self.sync_starts.items():
            p, probs = odlib.plan_node(self.settings, n, ods[n], maps.get(n), store=store, sync=sy)
            odlib.raise_problems(probs)
            plans[n] = p   # type: ignore[assignment]  # no problems ⇒ a plan

    def _remap_refused(self, plans: dict[int, NodePlan], trs: Sequence[SdoTransfer]) -> dict[int, str]:
        """node → why, for nodes that refused a write to a mapping object with an abort meaning its maps
        are fixed (read only, cannot be mapped, too long); those nodes' other mapping aborts are theirs."""
        out: dict[int, str] = {}
        for t in trs:
            e = t.error
            if (isinstance(e, SdoAbortError) and e.code in odlib.REMAP_REFUSALS and t.node not in out
                    and _is_map(t.index) and not plans[t.node].fixed):
                out[t.node] = f"0x{t.index:04X}:{t.sub} aborted with 0x{e.code:08X} {e.text}"
        return out

    def _own_maps(self, refused: dict[int, str], plans: dict[int, NodePlan], store: bool) -> int:
        """Nodes that refused the remap: read their maps back, plan them on those (EdsError if the maps
        lack what the cycle needs) and switch their PDOs on; returns the writes sent."""
        maps = self.read_maps(sorted(refused))
        problems: list[tuple[int, str]] = []
        for n in sorted(refused):
            od = odlib.load_od(self.settings.eds_file(n))
            sy = self.sync_starts.get(n)
            p, probs = odlib.plan_node(self.settings, n, od, maps[n], store=store, sync=sy)
            if probs and sy is not None:   # its own TPDO2 may take no start value: the counter, unspread
                p, probs = odlib.plan_node(self.settings, n, od, maps[n], store=store, sync=(sy[0], 0))
            problems += probs
            if p is not None:
                plans[n] = p
            self.events.publish(Event(self.clock.now(), n, EventKind.INFO,
                                      f"PDO remap refused ({refused[n]}): running on the drive's own maps",
                                      {"fixed_maps": True}))
        odlib.raise_problems(problems, "refused the drives' own PDO maps (their remap was refused)")
        again = [(n, w.index, w.sub, w.data()) for n in sorted(refused) for w in plans[n].writes
                 if not _is_map(w.index)]
        self._raise_first(self.sdo_batch(downloads=again))
        return len(again)

    def configure(self, store: bool = False) -> ConfigureReport:
        """Pre-op all, check identity, check the plan against each node's EDS (nothing written if it
        fails), write PDO maps and parameters, read back and diff; store only if asked. A drive that
        refuses the remap (0x06010002, 0x06040041, 0x06040042) runs on its own maps, read back."""
        if self.cyclic:
            raise DriverError("configure: drives are started; call stop() first")
        t0 = time.perf_counter()
        self.nmt(NmtCommand.ENTER_PREOPERATIONAL)
        self.producer.state = NmtState.PREOPERATIONAL
        self.producer.enabled = self.producer.period_s > 0   # again after a release_heartbeat_watch
        self.producer.forget()
        ids = self.check_identity()
        self.check_scaling()
        plans = self.plan(store=store, identities=ids)
        fixed = {n: "read-only PDO maps in its EDS " + p.eds for n, p in plans.items() if p.fixed}
        downs = [(n, w.index, w.sub, w.data()) for n in self.nodes for w in plans[n].writes]
        trs = self.sdo_batch(downloads=downs)
        self.watching |= {d[0] for d, t in zip(downs, trs) if d[1] == 0x1016 and t.error is None}
        refused = self._remap_refused(plans, trs)
        self._raise_first([t for t in trs if t.error is not None and not (t.node in refused and _is_map(t.index))])
        writes = len(downs)
        if refused:
            writes += self._own_maps(refused, plans, store)
            fixed.update({n: f"the remap was refused ({why})" for n, why in refused.items()})
        checks: dict[tuple[int, int, int], ObjectWrite] = {}
        for n in self.nodes:
            for w in plans[n].writes:
                if w.verify:
                    checks[(n, w.index, w.sub)] = w
        keys = list(checks)
        rtrs = self.sdo_batch(uploads=keys)
        self._raise_first(rtrs)
        mism = []
        for (n, i, s), t in zip(keys, rtrs):
            w = checks[(n, i, s)]
            try:
                got = w.decode(t.payload)
            except struct.error:
                mism.append(f"node {n}: {w.name} wrote {w.value}, read back {t.payload.hex()} "
                            f"(length {len(t.payload)})")
                continue
            if got != w.value:
                mism.append(f"node {n}: {w.name} wrote {_fmt(w.value, w.fmt)}, read back {_fmt(got, w.fmt)}")
        if mism:
            raise ConfigMismatchError(mism)
        if store:
            self._raise_first(self.sdo_batch(downloads=[(n, 0x1010, 1, _U32.pack(STORE_SIGNATURE))
                                                        for n in self.nodes]))
        self.plans = plans
        self.cycle.use_layouts({n: p.layout for n, p in plans.items()})
        self.cycle.use_sync_counter(self.sync_overflow, self.counted_buses)
        return ConfigureReport(ids, writes + (len(self.nodes) if store else 0),
                               len(keys) + 5 * len(self.nodes), time.perf_counter() - t0, store, fixed)

    # -- going operational and the cycle -----------------------------------------------------------
    def start(self) -> None:
        """Read statusword/position of all drives, NMT start, and switch to cyclic mode (SYNC from now on)."""
        sws = self.read_all(0x6041, 0, "H")
        poss = self.read_all(0x6064, 0, "i")
        self.cycle.seed([sws[n] for n in self.nodes], [poss[n] for n in self.nodes])
        self.hold = [min(max(poss[n], lo), hi) for n, lo, hi in zip(self.nodes, self._lo, self._hi)]
        self.controlwords = [self._keep_cw(s) for s in self.cycle.states]
        self.producer.state = NmtState.OPERATIONAL
        self.nmt(NmtCommand.START)
        self.cyclic = True
        self._next_sync = None
        self._wait_nmt_state(NmtState.OPERATIONAL, self.settings.boot_timeout_s)

    def stop(self) -> None:
        """Leave cyclic mode and put all drives in pre-operational (SYNC stops)."""
        self.cyclic = False
        self.nmt(NmtCommand.ENTER_PREOPERATIONAL)
        self.producer.state = NmtState.PREOPERATIONAL

    @staticmethod
    def _keep_cw(state: State) -> int:
        """The controlword that keeps a drive in its present state."""
        return {State.READY_TO_SWITCH_ON: cia402.CW_SHUTDOWN, State.SWITCHED_ON: cia402.CW_SWITCH_ON,
                State.OPERATION_ENABLED: cia402.CW_ENABLE_OPERATION,
                State.QUICK_STOP_ACTIVE: cia402.CW_QUICK_STOP}.get(state, cia402.CW_DISABLE_VOLTAGE)

    def exchange(self, controlwords: Sequence[int] | np.ndarray, targets: Sequence[int] | np.ndarray,
                 now: float | None = None, decels: Sequence[int] | np.ndarray | None = None) -> CycleResult:
        """One SYNC cycle with the supervisor's controlwords and targets (counts, validated, never clamped)
        and, where the drives map it, each one's quick-stop deceleration (0x6085 counts/s²)."""
        res = self.cycle.exchange(controlwords, targets, self.clock.now() if now is None else now, decels)
        self.last_result = res
        self.controlwords = list(self.cycle.last_controlwords)
        states = res.states
        if not all(s is _OE for s in states):
            pos = res.positions.tolist()
            for i, s in enumerate(states):
                if s is not _OE:
                    self.hold[i] = min(max(pos[i], self._lo[i]), self._hi[i])
        return res

    def hold_cycle(self) -> CycleResult:
        """One cycle holding position (targets = actual while not enabled, else the frozen hold), then wait a period."""
        now = self.clock.now()
        if self._next_sync is None or now > self._next_sync + self.settings.sync_period_s:
            self._next_sync = now
        res = self.cycle.exchange(self.controlwords, self.hold, now)
        self.last_result = res
        pos = res.positions.tolist()
        for i, s in enumerate(res.states):
            if self._track[i] or s is not State.OPERATION_ENABLED:
                self.hold[i] = min(max(pos[i], self._lo[i]), self._hi[i])
        self._next_sync += self.settings.sync_period_s
        self.clock.sleep(self._next_sync - self.clock.now())
        return res

    def run_hold(self, cycles: int) -> CycleResult | None:
        """Run `cycles` hold cycles (keeps SYNC and heartbeats flowing while idle)."""
        res = None
        for _ in range(cycles):
            res = self.hold_cycle()
        return res

    # -- CiA 402 in parallel ---------------------------------------------------------------------------
    def _select(self, nodes: Sequence[int] | None) -> list[int]:
        ns = list(self.nodes if nodes is None else nodes)
        for n in ns:
            if n not in self._slot:
                raise DriverError(f"node {n} is not one of this master's nodes {list(self.nodes)}")
        return [self._slot[n] for n in ns]

    def _require_cyclic(self, what: str) -> None:
        if not self.cyclic:
            raise DriverError(f"{what}: drives not started (call start() first)")

    def drive_to(self, wanted: State, nodes: Sequence[int] | None = None, timeout_s: float | None = None,
                 *, allow_fault_reset: bool = False, accept: Iterable[State] = ()) -> StateReport:
        """Walk the selected drives to `wanted` in parallel, one CiA 402 step per SYNC, each with its own timeout."""
        self._require_cyclic(f"drive to {wanted.value}")
        slots = self._select(nodes)
        t_out = self.settings.enable_timeout_s if timeout_s is None else timeout_s
        ok_states = {wanted, *accept}
        t0 = self.clock.now()
        deadline = t0 + t_out
        states = self.cycle.states
        qso = self.settings.quick_stop_option
        pending = set(slots)
        failed: dict[int, str] = {}
        cycles = 0
        while pending:
            for i in list(pending):
                s = states[i]
                if s in ok_states:
                    pending.discard(i)
                    self.controlwords[i] = self._keep_cw(s) if s is wanted else self.controlwords[i]
                elif s is State.FAULT and not allow_fault_reset:
                    pending.discard(i)
                    failed[self.nodes[i]] = s.value
            if not pending:
                break
            if self.clock.now() >= deadline:
                for i in pending:
                    failed[self.nodes[i]] = states[i].value
                break
            for i in pending:
                cw, _ = cia402.next_controlword(states[i], wanted, prev_controlword=self.controlwords[i],
                                                quick_stop_option=qso)
                self.controlwords[i] = cw
            self.hold_cycle()
            cycles += 1
        okn = [self.nodes[i] for i in slots if self.nodes[i] not in failed]
        return StateReport(okn, failed, cycles, self.clock.now() - t0)

    def enable_all(self, nodes: Sequence[int] | None = None, timeout_s: float | None = None,
                   check: bool = True) -> StateReport:
        """Enable operation on all (selected) drives at once; drives in FAULT fail (reset is explicit)."""
        for i in self._select(nodes):
            self._track[i] = False
        rep = self.drive_to(State.OPERATION_ENABLED, nodes, timeout_s)
        return rep.check("enable") if check else rep

    def disable_all(self, nodes: Sequence[int] | None = None, wanted: State = State.SWITCH_ON_DISABLED,
                    timeout_s: float | None = None, check: bool = True) -> StateReport:
        """Take the drives out of operation (default: switch on disabled, power stage off)."""
        rep = self.drive_to(wanted, nodes, timeout_s)
        return rep.check("disable") if check else rep

    def quick_stop_all(self, nodes: Sequence[int] | None = None, timeout_s: float | None = None,
                       check: bool = True) -> StateReport:
        """Quick stop (controlword 0x02): drives ramp down per 0x605A and end in quick stop active or disabled."""
        self._require_cyclic("quick stop")
        slots = self._select(nodes)
        for i in slots:
            if self.cycle.states[i] is State.OPERATION_ENABLED:
                self.controlwords[i] = cia402.CW_QUICK_STOP
        rep = self.drive_to(State.QUICK_STOP_ACTIVE, nodes, timeout_s, accept=(State.SWITCH_ON_DISABLED,))
        return rep.check("quick stop") if check else rep

    def fault_reset(self, nodes: Sequence[int] | None = None, timeout_s: float | None = None,
                    check: bool = True) -> StateReport:
        """Reset faulted drives (rising edge of bit 7) to switch on disabled; others are left alone."""
        self._require_cyclic("fault reset")
        sel = [self.nodes[i] for i in self._select(nodes)
               if self.cycle.states[i] in (State.FAULT, State.FAULT_REACTION_ACTIVE)]
        for n in sel:
            self.controlwords[self._slot[n]] = cia402.CW_DISABLE_VOLTAGE  # bit 7 low first: an edge follows
            self._track[self._slot[n]] = True
        if not sel:
            return StateReport([], {}, 0, 0.0)
        self.hold_cycle()
        rep = self.drive_to(State.SWITCH_ON_DISABLED, sel, timeout_s, allow_fault_reset=True)
        return rep.check("fault reset") if check else rep

    def set_mode_all(self, mode: Mode | int, nodes: Sequence[int] | None = None,
                     timeout_s: float | None = None) -> list[int]:
        """Set modes of operation (0x6060) where 0x6061 differs (idempotent); returns the nodes changed."""
        ns = [self.nodes[i] for i in self._select(nodes)]
        cur = self.read_all(0x6061, 0, "b", ns)
        change = [n for n in ns if cur[n] != int(mode)]
        if change:
            self._raise_first(self.sdo_batch(downloads=[(n, 0x6060, 0, struct.pack("<b", int(mode))) for n in change]))
            t = self.settings.enable_timeout_s if timeout_s is None else timeout_s
            deadline = self.clock.now() + t
            left = list(change)
            while left:
                now_modes = self.read_all(0x6061, 0, "b", left)
                left = [n for n in left if now_modes[n] != int(mode)]
                if left and self.clock.now() >= deadline:
                    raise StateError(f"mode {int(mode)}", {n: f"mode display {now_modes[n]}" for n in left})
        return change

    def home_all(self, nodes: Sequence[int] | None = None, timeout_s: float | None = None,
                 csp_after: bool = True) -> StateReport:
        """Homing (mode 6) on enabled drives in parallel: start edge, wait for attained + target reached,
        detect homing error (bit 13); then back to CSP holding the new actual position."""
        self._require_cyclic("homing")
        slots = self._select(nodes)
        ns = [self.nodes[i] for i in slots]
        not_enabled = {self.nodes[i]: self.cycle.states[i].value for i in slots
                       if self.cycle.states[i] is not State.OPERATION_ENABLED}
        if not_enabled:
            raise StateError("homing (drives must be operation enabled)", not_enabled)
        self.set_mode_all(Mode.HOMING, ns)
        for i in slots:
            self._track[i] = True
            self.controlwords[i] = cia402.CW_ENABLE_OPERATION
        self.hold_cycle()
        for i in slots:
            self.controlwords[i] = cia402.CW_ENABLE_OPERATION | cia402.CW_HOMING_START
        t0 = self.clock.now()
        deadline = t0 + (self.settings.homing_timeout_s if timeout_s is None else timeout_s)
        pending = set(slots)
        failed: dict[int, str] = {}
        cycles = 0
        while pending:
            self.hold_cycle()
            cycles += 1
            sw = self.cycle.statuswords
            for i in list(pending):
                if sw[i] & cia402.SW_HOMING_ERROR:
                    failed[self.nodes[i]] = f"homing error (statusword 0x{sw[i]:04X})"
                    pending.discard(i)
                elif self.cycle.states[i] is not State.OPERATION_ENABLED:
                    failed[self.nodes[i]] = self.cycle.states[i].value
                    pending.discard(i)
                elif sw[i] & cia402.SW_HOMING_ATTAINED and sw[i] & cia402.SW_TARGET_REACHED and cycles > 1:
                    pending.discard(i)
            if pending and self.clock.now() >= deadline:
                for i in pending:
                    failed[self.nodes[i]] = f"homing timeout (statusword 0x{sw[i]:04X})"
                break
        for i in slots:
            self.controlwords[i] = cia402.CW_ENABLE_OPERATION
        self.hold_cycle()
        if csp_after:
            ok = [n for n in ns if n not in failed]
            if ok:
                self.set_mode_all(Mode.CYCLIC_SYNC_POSITION, ok)
        self.hold_cycle()
        for i in slots:
            self._track[i] = False
        return StateReport([n for n in ns if n not in failed], failed, cycles, self.clock.now() - t0).check("homing")

    # -- teardown ------------------------------------------------------------------------------------
    def release_heartbeat_watch(self, nodes: Sequence[int] | None = None, *, every: bool = False) -> dict[int, str]:
        """A deliberate stop: clear the master's entry in each drive's heartbeat consumer (0x1016, the
        sub-index `configure` wrote, := 0 by SDO, in parallel), then stop our own heartbeat. Without it
        the drives read the silence after the master exits as a dead master (consumer timeout, EMCY
        0x8130). Call in pre-operational (after `stop()`), on the drives that still answer; `configure`
        writes the entry and restarts the heartbeat again.
        Only drives in `watching` (written by this master's `configure`) are touched: a device refused by
        the identity check, or never configured, gets no write. `every`: each node given, whoever wrote
        its entry (before a bit-timing switch, nothing may watch the master).
        Returns {node: why} for drives whose entry could not be cleared (they will report the timeout)."""
        if self.cyclic:
            raise DriverError("release heartbeat watch: drives are started; call stop() first")
        ns = [n for n in (self.nodes if nodes is None else nodes) if every or n in self.watching]
        trs = []
        for n in ns:
            sub = next(w.sub for w in config_plan(self.settings, n) if w.index == 0x1016)
            trs.append(self.sdo.download(n, 0x1016, sub, _U32.pack(0)))
        try:
            if trs:
                self._sdo_wait(trs)
        except DriverError:
            self.sdo.cancel_all("cancelled: heartbeat watch release stalled")
        self.producer.enabled = False
        self.watching -= {t.node for t in trs if t.error is None}
        return {t.node: str(t.error) for t in trs if t.error is not None}

    def close(self) -> None:
        """Stop the cycle's event collection and cancel open SDO transfers (the bus is the caller's)."""
        self.cyclic = False
        self.sdo.cancel_all("cancelled: master closed")
        self.cycle.close()


def _is_map(index: int) -> bool:
    """True for a PDO mapping object (0x1600–0x1603, 0x1A00–0x1A03)."""
    return 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03


def _fmt(v: int, fmt: str) -> str:
    """Decimal, plus hex for u32 objects (COB-IDs, mapping entries)."""
    return f"{v} (0x{v & 0xFFFFFFFF:08X})" if fmt == "I" else str(v)
