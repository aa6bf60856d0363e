"""CAN error states in tiers (drivers/canerror.py and the master): warning and the return to
error-active are counted, error-passive past its limit is `bus_error`, bus-off is `bus_off` and the
master then sends nothing, until an explicit restart. SocketCAN meanings only on buses that carry them."""
from __future__ import annotations

import can
import numpy as np
import pytest

from drivers.canerror import (
    CAN_ERR_ACK,
    CAN_ERR_BUSOFF,
    CAN_ERR_CNT,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_WARNING,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_RESTARTED,
    BusErrorState,
    Tier,
    decode_socketcan_error,
)
from drivers.events import EventKind, SteppedClock
from drivers.master import Master
from tests.master_rig import Responder, channel, settings

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)


def err(cls: int, ctrl: int = 0, tec: int = 0, rec: int = 0) -> can.Message:
    """A SocketCAN error frame: class in the id, controller detail in data[1], counters in data[6:8]."""
    return can.Message(arbitration_id=cls, is_error_frame=True, data=bytes((0, ctrl, 0, 0, 0, 0, tec, rec)))


def test_decode_reads_classes_detail_and_counters() -> None:
    r = decode_socketcan_error(err(CAN_ERR_CRTL | CAN_ERR_CNT, CAN_ERR_CRTL_RX_WARNING, tec=12, rec=97))
    assert (r.tier, r.tec, r.rec, r.restarted) == (Tier.WARNING, 12, 97, False)
    assert "RX error warning" in r.text and "TEC 12 REC 97" in r.text
    assert decode_socketcan_error(err(CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE)).tier is Tier.PASSIVE
    assert decode_socketcan_error(err(CAN_ERR_CRTL, CAN_ERR_CRTL_ACTIVE)).tier is Tier.ACTIVE
    assert decode_socketcan_error(err(CAN_ERR_BUSOFF)).tier is Tier.BUS_OFF
    assert decode_socketcan_error(err(CAN_ERR_RESTARTED)).restarted
    ack = decode_socketcan_error(err(CAN_ERR_ACK))
    assert ack.tier is None and ack.text == "no ACK on transmission"


def test_warning_and_return_to_active_are_counted_not_faults() -> None:
    st = BusErrorState(0.2, socketcan=True)
    changes = st.on_error_frame(err(CAN_ERR_CRTL, CAN_ERR_CRTL_RX_WARNING), 1.0)
    changes += st.on_error_frame(err(CAN_ERR_ACK), 1.01)
    changes += st.on_error_frame(err(CAN_ERR_CRTL, CAN_ERR_CRTL_ACTIVE), 1.5)
    assert [c.fault for c in changes] == [None, None, None]
    assert st.tier is Tier.ACTIVE and st.check(10.0) == []
    h = st.health
    assert (h.error_frames, h.warnings, h.back_to_active, h.bus_errors, h.passive) == (3, 1, 1, 1, 0)
    assert "1 warning" in h.text() and "1 back to active" in h.text()


def test_error_passive_is_a_fault_only_past_its_limit() -> None:
    st = BusErrorState(0.2, socketcan=True)
    assert [c.fault for c in st.on_error_frame(err(CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE), 1.0)] == [None]
    assert st.check(1.19) == []
    fault = st.check(1.21)
    assert [c.fault for c in fault] == ["bus_error"] and "error-passive for 210 ms (limit 200 ms)" in fault[0].text
    assert st.check(1.5) == []                      # once
    # a short episode that ends in time is no fault
    short = BusErrorState(0.2, socketcan=True)
    short.on_error_frame(err(CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE), 1.0)
    short.on_error_frame(err(CAN_ERR_CRTL, CAN_ERR_CRTL_ACTIVE), 1.1)
    assert short.check(5.0) == [] and short.health.passive == 1
    # limit 0: error-passive is a fault at once
    zero = BusErrorState(0.0, socketcan=True)
    assert "bus_error" in [c.fault for c in zero.on_error_frame(err(CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE), 2.0)]


def test_bus_off_latches_until_a_restart() -> None:
    st = BusErrorState(0.2, socketcan=True)
    assert [c.fault for c in st.on_error_frame(err(CAN_ERR_BUSOFF), 1.0)] == ["bus_off"]
    assert st.on_error_frame(err(CAN_ERR_CRTL, CAN_ERR_CRTL_ACTIVE), 1.1) == []   # no way back but a restart
    assert st.tier is Tier.BUS_OFF
    back = st.on_error_frame(err(CAN_ERR_RESTARTED), 2.0)
    assert st.tier is Tier.ACTIVE and [c.fault for c in back] == [None] and st.health.restarts == 1


