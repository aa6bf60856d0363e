"""The phases of one SYNC cycle (bridge/cycle.py: plan → exchange → estimate → check → react → record, then the
end conditions), each driven on its own over a constructed CycleState: a runner with the shipped config's
geometry, allocator, safety limits and lag model, and a stand-in master whose drives follow the lag model
exactly (positions = the model's, in counts). No bus, no simulator, a stepped clock."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import bridge.cycle as cycle_mod
from bridge.allocation import Allocator
from bridge.assembly import safety_limits
from bridge.config import load_config
from bridge.cycle import CycleRecord, CycleRunner, CycleState
from bridge.demo import run_on_rig
from bridge.pathclock import PathClock
from bridge.residual import LagModel
from bridge.safety import SafetyMonitor
from bridge.supervisor import Fault, State, Supervisor
from bridge.trajectories import demo_stride
from drivers import cia402
from drivers.cia402 import State as DriveState
from drivers.cycle import CycleResult
from drivers.errors import TargetError
from drivers.events import Event, EventKind, SteppedClock
from drivers.heartbeat import HeartbeatProducer
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.trajectory import smoothstep5

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

CFG = load_config(None)
T = 0.01
N = 16
OE = DriveState.OPERATION_ENABLED
SW_OE = 0x0237                      # operation enabled, no following-error bit
ALARM_MM = float(CFG.fk["residual_alarm_mm"])


class Line:
    """A short move from `q0` by `dq` (mm, rad) over `duration` s, quintic in time (starts and ends at rest)."""

    def __init__(self, q0: np.ndarray, dq: np.ndarray, duration: float) -> None:
        self.q0, self.dq, self.duration = q0, dq, float(duration)

    def sample(self, t: np.ndarray) -> np.ndarray:
        u, _ = smoothstep5(np.atleast_1d(np.asarray(t, dtype=float)) / self.duration)
        return self.q0 + u[:, None] * self.dq


class ModelDrives:
    """What the phases use of drivers.master.Master. Its drives follow the runner's own lag model exactly
    (a copy of it, stepped with the targets sent); `replies` (CycleResult) answer first when given,
    `refuse` exchanges raise TargetError as the master does for a target it cannot encode."""

    def __init__(self, lag: LagModel, cpm: np.ndarray, clock: SteppedClock) -> None:
        self.plant = lag
        self.cpm = cpm
        self.clock = clock
        self.cycle = SimpleNamespace(cycle=0, reclassify_stale=lambda *a: self.stale.append(a))
        self.sent: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.replies: list[CycleResult] = []
        self.stale: list[tuple] = []
        self.refuse = 0
        self.last_sync: float | None = None

    def exchange(self, cw: np.ndarray, counts: np.ndarray, now: float) -> CycleResult:
        if self.refuse:
            self.refuse -= 1
            raise TargetError("node 3: target 9e12 counts is not an int32 (test)")
        self.sent.append((np.array(cw), np.array(counts), now))
        self.cycle.cycle += 1
        gap = 0.0 if self.last_sync is None else now - self.last_sync
        self.last_sync = now
        if self.replies:
            return self.replies.pop(0)
        pos = np.rint(self.plant.step(np.asarray(counts) / self.cpm) * self.cpm).astype(np.int32)
        return reply(pos, sync_s=now, gap=gap, cycle=self.cycle.cycle)


def reply(positions: np.ndarray, *, sync_s: float, gap: float = T, missing: tuple[int, ...] = (),
          states: list[DriveState] | None = None, cycle: int = 1) -> CycleResult:
    """A CycleResult as the master builds one (16 drives)."""
    mask = np.zeros(N, dtype=bool)
    mask[list(missing)] = True
    return CycleResult(cycle=cycle, time_s=sync_s, statuswords=np.full(N, SW_OE, dtype=np.uint16),
                       positions=np.asarray(positions, dtype=np.int32), following_errors=np.zeros(N, dtype=np.int32),
                       torques=np.zeros(N, dtype=np.int16), missing_mask=mask, states=list(states or [OE] * N),
                       sync_s=sync_s, sync_gap_s=gap)


class NoSleepClock(SteppedClock):
    """A stepped clock that fails a test which waits on it."""

    def sleep(self, dt: float) -> None:
        raise AssertionError(f"waited {dt} s")


def _lag() -> LagModel:
    cl = CFG.carriage_list
    return LagModel.for_drives([c.drive for c in cl], T, np.array([c.max_speed_mm_s for c in cl]),
                               np.array([c.max_accel_mm_s2 for c in cl]))


def make(*, clock: SteppedClock | None = None, telemetry: object = None, progress: object = None,
         sink_failure: object = None, dq: np.ndarray | None = None,
         duration: float = 1.0) -> tuple[CycleRunner, CycleState, ModelDrives, Line]:
    """A runner at the start of a Line from the home pose and its CycleState before cycle 0 (what `run`
    does before `_loop`: the lag model reset at the measured start, the first block of targets, MOVING)."""
    geom = Geometry.from_dict(CFG.geometry)
    alloc = Allocator.from_config(CFG)
    clock = clock or SteppedClock(100.0)
    q0 = np.array(CFG.carriages["home_pose"], dtype=float)
    traj = Line(q0, np.array([20.0, 0, 0, 0, 0, 0]) if dq is None else dq, duration)
    counts0 = np.rint(alloc.allocate(inverse_kinematics(geom, q0)) * alloc.counts_per_mm).astype(np.int64)
    s0 = alloc.counts_to_mm(counts0)
    lag, plant = _lag(), _lag()
    lag.reset(s0)
    plant.reset(s0)
    master = ModelDrives(plant, alloc.counts_per_mm, clock)
    cl = CFG.carriage_list
    runner = CycleRunner(master, geom=geom, allocator=alloc, supervisor=Supervisor(),
                         safety=SafetyMonitor(CFG.nodes, safety_limits(CFG), T, ropes=[c.rope for c in cl]),
                         lag=lag, tension=None, period_s=T, clock=clock, telemetry=telemetry,
                         progress=progress, sink_failure=sink_failure)
    runner.warm_up()
    runner.last_counts = counts0
    runner.last_s = s0.copy()
    runner._q_star = q0.copy()
    table = runner.prepare(traj)
    for s in (State.PREOP, State.READY, State.ENABLED, State.MOVING):
        runner.sup.go(s)
    st = runner._new_state(traj, CycleRecord(), PathClock(period_s=T), s0, q0.copy(), None, table)
    return runner, st, master, traj


def cycle(runner: CycleRunner, st: CycleState) -> bool:
    """One whole cycle, the phases in `_loop`'s order; True when the run would end."""
    runner._plan(st)
    runner._exchange(st)
    runner._estimate(st)
    runner._check(st)
    runner._react(st)
    runner._record(st)
    st.k += 1
    return runner._finished(st)


