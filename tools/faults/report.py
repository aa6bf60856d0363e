"""The campaign as one table: the rows run in order after one fault-free reference run, each measured
and closed before the next; the table in Markdown (the same text docs/reliability.md holds) or JSON."""
from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bridge.errors import UserError
from bridge.supervisor import FaultCause
from tools.faults.campaign import Env, RowRun, run_row
from tools.faults.matrix import Row, Trigger
from tools.faults.measure import Ropes, RowResult, consistency, measure

RESIDUAL_FACTOR = 2.0      # without rope caps (a session that has none): this × the fault-free run's maximum,
RESIDUAL_FLOOR_MM = 0.15   # and at least the raw in-motion maximum of the demo stride (docs/supervisor.md)

DEFINITIONS = """\
Definitions (lockstep rig: 16 simulated drives on python-can `virtual`, one stepped clock, SYNC 10 ms,
a 3 s stride at 88 % of the carriage speed limit after the start-up ramp from the measured pose):
- moments: ramp-in = half-way through the start-up ramp to the stride's start; fastest = the SYNC sample
  of the stride with the highest carriage speed against its limit; ramp-down = half-way through the
  stride's last period (its envelope back to rest). Nodes: top = node 3 (rope 2), bottom = node 14
  (rope 7), pair = nodes 5 and 6 (both carriages of rope 3).
- detectable: the first cycle in which the fault is visible in what the master has received: the
  heartbeat deadline passed (last heartbeat received + consumer time), the EMCY / boot-up / foreign
  SYNC / error frame arrived, the N-th TPDO1 missing in a row (N = bus.missing_tpdo_limit), the first
  sample of the faulty node that differs from the fault-free run (stuck axis, encoder jump), the send,
  the disk or the signal refused (that cycle).
- det→trip: detectable cycle → the cycle the supervisor tripped; detected = the right cause (and node)
  and exit code 3 (130/143 for SIGINT/SIGTERM).
- periods: SYNC periods from detectable to the first cycle whose targets follow the ramp-down (bound 2);
  where the master cannot command the drives (send failure, bus-off) to the cycle after which every
  drive is in its own stop (quick stop, fault reaction; bound: their SYNC-loss watch + 1); master killed:
  from its last heartbeat + the drives' consumer time to the last drive's fault reaction (bound 2).
- ropes consistent: measured on the healthy ropes (none of their carriages faulty; for an encoder jump
  the faulty rope's residual is the fault itself): from the drives' own positions after every cycle from
  the trip to the end, the pose fitted to the healthy ropes; its rms residual (max over the stop) must
  stay within {bound_text}.
  The fault-free run's maximum in motion: {ref:.4f} mm. Where the drives stop on their own because
  the master cannot command them (CAN send failure, bus-off, master killed), the residual and the
  tensions of that unsynchronised stop are stated ("own stop: stated"), not gated: the master has no
  part in them (docs/reliability.md, Findings, says what decides them).
- tension min–max: the max-margin tensions at the fitted pose, widened by k_max·‖residual‖₂ (the most
  an inconsistency of the ropes changes them, docs/windows.md), min and max over the stop: within
  [{tmin:g}, {tmax:g}] N.
- targets after standstill: RPDO1 target changes to a drive in operation enabled after the cycle the
  path came to rest (CAN log, and the record's targets): must be 0.
- files: the CAN log parses to its last line (`load_log`; a failed log's FILE.part); the .rrd
  ({rrd}) is finished with Rerun's footer (`rerun_bindings.check_for_rrd_footer`).
- recovered: the fault removed (where it lasts), a new master: reset communication, configure, start,
  fault-reset, CSP, enable all 16, 20 SYNCs holding: all in operation enabled, no fault, no motion."""

HEADER = ("row", "detected (cause, node)", "det→trip", "periods", "healthy-rope FK residual", "tension min–max",
          "targets after standstill", "CAN log", ".rrd", "recovered", "result")


def reference(env: Env) -> tuple[RowRun, float]:
    """The same session without a fault: its record (for `sample` detection) and the healthy ropes'
    maximum residual in motion, from the drives' positions after every cycle."""
    trig = Trigger("reference", "fault-free", lambda inj: None, reaction="none", per_node=False)
    run = run_row(env, Row(trig, "-", (), "fastest"))
    try:
        _user_stop(run)
    except KeyboardInterrupt:
        run.rig.close()
        raise
    env.caps = run.caps
    res = run.result
    if res is None or res.exit_code != 0 or res.stats is None:
        run.rig.close()
        why = run.never_at_rest or (res.reason if res is not None else "no result")
        raise UserError(f"the fault-free reference run did not end ok ({why}): no row can be judged", 1)
    rec = res.stats.record.arrays()
    poses = [rec["pose"][min(h - 1, len(rec["pose"]) - 1)] for h in range(1, len(run.trace.pos))]
    worst, _, _, _ = consistency(Ropes(env.cfg), run.trace.pos[1:], poses, np.ones(8, dtype=bool))
    run.rig.close()
    return run, worst


