"""Tests of drivers.cia402: statusword decoding, the drive-side transitions, the master's walk to a state."""
from __future__ import annotations

import pytest
from hypothesis import given, strategies as st

from drivers import cia402 as c
from drivers.cia402 import State as S

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

REAL_STATES = [s for s in S if s is not S.UNKNOWN]


@pytest.mark.parametrize("sw,state", [
    (0x0000, S.NOT_READY_TO_SWITCH_ON), (0x0250, S.SWITCH_ON_DISABLED), (0x0231, S.READY_TO_SWITCH_ON),
    (0x0233, S.SWITCHED_ON), (0x1637, S.OPERATION_ENABLED), (0x0217, S.QUICK_STOP_ACTIVE),
    (0x021F, S.FAULT_REACTION_ACTIVE), (0x0218, S.FAULT), (0x0208, S.FAULT), (0x0001, S.UNKNOWN),
])
def test_decode_statusword_typical_drive_words(sw: int, state: S) -> None:
    assert c.decode_statusword(sw) is state


@given(st.sampled_from(REAL_STATES), st.integers(0, 0xFFFF))
def test_encode_then_decode_is_identity_whatever_the_extra_bits(state: S, extra: int) -> None:
    assert c.decode_statusword(c.encode_statusword(state, extra)) is state


def test_every_transition_number_0_to_16_is_defined() -> None:
    assert sorted(c.TRANSITIONS) == list(range(17))
    assert "11: operation enabled -> quick stop active" in c.transition_text(11)


# (state, controlword) -> (new state, transition) straight from the CiA 402 table
CASES = [
    (S.SWITCH_ON_DISABLED, 0x06, S.READY_TO_SWITCH_ON, 2),
    (S.READY_TO_SWITCH_ON, 0x07, S.SWITCHED_ON, 3),
    (S.READY_TO_SWITCH_ON, 0x0F, S.SWITCHED_ON, 3),
    (S.SWITCHED_ON, 0x0F, S.OPERATION_ENABLED, 4),
    (S.OPERATION_ENABLED, 0x07, S.SWITCHED_ON, 5),
    (S.SWITCHED_ON, 0x06, S.READY_TO_SWITCH_ON, 6),
    (S.READY_TO_SWITCH_ON, 0x00, S.SWITCH_ON_DISABLED, 7),
    (S.READY_TO_SWITCH_ON, 0x02, S.SWITCH_ON_DISABLED, 7),
    (S.OPERATION_ENABLED, 0x06, S.READY_TO_SWITCH_ON, 8),
    (S.OPERATION_ENABLED, 0x00, S.SWITCH_ON_DISABLED, 9),
    (S.SWITCHED_ON, 0x02, S.SWITCH_ON_DISABLED, 10),
    (S.OPERATION_ENABLED, 0x02, S.QUICK_STOP_ACTIVE, 11),
    (S.OPERATION_ENABLED, 0x0B, S.QUICK_STOP_ACTIVE, 11),
    (S.QUICK_STOP_ACTIVE, 0x00, S.SWITCH_ON_DISABLED, 12),
    (S.QUICK_STOP_ACTIVE, 0x0F, S.OPERATION_ENABLED, 16),
    (S.FAULT, 0x80, S.SWITCH_ON_DISABLED, 15),
    (S.OPERATION_ENABLED, 0x0F, S.OPERATION_ENABLED, None),
    (S.SWITCH_ON_DISABLED, 0x0F, S.SWITCH_ON_DISABLED, None),
    (S.FAULT_REACTION_ACTIVE, 0x80, S.FAULT_REACTION_ACTIVE, None),
]


@pytest.mark.parametrize("state,cw,new,number", CASES)
def test_apply_controlword_table(state: S, cw: int, new: S, number: int | None) -> None:
    got = c.apply_controlword(state, cw, 0, quick_stop_option=6)
    assert got == (new, number)
    if number is not None:
        assert c.TRANSITIONS[number].target is new


