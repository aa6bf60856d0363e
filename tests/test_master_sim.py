"""The master against 16 simulated drives (drivers/sim) on a python-can virtual bus, in lockstep on one
stepped clock: boot, configure (read-back verified), enable in parallel, CSP following, quick stop,
disable, homing; injected faults detected with the right cause within 2 SYNC periods; recovery."""
from __future__ import annotations

import math

import can
import numpy as np
import pytest

from drivers.cia402 import Mode, State
from drivers.events import Event, EventKind, SteppedClock
from drivers.master import Master
from drivers.sim.network import SimNetwork
from drivers.sim.testing import default_params
from tests.master_rig import NODES, channel, settings

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

PERIOD = 0.01
PARAMS = default_params(NODES)
TAU = PARAMS[1].lag_s
VMAX = PARAMS[1].vmax


class LockstepBus(can.BusABC):
    """The master's bus: sends go to the virtual channel; every recv first lets the simulated drives
    process what is pending and run their timers on the shared stepped clock (single thread, deterministic)."""

    def __init__(self, inner: can.BusABC, net_ref: list) -> None:
        self.inner = inner
        self.net_ref = net_ref
        self.fail_send = False
        self.channel_info = "lockstep"
        super().__init__(channel="lockstep")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail_send:
            raise can.CanOperationError("Transmit buffer full (injected)")
        self.inner.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.net_ref:
            self.net_ref[0].poll()
            self.net_ref[0].tick()
        return self.inner.recv(0.0)

    def _recv_internal(self, timeout):  # pragma: no cover - recv is overridden
        return self.inner.recv(0.0), False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


class Rig:
    """16 simulated drives + the master, wired in lockstep; `events` collects every master event."""

    def __init__(self) -> None:
        ch = channel()
        self.clock = SteppedClock(100.0)
        ref: list = []
        self.bus = LockstepBus(can.Bus(interface="virtual", channel=ch), ref)
        self.sim_bus = can.Bus(interface="virtual", channel=ch)
        self.net = SimNetwork(self.sim_bus, PARAMS, clock=self.clock.now)
        ref.append(self.net)
        # lockstep: every TPDO is in as soon as the sim has run, so a generous real-time deadline only
        # guards against the scheduler (2 shared cores), it never slows a cycle whose TPDOs are all in
        self.master = Master(self.bus, settings(tpdo_deadline_ms=100), clock=self.clock)
        self.events: list[Event] = []
        self.master.events.subscribe(self.events.append)

    def up(self) -> None:
        """Boot, configure, start and enable all 16 in CSP."""
        m = self.master
        m.wait_boot()
        m.configure()
        m.start()
        m.set_mode_all(Mode.CYCLIC_SYNC_POSITION)
        m.enable_all()

    def close(self) -> None:
        self.master.close()
        self.bus.shutdown()
        self.sim_bus.shutdown()


@pytest.fixture()
def rig():
    r = Rig()
    yield r
    r.close()


def _kinds(events: list[Event], kind: EventKind) -> list[Event]:
    return [e for e in events if e.kind is kind]


def test_boot_configure_enable_and_csp_follow_1000_cycles(rig: Rig) -> None:
    m = rig.master
    assert m.wait_boot() == set(NODES)
    rep = m.configure()
    assert set(rep.identities) == set(NODES)
    d = rig.net.drives[16]
    assert d.read_value((0x1A01, 1)) == 0x60F40020 and d.read_value((0x1801, 2)) == 10
    m.start()
    assert all(m.heartbeat.state[n] == 0x05 for n in NODES)
    assert m.set_mode_all(Mode.CYCLIC_SYNC_POSITION) in (list(NODES), [])
    assert m.set_mode_all(Mode.CYCLIC_SYNC_POSITION) == []  # idempotent: nothing rewritten
    t0 = rig.clock.now()
    rep = m.enable_all()
    assert rep.ok == list(NODES) and not rep.failed
    assert rep.cycles <= 5  # in parallel: a few SYNCs for all 16, not 16 x that
    assert all(s is State.OPERATION_ENABLED for s in m.cycle.states)
    assert rig.clock.now() - t0 < 0.1
    start = np.array(m.hold, dtype=np.int64)
    amp = 65_536  # 5 mm: peak 0.4e6 counts/s keeps the lag (tau*v) inside the 1 mm following-error window
    worst = 0
    cw = np.full(16, 0x0F, dtype=np.uint16)
    for k in range(1000):
        phase = 2 * math.pi * 0.5 * k * PERIOD  # starts at the hold position: no jump
        tg = (start + amp * (1 + np.arange(16) / 16) * (1 - np.cos(phase))).astype(np.int32)
        res = m.exchange(cw, tg)
        rig.clock.advance(PERIOD)
        assert res.all_in
        worst = max(worst, int(np.abs(res.positions.astype(np.int64) - tg).max()))
    assert worst <= TAU * VMAX + 1, worst
    assert worst > 0  # it did move and lag
    assert sum(m.cycle.counters.missing) == 0 and not _kinds(rig.events, EventKind.DRIVE_FAULT)


