"""Many simulated drives in one process on ONE python-can bus: a receive thread (or manual
stepping for tests) dispatching frames by COB-ID, an injectable clock, scheduled faults."""
from __future__ import annotations

import errno
import queue
import select
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, TypeGuard, cast

import can

if TYPE_CHECKING:
    from can.interfaces.socketcan import SocketcanBus
    from can.interfaces.virtual import VirtualBus

from drivers import protocol as p
from drivers.cia402 import State
from drivers.events import SteppedClock
from drivers.realtime import RtStatus, check_priority, set_fifo
from drivers.sim.faults import FaultSpec, apply_fault, clear_fault
from drivers.sim.slave import EventFn, SimDrive, SimDriveParams

Clock = Callable[[], float]


#: during a burst of received frames the drives' timers (heartbeat producer, 0x1016 consumers) still run
#: this often: a burst of SDO requests on a slow host must not delay a heartbeat by its whole length
BURST_TICK_S = 0.005


class BusIO:
    """Frame I/O on any python-can bus (one Message per frame)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.send_errors = 0
        self.rx_stamp = 0.0   # the bus timestamp (wall clock) of the last frame received; 0: not known
        self.rx_channel: object = None   # the channel of the last frame received (a BusGroup names its member)

    def send(self, cob_id: int, data: bytes) -> None:
        """Send one standard frame; a send failure is counted, not raised (the drive goes on)."""
        try:
            self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
        except can.CanError:
            self.send_errors += 1

    def send_many(self, frames: Iterable[tuple[int, bytes]]) -> None:
        """Send frames in order."""
        for cob_id, data in frames:
            self.send(cob_id, data)

    def recv(self, timeout: float) -> tuple[int, bytes] | None:
        """One standard data frame, or None after `timeout` s (extended/remote/error frames dropped)."""
        msg = self.bus.recv(timeout)
        if msg is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return None
        self.rx_stamp = msg.timestamp
        self.rx_channel = msg.channel
        return msg.arbitration_id, bytes(msg.data)


_CAN_FRAME = struct.Struct("=IB3x8s")
_EFF_RTR_ERR = 0xE0000000


class SocketcanIO(BusIO):
    """Fast path on a python-can SocketcanBus: reads and writes `struct can_frame` on its raw socket
    directly (no Message objects; one syscall per frame)."""

    def __init__(self, bus: SocketcanBus) -> None:
        super().__init__(bus)
        self.sock = bus.socket
        self.fd = self.sock.fileno()
        self._pack = _CAN_FRAME.pack
        self._unpack = _CAN_FRAME.unpack_from

    def send(self, cob_id: int, data: bytes) -> None:
        frame = self._pack(cob_id, len(data), data)
        for _attempt in range(50):
            try:
                self.sock.send(frame)
                return
            except OSError as exc:
                if exc.errno != errno.ENOBUFS:
                    self.send_errors += 1
                    return
                select.select([], [self.fd], [], 0.001)
        self.send_errors += 1

    def send_many(self, frames: Iterable[tuple[int, bytes]]) -> None:
        send = self.send
        for cob_id, data in frames:
            send(cob_id, data)

    def recv(self, timeout: float) -> tuple[int, bytes] | None:
        if timeout > 0:
            ready, _, _ = select.select([self.fd], [], [], timeout)
            if not ready:
                return None
        try:
            raw = self.sock.recv(72, 0 if timeout > 0 else _MSG_DONTWAIT)
        except BlockingIOError:
            return None
        can_id, dlc, data = self._unpack(raw)
        if can_id & _EFF_RTR_ERR:
            return None
        return can_id, data[:dlc]


_MSG_DONTWAIT = 0x40


class VirtualIO(BusIO):
    """Fast send path on python-can's own VirtualBus: what `VirtualBus.send` does (one Message per
    listening queue, stamped with time, channel and is_rx), minus building a Message only to deepcopy it."""

    bus: VirtualBus

    def __init__(self, bus: VirtualBus) -> None:
        super().__init__(bus)
        self._check_open = bus._check_if_open

    def send(self, cob_id: int, data: bytes) -> None:
        bus = self.bus
        try:
            self._check_open()
        except can.CanError:
            self.send_errors += 1
            return
        timestamp = time.time()
        own = bus.queue
        skip_own = not bus.receive_own_messages
        channel_id = bus.channel_id
        all_sent = True
        for bus_queue in bus.channel:
            if bus_queue is own and skip_own:
                continue
            msg = _Message(timestamp=timestamp, arbitration_id=cob_id, is_extended_id=False,
                           channel=channel_id, data=bytearray(data), is_rx=bus_queue is not own)
            try:
                bus_queue.put(msg, block=True, timeout=None)
            except queue.Full:
                all_sent = False
        if not all_sent:
            self.send_errors += 1

    def send_many(self, frames: Iterable[tuple[int, bytes]]) -> None:
        send = self.send
        for cob_id, data in frames:
            send(cob_id, data)


_Message = can.Message


def _is_plain_virtual(bus: can.BusABC) -> TypeGuard[VirtualBus]:
    """A python-can VirtualBus with its own send (not a subclass, not patched, no preserved timestamps)."""
    from can.interfaces.virtual import VirtualBus
    return (type(bus) is VirtualBus and "send" not in vars(bus) and type(bus).send is _VIRTUAL_SEND
            and not getattr(bus, "preserve_timestamps", True))


def _virtual_send() -> object:
    from can.interfaces.virtual import VirtualBus
    return VirtualBus.send


_VIRTUAL_SEND = _virtual_send()


def make_io(bus: can.BusABC, fast: bool = True) -> BusIO:
    """The fastest I/O the bus allows: SocketcanIO on socketcan, VirtualIO on a plain VirtualBus,
    BusIO otherwise."""
    if fast and type(bus).__name__ == "SocketcanBus" and hasattr(bus, "socket"):
        return SocketcanIO(cast("SocketcanBus", bus))   # its class checked by name above
    if fast and _is_plain_virtual(bus):
        return VirtualIO(bus)
    return BusIO(bus)


def _fan_out(handlers: list[Callable[[bytes], None]]) -> Callable[[bytes], None]:
    """One route for the drives that consume one COB-ID (drives sharing a node id all answer)."""
    if len(handlers) == 1:
        return handlers[0]

    def route(data: bytes) -> None:
        for h in handlers:
            h(data)
    return route


class AnswerTimes:
    """How late the simulated drives answered each SYNC: from the SYNC's bus timestamp to the last of
    their TPDOs sent, on the wall clock python-can stamps frames with. Hardware answers within
    microseconds; a simulator on a busy host can be starved for periods, and a master's stop on missing
    TPDOs is then the host's, not a drive's. Measured only when `budget_s` is set (threaded mode on a bus
    that stamps received frames) and the SYNC carried a timestamp."""

    def __init__(self) -> None:
        self.budget_s: float | None = None   # an answer later than this counts as late (the TPDO deadline)
        self.count = 0
        self.late = 0
        self.worst_s = 0.0

    def note(self, sync_stamp: float) -> None:
        """One SYNC answered now; `sync_stamp` its bus timestamp (0: not known, not counted)."""
        if sync_stamp <= 0.0 or self.budget_s is None:
            return
        lat = time.time() - sync_stamp
        self.count += 1
        if lat > self.worst_s:
            self.worst_s = lat
        if lat > self.budget_s:
            self.late += 1

    def describe(self) -> str | None:
        """What was measured, for the summary's `simulated drives` row; None when nothing was."""
        if not self.count or self.budget_s is None:
            return None
        text = (f"answered {self.count} SYNCs, worst {self.worst_s * 1e3:.1f} ms after the SYNC, {self.late} after "
                f"the {self.budget_s * 1e3:.1f} ms TPDO deadline")
        if self.late:
            text += " (this host held the simulator up: a TPDO missed then is the host's doing, not a drive's)"
        return text


