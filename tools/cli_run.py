"""`cdpr run` (a trajectory on the configured bus) and `cdpr demo` (the main job on 16 simulated drives).

Both end with a summary table; the exit code is 0 for a completed run, 3 when a safety fault
stopped it, 130/143 on SIGINT/SIGTERM (controlled stop), 1–2 for refusals and bad arguments.
A completed run whose recording or CAN log could not be written whole exits 1 (its FILE.part kept).

Outputs: FILE.part renamed onto FILE only after a run that moved (see `_close_outputs`); a run that
never moved leaves an existing FILE as it was (docs/telemetry.md, "Output files").
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bridge.canbus import add_bus_arguments
from drivers.realtime import DEFAULT_RT_PRIORITY

DEMO_CHANNEL = "cdpr"   # the demo's in-process python-can virtual channel (also the CAN log's channel name)
# the demo's simulated drives are not the YAML's guess (τ 20 ms, no delay, linear): one period of delay,
# odd nodes linear with τ DEMO_LAG_S, even ones (each rope's second carriage) without interpolation with
# the τ of the same steady lag (drives whose fed-forward targets would be further from one pose on a
# master loss than a rope tolerates are refused: bridge/windows.check_held_targets; these hold 0.52 mm of
# 0.77 at 10 ms); `cdpr commission identify` measures them before the stride
DEMO_LAG_S = 0.02


def demo_dynamics(period_s: float) -> str:
    """The demo drives as a `--dynamics` SPEC (drivers/sim/dynamics.py) at this SYNC period: the τ of the
    drives without interpolation solves k·T/(1 − k) = DEMO_LAG_S (k = exp(−T/τ), DriveModel.ramp_lag_s)."""
    tau_none = -period_s / math.log(DEMO_LAG_S / (DEMO_LAG_S + period_s))
    return ";".join([f"tau_ms={DEMO_LAG_S * 1e3:g},delay=1,interp=linear,vff=off"] +
                    [f"{n}:interp=none,tau_ms={tau_none * 1e3:.4f}" for n in range(2, 17, 2)])
RT_HELP = ("SCHED_FIFO priority of the cycle thread while the trajectory runs, if permitted (CAP_SYS_NICE or an "
           "rtprio limit; otherwise normal scheduling, as the summary's cycle-work row says). 0 = off; "
           "default %(default)s.")


JSON_HELP = ("print the summary as one JSON document on stdout: result, fault, each row's text and the figures "
             "behind them (the table and every other line go to stderr)")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `run` and `demo` sub-commands."""
    pr = sub.add_parser("run", help="execute a trajectory on the drives (SYNC cycle, safe stops, logs)",
                        description="Execute a trajectory: pre-flight, boot, configure, home, enable, ramp, run, "
                                    "stop, disable. " + " ".join(__doc__.split("\n\n")[1].split()))
    pr.add_argument("--config", default=None, help="robot YAML (default config/skatebot.yaml, or a name like 'paper')")
    add_bus_arguments(pr)
    pr.add_argument("--trajectory", default="stride", metavar="stride|poses|FILE.csv",
                    help="stride (skating stride), poses (the paper's Table 1 with dwell) or a CSV with header "
                         "t,x,y,z,alpha,beta,gamma (default stride)")
    pr.add_argument("--duration", type=float, default=None, metavar="S",
                    help="stride length in s (default 20); for poses/CSV a controlled stop at S s")
    pr.add_argument("--dwell", type=float, default=None, metavar="S",
                    help="poses only: dwell at each Table 1 pose, s >= 0 (default 1)")
    pr.add_argument("--speed", type=float, default=None, metavar="MM_S",
                    help="poses only: peak pose speed of each leg, mm/s (default 200); the pre-flight "
                         "refuses legs the ropes or carriages cannot follow")
    pr.add_argument("--rate", type=float, default=None, metavar="RAD_S",
                    help="poses only: peak angular rate of each leg, rad/s (default 0.3)")
    pr.add_argument("--sync-ms", type=float, default=None, metavar="MS",
                    help="SYNC period (default: bus.sync_period_ms)")
    pr.add_argument("--rrd", default=None, metavar="FILE", help="write the Rerun recording to FILE")
    pr.add_argument("--can-log", default=None, metavar="FILE.log", help="write every frame to a candump -l log")
    pr.add_argument("--assume-homed", action="store_true", help="skip homing (drives without homing)")
    pr.add_argument("--no-progress", action="store_true", help="no progress output")
    pr.add_argument("--rt-priority", type=int, default=DEFAULT_RT_PRIORITY, metavar="N",
                    help=RT_HELP)
    pr.add_argument("--json", action="store_true", help=JSON_HELP)
    pr.set_defaults(func=_run)

    pd = sub.add_parser("demo", help="the main job on 16 simulated drives in-process (writes demo.rrd, demo.log)",
                        description="16 simulated CiA 402 drives on python-can virtual, homing method 35, a skating "
                                    "stride at 80-95 % of the carriage speed limit; writes demo.rrd and demo.log.")
    pd.add_argument("--out", default=".", metavar="DIR", help="folder for demo.rrd and demo.log (default: here)")
    pd.add_argument("--duration", type=float, default=20.0, metavar="S", help="stride length in s (default 20)")
    pd.add_argument("--sync-ms", type=float, default=10.0, metavar="MS", help="SYNC period (default 10)")
    pd.add_argument("--no-progress", action="store_true", help="no progress output")
    pd.add_argument("--buses", type=int, default=1, metavar="N",
                    help="split the drives over N virtual CAN buses in runs of consecutive nodes, one master "
                         "cycle over all (default 1); the bus load is then each bus's")
    pd.add_argument("--rt-priority", type=int, default=DEFAULT_RT_PRIORITY, metavar="N",
                    help=RT_HELP + " The simulator thread gets the same.")
    pd.add_argument("--json", action="store_true", help=JSON_HELP)
    pd.set_defaults(func=_demo)