def nominal_counts(runner: CycleRunner, traj: Line, tau: float) -> np.ndarray:
    """The path's targets at path time tau, counts (no feed-forward, no pins)."""
    s = runner.alloc.allocate(inverse_kinematics(runner.geom, traj.sample(tau)[0]))
    return np.rint(s * runner.alloc.counts_per_mm).astype(np.int64)


def settled_state(runner: CycleRunner, st: CycleState, cycles: int = 12) -> None:
    """A few clean cycles on the path, so every per-cycle field of the state is a real one."""
    for _ in range(cycles):
        assert not cycle(runner, st)
    assert not runner.sup.faults, runner.sup.faults


# --------------------------------------------------------------------------- the state and the loop

def test_clean_cycles_on_model_drives_send_the_path_and_trip_nothing() -> None:
    runner, st, master, traj = make()
    settled_state(runner, st, 30)
    assert st.path_i == 30 and st.tau == pytest.approx(30 * T)
    np.testing.assert_array_equal(master.sent[-1][1], nominal_counts(runner, traj, st.tau))
    assert st.residual_comp_mm < 0.1 * ALARM_MM and st.all_in and st.all_fresh
    assert len(st.rec.time_s) == 30 and all(st.rec.sent) and st.missed == 0


def test_one_cycle_state_per_run_handed_through_the_phases_in_order(monkeypatch: pytest.MonkeyPatch) -> None:
    made: list[int] = []

    class Counting(CycleState):
        __slots__ = ()

        def __init__(self, *a: object, **k: object) -> None:
            made.append(1)
            super().__init__(*a, **k)

    monkeypatch.setattr(cycle_mod, "CycleState", Counting)
    seen: list[tuple[str, int]] = []
    for name in ("_plan", "_exchange", "_estimate", "_check", "_react", "_record"):
        orig = getattr(CycleRunner, name)

        def wrapped(self: CycleRunner, st: CycleState, _orig=orig, _name=name) -> None:
            seen.append((_name, id(st)))
            _orig(self, st)
        monkeypatch.setattr(CycleRunner, name, wrapped)
    result, _, lines = run_on_rig(CFG, demo_stride(CFG, 3.0, T), handle_signals=False)
    assert result.reason is None, lines[-3:]
    cycles = result.stats.cycles
    assert made == [1] and cycles > 50
    assert len({i for _, i in seen}) == 1                      # the same object every phase, every cycle
    order = ["_plan", "_exchange", "_estimate", "_check", "_react", "_record"]
    assert [n for n, _ in seen] == order * cycles


