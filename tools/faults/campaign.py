"""One row of the campaign on the lockstep rig: a Session on a fresh SimRig with a CAN log (and, for
some rows, the .rrd), a hook that records the drives' own state every cycle and injects the trigger
when its moment comes, then the files, the recovery (`fault-reset` and a short re-enable) and the
figures of `tools.faults.measure`.

The drives' state is read on the rig (`SimDrive.state`, `position_actual`): the positions their TPDOs
carry, also in cycles where the master gets none. The moments, in path time of the session (the
start-up ramp to the stride's start comes first): ramp-in = half-way through that ramp; fastest = the
sample of the stride with the highest carriage speed against its limit; ramp-down = half-way through the
stride's last period, where its envelope takes it back to rest.
"""
from __future__ import annotations

import builtins
import errno
import math
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from bridge.config import Config, load_config
from bridge.trajectories import demo_stride
from tools.faults.matrix import Injection, Row

T = 0.01
STRIDE_S = 3.0            # one stride period of 1 s between its ramp-in and ramp-out periods
KILL_STEP_S = 0.001       # the drives' clock step after the master is killed
REACTED = ("quick stop active", "fault reaction active", "fault")   # a drive's own stop (0x6007 = 3: quick stop)
SESSION_TIMEOUT_S = 120.0  # a row whose session does not end in this wall time fails (blocked stderr)
MAX_CYCLES = 1500         # a run not at rest after this many cycles (the longest row needs ≈ 500) is stopped


class MasterKilled(BaseException):
    """Ends the session where the master process would have died (not an Exception: nothing handles it)."""


class NeverAtRest(BaseException):
    """Ends a session whose cycle loop runs on past MAX_CYCLES (a run that never comes to rest)."""


class DeadBus:
    """The master's bus after the kill: nothing goes out, nothing comes in."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Dropped: the process that would send it is gone."""

    def recv(self, timeout: float | None = None) -> None:
        """Nothing."""
        return None

    def shutdown(self) -> None:
        """Nothing to shut down."""


class SickFile:
    """The CAN log's file: writes and flushes fail with ENOSPC once `full` is set (a full disk)."""

    def __init__(self, f: Any) -> None:
        self.f = f
        self.full = False

    def write(self, s: str) -> int:
        self._check()
        return self.f.write(s)

    def flush(self) -> None:
        self._check()
        self.f.flush()

    def _check(self) -> None:
        if self.full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name: str) -> Any:
        return getattr(self.f, name)


class BlockedStream:
    """A text stream whose write() waits while `release` is clear (a stopped terminal, a full pipe)."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.release.set()
        self.calls = 0

    def write(self, s: str) -> int:
        self.calls += 1
        self.release.wait()
        return len(s)

    def flush(self) -> None:
        """Nothing buffered."""

    def isatty(self) -> bool:
        """Not a terminal."""
        return False


@dataclass
class Trace:
    """What the hook saw at the start of every cycle k (so entry k+1 is the state after cycle k)."""

    sync: list[int] = field(default_factory=list)       # the master's SYNC count of cycle k
    wall: list[float] = field(default_factory=list)     # time.time() (the CAN log's time base)
    states: list[list[Any]] = field(default_factory=list)
    pos: list[np.ndarray] = field(default_factory=list)  # position actual, counts (node order)
    k_inject: int | None = None
    master: Any = None
    kill: dict[str, Any] | None = None                   # the master-killed row's afterlife

    def capture(self, runner: Any, drives: list[Any]) -> None:
        """One entry: the drives' state now."""
        self.sync.append(int(runner.sync_count))
        self.wall.append(time.time())
        self.states.append([d.state for d in drives])
        self.pos.append(np.array([d.position_actual for d in drives], dtype=np.int64))


@dataclass
class RowRun:
    """Everything measured afterwards: the session's result, the trace, the rig, the files."""

    row: Row
    result: Any
    trace: Trace
    rig: Any
    lines: list[str]
    log_path: Path
    log_error: str | None
    rrd: Path | None
    rrd_error: str | None
    wall_s: float
    display: dict[str, Any] | None = None
    killed: bool = False
    never_at_rest: str | None = None   # why the run was cut off (MAX_CYCLES)
    caps: Any = None                   # the run's rope caps (bridge/windows.py: what a rope tolerates)


