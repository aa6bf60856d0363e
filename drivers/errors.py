"""Errors raised by the CANopen master: SDO aborts and timeouts, configuration mismatches, bad targets.

All are `DriverError`s with a one-line message naming node, object and values, so the CLI and the
supervisor can show them as they are (drivers/ must not import bridge/, hence its own hierarchy).
"""
from __future__ import annotations


class DriverError(Exception):
    """Base class of every error the drivers layer raises on purpose."""


class SettingsError(DriverError, ValueError):
    """The `bus`/`drives` settings handed to the master are incomplete or out of range."""


class SdoError(DriverError):
    """An SDO transfer failed; `node`, `index`, `sub` say which object."""

    def __init__(self, message: str, node: int, index: int, sub: int) -> None:
        super().__init__(message)
        self.node = node
        self.index = index
        self.sub = sub


class SdoAbortError(SdoError):
    """The server (or we) aborted the transfer with a CiA 301 abort code."""

    def __init__(self, node: int, index: int, sub: int, code: int, text: str, by_server: bool = True) -> None:
        who = "drive" if by_server else "master"
        super().__init__(
            f"node {node}: SDO 0x{index:04X}:{sub} aborted by {who}: 0x{code:08X} {text}", node, index, sub
        )
        self.code = code
        self.text = text


class SdoTimeoutError(SdoError):
    """No SDO response within the timeout, after all retries."""

    def __init__(self, node: int, index: int, sub: int, timeout_s: float, attempts: int) -> None:
        super().__init__(
            f"node {node}: SDO 0x{index:04X}:{sub} timed out ({attempts} attempts of {timeout_s * 1000:.0f} ms)",
            node, index, sub,
        )
        self.timeout_s = timeout_s
        self.attempts = attempts


class BootError(DriverError):
    """Nodes did not report boot-up (or any heartbeat) within the boot timeout."""

    def __init__(self, missing: list[int], timeout_s: float) -> None:
        super().__init__(f"no boot-up/heartbeat from node(s) {missing} within {timeout_s:.1f} s")
        self.missing = missing


class IdentityError(DriverError):
    """A drive's 0x1018 identity (or 0x1000 device type) is not the expected one."""


class ConfigMismatchError(DriverError):
    """Read-back after configuration differs from what was written: lists node, object and both values."""

    def __init__(self, mismatches: list[str]) -> None:
        head = "; ".join(mismatches[:4]) + (f"; … {len(mismatches) - 4} more" if len(mismatches) > 4 else "")
        super().__init__(f"configuration read-back differs: {head}")
        self.mismatches = mismatches


class EdsError(DriverError):
    """A drive's EDS cannot be loaded, or refuses the configuration before anything is written: an
    object missing, typed or accessible otherwise than the master needs, not mappable, or PDO maps
    without the cycle's objects. `problems` are one line each (node, object, EDS, need)."""

    def __init__(self, problems: list[str], head: str = "refused before any write") -> None:
        shown = "; ".join(problems[:4]) + (f"; … {len(problems) - 4} more" if len(problems) > 4 else "")
        super().__init__(f"EDS check {head}: {shown}")
        self.problems = problems


class TargetError(DriverError, ValueError):
    """A commanded target or controlword is not a valid integer in range (never clamped silently)."""


class StateError(DriverError):
    """Drives did not reach a wanted CiA 402 state in time; `failed` maps node → state name."""

    def __init__(self, what: str, failed: dict[int, str]) -> None:
        parts = ", ".join(f"node {n}: {s}" for n, s in sorted(failed.items()))
        super().__init__(f"{what} failed on {len(failed)} drive(s): {parts}")
        self.failed = failed