# --------------------------------------------------------------------------- plan

def test_plan_gives_the_ramp_down_targets_after_a_trip() -> None:
    runner, st, master, traj = make(dq=np.array([60.0, 0, 0, 0, 0, 0]))
    settled_state(runner, st, 40)
    path_i, tau0 = st.path_i, st.tau
    st.faults = [Fault("interrupted", "test stop", cycle=st.k, time_s=st.t_rel)]
    runner._react(st)
    assert st.pc.stopping and st.ramp_start == st.k + 1
    taus, rates = [tau0], []
    while not st.pc.at_rest:
        runner._plan(st)
        assert st.new_targets
        # the ramp-down: the path's own targets at the slowed path time, no new grid row
        np.testing.assert_array_equal(st.counts, nominal_counts(runner, traj, st.tau))
        taus.append(st.tau)
        rates.append(st.pc.rate)
        st.k += 1
        assert st.k < 400
    steps = np.diff(taus)
    assert st.path_i == path_i
    assert np.all(steps > 0) and np.all(np.diff(steps) < 0) and steps[0] < T   # slowing down, never back
    assert rates[-1] == 0.0 and np.all(np.diff(rates) < 0)
    before = st.counts
    runner._plan(st)                                           # at rest: the same place again
    np.testing.assert_array_equal(st.counts, before)


def test_plan_holding_at_rest_sends_the_last_targets_again() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 5)
    st.hold_left = 3
    counts, tau = st.counts, st.tau
    runner._plan(st)
    assert st.new_targets is False and st.counts is counts and st.tau == tau


def test_plan_in_quick_stop_sends_the_quick_stop_controlword_and_no_targets() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 5)
    st.qs_mode = True
    counts = st.counts
    runner._plan(st)
    assert st.new_targets is False and st.counts is counts
    assert st.cw.tolist() == [cia402.CW_QUICK_STOP] * N


def test_plan_a_target_over_the_speed_limit_trips_and_sends_nothing_new() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 5)
    st.s_prev = st.s_prev - 50.0    # the last targets 50 mm away: the next one would be 5 m/s
    st.s_prev2 = st.s_prev.copy()
    counts = st.counts
    runner._plan(st)
    assert runner.sup.reason is not None and runner.sup.reason.cause in ("carriage_speed", "carriage_accel")
    assert st.trip_cycle == st.k and not st.new_targets and st.counts is counts


# --------------------------------------------------------------------------- exchange

def test_exchange_a_late_sync_is_counted_and_rebases_the_schedule() -> None:
    runner, st, master, _ = make()
    settled_state(runner, st, 5)
    runner._plan(st)
    t0 = st.t0
    late = 0.7 * T
    master.replies.append(reply(np.rint(st.counts).astype(np.int32), sync_s=st.deadline + late, missing=(4,)))
    runner._exchange(st)
    assert st.late == 1 and st.t0 == pytest.approx(t0 + late) and st.sync_late == pytest.approx(late)
    assert st.missing_cycles == 1 and not st.all_in and not st.fresh[4] and st.fresh.sum() == N - 1
    assert st.following is None


def test_exchange_waits_for_the_deadline_and_decodes_the_drive_states() -> None:
    runner, st, master, _ = make()
    settled_state(runner, st, 5)
    runner._plan(st)
    early = runner.clock.now()
    assert early < st.deadline
    states = [OE] * N
    states[6] = DriveState.FAULT
    master.replies.append(reply(np.rint(st.counts).astype(np.int32), sync_s=st.deadline, states=states))
    runner._exchange(st)
    assert runner.clock.now() == st.deadline and st.t_start == st.deadline   # slept to it, not beyond
    assert st.following is not None and st.following.tolist() == [j != 6 for j in range(N)]
    np.testing.assert_array_equal(st.s_sent, st.counts / runner.alloc.counts_per_mm)


