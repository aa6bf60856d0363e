"""The baseline the benchmarks measure the master against: what any python-can program must do to
read one cycle's answers, with no CANopen layer (no attribution, no state, no checks)."""
from __future__ import annotations

import time

import can

from drivers.pdo import TPDO1
from drivers.protocol import TPDO_BASES

COB_TPDO1 = TPDO_BASES[0]


def recv_tpdo1s(bus: can.BusABC, pos: list[int], end: float | None = None) -> int:
    """Receive TPDO1 of nodes 1…len(pos) into `pos` (position actual) until each came or none is
    there (`end` None: what is queued, as on a lockstep bus) or `time.perf_counter()` passed `end`;
    the number received."""
    got = 0
    while got < len(pos):
        rx = bus.recv(0.0 if end is None else max(end - time.perf_counter(), 0.0))
        if rx is None:
            break
        i = rx.arbitration_id - COB_TPDO1 - 1
        if 0 <= i < len(pos):
            pos[i] = TPDO1.unpack_from(rx.data)[1]
            got += 1
    return got