def rt_priority_option(value: int) -> int:
    """--rt-priority checked (cdpr run, demo, sim): 0..98, else a one-line error (exit 2)."""
    from bridge.errors import UserError, num
    from drivers.realtime import MAX_PRIORITY, check_priority

    if abs(value) >= 10**6:   # the drivers' message would echo every digit
        raise UserError(f"--rt-priority {num(value)}: must be an integer 0 (off) to {MAX_PRIORITY}", 2)
    try:
        return check_priority(value, f"--rt-priority {value}")
    except ValueError as exc:
        raise UserError(str(exc), 2) from None


def _period(sync_ms: float | None, default_ms: float) -> float:
    from bridge.errors import UserError

    ms = default_ms if sync_ms is None else sync_ms
    if not (math.isfinite(ms) and 1.0 <= ms <= 100.0):
        raise UserError(f"--sync-ms {ms:g}: expected a SYNC period between 1 and 100 ms", 2)
    if abs(ms * 1000 - round(ms * 1000)) > 1e-6:
        raise UserError(f"--sync-ms {ms:g}: expected whole microseconds", 2)
    return ms / 1000.0


def _duration(d: float | None) -> None:
    from bridge.errors import UserError

    if d is not None and not (math.isfinite(d) and d > 0):
        raise UserError(f"--duration {d:g}: expected a positive number of seconds", 2)


def _out_file(path: str | None, what: str) -> Path | None:
    """--rrd / --can-log: a file name in a folder that can take it (one line, exit 2, otherwise)."""
    from bridge.outfiles import check_creatable

    return None if path is None else check_creatable(what, path)


def _refuse_clashes(args: argparse.Namespace, cfg: Any, rrd: Path | None, can_log: Path | None) -> None:
    """No output may be an input (the config, a CSV trajectory) or the other output."""
    from bridge.outfiles import refuse_clashes

    csv = Path(args.trajectory) if args.trajectory.lower().endswith(".csv") else None
    refuse_clashes([("--rrd", rrd), ("--can-log", can_log)],
                   [("--config", getattr(cfg, "path", None)), ("--trajectory", csv)])