def test_exchange_a_refused_target_trips_scaling_and_sends_the_last_counts() -> None:
    runner, st, master, _ = make()
    settled_state(runner, st, 5)
    last = runner.last_counts
    runner._plan(st)
    assert st.new_targets and not np.array_equal(st.counts, last)
    master.refuse = 1
    runner._exchange(st)
    assert runner.sup.reason is not None and runner.sup.reason.cause == "scaling"
    assert st.trip_cycle == st.k and st.pc.stopping
    np.testing.assert_array_equal(master.sent[-1][1], last)
    assert st.counts is last and runner.last_counts is last


# --------------------------------------------------------------------------- estimate

def test_estimate_a_missing_position_is_the_lag_models() -> None:
    runner, st, master, _ = make()
    settled_state(runner, st, 10)
    runner._plan(st)
    pos = np.rint(master.plant.step(st.counts / runner.alloc.counts_per_mm) * runner.alloc.counts_per_mm)
    pos[9] = 0                                # what the master leaves for a missing TPDO1: not a position
    master.replies.append(reply(pos.astype(np.int32), sync_s=st.deadline, missing=(9,)))
    runner._exchange(st)
    runner._estimate(st)
    assert not st.all_fresh and not st.drives_ahead
    assert st.s_meas[9] == st.s_pred[9]
    np.testing.assert_allclose(np.delete(st.s_meas, 9), np.delete(st.s_pred, 9), atol=1e-4)
    assert st.residual_comp_mm < 0.1 * ALARM_MM and np.isfinite(st.q_act).all()


# --------------------------------------------------------------------------- check

def _ready_for_check(runner: CycleRunner, st: CycleState) -> None:
    """This cycle's plan, exchange and estimate done (clean)."""
    runner._plan(st)
    runner._exchange(st)
    runner._estimate(st)


def test_check_trips_fk_residual_when_the_residual_exceeds_the_alarm() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 10)
    _ready_for_check(runner, st)
    st.residual_comp_mm = 0.9 * ALARM_MM
    runner._check(st)
    assert st.faults == []
    st.residual_comp_mm = 1.5 * ALARM_MM
    runner._check(st)
    assert [f.cause for f in st.faults] == ["fk_residual"]
    assert st.faults[0].node is None and st.faults[0].cycle == st.k   # no carriage deviates: no node named
    assert not runner.sup.faults                                       # found, not tripped: react trips


def test_check_names_the_slipping_node_and_its_following_error() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 10)
    _ready_for_check(runner, st)
    st.s_meas = st.s_meas.copy()
    st.s_meas[4] += 2.0                       # 2 mm from its model (its window: 1 mm)
    st.residual_comp_mm = 5 * ALARM_MM
    runner._check(st)
    assert [(f.cause, f.node) for f in st.faults] == [("fk_residual", 5), ("following_error", 5)]


def test_check_a_long_sync_gap_while_moving_is_a_sync_stall_and_ends_the_model_checks() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 10)
    _ready_for_check(runner, st)
    st.res.sync_gap_s = 6 * T
    st.moving = True
    st.residual_comp_mm = 5 * ALARM_MM
    runner._check(st)
    assert [f.cause for f in st.faults] == ["sync_stall"] and not st.model_ok
    assert "6.0 periods" in st.faults[0].detail
    st.k += 1                                 # the next cycle: an ordinary gap, the residual still high
    _ready_for_check(runner, st)
    st.residual_comp_mm = 5 * ALARM_MM
    runner._check(st)
    assert st.faults == []                    # the model checks stay off: the reason names the stall


def _emcy(node: int, code: int) -> Event:
    return Event(0.0, node, EventKind.EMCY, f"EMCY 0x{code:04X} (test)", {"code": code})


def test_check_a_drive_watchdog_after_a_long_gap_at_rest_names_the_stall() -> None:
    """At rest a long gap is harmless by itself; when a drive's own communication watch then runs out
    (EMCY 0x8130) within a few cycles, the stop names the master's stall, not the drive's report."""
    runner, st, _, _ = make()
    settled_state(runner, st, 10)
    _ready_for_check(runner, st)
    st.res.sync_gap_s = 13 * T
    st.moving = False
    runner._check(st)
    assert st.faults == [] and st.model_ok                  # at rest: a gap alone stops nothing
    st.k += 2
    _ready_for_check(runner, st)
    st.res.events = [_emcy(7, 0x8130)]
    runner._check(st)
    assert [f.cause for f in st.faults] == ["sync_stall", "emcy"] and not st.model_ok
    assert "13.0 periods" in st.faults[0].detail and "node 7's own watch ran out: EMCY 0x8130" in st.faults[0].detail


