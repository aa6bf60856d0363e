"""The cyclic exchange never takes a late TPDO1 (the answer to an earlier SYNC) as this cycle's: owed
answers are counted per node, a lone owed answer is flagged ambiguous and can be reclassified."""
from __future__ import annotations

import struct
import time

import can
import numpy as np

from drivers.cycle import CyclicExchange
from drivers.events import EventKind, EventStream

NODES = tuple(range(1, 5))
_T1 = struct.Struct("<Hi")


class ScriptBus:
    """A bus whose recv returns, after each SYNC, the frames scripted for that cycle (then None)."""

    def __init__(self) -> None:
        self.script: dict[int, list[tuple[int, int]]] = {}   # cycle -> [(node, position)]
        self.syncs = 0
        self._rx: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == 0x080:
            self.syncs += 1
            self._rx = [can.Message(arbitration_id=0x180 + n, data=_T1.pack(0x0237, p), is_extended_id=False)
                        for n, p in self.script.get(self.syncs, [])]

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._rx.pop(0) if self._rx else None


def _exchange() -> tuple[CyclicExchange, ScriptBus, EventStream]:
    bus = ScriptBus()
    events = EventStream()
    ex = CyclicExchange(bus, NODES, {n: (0, 10**6) for n in NODES}, lambda m, t: None, events,
                        deadline_s=0.001, missing_limit=3)
    return ex, bus, events


def _cycle(ex: CyclicExchange):
    return ex.exchange(np.full(len(NODES), 0x0F), np.full(len(NODES), 1000), 0.0)


def _all(pos: int, skip: int | None = None) -> list[tuple[int, int]]:
    return [(n, pos + n) for n in NODES if n != skip]


def test_late_answer_in_the_next_window_is_not_this_cycles() -> None:
    ex, bus, _ = _exchange()
    bus.script = {1: _all(100, skip=2),                      # node 2 misses its deadline
                  2: [(2, 102)] + _all(200),                  # its late answer comes first, then SYNC 2's
                  3: _all(300)}
    r1 = _cycle(ex)
    assert r1.missing_mask.tolist() == [False, True, False, False]
    r2 = _cycle(ex)
    assert r2.all_in and not r2.ambiguous_mask.any()
    assert r2.positions.tolist() == [201, 202, 203, 204]     # SYNC 2's answer, not the late 102
    assert ex.counters.late[1] == 1 and ex.counters.duplicates[1] == 0
    assert _cycle(ex).positions.tolist() == [301, 302, 303, 304]


def test_two_missed_cycles_owe_two_answers() -> None:
    ex, bus, _ = _exchange()
    bus.script = {1: _all(100, skip=3), 2: _all(200, skip=3), 3: [(3, 103), (3, 203)] + _all(300)}
    _cycle(ex)
    _cycle(ex)
    r3 = _cycle(ex)
    assert r3.all_in and r3.positions.tolist() == [301, 302, 303, 304]
    assert ex.counters.late[2] == 2


def test_lone_owed_answer_is_ambiguous_and_can_be_reclassified() -> None:
    ex, bus, events = _exchange()
    seen = []
    events.subscribe(seen.append)
    bus.script = {1: _all(100, skip=4), 2: _all(200, skip=4) + [(4, 104)], 3: _all(300, skip=4) + [(4, 204)],
                  4: _all(400, skip=4) + [(4, 304)], 5: _all(500)}
    assert _cycle(ex).missing_mask[3]
    r2 = _cycle(ex)
    assert r2.ambiguous_mask.tolist() == [False, False, False, True] and r2.positions[3] == 104
    ex.reclassify_stale(3, 0.0, behind=1)       # the caller's model says: SYNC 1's answer
    assert ex.counters.missing[3] == 2 and ex.counters.in_a_row[3] == 2
    r3 = _cycle(ex)                             # 204 answers SYNC 2: owed again, lone again
    assert r3.ambiguous_mask[3] and r3.positions[3] == 204
    ex.reclassify_stale(3, 0.0, behind=1)       # third in a row: TPDO_MISSING, published next cycle
    assert not [e for e in seen if e.kind is EventKind.TPDO_MISSING]
    r4 = _cycle(ex)
    assert [e.node for e in r4.events if e.kind is EventKind.TPDO_MISSING] == [4]
    # a lone answer that the caller accepts as this cycle's clears the debt
    r5 = _cycle(ex)
    assert r5.positions.tolist() == [501, 502, 503, 504] and not r5.ambiguous_mask.any()


def test_sync_time_and_gap_come_from_the_clock() -> None:
    bus = ScriptBus()
    t = [10.0]
    ex = CyclicExchange(bus, NODES, {n: (0, 10**6) for n in NODES}, lambda m, now: None, EventStream(),
                        deadline_s=0.001, clock=lambda: t[0])
    r1 = _cycle(ex)
    t[0] = 10.025
    r2 = _cycle(ex)
    assert r1.sync_s == 10.0 and r1.sync_gap_s == 0.0
    assert r2.sync_s == 10.025 and abs(r2.sync_gap_s - 0.025) < 1e-12


class StalledBus(ScriptBus):
    """As ScriptBus, but the master's thread is "held up" over the whole window: a blocking recv sleeps past
    the deadline and returns nothing; the answers are then already received, bus-stamped `stamp_s` after
    the SYNC (python-can stamps with the wall clock)."""

    def __init__(self, stamp_s: float) -> None:
        super().__init__()
        self.stamp_s = stamp_s

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        super().send(msg, timeout)
        if msg.arbitration_id == 0x080:
            t = time.time() + self.stamp_s
            for m in self._rx:
                m.timestamp = t

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if timeout:
            time.sleep(timeout + 0.002)
            return None
        return super().recv(timeout)


def _stalled(stamp_s: float) -> tuple[CyclicExchange, StalledBus]:
    bus = StalledBus(stamp_s)
    ex = CyclicExchange(bus, NODES, {n: (0, 10**6) for n in NODES}, lambda m, t: None, EventStream(),
                        deadline_s=0.005, missing_limit=3)
    return ex, bus


def test_answers_stamped_in_the_window_count_when_the_master_was_held_up() -> None:
    ex, bus = _stalled(0.001)
    bus.script = {1: _all(100), 2: _all(200)}
    r1 = _cycle(ex)
    assert r1.all_in and r1.positions.tolist() == [101, 102, 103, 104]
    assert _cycle(ex).positions.tolist() == [201, 202, 203, 204]
    assert ex.counters.missing == [0, 0, 0, 0] and ex.counters.late == [0, 0, 0, 0]


def test_answers_stamped_after_the_deadline_stay_late_and_are_taken_next_cycle() -> None:
    ex, bus = _stalled(0.050)                   # sent 50 ms after the SYNC: the drives were late
    bus.script = {1: _all(100), 2: _all(200)}
    r1 = _cycle(ex)
    assert r1.missing_mask.all()                # the first late frame ends the drain, none is taken
    bus.stamp_s = 0.001
    r2 = _cycle(ex)                             # SYNC 1's answers are owed and skipped: SYNC 2's are taken
    assert r2.all_in and r2.positions.tolist() == [201, 202, 203, 204]
    assert ex.counters.late == [1, 1, 1, 1] and ex.counters.missing == [1, 1, 1, 1]
