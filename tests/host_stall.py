"""Real time on a shared host: the stops a test may take as the host's own, not the code's.

A threaded demo or run keeps real time with the simulated drives on a thread of the same process. On a
busy 2-core machine either can be held up for tens of milliseconds. Two stops then follow, both the
master's checks working as they should:
- `sync_stall`: the master's SYNC thread was held up past the bound;
- `tpdo_missing` while the simulator says it answered SYNCs after the TPDO deadline (drivers/sim/network.py
  `AnswerTimes`; the demo's `simulated drives` summary row): its thread was starved, no drive was lost.
A third is the demo's drive identification refusing, with exit 1, because the host made SYNCs late: too
few SYNCs in motion brought their TPDO1 in time (`… (N late SYNC(s), …): too little to fit, run it again`).
A test that meets one says so in its output and runs once more; that run must then pass on its own."""
from __future__ import annotations

import re

#: the demo summary's row: `simulated drives  answered N SYNCs, worst X ms after the SYNC, L after the …`
_SIM_ROW = re.compile(r"simulated drives\s+answered \d+ SYNCs, worst [\d.]+ ms after the SYNC, (\d+) after the")
#: the identification's refusal for too few usable SYNCs, with the late SYNCs that took them: the whole
#: recording's (`cdpr demo: error: identify: …`) or one drive's (`cdpr commission identify: node 4: only …`)
_IDENTIFY_LATE = re.compile(r"^cdpr [\w ]+: (?:error: identify: |node \d+: )"
                            r".*\(([1-9]\d*) late SYNC\(s\).*run it again$")


def host_stop(code: int, text: str, sim_late: int | None = None) -> str | None:
    """The host's stop named, or None. `code` the exit code (3: a fault stopped the run), `text` what the
    command printed; `sim_late` the simulator's count of late answers where the test holds the simulator
    itself (else the demo's summary row in `text` says)."""
    if code == 1:
        late = next((m for m in map(_IDENTIFY_LATE.match, text.splitlines()) if m), None)
        return None if late is None else f"identify refused: {late.group(1)} late SYNCs on this host"
    if code != 3:
        return None
    low = text.lower()
    if "stopped: sync_stall" in low:
        return "sync_stall"
    if sim_late is None:
        m = _SIM_ROW.search(text)
        sim_late = int(m.group(1)) if m else 0
    if "stopped: tpdo_missing" in low and sim_late > 0:
        return f"tpdo_missing, {sim_late} SYNCs answered late by the simulator"
    return None


#: the run summary's `missed cycles` row: the SYNCs sent late
_LATE_ROW = re.compile(r"^\s+missed cycles\s+\d+ \(late (\d+),", re.M)
GUEST_LATE_SHARE = 0.5   # a run whose SYNCs were late more often than this did not run in real time


def summary_row(text: str, row: str) -> int | None:
    """The first integer of row `row` (e.g. `missed cycles`) of a run summary in `text`, or None."""
    m = re.search(rf"^\s+{re.escape(row)}\s+(\d+)", text, re.MULTILINE)
    return None if m is None else int(m.group(1))


def _late_share(text: str) -> tuple[int, int] | None:
    """(late SYNCs, cycles) from a run summary in `text`, or None without one."""
    cycles, late = summary_row(text, "cycles"), _LATE_ROW.search(text)
    return None if cycles is None or late is None else (int(late.group(1)), cycles)


def guest_stop(code: int, text: str) -> str | None:
    """The line of a vcan command the User-Mode Linux guest stalled (one guest CPU for every process, and
    this host's own stalls reach it too), or None:
    - `stopped: sync_stall` with exit 3: the master's own stop worked;
    - any other stop with exit 3 of a run whose summary says more than GUEST_LATE_SHARE of its SYNCs went
      out late: the guest did not run the master in real time (every cycle overran, seen at 20 ms with two
      `cdpr sim` beside it), and a model check then judges drives the master left alone period after period;
    - a start-up refused with exit 1 because the drives' watch ran out while the master stalled;
    - `commission identify` with exit 1 saying `run it again`: too few SYNCs brought their TPDOs in time;
    - a start-up with exit 1 where simulated drives starved of the guest's CPU did not answer in time: an
      SDO that timed out, or an enable the drives did not finish (seen with two `cdpr sim` processes
      beside the master on one guest CPU, on the session's start commit as well)."""
    lines = text.splitlines()
    if code == 3:
        late = _late_share(text)
        stall = next((x for x in lines if x.startswith("stopped: sync_stall")), None)
        if stall is None and late is not None and late[0] > GUEST_LATE_SHARE * late[1]:
            stop = next((x for x in lines if x.startswith("stopped: ")), "stopped")
            return f"{stop} after {late[0]} of {late[1]} SYNCs late (the guest did not keep the period)"
        return stall
    if code != 1:
        return None
    return next((x for x in lines if ("start-up refused:" in x and "the master stalled" in x)
                 or _IDENTIFY_LATE.match(x)
                 or (x.startswith("cdpr ") and " error: " in x
                     and (("SDO 0x" in x and " timed out (" in x) or "enable failed on" in x
                          or "start-up failed: enable" in x))), None)
