"""The CiA 402 power state machine as pure code, shared by the master and the simulated drive.

Master side: `decode_statusword` and `next_controlword` walk a drive to a wanted state.
Drive side: `apply_controlword` and the `on_*` events are the one definition of transitions 0–16.
"""
from __future__ import annotations

import enum
from typing import NamedTuple


class State(enum.Enum):
    """Power states of CiA 402 (plus UNKNOWN for a statusword matching no pattern)."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"
    UNKNOWN = "unknown"


class Mode(enum.IntEnum):
    """Modes of operation 0x6060 / 0x6061."""

    NONE = 0
    PROFILE_POSITION = 1
    PROFILE_VELOCITY = 3
    PROFILE_TORQUE = 4
    HOMING = 6
    INTERPOLATED_POSITION = 7
    CYCLIC_SYNC_POSITION = 8
    CYCLIC_SYNC_VELOCITY = 9
    CYCLIC_SYNC_TORQUE = 10


def supported_modes_bits(modes: list[int] | tuple[int, ...]) -> int:
    """0x6502 value for a list of modes (bit n-1 for mode n: PP bit 0, homing bit 5, CSP bit 7)."""
    bits = 0
    for m in modes:
        if not 1 <= m <= 10:
            raise ValueError(f"mode {m} has no bit in 0x6502")
        bits |= 1 << (m - 1)
    return bits


# --- statusword bits 0x6041 ---------------------------------------------------------------------
SW_READY_TO_SWITCH_ON = 0x0001
SW_SWITCHED_ON = 0x0002
SW_OPERATION_ENABLED = 0x0004
SW_FAULT = 0x0008
SW_VOLTAGE_ENABLED = 0x0010
SW_QUICK_STOP = 0x0020  # 1 = quick stop NOT active
SW_SWITCH_ON_DISABLED = 0x0040
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_INTERNAL_LIMIT = 0x0800
SW_OMS1 = 0x1000  # operation-mode specific bit 12
SW_OMS2 = 0x2000  # operation-mode specific bit 13
# mode-specific meanings of bits 10, 12, 13
SW_CSP_FOLLOWS_COMMAND = SW_OMS1  # CSP: 1 = target used; 0 = target position ignored
SW_CSP_FOLLOWING_ERROR = SW_OMS2
SW_PP_SETPOINT_ACK = SW_OMS1
SW_PP_FOLLOWING_ERROR = SW_OMS2
SW_HOMING_TARGET_REACHED = SW_TARGET_REACHED
SW_HOMING_ATTAINED = SW_OMS1
SW_HOMING_ERROR = SW_OMS2

# (mask, value) patterns of the CiA 402 statusword, in the order they are tested
STATUSWORD_PATTERNS: tuple[tuple[int, int, State], ...] = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

# the statusword base value a drive shows in each state (voltage enabled and remote are added by the sim)
STATE_STATUSWORD: dict[State, int] = {
    State.NOT_READY_TO_SWITCH_ON: 0x00,
    State.SWITCH_ON_DISABLED: 0x40,
    State.READY_TO_SWITCH_ON: 0x21,
    State.SWITCHED_ON: 0x23,
    State.OPERATION_ENABLED: 0x27,
    State.QUICK_STOP_ACTIVE: 0x07,
    State.FAULT_REACTION_ACTIVE: 0x0F,
    State.FAULT: 0x08,
}


def _build_sw_table() -> tuple[State, ...]:
    table = []
    for low in range(0x80):  # bits 0..6 decide the state
        state = State.UNKNOWN
        for mask, value, s in STATUSWORD_PATTERNS:
            if low & mask == value:
                state = s
                break
        table.append(state)
    return tuple(table)


_SW_TABLE = _build_sw_table()


def decode_statusword(sw: int) -> State:
    """Power state of a statusword by the CiA 402 masks (one table lookup)."""
    return _SW_TABLE[sw & 0x7F]


def encode_statusword(state: State, extra: int = SW_VOLTAGE_ENABLED | SW_REMOTE) -> int:
    """Statusword a drive in `state` reports, with `extra` bits (voltage, remote, mode bits) or-ed in.

    Bits that belong to the state pattern are forced, so `extra` cannot fake another state.
    """
    base = STATE_STATUSWORD[state]
    mask = 0x6F if state in _MASK_6F else 0x4F
    return (extra & ~mask & 0xFFFF) | base


_MASK_6F = frozenset({State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED,
                      State.QUICK_STOP_ACTIVE})

# --- controlword 0x6040 ---------------------------------------------------------------------------
CW_BIT_SWITCH_ON = 0x0001
CW_BIT_ENABLE_VOLTAGE = 0x0002
CW_BIT_QUICK_STOP = 0x0004  # 0 = quick stop requested
CW_BIT_ENABLE_OPERATION = 0x0008
CW_BIT_FAULT_RESET = 0x0080  # rising edge
CW_BIT_HALT = 0x0100
CW_PP_NEW_SETPOINT = 0x0010  # PP: new set-point (rising edge)
CW_PP_CHANGE_IMMEDIATELY = 0x0020
CW_PP_RELATIVE = 0x0040
CW_HOMING_START = 0x0010  # homing: operation start (rising edge)

CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_DISABLE_OPERATION = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_FAULT_RESET = 0x80
CW_STATE_BITS = 0x8F  # the bits the power state machine looks at

# --- transitions ----------------------------------------------------------------------------------
S = State


class Transition(NamedTuple):
    """One numbered CiA 402 transition: from, to, and what causes it."""

    number: int
    source: State | None
    target: State
    cause: str


TRANSITIONS: dict[int, Transition] = {t.number: t for t in (
    Transition(0, None, S.NOT_READY_TO_SWITCH_ON, "power on / reset"),
    Transition(1, S.NOT_READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, "initialisation complete"),
    Transition(2, S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, "shutdown"),
    Transition(3, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, "switch on"),
    Transition(4, S.SWITCHED_ON, S.OPERATION_ENABLED, "enable operation"),
    Transition(5, S.OPERATION_ENABLED, S.SWITCHED_ON, "disable operation"),
    Transition(6, S.SWITCHED_ON, S.READY_TO_SWITCH_ON, "shutdown"),
    Transition(7, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, "quick stop / disable voltage"),
    Transition(8, S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON, "shutdown"),
    Transition(9, S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED, "disable voltage"),
    Transition(10, S.SWITCHED_ON, S.SWITCH_ON_DISABLED, "quick stop / disable voltage"),
    Transition(11, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, "quick stop"),
    Transition(12, S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, "quick stop complete (option 0-4) / disable voltage"),
    Transition(13, None, S.FAULT_REACTION_ACTIVE, "fault"),
    Transition(14, S.FAULT_REACTION_ACTIVE, S.FAULT, "fault reaction complete"),
    Transition(15, S.FAULT, S.SWITCH_ON_DISABLED, "fault reset (rising edge of bit 7)"),
    Transition(16, S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED, "enable operation (quick stop option 5-8)"),
)}


def quick_stop_stays(option: int) -> bool:
    """True if quick-stop option code 0x605A keeps the drive in QUICK STOP ACTIVE (codes 5–8)."""
    return 5 <= option <= 8


def quick_stop_ramp(option: int) -> str:
    """Which deceleration a quick-stop option uses: 'none' (0: coast), 'profile' (1, 5: 0x6084),
    'quick' (2, 6: 0x6085) or 'limit' (3, 4, 7, 8: current/voltage limit)."""
    if option == 0:
        return "none"
    if option in (1, 5):
        return "profile"
    if option in (2, 6):
        return "quick"
    if option in (3, 4, 7, 8):
        return "limit"
    raise ValueError(f"quick stop option code {option} is not 0..8")


def _command(cw: int) -> str:
    """The device-control command a controlword carries (bit 7 handled by the caller)."""
    if not cw & CW_BIT_ENABLE_VOLTAGE:
        return "disable_voltage"
    if not cw & CW_BIT_QUICK_STOP:
        return "quick_stop"
    if not cw & CW_BIT_SWITCH_ON:
        return "shutdown"
    if cw & CW_BIT_ENABLE_OPERATION:
        return "enable_operation"
    return "switch_on"  # also 'disable operation' from OPERATION ENABLED


def apply_controlword(state: State, cw: int, prev_cw: int = 0, *,
                      quick_stop_option: int = 6) -> tuple[State, int | None]:
    """Drive-side: the state after receiving controlword `cw` (previous one `prev_cw`) and the
    transition number taken, or `(state, None)` if none. One transition per call: a drive given
    0x0F in READY TO SWITCH ON goes 3 then, on the next call, 4."""
    if state is S.FAULT:
        if cw & CW_BIT_FAULT_RESET and not prev_cw & CW_BIT_FAULT_RESET:
            return S.SWITCH_ON_DISABLED, 15
        return state, None
    if state is S.NOT_READY_TO_SWITCH_ON or state is S.FAULT_REACTION_ACTIVE or state is S.UNKNOWN:
        return state, None
    cmd = _command(cw)
    if state is S.QUICK_STOP_ACTIVE and cmd == "enable_operation" and not quick_stop_stays(quick_stop_option):
        return state, None   # 16 only where 0x605A keeps the drive in QUICK STOP ACTIVE (options 5-8)
    return DRIVE_TRANSITIONS.get((state, cmd), (state, None))


#: CiA 402's device control transitions, drive-side: (state, controlword command) -> (new state, number).
#: 0, 1, 13, 14 (power-up, self-test, fault) and 15 (fault reset, an edge) are not commands of this table.
DRIVE_TRANSITIONS: dict[tuple[State, str], tuple[State, int]] = {
    (S.SWITCH_ON_DISABLED, "shutdown"): (S.READY_TO_SWITCH_ON, 2),
    (S.READY_TO_SWITCH_ON, "switch_on"): (S.SWITCHED_ON, 3),
    (S.READY_TO_SWITCH_ON, "enable_operation"): (S.SWITCHED_ON, 3),
    (S.SWITCHED_ON, "enable_operation"): (S.OPERATION_ENABLED, 4),
    (S.OPERATION_ENABLED, "switch_on"): (S.SWITCHED_ON, 5),
    (S.SWITCHED_ON, "shutdown"): (S.READY_TO_SWITCH_ON, 6),
    (S.READY_TO_SWITCH_ON, "disable_voltage"): (S.SWITCH_ON_DISABLED, 7),
    (S.READY_TO_SWITCH_ON, "quick_stop"): (S.SWITCH_ON_DISABLED, 7),
    (S.OPERATION_ENABLED, "shutdown"): (S.READY_TO_SWITCH_ON, 8),
    (S.OPERATION_ENABLED, "disable_voltage"): (S.SWITCH_ON_DISABLED, 9),
    (S.SWITCHED_ON, "disable_voltage"): (S.SWITCH_ON_DISABLED, 10),
    (S.SWITCHED_ON, "quick_stop"): (S.SWITCH_ON_DISABLED, 10),
    (S.OPERATION_ENABLED, "quick_stop"): (S.QUICK_STOP_ACTIVE, 11),
    (S.QUICK_STOP_ACTIVE, "disable_voltage"): (S.SWITCH_ON_DISABLED, 12),
    (S.QUICK_STOP_ACTIVE, "enable_operation"): (S.OPERATION_ENABLED, 16),
}


def on_power_up() -> tuple[State, int]:
    """Drive-side: transition 0 (power on / node reset)."""
    return S.NOT_READY_TO_SWITCH_ON, 0


def on_init_complete(state: State) -> tuple[State, int | None]:
    """Drive-side: transition 1 once self-test is done."""
    if state is S.NOT_READY_TO_SWITCH_ON:
        return S.SWITCH_ON_DISABLED, 1
    return state, None


def on_fault(state: State) -> tuple[State, int | None]:
    """Drive-side: transition 13 (a fault occurs) from any state but FAULT / FAULT REACTION ACTIVE."""
    if state is S.FAULT or state is S.FAULT_REACTION_ACTIVE:
        return state, None
    return S.FAULT_REACTION_ACTIVE, 13


def on_fault_reaction_complete(state: State) -> tuple[State, int | None]:
    """Drive-side: transition 14 once the fault reaction (stop) is done."""
    if state is S.FAULT_REACTION_ACTIVE:
        return S.FAULT, 14
    return state, None


def on_quick_stop_complete(state: State, quick_stop_option: int) -> tuple[State, int | None]:
    """Drive-side: transition 12 when the quick-stop ramp has ended and option 0–4 says leave."""
    if state is S.QUICK_STOP_ACTIVE and not quick_stop_stays(quick_stop_option):
        return S.SWITCH_ON_DISABLED, 12
    return state, None


_WANTABLE = frozenset({S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED,
                       S.QUICK_STOP_ACTIVE})

# (state, wanted) -> (controlword, transition); built from the CiA 402 graph, shortest path first step
_NEXT: dict[tuple[State, State], tuple[int, int | None]] = {}
for _w, _cw in ((S.SWITCH_ON_DISABLED, CW_DISABLE_VOLTAGE), (S.READY_TO_SWITCH_ON, CW_SHUTDOWN),
                (S.SWITCHED_ON, CW_SWITCH_ON), (S.OPERATION_ENABLED, CW_ENABLE_OPERATION),
                (S.QUICK_STOP_ACTIVE, CW_QUICK_STOP)):
    _NEXT[(_w, _w)] = (_cw, None)  # already there: hold the command that keeps it
_NEXT.update({
    (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON): (CW_SHUTDOWN, 2),
    (S.SWITCH_ON_DISABLED, S.SWITCHED_ON): (CW_SHUTDOWN, 2),
    (S.SWITCH_ON_DISABLED, S.OPERATION_ENABLED): (CW_SHUTDOWN, 2),
    (S.SWITCH_ON_DISABLED, S.QUICK_STOP_ACTIVE): (CW_QUICK_STOP, None),
    (S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED): (CW_DISABLE_VOLTAGE, 7),
    (S.READY_TO_SWITCH_ON, S.SWITCHED_ON): (CW_SWITCH_ON, 3),
    (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED): (CW_SWITCH_ON, 3),
    (S.READY_TO_SWITCH_ON, S.QUICK_STOP_ACTIVE): (CW_QUICK_STOP, 7),
    (S.SWITCHED_ON, S.SWITCH_ON_DISABLED): (CW_DISABLE_VOLTAGE, 10),
    (S.SWITCHED_ON, S.READY_TO_SWITCH_ON): (CW_SHUTDOWN, 6),
    (S.SWITCHED_ON, S.OPERATION_ENABLED): (CW_ENABLE_OPERATION, 4),
    (S.SWITCHED_ON, S.QUICK_STOP_ACTIVE): (CW_QUICK_STOP, 10),
    (S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED): (CW_DISABLE_VOLTAGE, 9),
    (S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON): (CW_SHUTDOWN, 8),
    (S.OPERATION_ENABLED, S.SWITCHED_ON): (CW_DISABLE_OPERATION, 5),
    (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE): (CW_QUICK_STOP, 11),
    (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED): (CW_DISABLE_VOLTAGE, 12),
    (S.QUICK_STOP_ACTIVE, S.READY_TO_SWITCH_ON): (CW_DISABLE_VOLTAGE, 12),
    (S.QUICK_STOP_ACTIVE, S.SWITCHED_ON): (CW_DISABLE_VOLTAGE, 12),
})


def next_controlword(state: State, wanted: State, *, prev_controlword: int = 0,
                     quick_stop_option: int = 6) -> tuple[int, int | None]:
    """Master-side: the controlword that takes a drive in `state` one step towards `wanted`, and
    the transition number it causes (None: none, e.g. hold, or wait for the drive's own 0/1/14).

    From FAULT the step is fault reset (15), which needs a rising edge: if `prev_controlword`
    already had bit 7 set, 0x00 is returned first (no transition). A quick stop asked of a drive
    below OPERATION ENABLED drops it to SWITCH ON DISABLED (7/10). QUICK STOP ACTIVE goes back to
    OPERATION ENABLED by 16 if `quick_stop_option` is 5–8, else through SWITCH ON DISABLED (12).
    """
    if wanted not in _WANTABLE:
        raise ValueError(f"cannot command a drive into {wanted.value!r}: only {sorted(s.value for s in _WANTABLE)}")
    if state is S.FAULT:
        if prev_controlword & CW_BIT_FAULT_RESET:
            return CW_DISABLE_VOLTAGE, None
        return CW_FAULT_RESET, 15
    if state is S.NOT_READY_TO_SWITCH_ON or state is S.FAULT_REACTION_ACTIVE or state is S.UNKNOWN:
        return CW_DISABLE_VOLTAGE, None  # the drive moves on by itself (1 / 14)
    if state is S.QUICK_STOP_ACTIVE and wanted is S.OPERATION_ENABLED:
        if quick_stop_stays(quick_stop_option):
            return CW_ENABLE_OPERATION, 16
        return CW_DISABLE_VOLTAGE, 12
    return _NEXT[(state, wanted)]


def transition_text(number: int) -> str:
    """'11: operation enabled -> quick stop active (quick stop)' style text for events and logs."""
    t = TRANSITIONS[number]
    src = t.source.value if t.source else "any"
    return f"{t.number}: {src} -> {t.target.value} ({t.cause})"