def test_other_interfaces_error_frames_get_no_socketcan_meaning() -> None:
    """A vendor interface's error frame with the bus-off bit pattern is a counted bus error, not bus-off."""
    st = BusErrorState(0.2, socketcan=False)
    changes = st.on_error_frame(err(CAN_ERR_BUSOFF), 1.0)
    assert [c.fault for c in changes] == [None] and st.tier is Tier.ACTIVE and st.health.bus_errors == 1


def test_python_can_bus_state_drives_the_tiers() -> None:
    st = BusErrorState(0.1, socketcan=False)
    assert [c.tier for c in st.on_bus_state(can.BusState.PASSIVE, 1.0)] == [Tier.PASSIVE]
    assert [c.fault for c in st.check(1.2)] == ["bus_error"]
    assert [c.fault for c in st.on_bus_state(can.BusState.ERROR, 1.3)] == ["bus_off"]
    # an interface that never reports a state (always ACTIVE) does not undo an error frame's tier
    framed = BusErrorState(0.1, socketcan=True)
    framed.on_error_frame(err(CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE), 1.0)
    assert framed.on_bus_state(can.BusState.ACTIVE, 1.05) == [] and framed.tier is Tier.PASSIVE


# --------------------------------------------------------------------------- the master

@pytest.fixture()
def rig():
    ch = channel()
    resp = Responder(ch)
    bus = can.Bus(interface="virtual", channel=ch)
    sniffer = can.Bus(interface="virtual", channel=ch)
    clk = SteppedClock(100.0)
    m = Master(bus, settings(tpdo_deadline_ms=50, error_passive_limit_ms=30), clock=clk)
    yield m, resp, bus, sniffer, clk
    m.close()
    resp.close()
    bus.shutdown()
    sniffer.shutdown()


def _cycles(m: Master, clk: SteppedClock, n: int) -> list:
    events = []
    for _ in range(n):
        res = m.exchange(np.full(16, 0x0F, dtype=np.uint16), np.full(16, 5000, dtype=np.int32), clk.now())
        events += res.events
        clk.advance(0.01)
    return events


def _sent_by_master(sniffer: can.BusABC, resp_ids: set[int]) -> list[int]:
    """CAN ids the sniffer saw that are not the responder's TPDOs (the master's frames)."""
    out = []
    while (msg := sniffer.recv(0.0)) is not None:
        if msg.arbitration_id not in resp_ids and not msg.is_error_frame:
            out.append(msg.arbitration_id)
    return out


def test_master_counts_a_warning_and_keeps_cycling(rig) -> None:
    m, _, bus, sniffer, clk = rig
    sniffer.send(err(CAN_ERR_CRTL, CAN_ERR_CRTL_RX_WARNING))
    ev = _cycles(m, clk, 3)
    assert [e.kind for e in ev if e.kind.value.startswith("bus")] == [EventKind.BUS_STATE]
    assert not any(e.is_fault for e in ev) and m.errors.health.warnings == 1 and not m.silent


def test_master_error_passive_past_limit_is_bus_error(rig) -> None:
    m, _, bus, sniffer, clk = rig
    sniffer.send(err(CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE))
    ev = _cycles(m, clk, 6)                      # 60 ms > the 30 ms limit
    faults = [e for e in ev if e.kind is EventKind.BUS_ERROR]
    assert len(faults) == 1 and faults[0].is_fault and "error-passive" in faults[0].detail
    assert not m.silent                          # frames still get through: the ramp can be driven


def test_master_sends_nothing_after_bus_off_until_restarted(rig) -> None:
    m, resp, bus, sniffer, clk = rig
    tpdo_ids = {0x180 + n for n in range(1, 17)} | {0x280 + n for n in range(1, 17)}
    _cycles(m, clk, 2)
    assert 0x080 in _sent_by_master(sniffer, tpdo_ids)          # SYNCs before
    sniffer.send(err(CAN_ERR_BUSOFF))
    ev = _cycles(m, clk, 1)
    assert [e.kind for e in ev if e.kind is EventKind.BUS_OFF] == [EventKind.BUS_OFF] and m.silent
    _sent_by_master(sniffer, tpdo_ids)
    _cycles(m, clk, 20)                                         # 200 ms: SYNC, RPDO, heartbeat all due
    assert not m._send_raw(0x601, bytes(8))                    # an SDO request, say: refused, not sent
    assert _sent_by_master(sniffer, tpdo_ids) == []
    m.resume_after_restart()
    assert not m.silent and m.errors.tier is Tier.ACTIVE and m.errors.health.restarts == 1
    _cycles(m, clk, 2)
    assert 0x080 in _sent_by_master(sniffer, tpdo_ids)