def test_quick_stop_disable_reenable_and_homing(rig: Rig) -> None:
    rig.up()
    m = rig.master
    rep = m.quick_stop_all()
    assert rep.ok == list(NODES)
    assert all(s is State.QUICK_STOP_ACTIVE for s in m.cycle.states)  # option 6: stays in quick stop
    m.disable_all()
    assert all(s is State.SWITCH_ON_DISABLED for s in m.cycle.states)
    m.enable_all()
    assert all(s is State.OPERATION_ENABLED for s in m.cycle.states)
    before = list(m.cycle.positions)
    assert any(p != 0 for p in before)
    rep = m.home_all()
    assert rep.ok == list(NODES)
    assert all(abs(p) <= 1 for p in m.cycle.positions)  # method 35: here is home (offset 0)
    assert all(v == int(Mode.CYCLIC_SYNC_POSITION) for v in m.read_all(0x6061, 0, "b").values())
    assert all(s is State.OPERATION_ENABLED for s in m.cycle.states)
    res = m.run_hold(5)
    assert res is not None and res.all_in and np.abs(res.positions).max() <= 1


def _run_until(rig: Rig, kind: EventKind, node: int | None, max_cycles: int = 100) -> tuple[Event, int]:
    m = rig.master
    for k in range(max_cycles):
        n0 = len(rig.events)
        m.hold_cycle()
        for e in rig.events[n0:]:
            if e.kind is kind and (node is None or e.node == node):
                return e, k + 1
    raise AssertionError(f"no {kind.value} event for node {node} in {max_cycles} cycles: {rig.events[-5:]}")


def test_heartbeat_lost_detected_within_two_periods(rig: Rig) -> None:
    rig.up()
    m = rig.master
    rig.net.inject("node=5,kind=heartbeat_stop")
    m.hold_cycle()
    last = m.heartbeat.last_seen[5]
    ev, _ = _run_until(rig, EventKind.HEARTBEAT_LOST, 5, 60)
    detectable = last + m.settings.heartbeat_timeout_s
    assert ev.is_fault and ev.time_s - detectable <= 2 * PERIOD + 1e-9, (ev.time_s, detectable)
    assert not [e for e in _kinds(rig.events, EventKind.HEARTBEAT_LOST) if e.node != 5]


def test_emcy_following_error_then_fault_reset_and_reenable(rig: Rig) -> None:
    rig.up()
    m = rig.master
    t_inject = rig.clock.now()
    rig.net.inject("node=3,kind=emcy,code=0x8611")
    ev, cycles = _run_until(rig, EventKind.EMCY, 3, 5)
    assert ev.data["code"] == 0x8611 and ev.is_fault and ev.time_s - t_inject <= 2 * PERIOD
    if not [e for e in rig.events if e.kind is EventKind.DRIVE_FAULT and e.node == 3]:
        _run_until(rig, EventKind.DRIVE_FAULT, 3, 2)
    assert m.cycle.states[2] is State.FAULT
    assert m.enable_all(check=False).failed == {3: "fault"}  # recovery is explicit, never automatic
    rep = m.fault_reset([3])
    assert rep.ok == [3] and m.cycle.states[2] is State.SWITCH_ON_DISABLED
    m.enable_all()
    assert all(s is State.OPERATION_ENABLED for s in m.cycle.states)


def test_missing_tpdos_and_reboot_mid_run(rig: Rig) -> None:
    rig.up()
    m = rig.master
    rig.net.inject("node=7,kind=silence")
    ev, cycles = _run_until(rig, EventKind.TPDO_MISSING, 7, 10)
    # detectable when the limit-th TPDO is missing: the limit-th cycle after the injection
    assert cycles - m.settings.missing_tpdo_limit <= 2, cycles
    assert m.cycle.counters.in_a_row[6] >= m.settings.missing_tpdo_limit
    t_inject = rig.clock.now()
    rig.net.inject("node=6,kind=reboot")
    ev, cycles = _run_until(rig, EventKind.BOOTUP, 6, 5)
    assert ev.is_fault and ev.time_s - t_inject <= 2 * PERIOD


def test_send_failure_and_second_master(rig: Rig) -> None:
    rig.up()
    m = rig.master
    rig.bus.fail_send = True
    ev, cycles = _run_until(rig, EventKind.CAN_SEND_FAILED, None, 2)
    assert cycles == 1 and "Transmit buffer full" in ev.detail and ev.is_fault
    rig.bus.fail_send = False
    m.run_hold(3)
    other = can.Bus(interface="virtual", channel=rig.bus.inner.channel_id)
    try:
        other.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        other.send(can.Message(arbitration_id=0x201, data=bytes(6), is_extended_id=False))
        ev, cycles = _run_until(rig, EventKind.SECOND_MASTER, None, 2)
        assert cycles == 1 and ev.is_fault
    finally:
        other.shutdown()