def test_check_a_drive_watchdog_long_after_a_gap_or_another_emcy_is_the_drives_own() -> None:
    # too late, an overcurrent, and the bus's own EMCYs (CAN overrun, error passive): the drives' reports
    for later, code in ((cycle_mod.STALL_CONSEQUENCE_CYCLES + 1, 0x8130), (1, 0x2310), (1, 0x8110), (1, 0x8120)):
        runner, st, _, _ = make()
        settled_state(runner, st, 10)
        _ready_for_check(runner, st)
        st.res.sync_gap_s = 13 * T
        runner._check(st)
        for _ in range(later):                 # clean cycles, one SYNC period apart
            st.k += 1
            _ready_for_check(runner, st)
            if _ < later - 1:
                runner._check(st)
        st.res.events = [_emcy(3, code)]
        runner._check(st)
        assert [f.cause for f in st.faults] == ["emcy"], (later, code)


def test_check_a_gap_at_rest_that_silenced_our_heartbeat_near_the_drives_watch_is_a_stall() -> None:
    """Our heartbeat silent for more than HEARTBEAT_SILENCE_FRACTION of the drives' 0x1016 time: they
    drop out whatever the platform does, so the stall is named at once."""
    for silent_s, stalled in ((0.240, True), (0.150, False)):
        runner, st, master, _ = make()
        master.producer = HeartbeatProducer(127, 0.1, lambda cob, data: None)
        master.settings = SimpleNamespace(master_consumer_ms=250)
        settled_state(runner, st, 10)
        master.producer.service(runner.clock.now())
        runner.clock.advance(silent_s)
        _ready_for_check(runner, st)
        st.res.sync_gap_s = silent_s
        runner._check(st)
        assert [f.cause for f in st.faults] == (["sync_stall"] if stalled else []), silent_s
        if stalled:
            detail = st.faults[0].detail
            assert f"silent for {silent_s * 1e3:.0f} ms" in detail and "allows 250 ms" in detail


def test_heartbeat_producer_reports_the_longest_silence_once() -> None:
    hb = HeartbeatProducer(127, 0.1, lambda cob, data: None)
    assert hb.take_silence(5.0) == 0.0                   # nothing sent yet: no silence to bear
    for t in (0.0, 0.1, 0.45, 0.55):
        hb.service(t)
    assert hb.take_silence(0.6) == pytest.approx(0.35)   # the 0.1 → 0.45 stall
    assert hb.take_silence(0.62) == pytest.approx(0.07)  # only the one still open
    hb.enabled = False
    assert hb.take_silence(9.0) == 0.0
    hb.enabled = True                                    # enabled again (configure): the pause is no silence
    hb.forget()
    hb.service(20.0)
    assert hb.take_silence(20.05) == pytest.approx(0.05)


def test_check_a_short_gap_the_model_explains_is_no_fault() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 10)
    _ready_for_check(runner, st)
    st.res.sync_gap_s = 2.5 * T
    st.moving = True
    runner._gap_dev = 0.0
    runner._check(st)
    assert st.faults == [] and st.model_ok


def test_check_polls_a_failed_record_sink_once_and_reports_it_once() -> None:
    polls: list[int] = []

    def sink() -> str | None:
        polls.append(1)
        return "disk full" if len(polls) >= 3 else None
    runner, st, _, _ = make(sink_failure=sink)
    for i in range(5):
        _ready_for_check(runner, st)
        runner._check(st)
        assert len(polls) == min(i + 1, 3)    # polled every cycle until it failed, then never again
        if i == 2:
            assert [f.cause for f in st.faults] == ["log_write_failed"] and "disk full" in st.faults[0].detail
        else:
            assert st.faults == []
        runner._record(st)
        st.k += 1
    assert st.sink_failed


def test_check_does_not_expect_a_pinned_drive_to_be_enabled() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 10)
    _ready_for_check(runner, st)
    st.states = list(st.states)
    st.states[2] = DriveState.SWITCH_ON_DISABLED
    runner._check(st)
    assert [(f.cause, f.node) for f in st.faults] == [("drive_state", 3)]
    runner.pinned[2] = float(st.s_meas[2])
    runner._check(st)
    assert st.faults == []


# --------------------------------------------------------------------------- react