def _out_dir(path: str) -> Path:
    """--out DIR: created (with its parents) when it does not exist yet; one line when it cannot be."""
    from bridge.errors import UserError

    if not path.strip():
        raise UserError("--out '': expected a folder name", 2)
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {path}: exists and is not a folder", 2)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {path}: cannot create the folder: {exc.strerror or exc}", 2) from None
    return out


class Interrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM before the session could take it: `tools.cli` exits with `exit_code` (130/143)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.exit_code = 130 if signum == signal.SIGINT else 143


class StopSignals:
    """SIGINT/SIGTERM over the whole of `cdpr run`/`demo`. Before the session exists the first one
    interrupts (`Interrupted`: the outputs are closed on the way out); once `hold(session)` is called
    each one is a controlled stop request to it (`Session.request_stop`), and every later one is only
    counted: a second Ctrl-C never skips the ramp, the disable, the closing of the outputs or the
    summary, and the exit code stays 130 (143 for SIGTERM)."""

    def __init__(self) -> None:
        self.first: int | None = None       # the first signal received, if any
        self.count = 0
        self._to: Callable[[int], None] | None = None
        self._held = False
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._on_signal)
            except ValueError:   # not the main thread: nothing to take over
                pass
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)

    def hold(self, session: Any = None) -> None:
        """From now on a signal no longer interrupts: it asks `session` (if given) for a controlled stop,
        else it is only counted (the way out of a command that is closing its outputs)."""
        if session is not None:
            self._to = session.request_stop
        self._held = True

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.count += 1
        if self.first is None:
            self.first = signum
        if self._to is not None:
            self._to(self.first)
        elif not self._held:
            self._held = True    # the clean-up on the way out is not interrupted again
            raise Interrupted(signum)

    def exit_code(self, code: int) -> int:
        """The command's exit code: a run that completed while a signal came in exits 130/143 too."""
        if self.first is None or code != 0:
            return code
        return 130 if self.first == signal.SIGINT else 143


def _bus_load_gate(cfg: Any, period_s: float, real_bus: bool, period_from: str, bitrate_from: str) -> str | None:
    """The bus load before anything is opened: refused on a real bus above 80 % (one line naming where the
    SYNC period and the bitrate came from, exit 2); on `virtual` the warning line above 100 %, or None."""
    from bridge.busload import check_bus_load, load_warning

    load = check_bus_load(cfg, real_bus=real_bus, sync_period_s=period_s, period_from=period_from,
                          bitrate_from=bitrate_from)
    return load_warning(load, period_from, bitrate_from)


def _overrides_line(cfg: Any, command: str) -> str | None:
    """The line that says, at the start of a run, which safety keys the YAML takes outside their range."""
    from bridge.safety_ranges import describe_overrides

    if not cfg.overrides_safety:
        return None
    return f"cdpr {command}: safety overrides in {cfg.path}: {describe_overrides(cfg.overrides_safety_notes)}"


def _open_logs(cfg: Any, rrd: Path | None, can_log: Path | None, channel: str) -> tuple[Any, Any]:
    """The CAN log writer and the telemetry process, each writing FILE.part; if the second cannot be
    started, the first is closed again and its empty FILE.part removed."""
    from bridge.canlog import CanLogWriter

    log = CanLogWriter(can_log, channel=channel) if can_log is not None else None
    try:
        tel = _telemetry(cfg, rrd) if rrd is not None else None
    except BaseException:
        if log is not None:
            _close_unused(log)
        raise
    return tel, log