class SimNetwork:
    """Simulated drives sharing one bus. Threaded: `start()`/`stop()`. Manual (tests): `poll()`
    processes received frames, `tick()` runs timers, `step(dt)` advances a SteppedClock and does both.

    `params` is node → params, or a list of (node id, params) where drives may share a node id or be
    unconfigured (0xFF), as from the factory (drivers/sim/lss_slave.py `at_one_node_id`). `fleet` is
    every drive; `drives` maps each active node id to its drive (the first of those sharing it).

    `segments`: drives on several buses behind one BusGroup (drivers/busgroup.py), as the group's member
    name → the node ids on it. A drive then hears only its own bus's broadcasts (SYNC, NMT to all, LSS,
    the master's heartbeat), each of which the master sends on every bus."""

    def __init__(self, bus: can.BusABC, params: Mapping[int, SimDriveParams] | Sequence[tuple[int, SimDriveParams]],
                 *, clock: Clock | None = None, on_event: EventFn | None = None, fast_io: bool = True,
                 boot: bool = True, segments: Mapping[str, Iterable[int]] | None = None) -> None:
        self.bus = bus
        self.io = make_io(bus, fast_io)
        self.clock: Clock = clock or time.monotonic
        self.on_event = on_event
        self.t0 = self.clock()
        self.stats = {"rx": 0, "tx": 0, "sync": 0, "ignored": 0, "nmt": 0}
        self._pending_faults: list[FaultSpec] = []
        self._motion_t0: dict[int, float] = {}   # node → when it first moved in operation enabled
        self._active_faults: list[tuple[float, FaultSpec]] = []
        self._inject_queue: deque[FaultSpec] = deque()
        self._routes: dict[int, Callable[[bytes], None]] = {}
        self._by_node: dict[int, list[SimDrive]] = {}
        self._hb_watchers: dict[int, list[SimDrive]] = {}
        self._sync_out: list[tuple[int, bytes]] = []
        self._thread: threading.Thread | None = None
        self._running = False
        self.rt_status: RtStatus | None = None   # the simulator thread's scheduling (threaded mode)
        self.answers = AnswerTimes()
        self._last_tick = -1.0
        pairs = sorted(params.items()) if isinstance(params, Mapping) else list(params)
        self._frame_now: float | None = None   # threaded: the bus time of the frame being handled (`_loop`)
        self._frame_floor = -1e300
        self._wall_offset = time.time() - time.monotonic()
        self.fleet: list[SimDrive] = [SimDrive(node, prm, self._send, self._drive_clock, on_event=on_event,
                                               on_reroute=self._reroute) for node, prm in pairs]
        self._drive_list = self.fleet
        self._segments = {str(name): [d for d in self.fleet if d.node in set(nodes)]
                          for name, nodes in (segments or {}).items()}
        self.drives: dict[int, SimDrive] = {}
        self._index()
        self._ready = True
        if boot:
            self.boot()

    def _drive_clock(self) -> float:
        """The drives' time: the bus time of the frame being handled, else the clock (see `_loop`)."""
        t = self._frame_now
        return self.clock() if t is None else t

    def _at_frame(self) -> None:
        """Threaded, on the monotonic clock, a bus that stamps frames: the drives' time while they handle
        the frame just received is when it was on the bus (never later than now, never going back). A
        drive is hardware: it sees each SYNC when it arrives. Without this, frames queued while the
        simulator's thread was held up reach the drives late, and they run periods of their own (no SYNC
        for 2 periods) before a SYNC that was on the bus in time; a master must not be judged on that."""
        stamp = self.io.rx_stamp
        if stamp <= 0.0:
            self._frame_now = None
            return
        t = max(min(stamp - self._wall_offset, self.clock()), self._frame_floor)
        self._frame_now = self._frame_floor = t

    # --- sending -----------------------------------------------------------------------------------
    def _send(self, cob_id: int, data: bytes) -> None:
        self.stats["tx"] += 1
        self.io.send(cob_id, data)

    @property
    def send_errors(self) -> int:
        """Frames the bus refused to take."""
        return self.io.send_errors

    # --- setup -------------------------------------------------------------------------------------
    def boot(self) -> None:
        """Power up every drive: each sends its boot-up frame."""
        self._booting = True
        for d in self._drive_list:
            d.boot()
        self._booting = False
        self._reroute()

    def _reroute(self) -> None:
        if getattr(self, "_booting", False) or not getattr(self, "_ready", False):
            return
        routes: dict[int, list[Callable[[bytes], None]]] = {}
        watchers: dict[int, list[SimDrive]] = {}
        for d in self._drive_list:
            for cob_id, handler in d.rx_cob_ids().items():
                routes.setdefault(cob_id, []).append(handler)
            for node in d.consumer_nodes():
                watchers.setdefault(node, []).append(d)
        self._routes = {cob_id: _fan_out(hs) for cob_id, hs in routes.items()}
        self._hb_watchers = watchers
        self._index()

    def _index(self) -> None:
        """The drives by active node id (LSS may change it at a reset communication)."""
        by_node: dict[int, list[SimDrive]] = {}
        for d in self._drive_list:
            if d.configured:
                by_node.setdefault(d.node, []).append(d)
        self._by_node = by_node
        self.drives = {node: ds[0] for node, ds in sorted(by_node.items())}

    # --- frames ----------------------------------------------------------------------------------
    def _on_this_bus(self) -> list[SimDrive]:
        """The drives on the bus the frame being handled came from (all of them on one bus)."""
        if not self._segments:
            return self._drive_list
        return self._segments.get(str(self.io.rx_channel), [])

    def dispatch(self, cob_id: int, data: bytes) -> None:
        """Handle one received frame (any thread that owns the network)."""
        self.stats["rx"] += 1
        if cob_id == p.SYNC_COB_ID:
            self.stats["sync"] += 1
            out = self._sync_out
            counter = data[0] if data else 0
            for d in self._on_this_bus():
                d.on_sync(out, counter)
            if out:
                self.stats["tx"] += len(out)
                self.io.send_many(out)
                out.clear()
            if self.answers.budget_s is not None:
                self.answers.note(self.io.rx_stamp)
            return
        handler = self._routes.get(cob_id)
        if handler is not None:
            handler(data)
            return
        if cob_id == p.NMT_COB_ID:
            if len(data) >= 2:
                self.stats["nmt"] += 1
                cs, node = data[0], data[1]
                for d in self._on_this_bus() if node == 0 else self._by_node.get(node, ()):
                    d.on_nmt(cs)
            return
        if cob_id == p.LSS_MASTER_COB_ID:
            self._on_lss(data)
            return
        if p.HEARTBEAT_BASE < cob_id <= p.HEARTBEAT_BASE + p.MAX_NODE_ID:
            here = self._on_this_bus() if self._segments else None   # one bus: every watcher hears it
            for d in self._hb_watchers.get(cob_id - p.HEARTBEAT_BASE, ()):
                if here is None or d in here:
                    d.on_heartbeat(cob_id - p.HEARTBEAT_BASE, data)
            return
        self.stats["ignored"] += 1

    def _on_lss(self, data: bytes) -> None:
        """An LSS request: every drive's LSS slave sees it; identical answers go out as one frame (on a
        wire, identical frames sent at once by several nodes are one frame)."""
        answers: list[bytes] = []
        for d in self._on_this_bus():
            answer = d.lss.on_request(data)
            if answer is not None and answer not in answers:
                answers.append(answer)
        for answer in answers:
            self._send(p.LSS_SLAVE_COB_ID, answer)

    def poll(self, max_frames: int = 100_000) -> int:
        """Manual mode: dispatch every frame already received; returns how many."""
        n = 0
        recv = self.io.recv
        while n < max_frames:
            frame = recv(0.0)
            if frame is None:
                break
            self.dispatch(*frame)
            n += 1
        return n

    def tick(self) -> None:
        """Run every drive's timers and the fault schedule at the drives' time."""
        now = self._drive_clock()
        while self._inject_queue:
            self._apply(self._inject_queue.popleft(), now)
        if self._pending_faults:
            self._note_motion(now)
            due = [f for f in self._pending_faults if self._due(f, now)]
            if due:
                self._pending_faults = [f for f in self._pending_faults if f not in due]
                for f in due:
                    self._apply(f, now)
        if self._active_faults:
            ended = [(t, f) for t, f in self._active_faults if t <= now]
            if ended:
                self._active_faults = [(t, f) for t, f in self._active_faults if t > now]
                for _, f in ended:
                    for d in self._targets(f):
                        clear_fault(d, f)
        for d in self._drive_list:
            d.tick(now)

    def step(self, dt: float = 0.0) -> None:
        """Manual mode with a SteppedClock: advance it by dt, then poll and tick."""
        if dt:
            advance = getattr(self.clock, "advance", None)
            if advance is None:
                raise TypeError("step(dt) needs a SteppedClock")
            advance(dt)
        self.poll()
        self.tick()

    # --- faults ----------------------------------------------------------------------------------
    def _targets(self, spec: FaultSpec) -> list[SimDrive]:
        if spec.node is None:
            return list(self._drive_list)
        d = self.drives.get(spec.node)
        return [d] if d else []

    def _note_motion(self, now: float) -> None:
        """Remember when each drive first moves in operation enabled (the base of `from=motion` faults)."""
        for d in self._drive_list:
            if d.node not in self._motion_t0 and d.state is State.OPERATION_ENABLED and d.axis.velocity != 0.0:
                self._motion_t0[d.node] = now

    def _due(self, spec: FaultSpec, now: float) -> bool:
        """Whether `spec`'s time has come: `at` after the start, or after its node's (any node's) motion."""
        if spec.since == "start":
            return self.t0 + spec.at <= now
        t0s = [self._motion_t0[d.node] for d in self._targets(spec) if d.node in self._motion_t0] \
            if spec.node is not None else list(self._motion_t0.values())
        return bool(t0s) and min(t0s) + spec.at <= now

    def _apply(self, spec: FaultSpec, now: float) -> None:
        for d in self._targets(spec):
            apply_fault(d, spec)
        if spec.duration is not None:
            self._active_faults.append((now + spec.duration, spec))

    def schedule(self, spec: FaultSpec) -> None:
        """Inject `spec` at t0 + spec.at (thread-safe in effect: applied by the network's own thread)."""
        if spec.node is not None and spec.node not in self.drives:
            raise ValueError(f"fault {spec}: node {spec.node} is not simulated here ({sorted(self.drives)})")
        self._pending_faults.append(spec)

    def inject(self, spec: FaultSpec | str) -> None:
        """Inject a fault now (at the next tick; safe to call from another thread)."""
        if isinstance(spec, str):
            spec = FaultSpec.parse(spec)
        if spec.node is not None and spec.node not in self.drives:
            raise ValueError(f"fault {spec}: node {spec.node} is not simulated here ({sorted(self.drives)})")
        self._inject_queue.append(spec)
        if self._thread is None:
            self.tick()

    # --- threaded mode ---------------------------------------------------------------------------
    def start(self, rt_priority: int = 0) -> None:
        """Run the receive/timer loop on a daemon thread (SCHED_FIFO at `rt_priority` if permitted:
        the simulated drives stand in for hardware that does not wait for a CPU; see `rt_status`)."""
        if self._thread is not None:
            return
        check_priority(rt_priority, "simulator rt priority")
        self._running = True
        started = threading.Event()

        def body() -> None:
            self.rt_status = set_fifo(rt_priority)
            started.set()
            self._loop()

        self._thread = threading.Thread(target=body, name="cdpr-sim", daemon=True)
        self._thread.start()
        started.wait(2.0)

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread (the bus stays open: its owner shuts it down)."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def run(self, should_stop: Callable[[], bool] = lambda: False) -> None:
        """Run the loop in the calling thread until `should_stop()` or `stop()`."""
        self._running = True
        self._loop(should_stop)

    def _loop(self, should_stop: Callable[[], bool] = lambda: False) -> None:
        recv = self.io.recv
        dispatch = self.dispatch
        clock = self.clock
        tick_every = 0.001
        stepped = isinstance(clock, SteppedClock)
        at_frame = self._at_frame if clock is time.monotonic else None   # bus stamps are wall clock
        last_tick = clock() - 1.0
        while self._running and not should_stop():
            frame = recv(0.002)
            if frame is not None:
                if at_frame is not None:
                    at_frame()
                dispatch(*frame)
                for k in range(256):  # drain a burst before the timers, but not for longer than a few ms:
                    frame = recv(0.0)  # the drives' heartbeats are timers, and a slow host makes bursts long
                    if frame is None:
                        break
                    if at_frame is not None:
                        at_frame()
                    dispatch(*frame)
                    if k & 7 == 7 and self._drive_clock() - last_tick >= BURST_TICK_S:
                        last_tick = self._drive_clock()
                        self.tick()
                self._frame_now = None
            now = clock()
            if (now - last_tick >= tick_every or now < last_tick or self._inject_queue
                    or (stepped and now != last_tick)):
                last_tick = now
                self.tick()

    def __enter__(self) -> SimNetwork:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