def test_react_starts_the_synchronised_ramp_on_a_fault_and_pins_the_node() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 10)
    _ready_for_check(runner, st)
    runner._check(st)
    assert not st.pc.stopping and runner.sup.state is State.MOVING
    k = st.k
    st.faults = [Fault("emcy", "EMCY 0x5530 (test)", node=7, cycle=k, time_s=st.t_rel),
                 Fault("carriage_speed", "a target refused (test)", node=9, cycle=k, time_s=st.t_rel)]
    runner._react(st)
    assert runner.sup.state is State.STOPPING and runner.sup.reason.cause == "emcy"
    assert st.pc.stopping and st.trip_cycle == k and st.ramp_start == k + 1
    col7 = runner.col_of_node[7]
    assert runner.pinned == {col7: float(st.s_meas[col7])}   # the emcy node, not a refused target's
    assert st.qs_mode is False
    st.k += 1
    st.faults = [Fault("following_error", "later (test)", node=3, cycle=st.k)]
    runner._react(st)
    assert st.trip_cycle == k and st.ramp_start == k + 1      # the first trip and ramp stay


def test_react_a_dead_bus_hands_the_stop_to_the_drives_quick_stop() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 10)
    _ready_for_check(runner, st)
    st.faults = [Fault("can_send_failed", "transmit buffer full (test)", cycle=st.k)]
    runner._react(st)
    assert st.qs_mode and st.ramp_start == st.k + 1 and st.trip_cycle == st.k
    st.k += 1
    runner._plan(st)
    assert st.cw.tolist() == [cia402.CW_QUICK_STOP] * N and not st.new_targets


# --------------------------------------------------------------------------- record

def test_record_never_blocks_and_writes_one_row() -> None:
    samples: list = []
    events: list = []
    shown: list = []
    tel = SimpleNamespace(log_cycle=samples.append, log_event=events.append)
    clock = NoSleepClock(100.0)
    runner, st, master, traj = make(clock=clock, telemetry=tel, progress=lambda *a: shown.append(a))
    # cycle 0 is due at once (no wait): the whole cycle runs on a clock that fails any wait
    runner._plan(st)
    runner._exchange(st)
    runner._estimate(st)
    runner._check(st)
    runner._react(st)
    t = clock.now()
    runner._record(st)
    assert clock.now() == t                    # no time passed in the record phase on the stepped clock
    assert len(samples) == 1 and samples[0].cycle == master.cycle.cycle and samples[0].time_s == st.t_rel
    np.testing.assert_array_equal(samples[0].targets_mm, st.s_sent)
    assert shown == [(0, st.pc.tau_s, traj.duration, st.t_rel)]
    rec = st.rec.arrays()
    assert {k: len(v) for k, v in rec.items()} == {k: 1 for k in rec}
    assert rec["sent"][0] and rec["all_in"][0] and not rec["missed"][0] and rec["work_s"][0] == 0.0
    assert st.missed == 0 and st.overruns == 0


def test_record_counts_an_overrun_as_a_missed_cycle() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 3)
    _ready_for_check(runner, st)
    runner._check(st)
    runner._react(st)
    runner.clock.advance(1.2 * T)              # the work after the SYNC took longer than a period
    runner._record(st)
    assert st.overruns == 1 and st.missed == 1
    assert st.rec.missed[-1] is True and st.rec.work_s[-1] == pytest.approx(1.2 * T)


# --------------------------------------------------------------------------- the end conditions

def test_finished_holds_for_the_settle_cycles_at_the_end_of_the_path() -> None:
    runner, st, _, traj = make(duration=0.2)
    ends = 0
    while not cycle(runner, st):
        ends += 1
        assert ends < 200
    assert not runner.sup.faults
    assert st.rest_cycle is not None and st.k - st.rest_cycle == runner.settle_cycles
    assert st.tau == traj.duration
    assert all(st.rec.sent[:st.rest_cycle]) and not any(st.rec.sent[st.rest_cycle:])   # holding: nothing new


def test_finished_ends_the_quick_stop_once_every_drive_stopped() -> None:
    runner, st, _, _ = make()
    settled_state(runner, st, 3)
    st.qs_mode = True
    st.states = [DriveState.QUICK_STOP_ACTIVE] * N
    st.all_in = True
    st.states[0] = OE
    assert runner._finished(st) is False       # one drive still enabled: not yet
    st.states[0] = DriveState.SWITCH_ON_DISABLED
    assert runner._finished(st) is True and st.rest_cycle == st.k
