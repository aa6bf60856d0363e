"""The cyclic exchange and the master's consumers against hand-made frames (a tiny PDO responder thread)."""
from __future__ import annotations

import random

import can
import numpy as np
import pytest

from drivers.errors import BootError, TargetError
from drivers.events import EventKind, SteppedClock
from drivers.master import Master
from drivers.nmt import NmtCommand
from tests.master_rig import LIMITS, NODES, Responder, channel, settings

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)


@pytest.fixture()
def rig():
    ch = channel()
    resp = Responder(ch)
    bus = can.Bus(interface="virtual", channel=ch)
    clk = SteppedClock(100.0)
    m = Master(bus, settings(tpdo_deadline_ms=200), clock=clk)
    yield m, resp, bus, clk
    m.close()
    resp.close()
    bus.shutdown()


def _cycle(m: Master, clk: SteppedClock, targets, cw=0x0F):
    res = m.exchange(np.full(16, cw, dtype=np.uint16), np.asarray(targets, dtype=np.int32), clk.now())
    clk.advance(0.01)
    return res


def test_exchange_follows_targets_and_decodes_tpdo2(rig) -> None:
    m, resp, _, clk = rig
    base = np.array([LIMITS[n][1] // 2 for n in NODES])
    for k in range(30):
        tg = base + 100 * k + np.arange(16)
        res = _cycle(m, clk, tg)
        assert res.all_in, res.missing_mask
        assert np.array_equal(res.positions, tg)  # the responder echoes the target it latched
        assert (res.statuswords == 0x0237).all()
    assert resp.syncs == 30 and resp.rpdos == 30 * 16
    _cycle(m, clk, tg)  # TPDO2 of SYNC 30 are picked up at the start of the next cycle
    assert m.cycle.following_errors == list(NODES) and m.cycle.torques == [-n for n in NODES]
    assert m.cycle.counters.missing == [0] * 16


def test_bad_targets_are_refused_naming_node(rig) -> None:
    m, _, _, clk = rig
    ok = np.full(16, 1000, dtype=np.int32)
    with pytest.raises(TargetError, match="integer counts, got dtype float64"):
        m.exchange(np.zeros(16, np.uint16), ok.astype(float), clk.now())
    bad = ok.copy()
    bad[4] = LIMITS[5][1] + 1
    with pytest.raises(TargetError, match=rf"node 5: target {LIMITS[5][1] + 1} counts outside software limits"):
        m.exchange(np.zeros(16, np.uint16), bad, clk.now())
    with pytest.raises(TargetError, match="need 16 controlwords"):
        m.exchange(np.zeros(15, np.uint16), ok, clk.now())
    with pytest.raises(TargetError, match="node 1: controlword 70000 is not a u16"):
        m.exchange(np.array([70000] + [0] * 15), ok, clk.now())
    assert m.cycle.cycle == 0  # nothing was sent


def test_missing_tpdos_fault_after_limit(rig) -> None:
    m, resp, _, clk = rig
    m.cycle.deadline_s = 0.03
    tg = np.full(16, 5000, dtype=np.int32)
    _cycle(m, clk, tg)
    resp.silent.add(9)
    kinds = []
    for _ in range(3):
        res = _cycle(m, clk, tg)
        assert res.missing_mask.tolist() == [n == 9 for n in NODES]
        kinds.append([(e.kind, e.node) for e in res.events])
    assert kinds[0] == [] and kinds[1] == []
    assert (EventKind.TPDO_MISSING, 9) in kinds[2]
    assert m.cycle.counters.missing[8] == 3 and m.cycle.counters.in_a_row[8] == 3
    resp.silent.clear()
    res = _cycle(m, clk, tg)
    assert res.all_in and m.cycle.counters.in_a_row[8] == 0


class FailingBus(can.BusABC):
    """Wraps a bus; `send` raises CanOperationError (a full transmit queue) while `fail` is set."""

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        self.fail = False
        self.channel_info = "failing"
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail:
            raise can.CanOperationError("Transmit buffer full")
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        self._is_shutdown = True
        super().shutdown()


def test_can_send_failure_is_a_fault_event_with_cause() -> None:
    ch = channel()
    resp = Responder(ch)
    inner = can.Bus(interface="virtual", channel=ch)
    bus = FailingBus(inner)
    clk = SteppedClock()
    m = Master(bus, settings(tpdo_deadline_ms=30), clock=clk)
    try:
        tg = np.full(16, 5000, dtype=np.int32)
        first = _cycle(m, clk, tg)
        assert {e.kind for e in first.events} == {EventKind.STATE_402} and first.all_in
        bus.fail = True
        res = _cycle(m, clk, tg)
        ev = [e for e in res.events if e.kind is EventKind.CAN_SEND_FAILED]
        assert ev and ev[0].is_fault and "Transmit buffer full" in ev[0].detail
        assert res.missing_mask.all()  # nothing went out, nothing came back
        bus.fail = False
        assert _cycle(m, clk, tg).all_in
    finally:
        m.close()
        resp.close()
        bus.shutdown()
        inner.shutdown()


def test_second_master_on_sync_and_rpdo_ids(rig) -> None:
    m, _, _, clk = rig
    tg = np.full(16, 5000, dtype=np.int32)
    other = can.Bus(interface="virtual", channel=rig[2].channel_id)
    try:
        other.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        other.send(can.Message(arbitration_id=0x203, data=bytes(6), is_extended_id=False))
        res = _cycle(m, clk, tg)
        sm = [e for e in res.events if e.kind is EventKind.SECOND_MASTER]
        assert len(sm) == 2 and {e.data["cob_id"] for e in sm} == {0x080, 0x203}
        assert all(e.is_fault for e in sm)
    finally:
        other.shutdown()


def _frames(bus: can.BusABC, *frames: tuple[int, bytes]) -> None:
    for cob, data in frames:
        bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))