def test_fault_reset_needs_a_rising_edge() -> None:
    assert c.apply_controlword(S.FAULT, 0x80, 0x80) == (S.FAULT, None)
    assert c.apply_controlword(S.FAULT, 0x80, 0x00) == (S.SWITCH_ON_DISABLED, 15)
    assert c.next_controlword(S.FAULT, S.OPERATION_ENABLED, prev_controlword=0x80) == (0x00, None)
    assert c.next_controlword(S.FAULT, S.OPERATION_ENABLED, prev_controlword=0x00) == (0x80, 15)


@pytest.mark.parametrize("option,stays", [(0, False), (1, False), (2, False), (3, False), (4, False),
                                          (5, True), (6, True), (7, True), (8, True)])
def test_quick_stop_option_codes(option: int, stays: bool) -> None:
    assert c.quick_stop_stays(option) is stays
    re_enable = c.apply_controlword(S.QUICK_STOP_ACTIVE, 0x0F, 0, quick_stop_option=option)
    assert re_enable == ((S.OPERATION_ENABLED, 16) if stays else (S.QUICK_STOP_ACTIVE, None))
    done = c.on_quick_stop_complete(S.QUICK_STOP_ACTIVE, option)
    assert done == ((S.QUICK_STOP_ACTIVE, None) if stays else (S.SWITCH_ON_DISABLED, 12))
    assert c.quick_stop_ramp(option) in {"none", "profile", "quick", "limit"}
    with pytest.raises(ValueError, match="9"):
        c.quick_stop_ramp(9)


def test_drive_side_events() -> None:
    assert c.on_power_up() == (S.NOT_READY_TO_SWITCH_ON, 0)
    assert c.on_init_complete(S.NOT_READY_TO_SWITCH_ON) == (S.SWITCH_ON_DISABLED, 1)
    assert c.on_fault(S.OPERATION_ENABLED) == (S.FAULT_REACTION_ACTIVE, 13)
    assert c.on_fault(S.FAULT) == (S.FAULT, None)
    assert c.on_fault_reaction_complete(S.FAULT_REACTION_ACTIVE) == (S.FAULT, 14)


def _walk(start: S, wanted: S, option: int) -> list[int]:
    """Drive the machine with next_controlword/apply_controlword (and the drive's own events)."""
    state, prev, taken = start, 0, []
    for _ in range(8):
        if state is wanted:
            return taken
        cw, expected = c.next_controlword(state, wanted, prev_controlword=prev, quick_stop_option=option)
        new, number = c.apply_controlword(state, cw, prev, quick_stop_option=option)
        assert number == expected, (state, wanted, cw)
        if number is None:
            new, number = (c.on_init_complete(state) if state is S.NOT_READY_TO_SWITCH_ON
                           else c.on_fault_reaction_complete(state))
        if number is not None:
            taken.append(number)
        state, prev = new, cw
    raise AssertionError(f"{start} never reached {wanted}: {taken}")


@given(st.sampled_from(REAL_STATES), st.sampled_from([S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON,
                                                      S.SWITCHED_ON, S.OPERATION_ENABLED]),
       st.integers(0, 8))
def test_next_controlword_reaches_every_wanted_state(start: S, wanted: S, option: int) -> None:
    taken = _walk(start, wanted, option)
    assert len(taken) <= 5
    for number in taken:
        assert number in c.TRANSITIONS


def test_walk_from_fault_to_enabled_uses_15_2_3_4() -> None:
    assert _walk(S.FAULT, S.OPERATION_ENABLED, 6) == [15, 2, 3, 4]
    assert _walk(S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED, 6) == [16]
    assert _walk(S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED, 2) == [12, 2, 3, 4]
    assert c.next_controlword(S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE) == (0x02, 11)
    with pytest.raises(ValueError, match="fault"):
        c.next_controlword(S.SWITCHED_ON, S.FAULT)


def test_supported_modes_bits() -> None:
    assert c.supported_modes_bits([1, 6, 8]) == 0xA1
    with pytest.raises(ValueError):
        c.supported_modes_bits([0])
