"""What a drive does on its own: CiA 402 option codes and the CiA 301 error behaviour, the values the
master writes, and what a drive's EDS lets it know when it cannot write them.

A ball screw back-drives under rope tension: every 402 state other than operation enabled removes the
motor's torque, so the carriages hold only by their brakes (`drives.holding_brake`). Each reaction must
therefore ramp first and leave the rest to the brake; an option code that removes torque at once
(0x605B/0x605C/0x605E = 0, 0x6007 = 2) is refused.

- 0x605A quick-stop option and 0x6085 quick-stop deceleration: required (the master's and the drives'
  own stop); 0x6085 per carriage, so that every carriage stops in the same time.
- 0x605B shutdown, 0x605C disable operation: 1, the slow-down ramp first; 0x605E fault reaction: 2, the
  quick-stop ramp; 0x6007 abort connection (a 0x1016 consumer timed out): 3, quick stop; 0x1029:1 error
  behaviour on a communication error: 1, no NMT change (the drive goes on answering SDO and sending its
  TPDOs, so a master that comes back sees the stop). Written where the EDS has them; where it does not,
  `check` and the start-up say that the drive's own behaviour is unknown.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from drivers.pdo import ObjectWrite


@dataclass(frozen=True)
class Reaction:
    """One object that decides what a drive does on its own: the value the master writes, what each
    value means, and the values that remove torque without a ramp first."""

    index: int
    sub: int
    fmt: str
    value: int
    name: str
    when: str                                   # the event it decides, for `check`
    meaning: Mapping[int, str]
    torque_off_at_once: frozenset[int] = frozenset()

    @property
    def key(self) -> str:
        return f"0x{self.index:04X}:{self.sub}"

    def describe(self, value: int) -> str:
        """e.g. '2 (quick-stop ramp)'."""
        return f"{value} ({self.meaning.get(value, 'vendor-specific')})"


SHUTDOWN = Reaction(0x605B, 0, "h", 1, "shutdown option code", "on shutdown",
                    {0: "torque off at once", 1: "slow-down ramp, then torque off"}, frozenset({0}))
DISABLE_OPERATION = Reaction(0x605C, 0, "h", 1, "disable operation option code", "on disable operation",
                             {0: "torque off at once", 1: "slow-down ramp, then torque off"}, frozenset({0}))
FAULT_REACTION = Reaction(0x605E, 0, "h", 2, "fault reaction option code", "on a fault",
                          {0: "torque off at once", 1: "slow-down ramp, then torque off",
                           2: "quick-stop ramp, then torque off", 3: "current limit, then torque off",
                           4: "voltage limit, then torque off"}, frozenset({0}))
ABORT_CONNECTION = Reaction(0x6007, 0, "h", 3, "abort connection option code", "on a lost master (0x1016)",
                            {0: "no action", 1: "fault, then the fault reaction",
                             2: "disable voltage: torque off at once", 3: "quick stop"}, frozenset({2}))
ERROR_BEHAVIOUR = Reaction(0x1029, 1, "B", 1, "error behaviour, communication error", "NMT on a communication error",
                           {0: "pre-operational", 1: "no change", 2: "stopped"})
#: written where the EDS has them (the quick-stop pair is required: drivers/pdo.parameter_plan)
OPTIONAL = (SHUTDOWN, DISABLE_OPERATION, FAULT_REACTION, ABORT_CONNECTION, ERROR_BEHAVIOUR)
QUICK_STOP_MEANING = {0: "torque off at once", 1: "slow-down ramp, then switch on disabled",
                      2: "quick-stop ramp, then switch on disabled", 5: "slow-down ramp, then hold",
                      6: "quick-stop ramp, then hold", 7: "current limit, then hold", 8: "voltage limit, then hold"}


def reaction_writes(present: Callable[[int], bool] | None) -> list[ObjectWrite]:
    """The optional reactions' writes, for the objects the EDS has (`present(index)`; all without one)."""
    return [ObjectWrite(r.index, r.sub, r.fmt, r.value) for r in OPTIONAL if present is None or present(r.index)]


def _default(var: Any) -> int | None:
    try:
        return int(var.default) if var is not None and var.default is not None else None
    except (TypeError, ValueError):
        return None


def reaction_problems(od: Any, node: int) -> list[tuple[int, str]]:
    """(node, problem) for a reaction the EDS has read-only with a value that removes torque at once."""
    out = []
    for r in OPTIONAL:
        var = od.var(r.index, r.sub)
        value = _default(var)
        if var is not None and not var.writable and value in r.torque_off_at_once:
            out.append((node, f"{r.key} {r.name} is {r.describe(value)} and read-only in the EDS {od.file}: "
                              f"{r.when} the carriage would lose torque without a ramp first"))
    return out


def reaction_table(od: Any, quick_stop_option: int) -> list[tuple[str, str]]:
    """(event, what the drive does) as the master leaves it configured, for `check` and the start-up:
    the value written, the EDS's read-only value, or unknown where the EDS lacks the object."""
    meaning = QUICK_STOP_MEANING.get(quick_stop_option, 'vendor-specific')
    rows = [("on quick stop", f"0x605A:0 {quick_stop_option} ({meaning})")]
    for r in OPTIONAL:
        var = od.var(r.index, r.sub)
        if var is None:
            rows.append((r.when, f"{r.key} not in its EDS: the drive's own behaviour, unknown"))
        elif var.writable:
            rows.append((r.when, f"{r.key} {r.describe(r.value)}"))
        else:
            value = _default(var)
            rows.append((r.when, f"{r.key} {r.describe(value) if value is not None else 'unknown'} (read-only)"))
    return rows


def unknown_reactions(od: Any) -> list[str]:
    """What a drive with this EDS decides on its own that the master cannot know (objects it lacks)."""
    return [f"{r.key} {r.name} not in the EDS {od.file}: {r.when}, the drive's own behaviour (unknown)"
            for r in OPTIONAL if od.var(r.index, r.sub) is None]


__all__ = ["ABORT_CONNECTION", "DISABLE_OPERATION", "ERROR_BEHAVIOUR", "FAULT_REACTION", "OPTIONAL",
           "QUICK_STOP_MEANING", "Reaction", "SHUTDOWN", "reaction_problems", "reaction_table", "reaction_writes",
           "unknown_reactions"]
