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


@dataclass(frozen=True)
class Fault:
    """One safety trigger: what (cause), where (node, None for the whole robot), when, and detail."""

    cause: str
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
