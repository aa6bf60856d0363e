"""Faults injectable into simulated drives at run time, and their text form for the CLI and SDO.

`FaultSpec.parse("node=3,kind=emcy,code=0x8611,at=2.5")`; kinds: heartbeat_stop, emcy, stuck,
jump (counts=N), reboot, silence, slow_sdo (ms=N), power_off; optional `for=S` ends the fault
after S seconds (heartbeat_stop, stuck, silence, slow_sdo, power_off). `at` counts from the simulator's
start, or with `from=motion` from the moment the node (any node, without `node=`) first moves in
operation enabled: a fault at a point of the master's path, wherever its start-up puts that.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from drivers import protocol as p

if TYPE_CHECKING:
    from drivers.sim.slave import SimDrive

KINDS = ("heartbeat_stop", "emcy", "stuck", "jump", "reboot", "silence", "slow_sdo", "power_off")
_ALIASES = {"hb_stop": "heartbeat_stop", "heartbeat": "heartbeat_stop", "glitch": "jump",
            "position_jump": "jump", "no_tpdo": "silence", "reset": "reboot"}
_KEYS = ("node", "kind", "at", "code", "counts", "ms", "for", "from")
SINCE = ("start", "motion")   # what `at` counts from


def _int(key: str, text: str, spec: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise ValueError(f"fault spec {spec!r}: {key}={text!r} is not an integer") from None


def _float(key: str, text: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"fault spec {spec!r}: {key}={text!r} is not a number") from None
    if value < 0 or value != value:
        raise ValueError(f"fault spec {spec!r}: {key}={text!r} must be >= 0")
    return value


@dataclass(frozen=True)
class FaultSpec:
    """One fault: which node (None = all), what, when (s after start) and its parameters."""

    kind: str
    node: int | None = None
    at: float = 0.0
    code: int = p.EMCY_GENERIC
    counts: int = 0
    ms: int = 0
    duration: float | None = None  # the `for=` key
    since: str = "start"           # the `from=` key: what `at` counts from (SINCE)

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """Parse `key=value,...`; every error names the spec and the bad key."""
        spec = text.strip()
        if not spec:
            raise ValueError("fault spec is empty (expected e.g. 'node=3,kind=stuck,at=1.0')")
        fields: dict[str, str] = {}
        for part in spec.split(","):
            if "=" not in part:
                raise ValueError(f"fault spec {spec!r}: {part.strip()!r} is not key=value")
            key, value = (s.strip() for s in part.split("=", 1))
            if key not in _KEYS:
                raise ValueError(f"fault spec {spec!r}: unknown key {key!r} (keys: {', '.join(_KEYS)})")
            if key in fields:
                raise ValueError(f"fault spec {spec!r}: key {key!r} given twice")
            fields[key] = value
        if "kind" not in fields:
            raise ValueError(f"fault spec {spec!r}: kind= is missing (one of {', '.join(KINDS)})")
        kind = _ALIASES.get(fields["kind"], fields["kind"])
        if kind not in KINDS:
            raise ValueError(f"fault spec {spec!r}: kind={fields['kind']!r} unknown (one of {', '.join(KINDS)})")
        node: int | None = None
        if fields.get("node", "all") != "all":
            node = _int("node", fields["node"], spec)
            if not 1 <= node <= p.MAX_NODE_ID:
                raise ValueError(f"fault spec {spec!r}: node={node} outside 1..127")
        code = _int("code", fields["code"], spec) if "code" in fields else p.EMCY_GENERIC
        if not 0 <= code <= 0xFFFF:
            raise ValueError(f"fault spec {spec!r}: code={fields['code']} does not fit 16 bits")
        counts = _int("counts", fields["counts"], spec) if "counts" in fields else 0
        ms = _int("ms", fields["ms"], spec) if "ms" in fields else 0
        if kind == "jump" and "counts" not in fields:
            raise ValueError(f"fault spec {spec!r}: kind=jump needs counts=N")
        if kind == "slow_sdo" and ms <= 0:
            raise ValueError(f"fault spec {spec!r}: kind=slow_sdo needs ms=N > 0")
        duration = _float("for", fields["for"], spec) if "for" in fields else None
        at = _float("at", fields["at"], spec) if "at" in fields else 0.0
        since = fields.get("from", "start")
        if since not in SINCE:
            raise ValueError(f"fault spec {spec!r}: from={since!r} unknown (one of {', '.join(SINCE)})")
        return cls(kind=kind, node=node, at=at, code=code, counts=counts, ms=ms, duration=duration, since=since)

    def __str__(self) -> str:
        parts = [f"kind={self.kind}"]
        if self.node is not None:
            parts.insert(0, f"node={self.node}")
        if self.at:
            parts.append(f"at={self.at:g}")
        if self.since != "start":
            parts.append(f"from={self.since}")
        if self.kind == "emcy":
            parts.append(f"code=0x{self.code:04X}")
        if self.kind == "jump":
            parts.append(f"counts={self.counts}")
        if self.kind == "slow_sdo":
            parts.append(f"ms={self.ms}")
        if self.duration is not None:
            parts.append(f"for={self.duration:g}")
        return ",".join(parts)


def apply_fault(drive: SimDrive, spec: FaultSpec) -> None:
    """Make `spec` happen on `drive` now (`SimDrive.inject`)."""
    drive.inject(spec)


def clear_fault(drive: SimDrive, spec: FaultSpec) -> None:
    """End a lasting fault (its `for=` time is over: `SimDrive.end_fault`)."""
    drive.end_fault(spec)
