"""Start-up and shut-down around the SYNC cycle (docs/design.md): pre-flight, boot, identity,
configure, bus load, home, enable, pose from the encoders, a C2 ramp to the trajectory's start,
the run, the stop, disable, and the logs closed (telemetry and CAN log renamed atomically).

SIGINT/SIGTERM during a session is a controlled stop (the same synchronised ramp), then disable,
flush and exit 130/143. The trajectories are built in bridge/trajectories.py; what the session hands the
layers below it (safety limits, the master's settings) in bridge/assembly.py.
"""
from __future__ import annotations

import gc
import math
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.allocation import Allocator
from bridge.assembly import master_settings, safety_limits, unknown_reaction_lines
from bridge.canbus import check_holding_brake
from bridge.config import Config
from bridge.cycle import SYNC_STALL_PERIODS, CycleRunner, RunStats
from bridge.display import CLOSE_TIMEOUT_S, Display
from bridge.errors import UserError
from bridge.feedforward import FeedForward
from bridge.homing import home_offsets_counts
from bridge.residual import LagModel
from bridge.safety import SafetyMonitor
from bridge.safety_ranges import describe_overrides
from bridge.startup import StartUp, leave
from bridge.supervisor import Fault, FaultCause, State, Supervisor
from bridge.trajectories import ChainedPath, pose_speed_peaks
from bridge.windows import (
    WindowError,
    Windows,
    check_held_targets,
    check_identified_drives,
    check_identified_period,
    derive_windows,
    identification_of,
    path_caps,
    tighter,
)
from drivers.cia402 import State as DriveState
from drivers.events import EventKind
from drivers.protocol import node_span
from drivers.realtime import check_priority
from kinematics.forward import forward_kinematics_cold
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.tension import TensionCheck, TensionLimits, gated_load_set, load_sets
from kinematics.trajectory import PosePath

#: what a drive may report in the start-up's hold cycles that makes it unfit to run (`_check_still_enabled`)
_HOLD_FAULTS = frozenset({EventKind.EMCY, EventKind.DRIVE_FAULT, EventKind.HEARTBEAT_LOST})

EXIT_FAULT = 3            # a safety fault stopped the run
EXIT_SIGNAL = {signal.SIGINT: 130, signal.SIGTERM: 143}
LOCKSTEP_HOLD_CYCLES = 10  # hold cycles on a stepped clock before waiting for the start-up work (`_while_holding`)
RAMP_SPEED_MM_S = 150.0   # pose speed of the start-up ramp
RAMP_RATE_RAD_S = 0.3
RAMP_DWELL_S = (0.2, 0.1)  # at the measured pose and at the start (the latter + the largest feed-forward lead)


# =========================================================================== the session

@dataclass
class SessionResult:
    """What a session did: the run's stats, the figures for the summary, and the exit code."""

    exit_code: int
    reason: Fault | None
    stats: RunStats | None
    summary: dict[str, Any] = field(default_factory=dict)
    preflight: Any = None
    ramp_s: float = 0.0
    messages: list[str] = field(default_factory=list)
    cfg: Config | None = None


def _silenced_buses(master: Any) -> list[str]:
    """The buses of several a master sends nothing more on (one lost), while others remain; else []."""
    g = getattr(master, "group", None)
    if g is None or not 0 < len(g.silenced) < len(g.buses):
        return []
    return [g.names[i] for i in sorted(g.silenced)]


def _on(master: Any, node: int, buses: Sequence[str]) -> bool:
    """Whether `node` is on one of the named buses of the master's group (none named: False)."""
    if not buses:
        return False
    g = master.group
    i = g.bus_of(node)
    return i is not None and g.names[i] in buses