def _telemetry(cfg: Any, rrd: Path) -> Any:
    """The .rrd writer in a child process: no Rerun work under the cycle's interpreter lock."""
    from bridge.telemetry import SceneGeometry, SinkSpec
    from bridge.telemetry.process import TelemetryProcess
    from tools import __version__

    return TelemetryProcess(SceneGeometry.from_config(cfg), SinkSpec(rrd=rrd), node_ids=cfg.nodes,
                            meta={"config": str(cfg.path), "config_sha256": cfg.sha256,
                                  "program": f"cdpr-bridge {__version__}"},
                            tension_range_n=(cfg.tension["min_n"], cfg.tension["max_n"]),
                            flush_period_s=0.1)


def _close_unused(log: Any) -> str | None:
    """A CAN log of a run that did not end normally: FILE untouched; FILE.part removed if no frame was
    written, else kept (the line saying so is returned)."""
    from bridge.errors import UserError
    from bridge.outfiles import settle_unused

    try:
        log.close(finalise=False)
    except UserError as exc:
        return str(exc)
    return settle_unused(log.path, log.part_path, log.frames_written > 0)


def _close_outputs(tel: Any, log: Any, moved: bool) -> tuple[list[str], bool]:
    """Close both writers; FILE.part → FILE only after a run that moved (a normal end or a controlled
    stop). Returns the lines to print and whether an output that should have been written was not."""
    lines: list[str] = []
    lost = False
    if tel is not None:
        lines, lost = _close_telemetry(tel, moved)
    if log is not None:
        if moved:
            written, why = _close_log(log)
            lost = lost or written is None
            lines.append(f"wrote {written}" if written is not None else why)
        elif (note := _close_unused(log)) is not None:
            lines.append(note)
    return lines, lost


def _close_telemetry(tel: Any, moved: bool) -> tuple[list[str], bool]:
    """Close the telemetry process (bounded); (lines to print, whether the recording was lost)."""
    from bridge.outfiles import settle_unused

    st = tel.close(finalise=moved)
    part = tel.sinks.part_path
    if not moved:
        note = settle_unused(tel.sinks.rrd, part, st.cycles_sent + st.events_sent > 0)
        return ([note] if note else []), False
    if st.rrd is None:   # asked for, not written: say why, keep FILE.part, exit non-zero
        kept = f"; kept {part}" if part.exists() else ""
        why = st.write_error or st.first_error or "the writer did not finish"
        return [f"telemetry: no recording written: {why}{kept}"], True
    lines = ([f"telemetry: {st.cycles_dropped} cycles dropped ({st.first_error or 'queue full'})"]
             if st.cycles_dropped else [])
    return lines + [f"wrote {st.rrd}"], False


def _close_log(log: Any) -> tuple[Path | None, str]:
    """Finish the CAN log of a run that moved: (FILE, '') or (None, why, FILE.part kept)."""
    from bridge.errors import UserError

    try:
        return log.close(), ""
    except UserError as exc:
        return None, f"{exc}; kept {log.part_path}"


def _finish(result: Any, tel: Any, log: Any, title: str, bus_text: str, sim_text: str | None = None,
            as_json: bool = False) -> int:
    """Close the outputs (see `_close_outputs`), print the summary (with `sim_text`, how the in-process
    simulator kept its time, as its `simulated drives` row) and what was written; the exit code. A
    recording or log that should have been written and was not makes a completed run exit 1. With
    `as_json` the summary is one JSON document on stdout and its table goes to stderr."""
    from bridge.display import err_line
    from bridge.summary import RunSummary

    moved = result is not None and result.stats is not None
    lines, lost = _close_outputs(tel, log, moved)
    summary = None if result is None else RunSummary(
        {**result.summary, "bus": bus_text, "simulated_drives": sim_text} if moved else {}, result.reason)
    if moved and summary is not None:
        print(f"{title}:\n{summary.text()}", file=sys.stderr if as_json else sys.stdout)
    for line in lines:
        err_line(line)
    if result is None:
        return 1
    if result.reason is not None:
        err_line(f"stopped: {result.reason}")
    code = int(result.exit_code) or (1 if lost else 0)
    if as_json and summary is not None:
        doc = {**summary.as_json(title), "moved": moved, "exit_code": code, "notes": lines}
        print(json.dumps(doc, indent=2, allow_nan=False))
    return code


