"""The soak: the demo's rig (16 simulated drives on their own thread, python-can `virtual`, real time) running
one long stride at the SYNC period with the .rrd (telemetry child process) and the CAN log written, while a
thread samples the resident memory of every process of the run once a second: this one, the telemetry
child and whatever else it started. Memory must be flat: less than 5 MB of growth after the warm-up.

A host stall that stops the run (`sync_stall`: no SYNC for more than 4.5 periods) is reported with its time;
the soak then starts a new segment (a fresh rig, session and files) for the time that is left, and the
memory figures cover every segment. Any other stop is reported the same way and restarted too, but makes
the soak fail. Growth is counted per process over each segment's run: from its first sample `--warm-up`
seconds after the run's first SYNC cycle to its last sample before the run's last cycle (not the pre-flight
and start-up before it, nor the shut-down and summary after it), as the peak of its last minute against the
peak of its first (`window_growth`: the telemetry child's held-back batch is a bounded saw-tooth); a
process's growth is the sum over the segments, and the soak's the sum over the processes.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.supervisor import FaultCause
from bridge.telemetry.writer import RRD_CHUNK_S

GROWTH_LIMIT_MB = 5.0
HELD_SPAN_S = RRD_CHUNK_S   # growth compares peaks over this span (`window_growth`)
MIN_SEGMENT_S = 10.0      # a restart needs at least this much time left
_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb(pid: int) -> float | None:
    """Resident memory of a process in MB (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/statm", "rb") as f:
            return int(f.read().split()[1]) * _PAGE / 1e6
    except (OSError, ValueError, IndexError):
        return None


def children(pid: int) -> list[int]:
    """Every descendant of `pid` (from /proc: parent ids)."""
    parent: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat", "rb") as f:
                    parent[int(d)] = int(f.read().rsplit(b")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


@dataclass
class MemorySampler:
    """Samples the RSS of this process and its descendants every `period_s` on a thread; the set of
    descendants is refreshed every 2 s (reading all of /proc each second would cost the cycle)."""

    period_s: float = 1.0
    samples: list[tuple[float, dict[int, float]]] = field(default_factory=list)
    names: dict[int, str] = field(default_factory=dict)

    def start(self) -> None:
        """Begin sampling."""
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="soak-memory", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """End sampling."""
        self._stop.set()
        self._thread.join(5.0)

    def _name(self, pid: int) -> str:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            cmd = "?"
        if pid == os.getpid():
            return "this process"
        if "resource_tracker" in cmd:
            return "multiprocessing resource tracker"
        return "telemetry child" if "multiprocessing" in cmd else cmd[:40]

    def _run(self) -> None:
        me = os.getpid()
        pids: list[int] = []
        next_scan = 0.0
        while not self._stop.wait(self.period_s):
            now = time.monotonic()
            if now >= next_scan:
                pids = [me] + children(me)
                next_scan = now + 2.0
                for p in pids:
                    self.names.setdefault(p, self._name(p))
            snap = {p: v for p in pids if (v := rss_mb(p)) is not None}
            self.samples.append((now - self._t0, snap))

    def since_start(self, t_monotonic: float) -> float:
        """A time.monotonic() as the samples' time (s since `start`)."""
        return t_monotonic - self._t0

    def report(self, warm_up_s: float, runs: list[tuple[float, float]] | None = None) -> dict[str, Any]:
        """Per process: first, after the warm-up, last, max, and the growth over each run (`runs`: (first,
        last cycle) in the samples' time) from `warm_up_s` after its first cycle to its last, summed over the
        runs (without runs: from `warm_up_s` after the process's first sample to its last); the sum of the growths."""
        procs: dict[str, Any] = {}
        growth = 0.0
        for pid, name in self.names.items():
            series = [(t, s[pid]) for t, s in self.samples if pid in s]
            if not series:
                continue
            if runs is None:
                t_warm = max(warm_up_s, series[0][0] + (warm_up_s if pid != os.getpid() else 0.0))
                windows = [[(t, v) for t, v in series if t >= t_warm]]
            else:
                windows = [[(t, v) for t, v in series if a + warm_up_s <= t <= b] for a, b in runs]
            windows = [w for w in windows if w]
            after = [x for w in windows for x in w]
            g = sum(window_growth(w, HELD_SPAN_S) for w in windows) if windows else None
            growth += g or 0.0
            procs[f"{name} ({pid})"] = {"first_mb": series[0][1], "warm_mb": after[0][1] if after else None,
                                        "last_mb": series[-1][1], "max_mb": max(v for _, v in series),
                                        "growth_mb": g, "slope_mb_per_min": _slope(windows[0]) if windows else 0.0,
                                        "counted_s": sum(w[-1][0] - w[0][0] for w in windows),
                                        "seconds": series[-1][0] - series[0][0]}
        totals = [(t, sum(s.values())) for t, s in self.samples]
        return {"processes": procs, "growth_mb": growth, "samples": len(self.samples), "runs_s": runs,
                "total_max_mb": max((v for _, v in totals), default=0.0)}


def window_growth(series: list[tuple[float, float]], span_s: float) -> float:
    """Growth of (t, MB) samples, never below 0 (a process that shrank does not offset another's growth): the
    peak of the last 1.25 spans against the peak of the first. The telemetry child holds up to one batch span
    of cycles before it writes them (bridge/telemetry/writer.RRD_CHUNK_S, plus a drain), a bounded saw-tooth
    of a few MB that last-minus-first would count as growth or loss depending on where in a batch the run
    ended; peaks over more than a whole period compare like with like. Shorter than 2.5 spans: last − first."""
    if not series:
        return 0.0
    window = 1.25 * span_s
    t0, t1 = series[0][0], series[-1][0]
    if t1 - t0 < 2 * window:
        return max(0.0, series[-1][1] - series[0][1])
    first = max(v for t, v in series if t <= t0 + window)
    last = max(v for t, v in series if t >= t1 - window)
    return max(0.0, last - first)


def _slope(series: list[tuple[float, float]]) -> float:
    """Least-squares MB per minute."""
    if len(series) < 2:
        return 0.0
    import numpy as np

    t = np.array([a for a, _ in series])
    v = np.array([b for _, b in series])
    return float(np.polyfit(t, v, 1)[0] * 60.0)


def record_bytes(stats: Any) -> dict[str, Any]:
    """A run's CycleRecord (bridge/runstats.py): the rows it kept of how many cycles, its ring's capacity
    and bytes a row (the ring, preallocated, was capacity × row bytes while the run went on)."""
    rec = stats.record
    return {"record_cycles": rec.rows, "record_bytes_per_cycle": float(rec.row_bytes), "record_run_cycles": rec.cycles,
            "record_dropped": rec.dropped, "record_capacity": rec.capacity,
            "record_ring_mb": rec.capacity * rec.row_bytes / 1e6}


class RunWindow:
    """The session's progress callback: when the run's first and last SYNC cycles were (time.monotonic())."""

    def __init__(self) -> None:
        self.first: float | None = None
        self.last: float | None = None

    def __call__(self, k: int, tau: float, duration: float, t: float) -> None:
        now = time.monotonic()
        if self.first is None:
            self.first = now
        self.last = now


def segment(cfg: Any, duration_s: float, period_s: float, out: Path, index: int, display: Any,
            rt_priority: int) -> dict[str, Any]:
    """One session on a fresh threaded rig with its .rrd and CAN log; what it did (`run_from`/`run_to`: the
    run's first and last cycle, time.monotonic())."""
    from bridge.canlog import CanLogWriter
    from bridge.demo import SimRig
    from bridge.errors import UserError
    from bridge.session import Session
    from bridge.trajectories import demo_stride
    from tools.cli_run import DEMO_CHANNEL, _close_outputs, _telemetry

    traj = demo_stride(cfg, duration_s, period_s)
    rrd, log_path = out / f"soak-{index}.rrd", out / f"soak-{index}.log"
    log = CanLogWriter(log_path, channel=DEMO_CHANNEL)
    tel = _telemetry(cfg, rrd)
    rig = SimRig(cfg, mode="threaded", can_log=log, channel=f"{DEMO_CHANNEL}-soak-{index}")
    t0 = time.monotonic()
    result = None
    refused: str | None = None
    window = RunWindow()
    try:
        rig.start(rt_priority)
        sess = Session(cfg, rig.bus, period_s=period_s, clock=rig.clock, home_offsets=rig.home_offsets, telemetry=tel,
                       log=lambda s: display.put(f"  {s}\n"), rt_priority=rt_priority, progress=window)
        result = sess.run(traj)
    except UserError as exc:          # start-up refused (e.g. drives that faulted in a host stall)
        refused = str(exc)
    finally:
        rig.close()
        lines, lost = _close_outputs(tel, log, result is not None and result.stats is not None)
    wall = time.monotonic() - t0
    st = result.stats if result is not None else None
    record = record_bytes(st) if st is not None else {"record_cycles": 0, "record_bytes_per_cycle": 0.0}
    run = {"run_from": window.first, "run_to": window.last}
    reason = result.reason if result is not None else None
    if refused is not None:
        return {"index": index, "planned_s": duration_s, "wall_s": wall, "cycles": 0, "missed_cycles": None,
                "work_max_ms": None, "reason": refused, "cause": FaultCause.START_UP, "stopped_at_s": 0.0,
                "files": lines, "files_lost": False, "record_cycles": 0, "record_bytes_per_cycle": 0.0, "exit_code": 1,
                **run}
    return {"index": index, "planned_s": duration_s, "wall_s": wall, "cycles": st.cycles if st else 0,
            "missed_cycles": st.missed_cycles if st else None,
            "work_max_ms": result.summary.get("work_max_ms") if result is not None and result.summary else None,
            "reason": str(reason) if reason is not None else None, "cause": reason.cause if reason else None,
            "stopped_at_s": reason.time_s if reason else None, "files": lines, "files_lost": lost,
            **record, **run,
            "exit_code": result.exit_code if result else None,
            "rt": st.rt_note if st else "", "sim_rt": rig.net.rt_status.note if rig.net.rt_status is not None else ""}


def main(args: argparse.Namespace) -> int:
    """`cdpr faults soak`."""
    from bridge.config import load_config
    from bridge.display import Display
    from bridge.errors import UserError

    if not 0.1 <= args.minutes <= 24 * 60:
        raise UserError(f"--minutes {args.minutes:g}: expected 0.1 … 1440", 2)
    from tools.cli_run import rt_priority_option

    period = args.sync_ms / 1000.0
    rt = rt_priority_option(args.rt_priority)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="cdpr-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(None)
    total_s = 60.0 * args.minutes
    display = Display(sys.stderr)
    mem = MemorySampler()
    mem.start()
    t0 = time.monotonic()
    segments: list[dict[str, Any]] = []
    ok = True
    try:
        while True:
            left = total_s - (time.monotonic() - t0)
            if left < MIN_SEGMENT_S and segments:
                break
            display.put(f"cdpr faults soak: segment {len(segments) + 1}, {max(left, MIN_SEGMENT_S):.0f} s of stride, "
                        f"SYNC {args.sync_ms:g} ms, files in {out}\n")
            seg = segment(cfg, max(left, MIN_SEGMENT_S), period, out, len(segments) + 1, display, rt)
            seg["started_s"] = round(time.monotonic() - t0 - seg["wall_s"], 1)
            segments.append(seg)
            if seg["files_lost"] or (seg["cause"] is not None and seg["cause"] != FaultCause.SYNC_STALL):
                ok = False
            if seg["cause"] in (None, FaultCause.INTERRUPTED):
                break
            display.put(f"  stopped: {seg['reason']} ({seg['started_s'] + (seg['stopped_at_s'] or 0):.0f} s into "
                        f"the soak); restarting\n")
    finally:
        mem.stop()
        display.close()
    runs = [(mem.since_start(s["run_from"]), mem.since_start(s["run_to"])) for s in segments
            if s.get("run_from") is not None and s.get("run_to") is not None]
    memory = mem.report(args.warm_up, runs)
    counted = any(m["counted_s"] > 0 for m in memory["processes"].values())
    flat = memory["growth_mb"] < GROWTH_LIMIT_MB and counted   # nothing counted (runs within the warm-up): no verdict
    _print(segments, memory, args, time.monotonic() - t0, flat)
    if args.json:
        Path(args.json).write_text(json.dumps({"segments": segments, "memory": memory,
                                               "samples": mem.samples}, indent=1, default=str) + "\n")
    return 0 if ok and flat else 1


def _print(segments: list[dict[str, Any]], memory: dict[str, Any], args: argparse.Namespace, wall: float,
           flat: bool) -> None:
    print(f"soak: {wall / 60:.1f} min wall, {len(segments)} segment(s), SYNC {args.sync_ms:g} ms, threaded rig, "
          f"cycle and simulator threads at SCHED_FIFO {args.rt_priority} if permitted")
    for s in segments:
        work = "—" if s["work_max_ms"] is None else f"{s['work_max_ms']:.2f} ms"
        print(f"  segment {s['index']}: from {s['started_s']:.0f} s, {s['wall_s']:.0f} s, {s['cycles']:,} cycles, "
              f"missed {s['missed_cycles']}, max cycle work {work}, "
              f"{'ended ok' if s['reason'] is None else 'stopped: ' + s['reason']}")
        if s.get("record_capacity"):
            print(f"    CycleRecord: ring of {s['record_capacity']:,} rows x {s['record_bytes_per_cycle']:.0f} B "
                  f"({s['record_ring_mb']:.1f} MB, preallocated), kept the last {s['record_cycles']:,} of "
                  f"{s['record_run_cycles']:,} cycles ({s['record_dropped']:,} dropped); the summary from running "
                  f"figures")
        if s.get("rt") or s.get("sim_rt"):
            print(f"    scheduling: cycle thread {s.get('rt') or '—'}; simulator thread {s.get('sim_rt') or '—'}")
        for line in s["files"]:
            print(f"    {line}")
    print(f"  memory (RSS, sampled every 1 s; growth counted over each run, from {args.warm_up:g} s after its first "
          f"cycle to its last):")
    for name, m in memory["processes"].items():
        print(f"    {name:40s} first {m['first_mb']:.1f} MB, after warm-up {_mb(m['warm_mb'])}, "
              f"last {m['last_mb']:.1f} MB, "
              f"max {m['max_mb']:.1f} MB, growth {_mb(m['growth_mb'])} ({m['slope_mb_per_min']:+.2f} MB/min) over "
              f"{m['counted_s']:.0f} s of run ({m['seconds']:.0f} s sampled)")
    if not any(m["counted_s"] > 0 for m in memory["processes"].values()):
        print(f"  memory: nothing counted (no run lasted more than the {args.warm_up:g} s warm-up)")
    print(f"  memory {'flat' if flat else 'NOT flat'}: growth {memory['growth_mb']:+.1f} MB summed over the processes "
          f"(limit {GROWTH_LIMIT_MB:g} MB); all processes together at most {memory['total_max_mb']:.0f} MB")


def _mb(v: float | None) -> str:
    return "—" if v is None else f"{v:.1f} MB"