# --------------------------------------------------------------------------- a whole run (lockstep rig)

def _stride_with(frames_at: dict[float, list[can.Message]], limit_ms: float | None = None):
    """A 3 s stride on the lockstep rig with error frames injected at path times (s after the start-up
    ramp), from a second bus object on the rig's channel (as a CAN controller would report them)."""
    import dataclasses

    from bridge.config import load_config
    from bridge.demo import run_on_rig
    from bridge.trajectories import demo_stride

    cfg = load_config(None)
    if limit_ms is not None:
        cfg = dataclasses.replace(cfg, bus={**cfg.bus, "error_passive_limit_ms": limit_ms})
    traj = demo_stride(cfg, 3.0, 0.01)
    pending = sorted(frames_at.items())
    state: dict = {"bus": None, "k": {}, "after": []}

    def hook(rig, runner, k):
        if state["bus"] is None:
            state["bus"] = rig.other_bus()
        while (msg := state["bus"].recv(0.0)) is not None:   # what went on the wire since the last cycle
            if state["k"]:
                state["after"].append(msg.arbitration_id)
        while pending and k > 0 and runner.tau_s >= pending[0][0] + runner.null_offset_until_s:
            t, msgs = pending.pop(0)
            state["k"][t] = k
            for msg in msgs:
                state["bus"].send(msg)

    try:
        result, rig, lines = run_on_rig(cfg, traj, rig_hooks=[hook])
        while state["bus"] is not None and (msg := state["bus"].recv(0.0)) is not None:
            state["after"].append(msg.arbitration_id)     # the session's shutdown too
    finally:
        if state["bus"] is not None:
            state["bus"].shutdown()
    return result, rig, lines, state["k"], state["after"]


MASTER_IDS = (0x000, 0x080, *range(0x201, 0x211), *range(0x601, 0x611), 0x77F)   # NMT, SYNC, RPDO1, SDO, heartbeat


def test_error_warning_mid_stride_runs_on_to_result_ok_and_is_counted() -> None:
    from bridge.summary import format_summary

    result, _, _, ks, _ = _stride_with({1.3: [err(CAN_ERR_CRTL, CAN_ERR_CRTL_RX_WARNING)],
                                     1.6: [err(CAN_ERR_CRTL, CAN_ERR_CRTL_ACTIVE)]})
    assert len(ks) == 2 and result.reason is None and result.exit_code == 0
    text = format_summary(result.summary, result.reason)
    assert "1 warning" in text and "1 back to active" in text and "result" in text and "ok" in text.splitlines()[-1]


def test_error_passive_past_its_limit_stops_on_the_synchronised_ramp() -> None:
    result, _, _, ks, after = _stride_with({1.3: [err(CAN_ERR_CRTL, CAN_ERR_CRTL_TX_PASSIVE)]}, limit_ms=50)
    st = result.stats
    assert result.reason is not None and result.reason.cause == "bus_error", result.reason
    k0 = ks[1.3]
    assert k0 + 4 <= st.trip_cycle <= k0 + 7, (k0, st.trip_cycle)     # 50 ms = 5 SYNCs after it arrived
    rate = st.record.arrays()["rate"]
    assert rate[st.trip_cycle + 2] < 1.0 and rate[-1] == 0.0 and not st.quick_stop_fallback


def test_bus_off_stops_and_the_master_sends_nothing_more_the_drives_stop_themselves() -> None:
    result, rig, _, ks, after = _stride_with({1.3: [err(CAN_ERR_BUSOFF)]})
    st = result.stats
    assert result.reason is not None and result.reason.cause == "bus_off" and st.quick_stop_fallback
    assert result.exit_code == 3
    # after bus-off not one frame of the master's is on the wire (cycle and shutdown), while the drives
    # still send theirs; each stopped itself on its own watch (heartbeat consumer 0x1016 / SYNC loss)
    from drivers.cia402 import State as S

    assert after, "the sniffer saw nothing after bus-off at all"
    assert [a for a in after if a in MASTER_IDS] == []
    assert any(0x701 <= a <= 0x710 or 0x081 <= a <= 0x090 for a in after)   # drives' heartbeats / EMCY
    states = {n: d.state for n, d in rig.net.drives.items()}
    assert all(s in (S.QUICK_STOP_ACTIVE, S.FAULT, S.FAULT_REACTION_ACTIVE, S.SWITCH_ON_DISABLED)
               for s in states.values()), states