def _indented(display: Any) -> Callable[[str], None]:
    """The session's `log`: each line indented, through the display."""
    def log(s: str) -> None:
        display.put(f"  {s}\n")
    return log


def _demo_identify(cfg: Any, rig: Any, period: float, display: Any, rt: int, out: Any = None) -> Any:
    """The demo's bring-up before the stride: boot, home and `cdpr commission identify` on the rig (its
    frames stay out of demo.log, which holds the run); prints the table (to `out`, default stdout),
    returns the identified config."""
    from tools.commission.identify import describe_excitation, format_identification, identify_in_process

    display.put(f"  identify: drives {demo_dynamics(period).split(';')[0]}, even nodes interp=none (the YAML "
                f"guesses τ 20 ms, delay 0, linear)\n")
    run_cfg, ident = identify_in_process(cfg, rig.bus.inner, rig.clock, period, rt_priority=rt)
    pairs = [cfg.nodes_of_rope(r) for r in range(1, 9)]
    print("\n".join(describe_excitation(ident.excitation, cfg.nodes, pairs)), file=out or sys.stdout)
    print(format_identification(ident), flush=True, file=out or sys.stdout)
    return dataclasses.replace(run_cfg, buses=cfg.buses)   # the demo's own split (--buses), not in the YAML text


def _buses_option(n: int) -> int:
    """--buses checked: 1 to the most links a robot may have, else one line (exit 2)."""
    from bridge.buslinks import MAX_LINKS
    from bridge.errors import UserError, num

    if not 1 <= n <= MAX_LINKS:
        raise UserError(f"--buses {num(n)}: expected 1 to {MAX_LINKS} buses", 2)
    return n


def _demo_buses(cfg: Any, channel: str | None = None) -> str:
    """`python-can virtual` (`virtual:CHANNEL` given its channel), or the buses and their nodes:
    `2 python-can virtual buses (cdpr-1: nodes 1-8, …)`."""
    from bridge.buslinks import links_of
    from drivers.protocol import node_span

    links = links_of(cfg)
    if len(links) == 1:
        return "python-can virtual" if channel is None else f"virtual:{channel}"
    return (f"{len(links)} python-can virtual buses ("
            + ", ".join(f"{x.channel}: nodes {node_span(x.nodes)}" for x in links) + ")")


def _demo(args: argparse.Namespace) -> int:
    with StopSignals() as signals:
        return signals.exit_code(_demo_in(args, signals))