def run_campaign(rows: list[Row], env: Env, *, on_row: Callable[[int, RowResult], None] | None = None,
                 recovery: bool = True) -> tuple[list[RowResult], float]:
    """Every row in order; returns the results and the reference run's residual (mm)."""
    ropes = Ropes(env.cfg)
    ref, ref_res = reference(env)
    env.residual_bound_mm = (env.caps.residual_mm if env.caps is not None
                             else max(RESIDUAL_FACTOR * ref_res, RESIDUAL_FLOOR_MM))
    out = []
    for i, row in enumerate(rows):
        run = run_row(env, row)
        try:
            _user_stop(run)
            res = measure(run, env, ropes, ref, recovery=recovery)
        finally:
            run.rig.close()
        out.append(res)
        if on_row is not None:
            on_row(i, res)
    return out, ref_res


def _user_stop(run: RowRun) -> None:
    """A SIGINT/SIGTERM the row did not inject (Ctrl-C): the session stopped on it; so does the campaign."""
    res = run.result
    if res is not None and res.reason is not None and res.reason.cause == FaultCause.INTERRUPTED \
            and run.row.trigger.key not in ("sigint", "sigterm"):
        raise KeyboardInterrupt


def _num(v: float | None, fmt: str) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def cells(r: RowResult) -> list[str]:
    """One table row as text."""
    who = r.cause or "—"
    if r.cause_node is not None:
        who += f", node {r.cause_node}"
    det = "yes" if r.detected else "NO"
    if r.trigger.startswith("a blocked"):    # not a fault: the run must end as without it
        det, who = ("none needed" if r.detected else "NO"), "ran to its end, result ok" if r.detected else who
    trip = "—" if r.k_detect is None and r.k_trip is None else f"{_num(r.k_detect, 'd')}→{_num(r.k_trip, 'd')}"
    if r.end_wait_s is not None:
        per = f"— (end waited {r.end_wait_s:.2f} s)"
    elif r.periods is None:
        per = "—"
    else:
        per = f"{r.periods:.1f}" if r.periods != int(r.periods) else f"{int(r.periods)}"
        per += f" (≤ {_num(r.periods_bound, 'g')})"
    res = "—" if r.residual_mm is None else f"{r.residual_mm:.4f} mm"
    ten = "—" if r.tension_min_n is None else f"{_num(r.tension_min_n, '.0f')}–{_num(r.tension_max_n, '.0f')} N"
    if r.tension_ok is False:
        ten += " (OUT)"
    if r.ropes_stated and r.residual_mm is not None:
        res += " (own stop: stated)"
    log = "ok" if r.log.startswith("ok") else r.log
    if ".part" in r.log:
        log = "ok (.part)"
    return [r.id, f"{det} ({who})", trip, per, res, ten, _num(r.targets_after, "d"), log, r.rrd,
            r.recovered.split(" (")[0], "pass" if r.ok else "FAIL: " + ", ".join(r.failures)]


def markdown(results: list[RowResult]) -> str:
    """The table in Markdown."""
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(c.replace("|", "/") for c in cells(r)) + " |" for r in results]
    return "\n".join(lines)


def notes(results: list[RowResult]) -> list[str]:
    """The rows' notes, one line each."""
    return [f"- {r.id}: {n}" for r in results for n in r.notes]


def definitions(env: Env, ref_res: float) -> str:
    """The definitions with this run's figures."""
    ropes = Ropes(env.cfg)
    rrd = {"all": "every row but the master-killed ones", "fastest": "the rows at the fastest moment",
           "none": "no row"}[env.rrd_rows]
    if env.caps is not None:
        c = env.caps
        bound_text = (f"the run's residual cap, {env.residual_bound_mm:.4f} mm (bridge/windows.py, what a rope "
                      f"tolerates: the path's\n  tension margin {c.margin_n:.0f} N / (EA {c.ea_n:.3g} N / shortest "
                      f"rope {c.rope_min_mm:.0f} mm = {c.stiffness_n_per_mm:.0f} N/mm) / √8)")
    else:
        bound_text = (f"{RESIDUAL_FACTOR:g} × the fault-free run's maximum, at least {RESIDUAL_FLOOR_MM:g} mm: "
                      f"{env.residual_bound_mm:.4f} mm")
    return DEFINITIONS.format(bound_text=bound_text, ref=ref_res, tmin=ropes.t_min,
                              tmax=ropes.t_max, rrd=rrd)


def write_json(path: Path, results: list[RowResult], ref_res: float, env: Env, wall_s: float) -> None:
    """The table as JSON: the rows and the figures the definitions use."""
    doc: dict[str, Any] = {"reference_residual_mm": ref_res, "residual_bound_mm": env.residual_bound_mm,
                           "wall_s": wall_s, "rrd_rows": env.rrd_rows, "rows": [r.as_json() for r in results]}
    path.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")


def progress_line(total: int, t0: float) -> Callable[[int, RowResult], None]:
    """A line on stderr per finished row."""
    def show(i: int, r: RowResult) -> None:
        verdict = "pass" if r.ok else "FAIL: " + ", ".join(r.failures)
        print(f"[{i + 1:3d}/{total}] {r.id:34s} {verdict} ({r.wall_s:.1f} s, {time.monotonic() - t0:.0f} s in all)",
              file=sys.stderr, flush=True)
    return show
