"""Supervisor state machine and the path clock's synchronised ramp-down."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, strategies as st

from bridge.pathclock import PathClock, stop_time_s
from bridge.supervisor import Fault, State, Supervisor, TransitionError

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)


def _walk_to_moving(sup: Supervisor) -> None:
    for s in (State.PREOP, State.READY, State.ENABLED, State.MOVING):
        sup.go(s, "test")


def test_fault_while_moving_stops_and_first_fault_is_reason() -> None:
    sup = Supervisor()
    _walk_to_moving(sup)
    assert sup.state is State.MOVING and not sup.faults
    assert sup.trip(Fault("heartbeat_lost", "no heartbeat for 250 ms", node=3, cycle=10))
    assert sup.state is State.STOPPING and sup.faults
    assert not sup.trip(Fault("missing_tpdo", "3 in a row", node=4, cycle=11))
    assert sup.reason is not None and sup.reason.node == 3
    sup.go(State.FAULT, "at rest")
    with pytest.raises(TransitionError):
        sup.go(State.MOVING, "no motion on its own")
    sup.reset()
    assert sup.state is State.PREOP and not sup.faults


def test_fault_before_enable_goes_to_fault_directly() -> None:
    sup = Supervisor()
    sup.go(State.PREOP)
    sup.trip(Fault("identity", "vendor mismatch", node=1))
    assert sup.state is State.FAULT


def test_illegal_transition_raises() -> None:
    with pytest.raises(TransitionError):
        Supervisor().go(State.MOVING)


@given(period=st.floats(0.001, 0.05), duration=st.floats(0.05, 2.0))
def test_path_clock_ramp_reaches_rest_monotonically(period: float, duration: float) -> None:
    clock = PathClock(period_s=period)
    for _ in range(5):
        clock.advance()
    clock.stop(duration)
    last_tau, last_rate = clock.tau_s, clock.rate
    steps = 0
    while not clock.at_rest:
        tau = clock.advance()
        assert tau >= last_tau and clock.rate <= last_rate
        last_tau, last_rate = tau, clock.rate
        steps += 1
        assert steps <= math.ceil(max(duration, period) / period) + 1
    # path time gained during the stop is about half the ramp (cosine rate), never more than the ramp
    assert clock.tau_s - 5 * period <= max(duration, period) + 1e-9


def test_stop_time_respects_acceleration() -> None:
    t = stop_time_s(250.0, 5000.0)
    assert t >= math.pi * 250.0 / 5000.0
    assert stop_time_s(1.0, 5000.0) == 0.1
    with pytest.raises(ValueError):
        stop_time_s(1.0, 0.0)
