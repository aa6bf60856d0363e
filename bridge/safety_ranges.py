"""The plausible range of every safety key of the robot YAML (docs/config.md), in one table.

A value can be valid (a number the drives can store) and still defeat the check it sets: a residual
alarm of 1e9 mm never fires, a 65 s heartbeat finds a dead drive after a minute. `check_safety`
refuses a safety key outside its range with one line naming the key and the range, unless the
top-level `overrides_safety: [key.path, …]` lists it: a deliberate exception, reported at the start
of `cdpr run` and in every run summary. The table is listed in docs/config.md.

Carriage keys hold for `carriages.defaults.KEY` and every `carriages.overrides.N.KEY`. Two ranges
are not plain numbers: the following-error window is in counts but ranged in mm of carriage (at each
carriage's counts_per_mm), and the workspace box must lie inside the frame.
"""
from __future__ import annotations

import difflib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from bridge.errors import num

CARRIAGE_PREFIX = "carriages.defaults."


@dataclass(frozen=True)
class SafetyRange:
    """One safety key: its plausible [lo, hi] (None: only the key's own hard bound) and what a
    value outside it would defeat."""

    key: str
    lo: float | None
    hi: float | None
    unit: str
    why: str

    def describe(self) -> str:
        """The range as messages and docs print it, e.g. `0.001 … 0.5 mm`."""
        unit = f" {self.unit}" if self.unit else ""
        if self.key == "drives.following_error_window_counts":
            return f"1 count … {num(self.hi)} mm of carriage (at each carriage's counts_per_mm)"  # type: ignore[arg-type]  # hi set
        if self.key in ("workspace.x_mm", "workspace.y_mm"):
            return f"inside the frame anchors' {self.key[10]} extent"
        if self.key == "workspace.z_mm":
            return "lowest frame anchor … highest less the platform height"
        if self.lo is None:
            return f"<= {num(self.hi)}{unit}"  # type: ignore[arg-type]  # a range has a bound
        if self.hi is None:
            return f">= {num(self.lo)}{unit}"
        return f"{num(self.lo)} … {num(self.hi)}{unit}"


SAFETY_RANGES: tuple[SafetyRange, ...] = (
    SafetyRange("fk.residual_alarm_mm", 0.001, 0.5, "mm",
                "above it a slipped rope or a bad encoder goes unseen"),
    SafetyRange("drives.following_error_window_counts", None, 5.0, "mm",
                "beyond it a blocked or slipping carriage runs on"),
    SafetyRange("drives.following_error_timeout_ms", 0, 100, "ms",
                "how long a drive tolerates a following error; 100 ms is 25 mm at 250 mm/s"),
    SafetyRange("drives.heartbeat_ms", 10, 1000, "ms",
                "a dead drive is seen after 2.5 x this"),
    SafetyRange("drives.master_consumer_ms", 10, 2500, "ms",
                "a dead master stops the drives after this"),
    SafetyRange("drives.quick_stop_option", 5, 8, "",
                "5-8 stop and hold; 0 lets the carriages coast, 1-4 end with the loop off"),
    SafetyRange("bus.master_heartbeat_ms", 10, 1000, "ms",
                "the drives see a dead master after 2.5 x this by default"),
    SafetyRange("bus.missing_tpdo_limit", 1, 10, "cycles",
                "cycles without a drive's position before a fault"),
    SafetyRange("bus.tpdo_deadline_ms", 0.1, 100, "ms",
                "how long the master waits for a cycle's TPDOs"),
    SafetyRange("bus.error_passive_limit_ms", 0, 1000, "ms",
                "how long the bus may stay error-passive"),
    SafetyRange("ropes.max_speed_mm_s", None, 2000, "mm/s",
                "the rope speed the pre-flight and every cycle allow"),
    SafetyRange(CARRIAGE_PREFIX + "max_speed_mm_s", None, 1000, "mm/s",
                "the carriage speed the pre-flight and every cycle allow"),
    SafetyRange(CARRIAGE_PREFIX + "max_accel_mm_s2", None, 20000, "mm/s²",
                "2 g of carriage acceleration"),
    SafetyRange("tension.min_n", 1, None, "N",
                "below it a rope the pre-flight calls taut can be slack"),
    SafetyRange("tension.max_n", None, 10000, "N",
                "the rope load the wrench-feasibility check allows"),
    SafetyRange("clearance_mm", 1, None, "mm",
                "the closest two ropes may come"),
    SafetyRange("workspace.x_mm", None, None, "mm", "the box every pose of a trajectory must stay in"),
    SafetyRange("workspace.y_mm", None, None, "mm", "the box every pose of a trajectory must stay in"),
    SafetyRange("workspace.z_mm", None, None, "mm", "the box every pose of a trajectory must stay in"),
    SafetyRange("workspace.angle_rad", None, 0.5, "rad", "the largest tilt of the platform, with an athlete on it"),
)
_BY_KEY = {r.key: r for r in SAFETY_RANGES}


def range_of(key: str) -> SafetyRange | None:
    """The table row of a key path (a carriage override path maps to its defaults row), or None."""
    parts = key.split(".")
    if len(parts) == 4 and parts[:2] == ["carriages", "overrides"]:
        key = CARRIAGE_PREFIX + parts[3]
    return _BY_KEY.get(key)


