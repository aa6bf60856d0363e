"""The supervisor's state machine (docs/design.md, where a fault goes): which state the robot is in, and why it left it.

States run OFFLINE → PREOP → READY → ENABLED → MOVING → STOPPING → FAULT; recovery is explicit
(fault reset, re-enable), never motion on its own. The first fault of a run is its reason.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field


class State(enum.Enum):
    """Supervisor states."""

    OFFLINE = "offline"
    PREOP = "preop"
    READY = "ready"
    ENABLED = "enabled"
    MOVING = "moving"
    STOPPING = "stopping"
    FAULT = "fault"


#: Allowed transitions; anything else is a programming error.
_ALLOWED: dict[State, frozenset[State]] = {
    State.OFFLINE: frozenset({State.PREOP, State.FAULT}),
    State.PREOP: frozenset({State.READY, State.OFFLINE, State.FAULT}),
    State.READY: frozenset({State.ENABLED, State.PREOP, State.OFFLINE, State.FAULT}),
    State.ENABLED: frozenset({State.MOVING, State.READY, State.STOPPING, State.FAULT}),
    State.MOVING: frozenset({State.ENABLED, State.STOPPING, State.FAULT}),
    State.STOPPING: frozenset({State.FAULT, State.READY, State.ENABLED}),
    State.FAULT: frozenset({State.PREOP, State.READY, State.OFFLINE}),
}


class FaultCause(enum.StrEnum):
    """Why a run stopped: one name per trigger of the safety list. A `str`, so the summary, the JSON and
    the tests read the names as they are printed."""

    # reported by the drives or the bus (master events, bridge/safety.py)
    HEARTBEAT_LOST = "heartbeat_lost"
    EMCY = "emcy"
    DRIVE_FAULT = "drive_fault"
    NODE_REBOOT = "node_reboot"
    TPDO_MISSING = "tpdo_missing"
    CAN_SEND_FAILED = "can_send_failed"
    BUS_ERROR = "bus_error"
    BUS_OFF = "bus_off"
    SECOND_MASTER = "second_master"
    # the cycle's checks of targets and feedback
    FOLLOWING_ERROR = "following_error"
    FK_RESIDUAL = "fk_residual"
    DRIVE_STATE = "drive_state"
    TARGET_NAN = "target_nan"
    ROPE_SPEED = "rope_speed"
    TRAVEL = "travel"
    CARRIAGE_SPEED = "carriage_speed"
    CARRIAGE_ACCEL = "carriage_accel"
    SCALING = "scaling"
    ALLOCATION = "allocation"
    MODEL_MISMATCH = "model_mismatch"
    SYNC_STALL = "sync_stall"
    LOG_WRITE_FAILED = "log_write_failed"
    # the session: start-up, pre-flight, the user
    START_UP = "start_up"
    POSE_UNKNOWN = "pose_unknown"
    PREFLIGHT = "preflight"
    WINDOWS = "windows"
    INTERRUPTED = "interrupted"


@dataclass(frozen=True)
class Fault:
    """One safety trigger: what (cause), where (node, None for the whole robot), when, and detail."""

    cause: FaultCause
    detail: str
    node: int | None = None
    cycle: int = -1
    time_s: float = 0.0

    def __str__(self) -> str:
        where = f" on node {self.node}" if self.node is not None else ""
        return f"{self.cause}{where} at cycle {self.cycle} (t={self.time_s:.3f} s): {self.detail}"


class TransitionError(RuntimeError):
    """A state change the state machine does not allow (a bug, not a user error)."""


@dataclass
class Supervisor:
    """Holds the state, the transition history and the faults; the cycle asks it what to do."""

    state: State = State.OFFLINE
    faults: list[Fault] = field(default_factory=list)
    history: list[tuple[State, State, str]] = field(default_factory=list)

    def go(self, new: State, reason: str = "") -> None:
        """Change state, recording why; refuses transitions the machine does not have."""
        if new is self.state:
            return
        if new not in _ALLOWED[self.state]:
            raise TransitionError(f"{self.state.value} -> {new.value} is not allowed ({reason})")
        self.history.append((self.state, new, reason))
        self.state = new

    def trip(self, fault: Fault) -> bool:
        """Record a fault; start stopping if the robot may be moving. True if this is the first fault."""
        first = not self.faults
        self.faults.append(fault)
        if self.state in (State.MOVING, State.ENABLED):
            self.go(State.STOPPING, str(fault))
        elif self.state not in (State.STOPPING, State.FAULT):
            self.go(State.FAULT, str(fault))
        return first

    @property
    def reason(self) -> Fault | None:
        """The first fault of the run, the one that stopped it."""
        return self.faults[0] if self.faults else None

    def reset(self) -> None:
        """Explicit fault reset: back to PREOP with the fault list cleared (no motion follows by itself)."""
        if self.state is not State.FAULT:
            raise TransitionError(f"fault reset only from fault, not {self.state.value}")
        self.go(State.PREOP, "fault reset")
        self.faults.clear()