@dataclass
class Env:
    """What every row shares: the config, the stride, its fastest point, the output folder."""

    cfg: Config
    traj: Any
    t_fast_s: float
    out: Path
    rrd_rows: str = "all"          # all | fastest | none: which rows write a .rrd
    residual_bound_mm: float = math.nan   # healthy ropes' FK residual allowed during a stop (from the reference run)
    caps: Any = None                      # the reference run's rope caps (bridge/windows.py)

    @classmethod
    def create(cls, out: Path | None = None, rrd_rows: str = "all") -> Env:
        """The shipped config, a 3 s stride at 10 ms, a folder for the files (a fresh temporary one by default)."""
        cfg = load_config(None)
        traj = demo_stride(cfg, STRIDE_S, T)
        folder = Path(tempfile.mkdtemp(prefix="cdpr-faults-")) if out is None else out
        folder.mkdir(parents=True, exist_ok=True)
        return cls(cfg, traj, fastest_time_s(cfg, traj), folder, rrd_rows)

    def moment_tau(self, moment: str, ramp_s: float) -> float:
        """Path time (s, the session's path: start-up ramp, then the stride) at which `moment` comes."""
        if moment == "ramp-in":
            return 0.5 * ramp_s
        if moment == "fastest":
            return ramp_s + self.t_fast_s
        return ramp_s + self.traj.duration - 0.5 * self.traj.period_s

    def wants_rrd(self, row: Row) -> bool:
        """Whether this row writes (and verifies) a .rrd."""
        if row.trigger.reaction == "killed":
            return False
        return self.rrd_rows == "all" or (self.rrd_rows == "fastest" and row.moment == "fastest")


def fastest_time_s(cfg: Config, traj: Any) -> float:
    """Stride time (s) of the SYNC sample with the highest carriage speed against its limit."""
    from bridge.allocation import Allocator
    from kinematics.geometry import Geometry
    from kinematics.inverse import inverse_kinematics

    t = np.arange(0.0, traj.duration + 0.5 * T, T)
    s = Allocator.from_config(cfg).allocate(inverse_kinematics(Geometry.from_dict(cfg.geometry), traj.sample(t)))
    frac = (np.abs(np.diff(s, axis=0)) / T / cfg.per_carriage.max_speed_mm_s).max(axis=1)
    return float(t[1 + int(np.argmax(frac))])


def _sick_log(path: Path, channel: str) -> tuple[Any, SickFile]:
    """A CanLogWriter whose file fails on demand (built with the module's open() replaced)."""
    import bridge.canlog.writer as canlog

    canlog.open = lambda *a, **kw: SickFile(builtins.open(*a, **kw))  # type: ignore[attr-defined]  # shadows open()
    try:
        log = canlog.CanLogWriter(path, channel=channel)
    finally:
        del canlog.open  # type: ignore[attr-defined]  # the builtin again
    return log, log._file  # type: ignore[return-value]  # the SickFile the patched open() returned


def _telemetry(cfg: Config, rrd: Path) -> Any:
    from bridge.telemetry import SceneGeometry, SinkSpec
    from bridge.telemetry.process import TelemetryProcess

    return TelemetryProcess(SceneGeometry.from_config(cfg), SinkSpec(rrd=rrd), node_ids=cfg.nodes,
                            flush_period_s=0.1)


def _afterlife(rig: Any, master: Any, drives: list[Any], horizon_s: float) -> dict[str, Any]:
    """The master is gone mid-cycle: its bus object neither sends nor receives, and the drives run on
    their own clock in 1 ms steps. Their SYNC-loss watch (0x2000) is off, as in tests/test_vcan_master.py,
    so that only the 0x1016 consumer of the master's heartbeat can stop them. Returns what they did."""
    rig.bus.log = None
    rig.bus.inner = DeadBus()
    master_id = master.settings.master_node_id
    for d in drives:
        d.sync_loss_periods = 0
    seen = [e[2] for d in drives for e in d.consumers if e[0] == master_id and e[2] is not None]
    consumer_s = [e[1] for d in drives for e in d.consumers if e[0] == master_id]
    clock = rig.clock
    t_kill = clock.now()
    faulted: dict[int, float] = {}
    codes: dict[int, int] = {}
    samples_t: list[float] = []
    samples_pos: list[np.ndarray] = []
    next_sample = t_kill
    while clock.now() < t_kill + horizon_s:
        clock.advance(KILL_STEP_S)
        rig.net.poll()
        rig.net.tick()
        now = clock.now()
        for d in drives:
            if d.node not in faulted and d.state.value in REACTED:
                faulted[d.node] = now
                codes[d.node] = int(d.error_code)
        if now >= next_sample - 1e-9:
            samples_t.append(now)
            samples_pos.append(np.array([d.position_actual for d in drives], dtype=np.int64))
            next_sample += T
    return {"t_kill": t_kill, "last_heartbeat": max(seen) if seen else math.nan,
            "consumer_s": min(consumer_s) if consumer_s else math.nan, "faulted": faulted, "codes": codes,
            "t": np.array(samples_t), "pos": samples_pos,
            "standstill": all(d.axis.velocity == 0.0 for d in drives)}


