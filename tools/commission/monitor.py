"""`monitor`: SYNC at the configured period (holding actual positions while not enabled) and a live table
of per-node NMT state, CiA 402 state, position, following error, last EMCY and heartbeat age; rewritten
in place on a terminal, appended once a second otherwise (one line per node, with the time).

The SYNC loop only queues the table's text; a `Display` thread writes it (bridge/display.py), so a
stopped terminal or an unread pipe never holds SYNC back (the drives' SYNC watch would stop them)."""
from __future__ import annotations

import argparse
import math
import sys
from typing import TextIO

from bridge.display import Display
from bridge.errors import UserError
from drivers.cia402 import State
from drivers.events import Event
from drivers.nmt import state_name
from tools.commission.connect import Link, bring_up
from tools.commission.table import current_report, format_row, format_table

HEADER = ["t (s)", "node", "NMT", "402 state", "position (mm)", "following error (mm)", "last EMCY",
          "heartbeat age (ms)"]
TTY_REFRESH_S = 0.25
LOG_EVERY_S = 1.0


def node_rows(lk: Link, t: float, codes: dict[int, int]) -> list[list[object]]:
    """One row per node at time t (s) from the master's latest cycle, heartbeat and EMCY records;
    `codes` = 0x603F read at start for drives already in fault (their EMCY came before us)."""
    m = lk.master
    now = m.clock.now()
    res = m.last_result
    rows: list[list[object]] = []
    for i, n in enumerate(m.nodes):
        cpm = lk.cfg.carriage(n).counts_per_mm
        seen = m.heartbeat.last_seen.get(n)
        em = m.emcy.last.get(n)
        pos = f"{res.positions[i] / cpm:.4f}" if res is not None else "-"
        fe = f"{res.following_errors[i] / cpm:+.4f}" if res is not None else "-"
        emcy = f"0x{em[0]:04X}" if em is not None else (f"0x{codes[n]:04X}(603F)" if n in codes else "-")
        state = m.cycle.states[i].value.replace(" ", "_")
        rows.append([f"{t:.1f}", n, state_name(m.heartbeat.state.get(n)), state, pos, fe, emcy,
                     "-" if seen is None else f"{(now - seen) * 1000:.0f}"])
    return rows


def run_monitor(args: argparse.Namespace, lk: Link, nodes: list[int], out: TextIO | None = None) -> int:
    """Run until Ctrl-C (exit 0) or --seconds; events (EMCY, faults, NMT changes) are printed as they come."""
    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise UserError(f"--seconds {args.seconds:g}: expected a duration > 0", 2)
    events: list[Event] = []
    bring_up(lk, refuse_faults=False)
    m = lk.master
    m.events.subscribe(events.append)
    faulted = [n for n, s in zip(m.nodes, m.cycle.states) if s in (State.FAULT, State.FAULT_REACTION_ACTIVE)]
    codes = {n: v for n, v in m.read_all(0x603F, 0, "H", faulted).items()} if faulted else {}
    display = Display(out or sys.stdout)
    tty = display.isatty()
    t0 = m.clock.now()
    every = TTY_REFRESH_S if tty else LOG_EVERY_S
    next_print = t0 + every
    cycles = 0
    widths = [max(len(h), 6) for h in HEADER]
    widths[2] = widths[3] = 18
    if not tty:
        display.put(format_row(HEADER, widths) + "\n")
    try:
        while args.seconds is None or m.clock.now() - t0 < args.seconds - 1e-9:
            m.hold_cycle()
            cycles += 1
            now = m.clock.now()
            if now + 1e-9 < next_print:
                continue
            next_print += every
            rows = node_rows(lk, now - t0, codes)
            report = current_report()
            if report is not None:   # --json: every refresh's rows, its time in the first column
                report.add_rows("monitor", HEADER, rows)
            display.put(_frame(lk, rows, events, widths, now - t0, tty))
    except KeyboardInterrupt:
        pass
    finally:
        display.put(f"monitor ended after {m.clock.now() - t0:.1f} s ({cycles} SYNC cycles)\n")
        display.close()
    return 0


def _frame(lk: Link, rows: list[list[object]], events: list[Event], widths: list[int], t: float, tty: bool) -> str:
    """One refresh as text: the table redrawn in place (terminal, with the last 5 events), or the new
    events and one line per node (the events are taken)."""
    if tty:
        return ("\x1b[H\x1b[J" + f"cdpr commission monitor on {lk.where}, SYNC {lk.period_s * 1e3:g} ms, "
                f"{t:.1f} s (Ctrl-C to end)\n" + format_table(HEADER[1:], [r[1:] for r in rows]) + "\n"
                + "".join(f"{e}\n" for e in events[-5:]))
    text = "".join(f"{e}\n" for e in events) + "".join(format_row(r, widths) + "\n" for r in rows)
    events.clear()
    return text