def test_heartbeat_lost_emcy_and_bootup_mid_run(rig) -> None:
    m, _, bus, clk = rig
    other = can.Bus(interface="virtual", channel=bus.channel_id)
    tg = np.full(16, 5000, dtype=np.int32)
    try:
        m.nmt(NmtCommand.START)
        for k in range(30):  # heartbeats of all nodes every 100 ms, except node 5 after 0.1 s
            if k % 10 == 0:
                _frames(other, *[(0x700 + n, b"\x05") for n in NODES if not (n == 5 and k > 0)])
            res = _cycle(m, clk, tg)
            lost = [e for e in res.events if e.kind is EventKind.HEARTBEAT_LOST]
            if lost:
                break
        # node 5's last heartbeat was at cycle 0 (t0); detectable at t0 + 250 ms = cycle 25
        assert lost and lost[0].node == 5 and k <= 25 + 2, k
        assert all(e.node == 5 for e in lost)
        _frames(other, (0x084, bytes((0x11, 0x86, 0x08, 0, 0, 0, 0, 0))))
        res = _cycle(m, clk, tg)
        em = [e for e in res.events if e.kind is EventKind.EMCY]
        assert em[0].node == 4 and em[0].data["code"] == 0x8611 and "following error" in em[0].detail
        _frames(other, (0x706, b"\x00"))
        res = _cycle(m, clk, tg)
        boot = [e for e in res.events if e.kind is EventKind.BOOTUP]
        assert boot[0].node == 6 and boot[0].is_fault and "rebooted" in boot[0].detail
    finally:
        other.shutdown()


def test_error_frames_become_tiered_bus_events(rig) -> None:
    """Error-passive is counted (its limit not yet passed), then bus-off is the fault (tiers: test_can_error_tiers)."""
    m, _, bus, clk = rig
    other = can.Bus(interface="virtual", channel=bus.channel_id)
    try:
        other.send(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes((0, 0x20, 0, 0, 0, 0, 0, 0))))
        other.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))
        res = _cycle(m, clk, np.full(16, 5000, dtype=np.int32))
        got = [(e.kind, e.detail.split(" [")[0]) for e in res.events
               if e.kind in (EventKind.BUS_STATE, EventKind.BUS_OFF)]
        assert got == [(EventKind.BUS_STATE, "controller problem, TX error-passive"), (EventKind.BUS_OFF, "bus-off")]
        assert "2 error frames, 0 warning, 1 passive, 1 bus-off" in res.events[-1].detail or any(
            "1 bus-off" in e.detail for e in res.events)
        assert m.silent
    finally:
        other.shutdown()


def test_master_heartbeat_producer_period(rig) -> None:
    m, _, bus, clk = rig
    other = can.Bus(interface="virtual", channel=bus.channel_id)
    try:
        for _ in range(50):  # 0.5 s at 10 ms
            _cycle(m, clk, np.full(16, 5000, dtype=np.int32))
        hb = []
        while (msg := other.recv(0.0)) is not None:
            if msg.arbitration_id == 0x77F:
                hb.append(msg.data[0])
        assert len(hb) == 5 and m.producer.sent == 5
    finally:
        other.shutdown()


