"""The end-of-run summary of `cdpr run` and `cdpr demo`: one labelled row per figure, as text for a
person and as JSON for a script (`--json`).

`RunSummary` holds the session's figures (`Session._summary`) and the fault that stopped the run, if
any. Its text is the table printed since the first release: the row labels, `result ok` and
`STOPPED: …` stay as they are, because scripts read them. The JSON has the same rows (label → text)
and the figures behind them as numbers, a non-finite figure as null.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from bridge.supervisor import Fault


@dataclass(frozen=True)
class RunSummary:
    """The figures of one run and why it stopped (`reason` None: it completed)."""

    figures: dict[str, Any]
    reason: Fault | None = None

    @property
    def result(self) -> str:
        """`ok`, or `STOPPED: <fault>` (the last row)."""
        return "ok" if self.reason is None else f"STOPPED: {self.reason}"

    def rows(self) -> list[tuple[str, str]]:
        """(label, text) in print order; rows whose figure the run did not produce are left out."""
        s = self.figures
        rows = [("cycles", f"{s['cycles']}"), *_timing_rows(s), *_pose_rows(s), *_model_rows(s),
                *_bus_rows(s), ("result", self.result)]
        if s.get("simulated_drives"):   # the demo: how its in-process simulator kept time (a busy host shows here)
            rows.insert(-1, ("simulated drives", str(s["simulated_drives"])))
        if s.get("bus"):   # which bus, and which source (flag, YAML, environment) gave it
            rows.insert(0, ("bus", str(s["bus"])))
        return rows

    def text(self) -> str:
        """The table: labels left-aligned, two spaces in."""
        rows = self.rows()
        w = max(len(a) for a, _ in rows)
        return "\n".join(f"  {a:<{w}}  {b}" for a, b in rows)

    def as_json(self, title: str) -> dict[str, Any]:
        """The summary as a JSON-able dict: title, result (`ok` / `stopped`), the fault, rows and figures
        (none of either for a run that stopped before it moved)."""
        r = self.reason
        fault = None if r is None else {"cause": str(r.cause), "node": r.node, "cycle": r.cycle,
                                        "time_s": r.time_s, "detail": r.detail}
        rows = dict(self.rows()) if self.figures else {}
        return {"title": title, "result": "ok" if r is None else "stopped", "fault": fault, "rows": rows,
                "figures": {k: _json_value(v) for k, v in self.figures.items()}}


def format_summary(s: dict[str, Any], reason: Fault | None) -> str:
    """The end-of-run table (cdpr run / demo) of the figures `s`."""
    return RunSummary(s, reason).text()


def _json_value(v: Any) -> Any:
    """A figure as JSON: numbers as numbers (NaN, ±inf as null), text and flags as they are."""
    if isinstance(v, bool | str | int) or v is None:
        return v
    try:
        f = float(v)   # floats and numpy scalars
    except (TypeError, ValueError):
        return str(v)
    return f if math.isfinite(f) else None


def _timing_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    """Missed cycles, the drives' clock, the buses' skew and a lost bus."""
    return [
        ("missed cycles", f"{s['missed_cycles']} (late {s['late_starts']}, overrun {s['overruns']}, "
                          f"missing TPDOs {s['missing_tpdo_cycles']})"),
        ("drive clock re-identified", f"{s.get('drives_ahead_cycles', 0)} cycles with drives periods ahead, "
                                      f"{s.get('stale_tpdos', 0)} stale TPDOs recognised"),
        *([("SYNC skew between buses", s["sync_skew_text"])] if s.get("sync_skew_text") else []),
        *([("bus lost", s["lost_bus_text"])] if s.get("lost_bus_text") else []),
    ]


def _pose_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    """Pose tracking against its bound, and the FK residuals (raw and lag-compensated)."""
    nx = int(s.get("residual_excluded_cycles", 0))
    excluded = f" ({nx} cycle{'s' if nx != 1 else ''} without all TPDOs excluded)" if nx else ""
    bound = "no-feed-forward " if s.get("feed_forward") else ""   # the error is against the path, unshifted
    none = "none: no cycle with all TPDOs"
    return [
        ("pose tracking error, position", f"max {s['track_max_mm']:.3f} mm, rms {s['track_rms_mm']:.3f} mm "
                                          f"({bound}bound (τ+(d+1)·T)·v = {s['bound_mm']:.3f} mm)"),
        ("pose tracking error, rotation", f"max {s['track_max_mrad']:.3f} mrad, rms {s['track_rms_mrad']:.3f} mrad "
                                          f"({bound}bound (τ+(d+1)·T)·ω = {s['bound_mrad']:.3f} mrad)"),
        ("FK residual (raw)", (f"max {s['residual_max_mm']:.4f} mm" if math.isfinite(s['residual_max_mm'])
                               else none) + excluded),
        ("FK residual (lag-compensated)", (f"max {s['residual_comp_max_mm']:.5f} mm, "
                                           f"p99 {s['residual_comp_p99_mm']:.5f} mm"
                                           if math.isfinite(s['residual_comp_max_mm']) else none) + excluded),
    ]


#: the model checks' rows that are there only when the run had them: label -> figure key
MODEL_TEXT_ROWS = (("model check window", "window_following"), ("FK residual alarm", "window_residual"),
                   ("drive timing vs model (ramp-in)", "ramp_in"), ("feed-forward", "feed_forward_text"),
                   ("drives' own quick stop", "quick_stop_text"))


def _model_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    """The following error against the lag model, the model checks' windows, and the rope tensions."""
    return [
        ("following error vs lag model", f"max {s['following_max_mm']:.4f} mm"),
        *[(label, str(s[key])) for label, key in MODEL_TEXT_ROWS if s.get(key)],
        ("rope tension (max-margin model)", f"min {s['tension_min_n']:.1f} N, max {s['tension_max_n']:.1f} N; "
                                            f"min margin {s['margin_min_n']:.1f} N"),
    ]


def _bus_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    """Bus load and errors, the carriages' peak speed, the cycle's work and the safety overrides."""
    return [
        ("bus load", f"{100 * s['bus_load']:.1f} %"),
        ("bus errors", s.get("bus_errors") or "0 error frames"),
        ("peak carriage speed", f"{100 * s['peak_carriage_fraction']:.0f} % of the limit"),
        ("cycle work", f"mean {s['work_mean_ms']:.2f} ms, max {s['work_max_ms']:.2f} ms"
                       + (f" ({s['rt_note']})" if s.get("rt_note") else "")),
        ("safety overrides", s.get("safety_overrides") or "none"),   # overrides_safety of the YAML
    ]