# --------------------------------------------------------------------------- overrides_safety

def parse_overrides(v: Any, value: Any, override_nodes: Sequence[int]) -> tuple[str, ...]:
    """`overrides_safety`: a list of safety key paths (a carriage key as `carriages.defaults.KEY` or
    `carriages.overrides.N.KEY` for a node N with overrides); one line naming the entry otherwise."""
    p = "overrides_safety"
    if value is None:
        return ()
    items = v.seq(value, p)
    out: list[str] = []
    for i, item in enumerate(items):
        key = v.string(item, f"{p}[{i}]").strip()
        parts = key.split(".")
        node_ok = (len(parts) != 4 or parts[:2] != ["carriages", "overrides"]
                   or (parts[2].isdigit() and int(parts[2]) in override_nodes))
        if range_of(key) is None or not node_ok:
            known = [r.key for r in SAFETY_RANGES]
            close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
            hint = f"; did you mean '{close[0]}'?" if close else " (docs/config.md lists the safety keys)"
            why = ("not a node with carriages.overrides" if range_of(key) is not None and not node_ok
                   else "not a safety key")
            raise v.fail(f"{p}[{i}]", f"'{key}' is {why}{hint}")
        if key in out:
            raise v.fail(f"{p}[{i}]", f"'{key}' is listed twice")
        out.append(key)
    return tuple(out)


# --------------------------------------------------------------------------- the check

def _values(sections: dict[str, Any]) -> list[tuple[str, Any]]:
    """(key path, validated value) of every safety key present in the sections."""
    out: list[tuple[str, Any]] = []
    for r in SAFETY_RANGES:
        if r.key.startswith(CARRIAGE_PREFIX):
            leaf = r.key[len(CARRIAGE_PREFIX):]
            c = sections["carriages"]
            out.append((r.key, c["defaults"][leaf]))
            out += [(f"carriages.overrides.{n}.{leaf}", ov[leaf]) for n, ov in c["overrides"].items() if leaf in ov]
            continue
        section, _, leaf = r.key.partition(".")
        if not leaf:
            out.append((r.key, sections[section]))
        elif leaf in sections[section]:
            out.append((r.key, sections[section][leaf]))
    return out


def _frame_box(geometry: dict[str, Any]) -> dict[str, tuple[float, float]]:
    """The workspace box the frame allows: x, y within the anchors; z up to the top anchors less the platform."""
    a = geometry["frame_anchors"]
    height = float(geometry["platform"]["size_mm"][2])
    xs, ys, zs = ([p[i] for p in a] for i in range(3))
    return {"x_mm": (min(xs), max(xs)), "y_mm": (min(ys), max(ys)), "z_mm": (min(zs), max(zs) - height)}


def _outside(r: SafetyRange, key: str, value: Any, sections: dict[str, Any]) -> str | None:
    """Why `value` lies outside the row's range (the text after the key), or None if inside."""
    if r.key == "drives.following_error_window_counts":
        cl = sections["carriage_list"]
        worst = min(cl, key=lambda c: c.counts_per_mm)
        mm = value / worst.counts_per_mm
        if mm <= r.hi:
            return None
        return (f"must be <= {math.floor(r.hi * worst.counts_per_mm)} counts, {num(r.hi)} mm of carriage at node "  # type: ignore[arg-type]  # hi set
                f"{worst.node}'s {num(worst.counts_per_mm, 1)} counts/mm (safety range: {r.why}), got {num(value)} "
                f"({num(mm, 3)} mm)")
    if r.key.startswith("workspace.") and r.key != "workspace.angle_rad":
        lo, hi = _frame_box(sections["geometry"])[r.key.split(".")[1]]
        if lo <= value[0] and value[1] <= hi:
            return None
        return (f"must lie inside the frame, [{num(lo)}, {num(hi)}] mm (safety range: {r.why}), "
                f"got [{num(value[0])}, {num(value[1])}]")
    if (r.lo is None or value >= r.lo) and (r.hi is None or value <= r.hi):
        return None
    verb = "must lie in" if r.lo is not None and r.hi is not None else "must be"
    return f"{verb} {r.describe()} (safety range: {r.why}), got {num(value)}"


def check_safety(fail: Callable[[str, str], Exception], sections: dict[str, Any],
                 overrides: Sequence[str]) -> tuple[str, ...]:
    """Refuse (`fail(key, problem)`) the first safety key outside its range that `overrides` does not
    list; returns the listed ones as `key = value (range …)` lines for the run summary."""
    noted: list[str] = []
    for key, value in _values(sections):
        r = range_of(key)
        assert r is not None
        why = _outside(r, key, value, sections)
        if key in overrides:
            shown = f"[{num(value[0])}, {num(value[1])}]" if isinstance(value, (list, tuple)) else num(value)
            unit = "" if r.key == "drives.following_error_window_counts" else f" {r.unit}".rstrip()
            noted.append(f"{key} = {shown}{unit} ({'outside' if why else 'inside'} {r.describe()})")
        elif why is not None:
            raise fail(key, why + "; or list it in overrides_safety")
    return tuple(noted)


def describe_overrides(notes: Sequence[str]) -> str:
    """The `safety overrides` row of a run summary: `none`, or each overridden key with its value."""
    return "; ".join(notes) if notes else "none"