class Session:
    """One start-up → run → shut-down on a bus object (python-can or a wrapper), see module doc."""

    def __init__(self, cfg: Config, bus: Any, *, period_s: float, clock: Any = None, real_bus: bool = False,
                 assume_homed: bool = False, home_offsets: dict[int, int] | None = None, telemetry: Any = None,
                 hooks: list[Callable[[CycleRunner, int], None]] | None = None,
                 progress: Callable[[int, float, float, float], None] | None = None,
                 log: Callable[[str], None] | None = None, handle_signals: bool = True,
                 rt_priority: int = 0, feed_forward: bool = True) -> None:
        from drivers.events import MonotonicClock

        self.cfg = cfg
        self.bus = bus
        self.T = float(period_s)
        self.clock = clock or MonotonicClock()
        self.real_bus = real_bus
        self.assume_homed = assume_homed
        self.home_offsets = home_offsets_counts(cfg) if home_offsets is None else home_offsets
        self.telemetry = telemetry
        self.hooks = hooks or []
        self.progress = progress
        self.log = log or (lambda s: None)
        self.handle_signals = handle_signals
        # SCHED_FIFO of the cycle thread during the trajectory run (CycleRunner.run), not during start-up:
        # there `_while_holding` runs work on a normal-priority helper thread that holds the interpreter
        # lock, and a real-time holding thread behind it is a priority inversion (measured in UML: the
        # master stalled 550 ms in homing/hold and every drive reported the master's heartbeat lost)
        self.rt_priority = check_priority(rt_priority, "rt priority")
        self._down = False                        # _shutdown has run
        self.geom = Geometry.from_dict(cfg.geometry)
        self.alloc = Allocator.from_config(cfg)
        self.sup = Supervisor()
        self.master: Any = None
        self.runner: CycleRunner | None = None
        self._signal: int | None = None
        self.load: Any = None
        self._origin = 0.0
        self.released: dict[int, str] | None = None   # after shut-down: nodes whose 0x1016 stayed set
        self.feed_forward = feed_forward              # targets sent ahead by each drive's model (bridge/feedforward.py)
        self.ff: FeedForward | None = None
        self.windows: Windows | None = None           # the model checks' windows and caps (bridge/windows.py)
        self.peak_speeds: np.ndarray | None = None    # per carriage, of the targets sent (pre-flight)
        self.held_mm = 0.0
        self.quick_stop: Any = None                   # the drives' own stop from this path (bridge/quickstop.py)
        self._hold_reports: dict[int, str] = {}       # node → the first fault it reported in a hold cycle
        self._hold_gap_s = 0.0                        # the longest SYNC gap of those hold cycles

    # -- signals --------------------------------------------------------------------------------
    def _on_signal(self, signum: int, frame: Any) -> None:
        self._signal = signum

    def request_stop(self, signum: int) -> None:
        """A controlled stop asked by the caller's own SIGINT/SIGTERM handler (`handle_signals=False`):
        the same as that signal arriving during `run`; before it, start-up ends at its next check."""
        self._signal = signum

    def _stop_request(self) -> Fault | None:
        if self._signal is None:
            return None
        name = signal.Signals(self._signal).name
        return Fault(FaultCause.INTERRUPTED, f"{name}: controlled stop requested")

    def _check_signal(self, where: str) -> None:
        if self._signal is not None:
            name = signal.Signals(self._signal).name
            raise _Interrupted(self._signal, f"{name} during {where}")

    # -- the sequence ---------------------------------------------------------------------------
    def run(self, trajectory: Any, *, stop_after_s: float | None = None) -> SessionResult:
        """Pre-flight, start-up, ramp, run, stop, disable; returns the result (never leaves drives enabled)."""
        old: dict[int, Any] = {}
        if self.handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    old[sig] = signal.signal(sig, self._on_signal)
                except ValueError:  # not the main thread
                    pass
        try:
            return self._run(trajectory, stop_after_s)
        except _Interrupted as exc:
            self._shutdown(None)
            return SessionResult(EXIT_SIGNAL.get(exc.signum, 1), Fault(FaultCause.INTERRUPTED, exc.text), None,
                                 messages=[f"interrupted: {exc.text}"])
        except BaseException:
            self._shutdown(None)   # whatever went wrong, the drives are not left enabled (no-op if done)
            raise
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)

    def _recheck_load(self, master: Any) -> None:
        """The bus load again with the maps the drives run on (drivers with fixed maps may send longer
        PDOs than the default ones the first check assumed); refused on a real bus like the first."""
        from bridge.busload import check_bus_load
        from drivers.pdo import default_layout

        layouts = getattr(getattr(master, "cycle", None), "layouts", None)
        decel = self.cfg.quick_stop_per_cycle
        if not layouts or all(lay.maps == default_layout(n, decel).maps for n, lay in layouts.items()):
            return
        self.load = check_bus_load(self.cfg, real_bus=self.real_bus, sync_period_s=self.T, layouts=layouts,
                                   rpdo2_every=master.settings.decel_every)
        self.log(f"bus load with the drives' own PDO maps: {self.load.describe()}")
        if self.runner is not None:
            self.runner.bus_load = self.load.fraction   # what telemetry shows, as the summary

    def _run(self, trajectory: Any, stop_after_s: float | None) -> SessionResult:
        """The sequence: pre-flight (nothing sent yet), the cycle built, the drives brought up, the ramp
        from the encoders' pose to the start, the run, the shut-down and the summary."""
        pre = self._preflight(trajectory)
        settings = self._build(pre)
        unsub = self.master.events.subscribe(self._to_telemetry)   # type: ignore[union-attr]  # the master exists once configured  # built just now
        self._bring_up(settings, unsub)
        ramp, chain, offset, q_now = self._ramp_to_start(trajectory, pre)
        # 5. run
        runner = self.runner
        runner.set_split_blend(offset, ramp.duration)
        self._note("INFO", f"trajectory start: ramp {ramp.duration:.2f} s, then {trajectory.duration:.2f} s")
        self._while_holding(lambda: runner.prepare(chain))  # first target block: SYNC keeps going
        self._check_still_enabled()
        unsub()  # during the run the cycle logs the bus events with their cycle
        try:
            stats = runner.run(chain, q_now, stop_at_s=None if stop_after_s is None else ramp.duration + stop_after_s)
        finally:
            unsub = self.master.events.subscribe(self._to_telemetry)   # type: ignore[union-attr]  # the master exists once configured
        # 6. stop, disable, report
        self._shutdown(stats)
        unsub()
        summary = self._summary(stats, chain, pre)
        return SessionResult(self._exit_code(), self.sup.reason, stats, summary, pre, ramp.duration, cfg=self.cfg)

    def _exit_code(self) -> int:
        """0 for a run that ended as planned, 130/143 for SIGINT/SIGTERM, EXIT_FAULT for any other stop."""
        reason = self.sup.reason
        if reason is None:
            return 0
        if reason.cause == FaultCause.INTERRUPTED:
            return 130 if "SIGINT" in reason.detail else 143
        return EXIT_FAULT

    def _preflight(self, trajectory: Any) -> Any:
        """1. Bus load, the identified period, the holding brake, the feed-forward and the pre-flight of
        the trajectory with its model windows: all refused before any frame is sent. Returns the report."""
        from bridge.busload import check_bus_load
        from bridge.preflight import preflight

        cfg, T = self.cfg, self.T
        self.load = check_bus_load(cfg, real_bus=self.real_bus, sync_period_s=T)
        self.log(f"bus load: {self.load.describe()}")
        check_identified_period(cfg, T)
        check_holding_brake(cfg, self.real_bus)
        pc = cfg.per_carriage
        if self.feed_forward:
            self.ff = FeedForward(list(pc.drives), T, pc.travel_lo_mm, pc.travel_hi_mm, pc.max_speed_mm_s,
                                  pc.max_accel_mm_s2)
        pre = preflight(cfg, trajectory, T, geom=self.geom, sent=self._sent, sent_lead_s=self._mean_lead())
        pre.raise_if_failed()
        self._check_windows(list(pc.drives), pre, trajectory)
        self.log(f"pre-flight passed: peak carriage speed {pre.peak_carriage_speed_mm_s:.0f} mm/s "
                 f"({100 * pre.peak_carriage_speed_fraction:.0f} % of the limit), min tension margin "
                 f"{pre.min_gate_margin_n:.0f} N, min rope clearance {pre.min_clearance_mm:.0f} mm")
        self._warm_up()
        self._check_signal("pre-flight")
        return pre

    @property
    def _sent(self) -> Any:
        """What the pre-flight checks as sent: the feed-forward's targets, or the path itself."""
        return self.ff.apply if self.ff is not None else None

    def _build(self, pre: Any) -> Any:
        """2a. Everything the cycle needs, before any drive is cyclic (then nothing may stall the bus
        thread for more than a SYNC period or two): the master, the lag model, the tension check, the
        CycleRunner with its compiled kernels loaded. Returns the master's settings."""
        from drivers.master import Master

        cfg, T, pc = self.cfg, self.T, self.cfg.per_carriage
        settings = master_settings(cfg, T, self.home_offsets, pre.quick_stop)
        self.quick_stop = pre.quick_stop
        self.master = m = Master(self.bus, settings, clock=self.clock)
        lag = LagModel.for_drives(list(pc.drives), T, pc.max_speed_mm_s, pc.max_accel_mm_s2)
        tension = TensionCheck(self.geom, gated_load_set(load_sets(self.geom, cfg.loads)),
                               TensionLimits.from_dict(cfg.tension))
        self.runner = CycleRunner(
            m, geom=self.geom, allocator=self.alloc, supervisor=self.sup,
            safety=SafetyMonitor(cfg.nodes, safety_limits(cfg), T, ropes=[int(r) for r in pc.ropes]), lag=lag,
            tension=tension, period_s=T, clock=self.clock, telemetry=self.telemetry, bus_load=self.load.fraction,
            hooks=list(self.hooks), progress=self.progress, stop_request=self._stop_request,
            sink_failure=self._record_watch(), feed_forward=self.ff, windows=self.windows)
        self.runner.rt_priority = self.rt_priority
        self.runner.warm_up()   # compiled kernels loaded now, before any drive is cyclic
        gc.collect()
        self._origin = self.clock.now()    # the run's t = 0: just before the first frame
        self.runner.time_origin = self._origin
        return settings

    def _bring_up(self, settings: Any, unsub: Callable[[], None]) -> None:
        """2b-3. Boot, identity, configure, operational, CSP, enable, home, a few hold cycles. A driver
        error trips `start_up`, shuts down and becomes one UserError (exit 1)."""
        from drivers.errors import DriverError

        m = self.master
        assert m is not None
        su = StartUp(m)
        try:
            su.boot()
            self._check_signal("boot")
            self.sup.go(State.PREOP, "drives booted")
            rep = su.configure()
            self._check_serials(rep.identities)
            self.log(f"configured {len(rep.identities)} drives ({rep.writes} SDO writes, "
                     f"{rep.duration_s * 1e3:.0f} ms)")
            self._note("INFO", f"configured {len(rep.identities)} drives, identities checked")
            for line in unknown_reaction_lines(m):
                self.log(line)
            self._recheck_load(m)
            self._check_signal("configure")
            su.operational()
            self.sup.go(State.READY, "operational, CSP")
            su.enable()
            self.sup.go(State.ENABLED, "all drives enabled")
            self._note("INFO", "all drives operation enabled (CSP)")
            self._check_signal("enable")
            if not self.assume_homed:
                hr = su.home()
                self.log(f"homed {len(hr.ok)} drives (method {settings.homing_method}) in {hr.duration_s:.2f} s")
                self._note("INFO", f"homed {len(hr.ok)} drives (method {settings.homing_method}) in "
                                   f"{hr.duration_s:.2f} s")
            self._check_signal("homing")
            m.run_hold(3)
        except (DriverError, UserError) as exc:
            self.sup.trip(Fault(FaultCause.START_UP, str(exc)))
            self._note("FAULT", f"start-up failed: {exc}")
            self._shutdown(None)
            unsub()
            if isinstance(exc, UserError):   # a refusal of its own (the bus load with the drives' maps)
                raise
            raise UserError(f"start-up failed: {exc}", 1) from None
        finally:
            su.close()

    def _ramp_to_start(self, trajectory: Any, pre: Any) -> tuple[Any, Any, np.ndarray, np.ndarray]:
        """4. The pose from the encoders (cold FK), the ramp from it to the trajectory's start (long enough
        for the carriages' split to blend out), its pre-flight and the windows over it; a refusal trips,
        shuts down and raises. Returns (ramp, ramp + trajectory, the split offset, the pose)."""
        from bridge.preflight import preflight

        cfg, T, m = self.cfg, self.T, self.master
        assert m is not None
        res = m.last_result
        s_now = self.alloc.counts_to_mm(res.positions.astype(np.int64))
        l_now = self.alloc.lengths_from_carriages(s_now)
        fk = self._while_holding(lambda: forward_kinematics_cold(
            self.geom, l_now, workspace=cfg.workspace, residual_tol_mm=max(0.5, cfg.fk["residual_converged_mm"])))
        if not fk.converged:
            self.sup.trip(Fault(FaultCause.POSE_UNKNOWN, f"cold FK of the encoder lengths did not converge "
                                                f"(residual {fk.residual_mm:.3f} mm): ropes or homing wrong"))
            self._shutdown(None)
            raise UserError(f"start-up refused: the pose cannot be computed from the encoders "
                            f"(FK residual {fk.residual_mm:.3f} mm)", 1)
        q_now = fk.pose
        q_start = trajectory.sample(0.0)[0]
        offset = s_now - self.alloc.allocate(inverse_kinematics(self.geom, q_now))
        # the end dwell covers the feed-forward's lead: the ramp's last targets aim inside it
        dwell = (RAMP_DWELL_S[0], RAMP_DWELL_S[1] + (float(np.max(self.ff.leads_s)) if self.ff is not None else 0.0))
        ramp = PosePath(np.stack([q_now, q_start]), dwell_s=list(dwell), max_speed_mm_s=RAMP_SPEED_MM_S,
                        max_rate_rad_s=RAMP_RATE_RAD_S)
        vmin = float(np.min(cfg.per_carriage.max_speed_mm_s))
        split_s = 1.875 * float(np.max(np.abs(offset))) / (0.4 * vmin)
        if split_s > ramp.duration - sum(dwell):
            ramp = PosePath(np.stack([q_now, q_start]), dwell_s=list(dwell), max_speed_mm_s=RAMP_SPEED_MM_S,
                            max_rate_rad_s=RAMP_RATE_RAD_S, min_leg_s=split_s)
        pre_ramp = self._while_holding(lambda: preflight(cfg, ramp, T, geom=self.geom, sent=self._sent,
                                                                 sent_lead_s=self._mean_lead()))
        if not pre_ramp.ok:
            self.sup.trip(Fault(FaultCause.PREFLIGHT, f"start-up ramp refused: {pre_ramp.failure}"))
            self._shutdown(None)
            pre_ramp.raise_if_failed()
        try:   # the caps hold over the ramp too (its margin and ropes), before it moves
            self._check_windows(list(cfg.per_carriage.drives), pre, trajectory, pre_ramp, ramp)
        except WindowError as exc:
            self.sup.trip(Fault(FaultCause.WINDOWS, str(exc), node=exc.node))
            self._shutdown(None)
            raise
        runner = self.runner
        runner.windows = self.windows
        runner.ramp_in_until_s = ramp.duration - dwell[1]   # the ramp's motion is over: the verdict
        runner.ramp_in_speed_mm_s = self.peak_speeds
        self.log(f"pose from encoders {np.array2string(q_now, precision=3)}; ramp to the start {ramp.duration:.2f} s")
        return ramp, ChainedPath(ramp, trajectory), offset, q_now

    def _check_windows(self, models: list[Any], pre: Any, trajectory: Any, pre_ramp: Any = None,
                       ramp: Any = None) -> None:
        """The model checks' windows of this run (bridge/windows.py): derived from the identification (or
        the prior) at the peak speeds of the targets sent, held against the caps of the path (and of the
        start-up ramp, once it is known); with feed-forward the spread of the leads too. WindowError (one
        line) when one exceeds its cap: refused before motion."""
        cfg, T = self.cfg, self.T
        speeds = np.array([pre.carriage_speed_by_node[n] for n in cfg.nodes])
        caps = path_caps(self.geom, trajectory, T, pre.min_gate_margin_n)
        if pre_ramp is not None:
            speeds = np.maximum(speeds, [pre_ramp.carriage_speed_by_node[n] for n in cfg.nodes])
            caps = tighter(caps, path_caps(self.geom, ramp, T, pre_ramp.min_gate_margin_n))
        self.windows = derive_windows(cfg, models, identification_of(cfg), caps=caps, speed_mm_s=speeds)
        self.peak_speeds = speeds
        if self.ff is not None:
            for p in (pre, pre_ramp):
                if p is not None and p.held is not None:
                    check_held_targets(p.held, caps, self.ff.leads_s)
                    self.held_mm = max(self.held_mm, p.held.inconsistency_mm)
        if pre_ramp is None:
            self.log(f"model check window {self.windows.describe_following(speeds)}; FK residual alarm "
                     f"{self.windows.describe_residual()}")

    def _mean_lead(self) -> float:
        """The feed-forward leads' mean (s; 0 without feed-forward): the held targets' reference."""
        return float(np.mean(self.ff.leads_s)) if self.ff is not None else 0.0

    def _check_serials(self, identities: dict[int, tuple[int, int, int, int]]) -> None:
        """Refuse drives other than the identified ones (0x1018:4 serial numbers read at boot)."""
        try:
            check_identified_drives(self.cfg, {n: ident[3] for n, ident in identities.items()})
        except WindowError as exc:
            self.sup.trip(Fault(FaultCause.MODEL_MISMATCH, str(exc), node=exc.node))
            self._shutdown(None)
            raise

    def _record_watch(self) -> Callable[[], str | None] | None:
        """What the cycle polls for a failed record sink (`log_write_failed`): the CAN log of a LoggedBus
        and the telemetry, if there are any."""
        from bridge.buslog import LoggedBus
        from bridge.safety import RecordWatch

        can_log = self.bus.log if isinstance(self.bus, LoggedBus) else None
        if can_log is None and self.telemetry is None:
            return None
        return RecordWatch(can_log, self.telemetry).failure

    def _to_telemetry(self, ev: Any) -> None:
        """A bus event outside the run (boot-ups, NMT, 402 transitions, homing): to the telemetry
        `events`, stamped on the run's time base (seconds since the first frame of the session)."""
        if self.telemetry is None:
            return
        from bridge.telemetry import Event as TEvent

        e = TEvent.from_bus_event(ev, None)
        e.time_s = float(ev.time_s) - self._origin
        self.telemetry.log_event(e)

    def _note(self, kind: str, text: str) -> None:
        """A session milestone as a telemetry event (run time base)."""
        if self.telemetry is None:
            return
        from bridge.telemetry import Event as TEvent

        self.telemetry.log_event(TEvent(time_s=self.clock.now() - self._origin, cycle=None, node=None,
                                        kind=kind, text=text))

    def _check_still_enabled(self) -> None:
        """Before the run: every drive still in operation enabled. A drive that left it in the hold cycles
        of the start-up (its SYNC or heartbeat watch ran out while the master computed, an EMCY) would
        never move and never be asked why: refused here, naming it, its state and what it reported."""
        m = self.master
        res = self._hold_once()      # the drives as they are now, not as the last hold cycle found them
        bad = [(n, st, int(sw)) for n, st, sw in zip(m.nodes, res.states, res.statuswords.tolist())
               if st is not DriveState.OPERATION_ENABLED]
        if not bad:
            return
        n, st, sw = bad[0]
        said = self._hold_reports.get(n)
        gap = self._hold_gap_s
        stalled = (f"; the longest SYNC gap of the start-up's hold cycles was {gap * 1e3:.0f} ms "
                   f"({gap / self.T:.1f} periods): the master stalled" if gap > SYNC_STALL_PERIODS * self.T else "")
        text = (f"node{'s' if len(bad) > 1 else ''} {node_span([b[0] for b in bad])} left operation enabled "
                f"before the run: node {n} is {st.value} (statusword 0x{sw:04X})"
                + (f"; it reported {said}" if said else "") + stalled)
        self.sup.trip(Fault(FaultCause.DRIVE_STATE, text, node=n))
        self._note("FAULT", text)
        self._shutdown(None)
        raise UserError(f"start-up refused: {text}", 1)

    def _hold_once(self) -> Any:
        """One hold cycle; what a drive reports in it and its SYNC gap are kept for _check_still_enabled."""
        res = self.master.hold_cycle()
        self._hold_gap_s = max(self._hold_gap_s, res.sync_gap_s)
        for ev in res.events:
            if ev.node is not None and ev.kind in _HOLD_FAULTS and ev.node not in self._hold_reports:
                self._hold_reports[ev.node] = ev.detail
        return res

    def _while_holding(self, fn: Callable[[], Any]) -> Any:
        """Run fn on a helper thread while this thread keeps SYNC and heartbeats going (hold cycles):
        the drives' SYNC-loss and heartbeat watchdogs must not fire during start-up work. On a stepped
        clock (lockstep) no time passes unless a cycle steps it, so after LOCKSTEP_HOLD_CYCLES (what a
        drive reports in the hold is still seen) this thread waits: more cycles would only take the
        interpreter from the helper, and how many ran would depend on the host's speed."""
        import threading

        box: dict[str, Any] = {}

        def work() -> None:
            try:
                box["value"] = fn()
            except BaseException as exc:  # noqa: BLE001 - re-raised on the caller's thread
                box["error"] = exc

        th = threading.Thread(target=work, name="session-work", daemon=True)
        th.start()
        stepped, held = getattr(self.clock, "stepped", False), 0
        while th.is_alive():
            self._hold_once()
            held += 1
            th.join(None if stepped and held >= LOCKSTEP_HOLD_CYCLES else 0.0)
        if "error" in box:
            raise box["error"]
        return box["value"]

    def _warm_up(self) -> None:
        """Compile and touch the kernels of the cycle (FK, tension LP) and of the start-up's held work (the
        cold FK of the homed pose) before any drive is started. A kernel's first call compiles it (seconds
        on a fresh install, whose numba cache is empty) holding the interpreter lock, so a first call on
        the held start-up's helper thread would stall its SYNC past the drives' watchdogs."""
        from kinematics.forward import forward_kinematics, forward_kinematics_cold

        q = np.array([0.0, 0.0, 1500.0, 0.0, 0.0, 0.0])
        l = inverse_kinematics(self.geom, q)
        forward_kinematics(self.geom, l, q + 1.0)
        forward_kinematics_cold(self.geom, l, workspace=self.cfg.workspace)
        sets = load_sets(self.geom, self.cfg.loads)
        tc = TensionCheck(self.geom, gated_load_set(sets), TensionLimits.from_dict(self.cfg.tension))
        tc.margin(q)
        tc.check(q)
        self.alloc.allocate(l)

    def _shutdown(self, stats: RunStats | None) -> None:
        """Hold the last targets, disable, pre-op, release the drives' heartbeat watch on the master,
        NMT-stop a faulty node that still answers."""
        if self._down:
            return
        self._down = True
        m = self.master
        if m is None or not m.cyclic:
            if m is not None:   # start-up ended before the drives went cyclic: 0x1016 may be set already
                self._release_heartbeat_watch(stats)
            if self.sup.faults and self.sup.state not in (State.FAULT,):
                self._to_fault()
            return
        if self.runner is not None and self.runner.last_counts is not None:
            m.hold[:] = [int(x) for x in self.runner.last_counts]
        faulty = [] if stats is None else stats.pinned_nodes
        leave(m, self.log)
        self._release_heartbeat_watch(stats)
        for node in faulty:
            if node not in m.heartbeat.lost and m.heartbeat.last_seen.get(node) is not None:
                m.nmt(0x02, node)  # NMT stop: the faulty node goes silent and stays stopped
                self.log(f"node {node}: NMT stopped (faulty)")
        if self.sup.faults:
            self._to_fault()
        elif self.sup.state in (State.ENABLED,):
            self.sup.go(State.READY, "disabled")

    def _release_heartbeat_watch(self, stats: RunStats | None) -> None:
        """A deliberate stop is not a dead master: clear the master's 0x1016 entry on every drive that
        still answers, then stop the master heartbeat (`Master.release_heartbeat_watch`). Not when the
        bus cannot be trusted (CAN send failure, bus error): there the drives' own watch is the stop.
        Where one bus of several was lost (silenced), the drives of the others are released."""
        from bridge.cycle import BUS_DEAD_CAUSES

        m = self.master
        dead = sorted({f.cause for f in self.sup.faults if f.cause in BUS_DEAD_CAUSES})
        lost = _silenced_buses(m)
        if (dead or (stats is not None and stats.quick_stop_fallback)) and not lost:
            self.log(f"heartbeat watch left set: the bus cannot be trusted ({', '.join(dead) or 'quick stop'}); "
                     f"the drives will report the master's heartbeat lost")
            return
        hb = m.heartbeat
        nodes = [n for n in m.nodes if n not in hb.lost and hb.last_seen.get(n) is not None and not _on(m, n, lost)]
        if lost:
            self.log(f"heartbeat watch left set on {', '.join(lost)} (lost: nothing is sent on it); released on "
                     f"the other buses' drives")
        try:
            failed = m.release_heartbeat_watch(nodes)
        except Exception as exc:  # noqa: BLE001 - best effort at shut-down: the drives' watch stays
            failed = {n: str(exc) for n in nodes}
        failed.update({n: "its bus was lost" if _on(m, n, lost) else "no heartbeat"
                       for n in sorted(m.watching) if n not in nodes and n not in failed})
        self.released = failed
        if failed:
            self.log(f"heartbeat watch not released on node(s) {sorted(failed)} (they will report the master's "
                     f"heartbeat lost): {next(iter(failed.values()))}")

    def _to_fault(self) -> None:
        if self.sup.state is State.STOPPING:
            self.sup.go(State.FAULT, "at rest")
        elif self.sup.state is not State.FAULT:
            self.sup.go(State.FAULT, str(self.sup.reason))

    def _summary(self, stats: RunStats, traj: Any, pre: Any) -> dict[str, Any]:
        """The end-of-run figures. Those of the record come from its running statistics, updated every
        cycle (`CycleRecord.figures`, bridge/runstats.py): the whole run even where the record's ring
        kept only its last cycles. Pose tracking error: |pose − target| of every cycle; FK residuals only
        of cycles with every TPDO1 fresh (in the others a model estimate stood in for the missing
        positions, and the residual of that mix means nothing). The record's ring shrinks to the rows it
        holds (after the shut-down: the copy is no time the drives wait for)."""
        stats.record.trim()
        f = stats.record.figures()
        vmax, wmax = pose_speed_peaks(traj, self.T)
        tau = float(np.max(self.cfg.per_carriage.lag_s))
        # lag behind the target at constant speed: τ + (d + 1)·T at most (drivers/drive_model.py ramp_lag_s)
        lag = max(c.lag_s + (c.delay_periods + 1) * self.T for c in self.cfg.carriage_list)
        return {
            "cycles": stats.cycles, "missed_cycles": stats.missed_cycles,
            "missing_tpdo_cycles": stats.missing_tpdo_cycles, "overruns": stats.overruns,
            "late_starts": stats.late_starts,
            "drives_ahead_cycles": stats.drives_ahead_cycles, "stale_tpdos": stats.stale_tpdos,
            **({"lost_bus_text": f"{stats.lost_bus}: nothing more sent on it, its drives stop on their own watches; "
                                 f"the drives of the other buses on their quick stop (0x605A)"}
               if stats.lost_bus else {}),
            **({"sync_skew_text": f"max {stats.sync_skew_max_s * 1e6:.0f} µs over {stats.buses} buses (each bus's "
                                  f"SYNC as the master handed it over; the later buses' windows and the residual "
                                  f"alarm widen by |v|·skew every cycle; {stats.sync_skew_over} cycles above "
                                  f"T/2, counted as missed)"} if stats.buses > 1 else {}),
            "track_max_mm": f["track_max_mm"], "track_rms_mm": f["track_rms_mm"],
            "track_max_mrad": f["track_max_mrad"], "track_rms_mrad": f["track_rms_mrad"],
            "bound_mm": lag * vmax, "bound_mrad": lag * wmax * 1e3,
            "v_pose_max_mm_s": vmax, "w_pose_max_rad_s": wmax, "tau_s": tau,
            "residual_max_mm": f["residual_max_mm"],
            "residual_comp_max_mm": f["residual_comp_max_mm"],
            "residual_comp_p99_mm": f["residual_comp_p99_mm"],
            "residual_excluded_cycles": f["residual_excluded_cycles"],
            "following_max_mm": f["following_max_mm"],
            "tension_min_n": f["tension_min_n"],
            "tension_max_n": f["tension_max_n"],
            "margin_min_n": f["margin_min_n"],
            "bus_load": float(self.load.fraction) if self.load is not None else math.nan,
            "peak_carriage_fraction": float(pre.peak_carriage_speed_fraction),
            "work_max_ms": f["work_max_ms"], "work_mean_ms": f["work_mean_ms"],
            "record_rows_dropped": stats.record.dropped,   # > 0: the record kept the last cycles only
            "rt_note": stats.rt_note,
            "safety_overrides": describe_overrides(self.cfg.overrides_safety_notes),
            "bus_errors": self.master.bus_error_text() if self.master is not None else "",
            **self._model_rows(),
        }

    def _model_rows(self) -> dict[str, Any]:
        """The summary's rows of the model checks' windows, their caps, the ramp-in's verdict and the
        feed-forward (bridge/windows.py, bridge/feedforward.py)."""
        w, v = self.windows, self.peak_speeds
        if w is None or v is None:
            return {}
        rows: dict[str, Any] = {"feed_forward": self.ff is not None,
                                "window_following": w.describe_following(v), "window_residual": w.describe_residual()}
        if self.ff is not None:
            lead_lo = 1e3 * float(np.min(self.ff.leads_s))
            rows["feed_forward_text"] = (f"exact inverse of each drive model, leads {lead_lo:.1f}"
                                         f"–{1e3 * float(np.max(self.ff.leads_s)):.1f} ms; held targets "
                                         f"{self.held_mm:.4f} mm of rope from one pose on a master loss "
                                         f"(cap {w.caps.rope_mm:.4f} mm)")
        qs = getattr(self, "quick_stop", None)
        if qs is not None:
            per_cycle = getattr(getattr(self.master, "cycle", None), "decel_nodes", ())
            rows["quick_stop_text"] = qs.describe(w.caps.rope_mm, per_cycle)
        off = None if self.runner is None else self.runner.ramp_in_offsets_s
        if off is not None and np.isfinite(off).any():
            j = int(np.nanargmax(np.abs(off)))
            allow = w.timing_allowance_s(v)
            rows["ramp_in"] = (f"largest {1e3 * abs(float(off[j])):.3f} ms {'later' if off[j] >= 0 else 'earlier'} "
                               f"(node {self.cfg.nodes[j]}), allowed {1e3 * float(allow[j]):.3f} ms")
        return rows


