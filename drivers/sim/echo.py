"""A PDO echo responder: the cyclic side of N drives and nothing else, for tests and benchmarks that
measure the master alone.

On every SYNC it sends each node's TPDO1 (statusword, position actual) with the position the node's
last RPDO1 asked for, and, every `tpdo2_every` SYNCs, TPDO2. It has no object dictionary, no SDO, NMT
or CiA 402 state machine: `drivers/sim` (`SimNetwork`) is the drive; this is the cheapest peer the
master can have, so that a benchmark's cost is the master's.
"""
from __future__ import annotations

import threading
from collections.abc import Sequence

import can

from drivers.pdo import RPDO1, TPDO1, TPDO2
from drivers.protocol import RPDO_BASES, SYNC_COB_ID, TPDO_BASES

COB_RPDO1, COB_TPDO1, COB_TPDO2 = RPDO_BASES[0], TPDO_BASES[0], TPDO_BASES[1]


class EchoResponder:
    """Answers SYNC on virtual channel `ch` for `nodes` in its own thread; nodes in `silent` send nothing."""

    def __init__(self, ch: str, nodes: Sequence[int] = tuple(range(1, 17)), *, statusword: int = 0x0237,
                 start: int = 1000, tpdo2_every: int | None = 10) -> None:
        self.bus = can.Bus(interface="virtual", channel=ch)
        self.nodes = tuple(nodes)
        self.statusword = statusword
        self.tpdo2_every = tpdo2_every
        self.pos = {n: start + n for n in self.nodes}
        self.silent: set[int] = set()
        self.syncs = 0
        self.rpdos = 0
        self._tpdo1 = {n: can.Message(arbitration_id=COB_TPDO1 + n, data=bytes(TPDO1.size), is_extended_id=False)
                       for n in self.nodes}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="echo-responder", daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(0.02)
            if m is None:
                continue
            aid = m.arbitration_id
            if COB_RPDO1 < aid <= COB_RPDO1 + 0x7F and len(m.data) == RPDO1.size:
                self.rpdos += 1
                if aid - COB_RPDO1 in self.pos:
                    self.pos[aid - COB_RPDO1] = RPDO1.unpack(m.data)[1]
            elif aid == SYNC_COB_ID:
                self.syncs += 1
                self._answer()

    def _answer(self) -> None:
        """One SYNC's TPDOs: TPDO1 from every node not silent, TPDO2 on every `tpdo2_every`-th SYNC."""
        tpdo2 = self.tpdo2_every is not None and self.syncs % self.tpdo2_every == 0
        for n in self.nodes:
            if n in self.silent:
                continue
            out = self._tpdo1[n]
            TPDO1.pack_into(out.data, 0, self.statusword, self.pos[n])
            self.bus.send(out)
            if tpdo2:
                self.bus.send(can.Message(arbitration_id=COB_TPDO2 + n, is_extended_id=False,
                                          data=TPDO2.pack(n, -n)))

    def close(self) -> None:
        """Stop the thread and close its bus."""
        self._stop.set()
        self._t.join(1.0)
        self.bus.shutdown()