def test_random_foreign_frames_crash_nothing_and_are_counted(rig) -> None:
    m, _, bus, clk = rig
    other = can.Bus(interface="virtual", channel=bus.channel_id)
    own = {0x000, 0x080, 0x77F} | {b + n for b in (0x200, 0x300, 0x400, 0x500, 0x600) for n in NODES}
    rng = random.Random(1)
    ids = [i for i in range(0x800) if i not in own]
    try:
        for _ in range(10_000):
            if rng.random() < 0.02:
                other.send(can.Message(arbitration_id=rng.randrange(1 << 29), is_extended_id=True,
                                       data=rng.randbytes(rng.randrange(9))))
            else:
                other.send(can.Message(arbitration_id=rng.choice(ids), is_extended_id=False,
                                       data=rng.randbytes(rng.randrange(9))))
        before = m.stats.received
        m.pump(0.2)
        assert m.stats.received - before == 10_000
        assert sum(m.stats.by_kind.values()) == 10_000
        assert m.stats.second_master == 0
        assert m.stats.foreign > 1000 and m.stats.other > 0
        res = _cycle(m, clk, np.full(16, 5000, dtype=np.int32))  # the cycle still works afterwards
        assert res.all_in
    finally:
        other.shutdown()


def test_reset_communication_drains_a_backlog_first() -> None:
    """Frames queued while the bus was unread (heartbeats during pre-flight) are read before the NMT
    reset goes out, so the boot-ups that follow have room in the receive queue."""
    from drivers.protocol import NmtState, encode_heartbeat, heartbeat_cob_id

    ch = channel()
    bus = can.Bus(interface="virtual", channel=ch)
    other = can.Bus(interface="virtual", channel=ch)
    m = Master(bus, settings(), clock=SteppedClock(100.0))
    for _ in range(50):
        for n in NODES:
            other.send(can.Message(arbitration_id=heartbeat_cob_id(n), is_extended_id=False,
                                   data=encode_heartbeat(NmtState.PREOPERATIONAL)))
    assert m.drain() == 50 * len(NODES)
    assert bus.recv(0.0) is None and m.drain() == 0
    for _ in range(50):
        other.send(can.Message(arbitration_id=heartbeat_cob_id(1), is_extended_id=False,
                               data=encode_heartbeat(NmtState.PREOPERATIONAL)))
    with pytest.raises(BootError):   # nobody answers the reset
        m.reset_communication(timeout_s=0.01)
    assert m.stats.by_kind["heartbeat"] >= 51 * len(NODES) - 15   # the backlog was read first
    bus.shutdown()
    other.shutdown()


class _SlowClock(SteppedClock):
    """A stepped clock that advances `per_read` s at every read: dispatching a burst takes time."""

    def __init__(self, t0: float, per_read: float) -> None:
        super().__init__(t0)
        self.per_read = per_read

    def now(self) -> float:
        t = super().now()
        self.advance(self.per_read)
        return t


def test_a_heartbeat_behind_a_burst_is_not_judged_lost_before_it_is_read() -> None:
    """Node 3's heartbeat waits in the receive queue behind a burst of 40 frames that takes 40 ms to
    dispatch, arriving 240 ms after its previous one (consumer time 250 ms): it is read before the
    drives' heartbeats are judged, so no loss; a node that really is silent is still lost afterwards."""
    ch = channel()
    bus = can.Bus(interface="virtual", channel=ch)
    other = can.Bus(interface="virtual", channel=ch)
    clk = _SlowClock(100.0, 0.0)
    m = Master(bus, settings(), clock=clk)
    try:
        _frames(other, *[(0x700 + n, b"\x7f") for n in NODES])
        m.drain()
        clk.advance(0.240)
        _frames(other, *[(0x580 + 1, bytes(8))] * 40, (0x700 + 3, b"\x7f"))   # a burst, then the heartbeat
        clk.per_read = 0.0005
        events: list = []
        unsub = m.events.subscribe(events.append)
        m.drain()
        lost = [e.node for e in events if e.kind is EventKind.HEARTBEAT_LOST]
        assert 3 not in lost, lost
        assert set(lost) == set(NODES) - {3}      # the others' heartbeats are 250+ ms old by then
        unsub()
    finally:
        m.close()
        other.shutdown()
        bus.shutdown()