class _Interrupted(Exception):
    def __init__(self, signum: int, text: str) -> None:
        super().__init__(text)
        self.signum = signum
        self.text = text


class Progress:
    """Progress for a person: one line rewritten ≤ 4×/s on a terminal, else a line every `every_s`.

    Called from the cycle thread, it only queues the line: a `Display` thread writes it (bridge/display.py),
    so a stderr nobody reads or a stopped terminal never holds SYNC back. Give `display` to share one with
    the session's log lines (its owner closes it), else it writes to `stream` (default stderr)."""

    def __init__(self, stream: Any = None, every_s: float = 5.0, tty: bool | None = None,
                 display: Display | None = None) -> None:
        self._own = display is None
        self.display = display if display is not None else Display(stream or sys.stderr)
        self.stream = self.display.stream
        self.tty = self.display.isatty() if tty is None else tty
        self.every = 0.25 if self.tty else every_s
        self._last = -math.inf
        self._t0 = time.monotonic()

    def __call__(self, k: int, tau: float, duration: float, t: float) -> None:
        now = time.monotonic()
        if now - self._last < self.every:
            return
        self._last = now
        text = f"cycle {k:6d}  path {tau:6.2f}/{duration:.2f} s  ({100 * tau / max(duration, 1e-9):3.0f} %)"
        self.display.put("\r" + text if self.tty else text + "\n")

    def done(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """End the rewritten line; close the display if it is this one's (≤ `timeout_s` for a blocked stream)."""
        if self.tty and self._last > -math.inf:
            self.display.put("\n")
        if self._own:
            self.display.close(timeout_s)