def run_row(env: Env, row: Row) -> RowRun:
    """Run one row's session on a fresh lockstep rig (see module doc)."""
    from bridge.canlog import CanLogWriter
    from bridge.demo import SimRig
    from bridge.display import Display
    from bridge.session import Progress, Session

    cfg, trig = env.cfg, row.trigger
    t_wall = time.monotonic()
    slug = row.id.replace("/", "_")
    log_path = env.out / f"{slug}.log"
    sick = None
    if trig.needs == "log":
        log, sick = _sick_log(log_path, "cdpr")
    else:
        log = CanLogWriter(log_path, channel="cdpr")
    rrd = env.out / f"{slug}.rrd" if env.wants_rrd(row) else None
    tel = _telemetry(cfg, rrd) if rrd is not None else None
    rig = SimRig(cfg, can_log=log)
    drives = [rig.net.drives[n] for n in cfg.nodes]
    trace = Trace()
    lines: list[str] = []
    others: list[can.BusABC] = []
    stream = BlockedStream() if trig.needs == "stream" else None
    display = Display(stream) if stream is not None else None  # type: ignore[arg-type]  # BlockedStream: a duck-typed text stream
    progress = Progress(display=display, every_s=0.0, tty=False) if display is not None else None

    def other_bus() -> can.BusABC:
        others.append(rig.other_bus())
        return others[-1]

    box: dict[str, Any] = {}

    def kill() -> None:
        master = box["runner"].master
        trace.kill = _afterlife(rig, master, drives, 3 * master.settings.master_consumer_ms / 1000.0)
        raise MasterKilled

    def hook(runner: Any, k: int) -> None:
        box["runner"] = runner
        trace.master = runner.master
        trace.capture(runner, drives)
        if k >= MAX_CYCLES:
            sup = runner.sup
            raise NeverAtRest(f"cycle {k} ({sup.state.value}; first fault {sup.reason}; {len(sup.faults)} faults, "
                              f"the last {sup.faults[-1].cause if sup.faults else None})")
        if trace.k_inject is None and k > 0 and runner.tau_s >= env.moment_tau(row.moment, runner.null_offset_until_s):
            trace.k_inject = k
            trig.inject(Injection(rig, box["session"], row.nodes, other_bus, sick, stream, kill))

    def log_line(s: str) -> None:
        lines.append(s)
        if display is not None:
            display.put(f"  {s}\n")

    result = None
    killed = False
    never: str | None = None
    disp: dict[str, Any] | None = None
    try:
        rig.start()
        sess = box["session"] = Session(cfg, rig.bus, period_s=T, clock=rig.clock, home_offsets=rig.home_offsets,
                                        telemetry=tel, hooks=[hook], log=log_line, progress=progress,
                                        handle_signals=True)
        try:
            if stream is not None:
                result, disp = _run_blocked(sess, env, progress, display, stream)
            else:
                result = sess.run(env.traj)
        except MasterKilled:
            killed = True
        except NeverAtRest as exc:
            never = str(exc)
        if "runner" in box:
            trace.capture(box["runner"], drives)    # the state after the last cycle
        if result is not None:
            lines.extend(result.messages)
            if result.reason is not None:
                lines.append(f"stopped: {result.reason}")
        log_error = _close_log(log)
        rrd_out, rrd_error = _close_rrd(tel, rrd)
    except BaseException:
        rig.close()
        for b in others:
            b.shutdown()
        raise
    for b in others:
        b.shutdown()
    windows = getattr(box.get("session"), "windows", None)
    return RowRun(row, result, trace, rig, lines, log_path, log_error, rrd_out, rrd_error,
                  time.monotonic() - t_wall, disp, killed, never, getattr(windows, "caps", None))


def _run_blocked(sess: Any, env: Env, progress: Any, display: Any, stream: BlockedStream) -> tuple[Any, dict[str, Any]]:
    """The session on a worker thread (it must end although its stream blocks); how long the end of the
    run then waited for the display, and how many texts it dropped."""
    box: dict[str, Any] = {}
    th = threading.Thread(target=lambda: box.setdefault("result", sess.run(env.traj)), name="faults-session",
                          daemon=True)
    th.start()
    th.join(SESSION_TIMEOUT_S)
    finished = not th.is_alive()
    t0 = time.monotonic()
    progress.done(1.0)
    display.close(1.0)
    waited = time.monotonic() - t0
    blocked = not stream.release.is_set()
    stream.release.set()
    th.join(5.0)
    return box.get("result"), {"finished": finished, "close_wait_s": waited, "dropped": display.dropped,
                               "lost": display.lost, "blocked": blocked, "calls": stream.calls}


def _close_log(log: Any) -> str | None:
    """Close the CAN log (renamed onto its name); the error text if writing it failed (FILE.part kept)."""
    from bridge.errors import UserError

    try:
        log.close()
        return None
    except UserError as exc:
        return str(exc)


def _close_rrd(tel: Any, rrd: Path | None) -> tuple[Path | None, str | None]:
    """Close the telemetry child; the finished .rrd, or why there is none."""
    if tel is None:
        return None, None
    st = tel.close(finalise=True)
    if st.rrd is None:
        return None, st.write_error or st.first_error or "the writer did not finish"
    return Path(st.rrd), None
