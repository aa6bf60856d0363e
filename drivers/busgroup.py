"""Several CAN buses as one bus object: the master's view of a robot whose drives sit on more than one link.

`BusGroup` is a `can.BusABC` over a list of member buses, each with the node ids on it:
- a frame addressed to a node (an SDO request, an RPDO, a node's NMT error control) goes to the bus of
  that node only; the CANopen function code is the top 4 bits of the 11-bit COB-ID, the node id the low 7;
- broadcasts go to every bus, one after the other in the list's order: NMT (0x000), SYNC (0x080),
  TIME (0x100), LSS (0x7E5), the master's own heartbeat, and a frame for a node on no bus;
- every member's frames come out of one receive, each with `msg.channel` set to its member's name, so
  that the CAN log writes it per line as candump does, and the master knows which bus a frame, an error
  frame above all, came from;
- a member the master has `silence`d (its bus went bus-off) is sent nothing more until `unsilence`: the
  drives on it stop on their own watches, while the others still get the master's quick stop.

The receive does not spawn threads: where every member has a file descriptor (socketcan) it waits on all
of them with `select`; otherwise (python-can `virtual`, whose frames are in memory) it polls each member
without waiting and then sleeps `POLL_S` between rounds. The members are read round-robin from the one
after the last that gave a frame, so a busy bus cannot starve another.
"""
from __future__ import annotations

import select
import time
from collections.abc import Iterable, Sequence

import can

from drivers.protocol import SYNC_COB_ID

#: COB-IDs sent to every bus whatever their low 7 bits say
BROADCAST_IDS = frozenset({0x000, SYNC_COB_ID, 0x100, 0x7E4, 0x7E5})
POLL_S = 0.0002   # between polling rounds on members without a file descriptor (virtual)


def group_of(bus: can.BusABC) -> BusGroup | None:
    """The BusGroup `bus` is, or is in front of through proxies (drivers/busproxy.py), else None."""
    from drivers.busproxy import ProxyBus

    while isinstance(bus, ProxyBus):
        bus = bus.inner
    return bus if isinstance(bus, BusGroup) else None


def node_of(cob_id: int) -> int:
    """The node id in an 11-bit CANopen COB-ID (0 for the broadcasts)."""
    return 0 if cob_id in BROADCAST_IDS else cob_id & 0x7F


class BusGroup(can.BusABC):
    """The member buses `buses`, named `names`, with the node ids of each in `nodes` (see the module doc).
    `shutdown` shuts every member down."""

    def __init__(self, buses: Sequence[can.BusABC], names: Sequence[str], nodes: Sequence[Iterable[int]]) -> None:
        if not (len(buses) == len(names) == len(nodes)) or not buses:
            raise ValueError("a bus group needs one name and one node list per member bus")
        self.buses = list(buses)
        self.names = [str(x) for x in names]
        self.route: dict[int, int] = {}
        for i, members in enumerate(nodes):
            for node in members:
                if node in self.route:
                    raise ValueError(f"node {node} is on {self.names[self.route[node]]} and {self.names[i]}")
                self.route[node] = i
        self._next = 0
        self.silenced: set[int] = set()          # members sent nothing (bus-off), by index
        self.plain_sync: set[int] = set()        # members whose SYNC goes without the counter byte
        self._plain = can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)
        self.sent_at = [0.0] * len(self.buses)   # wall-clock time each member last took a frame (the CAN log's)
        super().__init__(channel="+".join(self.names))

    @property
    def channel_info(self) -> str:  # type: ignore[override]  # a class attribute in BusABC, the members' here
        """The members, `a+b`."""
        return "+".join(self.names)

    def bus_of(self, node: int) -> int | None:
        """The index of the member bus `node` is on, or None."""
        return self.route.get(node)

    @property
    def state(self) -> can.BusState:
        """The worst member's python-can state: ERROR (bus-off) over PASSIVE over ACTIVE."""
        states = [b.state for b in self.buses]
        for worst in (can.BusState.ERROR, can.BusState.PASSIVE):
            if worst in states:
                return worst
        return can.BusState.ACTIVE

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        for b in self.buses:
            b.state = new_state

    def members_of(self, msg: can.Message) -> list[int]:
        """The indices of the member buses `msg` goes to: its node's, or every one for a broadcast
        (silenced ones included: `send` skips them)."""
        i = None if msg.is_extended_id else self.route.get(node_of(msg.arbitration_id))
        return list(range(len(self.buses))) if i is None else [i]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """To the bus of the frame's node; a broadcast, or a node on no bus, to every bus in order; never
        to a silenced member."""
        for i in self.members_of(msg):
            if i in self.silenced:
                continue
            plain = msg.arbitration_id == SYNC_COB_ID and i in self.plain_sync and not msg.is_extended_id
            self.buses[i].send(self._plain if plain else msg, timeout)
            self.sent_at[i] = time.time()

    def silence(self, name: str) -> bool:
        """Send nothing more on member `name` (bus-off); False if no member has that name."""
        if name not in self.names:
            return False
        self.silenced.add(self.names.index(name))
        return True

    def unsilence(self) -> None:
        """Every member may be sent to again (after an explicit restart)."""
        self.silenced.clear()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """The next frame of any member (already filtered by it), named by its member, or None after `timeout`."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self._poll()
            if msg is not None:
                return msg, True
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return None, True
            self._wait(left)

    def _poll(self) -> can.Message | None:
        """One frame from the first member that has one, round-robin, without waiting."""
        n = len(self.buses)
        for k in range(n):
            i = (self._next + k) % n
            msg = self.buses[i].recv(0.0)
            if msg is not None:
                self._next = (i + 1) % n
                msg.channel = self.names[i]
                return msg
        return None

    def _wait(self, left: float | None) -> None:
        """Until a member may have a frame: select on their descriptors where all have one, else a short sleep."""
        fds = []
        for b in self.buses:
            try:
                fd = b.fileno()
            except (NotImplementedError, AttributeError, OSError):
                fd = -1
            if fd < 0:
                time.sleep(POLL_S if left is None else min(POLL_S, left))
                return
            fds.append(fd)
        select.select(fds, [], [], left)

    def fileno(self) -> int:
        """No one descriptor stands for the group."""
        return -1

    def shutdown(self) -> None:
        """Shut every member down."""
        if self._is_shutdown:
            return
        super().shutdown()
        for b in self.buses:
            b.shutdown()