def _demo_in(args: argparse.Namespace, signals: StopSignals) -> int:
    from bridge.assembly import master_settings
    from bridge.config import load_config
    from bridge.demo import SimRig, split_over_buses
    from bridge.display import Display
    from bridge.session import Progress, Session
    from bridge.trajectories import demo_stride

    period = _period(args.sync_ms, 10.0)
    _duration(args.duration)
    rt = rt_priority_option(args.rt_priority)
    out = _out_dir(args.out)
    cfg = split_over_buses(load_config(None), _buses_option(args.buses), DEMO_CHANNEL)
    warning = _bus_load_gate(cfg, period, False, "--sync-ms", "bus.bitrate of the demo's robot")
    traj = demo_stride(cfg, args.duration, period)
    rrd, can_log = out / "demo.rrd", out / "demo.log"
    tel, log = _open_logs(cfg, rrd, can_log, DEMO_CHANNEL)
    display = Display(sys.stderr)   # the session's lines and the progress: never written by the cycle thread
    progress = None if args.no_progress else Progress(display=display)
    result = None
    rig = SimRig(cfg, mode="threaded", can_log=log, channel=DEMO_CHANNEL, dynamics=demo_dynamics(period))
    try:
        rig.start(rt, master_settings(cfg, period).tpdo_deadline_s)
        display.put(f"cdpr demo: 16 simulated drives on {_demo_buses(cfg)}, SYNC {period * 1e3:g} ms, "
                    f"stride {traj.strides} x {traj.period_s:.2f} s, amplitude {traj.amplitude_mm:.0f} mm\n")
        if warning:
            display.put(f"cdpr demo: {warning}\n")
        if rig.net.rt_status is not None:
            display.put(f"  simulator thread: {rig.net.rt_status.note}\n")
        cfg = _demo_identify(cfg, rig, period, display, rt, sys.stderr if args.json else None)
        sess = Session(cfg, rig.bus, period_s=period, clock=rig.clock, home_offsets=rig.home_offsets,
                       telemetry=tel, progress=progress, log=_indented(display), rt_priority=rt,
                       handle_signals=False)
        signals.hold(sess)
        result = sess.run(traj)
    finally:
        signals.hold()
        if progress is not None:
            progress.done()
        display.close()
        rig.close()
        code = _finish(result, tel, log, "cdpr demo summary",
                       f"{_demo_buses(cfg, DEMO_CHANNEL)} in-process (the demo's own; the environment does not count)",
                       rig.net.answers.describe(), as_json=args.json)
    return code


def _run(args: argparse.Namespace) -> int:
    with StopSignals() as signals:
        return signals.exit_code(_run_in(args, signals))


def _run_in(args: argparse.Namespace, signals: StopSignals) -> int:
    from bridge.buslog import LoggedBus
    from bridge.canbus import open_bus, resolve_bus
    from bridge.config import load_config
    from bridge.display import Display
    from bridge.session import Progress, Session
    from bridge.trajectories import build_trajectory

    cfg = load_config(args.config)
    period = _period(args.sync_ms, float(cfg.bus["sync_period_ms"]))
    _duration(args.duration)
    rt = rt_priority_option(args.rt_priority)
    rrd = _out_file(args.rrd, "--rrd")
    can_log = _out_file(args.can_log, "--can-log")
    traj, desc = build_trajectory(args.trajectory, cfg, args.duration if args.trajectory == "stride" else None, period,
                                  dwell_s=args.dwell, speed_mm_s=args.speed, rate_rad_s=args.rate)
    stop_after = args.duration if args.trajectory != "stride" else None
    _refuse_clashes(args, cfg, rrd, can_log)
    cfg, bus = resolve_bus(cfg, args)
    period_from = "--sync-ms" if args.sync_ms is not None else f"bus.sync_period_ms in {cfg.path.name}"
    warning = _bus_load_gate(cfg, period, not bus.virtual, period_from, dict(bus.sources)["bitrate"])
    raw = open_bus(bus)
    try:
        tel, log = _open_logs(cfg, rrd, can_log, bus.channel)
    except BaseException:
        raw.shutdown()   # e.g. a --can-log that cannot be opened after all: the bus is not left open
        raise
    display = Display(sys.stderr)   # the session's lines and the progress: never written by the cycle thread
    progress = None if args.no_progress else Progress(display=display)
    result = None
    try:
        display.put(f"cdpr run: {desc} on {bus.describe()}, SYNC {period * 1e3:g} ms\n")
        for line in (_overrides_line(cfg, "run"), warning and f"cdpr run: {warning}"):
            if line:
                display.put(line + "\n")
        sess = Session(cfg, LoggedBus(raw, log), period_s=period, real_bus=not bus.virtual,
                       assume_homed=args.assume_homed, telemetry=tel, progress=progress,
                       log=_indented(display), rt_priority=rt, handle_signals=False)
        signals.hold(sess)
        result = sess.run(traj, stop_after_s=stop_after)
    finally:
        signals.hold()
        if progress is not None:
            progress.done()
        display.close()
        raw.shutdown()
        code = _finish(result, tel, log, "cdpr run summary", bus.describe(), as_json=args.json)
    return code
