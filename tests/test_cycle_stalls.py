"""Host stalls are missed cycles, never faults: on the THREADED rig (real time, simulator thread) a
cycle hook that sleeps 15–25 ms and a simulator thread that stalls 15 ms before answering a SYNC,
mid-stride, are counted as missed cycles while the lag model stays exact and the run completes."""
from __future__ import annotations

import time

import numpy as np
import pytest

from bridge.config import load_config
from bridge.demo import run_on_rig
from bridge.residual import LagModel
from bridge.trajectories import demo_stride

T = 0.01


def _once_more_on_host_stall(run, ours):
    """Real time on a shared 2-core host: a host stall of its own, longer than the bound (4.5 periods),
    stops a run on `sync_stall` (the master's stop working) where the test injected none of that length,
    or on `tpdo_missing` while the simulator says it answered late (tests/host_stall.py).
    That is said and the run goes once more, which must then pass on its own. `ours(result, state)` says
    whether the stop was the one the test injected."""
    result, lines, state = run()
    cause = result.reason.cause if result.reason is not None else None
    starved = cause == "tpdo_missing" and any(line.startswith("simulated drives:") for line in lines)
    if (cause == "sync_stall" or starved) and not ours(result, state):
        print(f"test_cycle_stalls: a host stall stopped the run ({result.reason.detail[:100]}): once more")
        result, lines, state = run()
    return result, lines, state


def test_lag_model_identifies_periods_the_drives_ran_alone() -> None:
    n = 4
    args = (np.full(n, 0.02), T, np.full(n, 250.0), np.full(n, 5000.0))
    plant, model = LagModel(*args), LagModel(*args)
    plant.reset(np.full(n, 100.0))
    model.reset(np.full(n, 100.0))
    v = np.array([220.0, -150.0, 60.0, 0.0])
    for k in range(1, 40):
        tgt = 100.0 + v * np.minimum(k, 30) * T
        if k in (12, 25):
            extra = 2 if k == 12 else 3
            for _ in range(extra):          # the drives hold the last target over the stall
                plant.step(plant.target)
            plant.step(tgt)
            got = model.step_after_gap(tgt, 4, plant.actual, np.ones(n, dtype=bool))
            assert model.extra_periods[:3].tolist() == [extra] * 3  # node 4 at rest: any count fits, 0 kept
        else:
            plant.step(tgt)
            got = model.step(tgt)
        np.testing.assert_allclose(got, plant.actual, atol=1e-9)
    # a lone TPDO1 equal to the prediction one SYNC back is recognised as stale
    assert model.cycles_behind(0, float(model.history[-1][0])) == 1
    assert model.cycles_behind(0, float(model.actual[0])) == 0


def test_one_carriage_deviation_is_not_taken_for_a_free_run() -> None:
    n = 16
    lag = LagModel(np.full(n, 0.02), T, np.full(n, 250.0), np.full(n, 5000.0))
    lag.reset(np.full(n, 100.0))
    for k in range(1, 20):
        lag.step(100.0 + 2.0 * k)
    plant = LagModel(np.full(n, 0.02), T, np.full(n, 250.0), np.full(n, 5000.0))
    plant.demand, plant.velocity, plant.actual = lag.demand.copy(), lag.velocity.copy(), lag.actual.copy()
    plant.target = lag.target.copy()
    for _ in range(2):
        plant.step(plant.target)
    meas = lag.actual + 0.0
    meas[5] = plant.step(lag.target + 2.0)[5]  # only carriage 6 looks like it ran ahead (a slip would)
    lag.step_after_gap(lag.target + 2.0, 4, meas, np.ones(n, dtype=bool), common=True, within_mm=0.02)
    assert not lag.extra_periods.any()


@pytest.fixture(scope="module")
def stalled_run():
    return _once_more_on_host_stall(_stalled_once, lambda result, plan: False)


def _stallable(d):
    """Drive `d` with its on_sync wrapped (once): setting `d._stall_next` to s seconds makes the simulator's
    thread sleep that long before `d` handles the next SYNC."""
    if not hasattr(d, "_stall_next"):
        d._stall_next = 0.0
        orig = d.on_sync

        def on_sync(out, *counter, d=d, orig=orig):
            if d._stall_next:
                dt, d._stall_next = d._stall_next, 0.0
                time.sleep(dt)
            orig(out, *counter)
        d.on_sync = on_sync
    return d


def _stalled_once():
    cfg = load_config(None)
    traj = demo_stride(cfg, 3.0, T)
    plan: dict[str, list[int]] = {"master": [], "sim": []}

    def hook(rig, runner, k):
        d1 = _stallable(rig.net.drives[1])   # the simulator thread stalls before answering a SYNC
        t_mid = runner.tau_s - runner.null_offset_until_s
        if 0.5 < t_mid < 2.6 and k % 23 == 0:
            if len(plan["master"]) <= len(plan["sim"]):
                plan["master"].append(k)
                time.sleep((0.015, 0.020, 0.025)[len(plan["master"]) % 3])   # the cycle thread stalls
            else:
                plan["sim"].append(k)
                d1._stall_next = 0.015   # < 2 periods: at most 2 TPDOs in a row late (3 = a fault)

    result, rig, lines = run_on_rig(cfg, traj, mode="threaded", rig_hooks=[hook], handle_signals=False)
    return result, lines, plan


def test_host_stalls_are_missed_cycles_not_faults(stalled_run) -> None:
    result, lines, plan = stalled_run
    s = result.summary
    assert len(plan["master"]) >= 3 and len(plan["sim"]) >= 3, plan
    assert result.exit_code == 0 and result.reason is None, lines[-3:]
    # every stall is counted: a cycle stall overruns / delays its SYNC, a simulator stall loses TPDOs
    assert s["missed_cycles"] >= len(plan["master"]) + len(plan["sim"]), s
    assert s["missing_tpdo_cycles"] >= len(plan["sim"]), s
    assert s["late_starts"] + s["overruns"] >= len(plan["master"]), s
    # the lag model stays exact through them: no following deviation beyond quantisation-level noise
    window = float(np.min(result.cfg.drives["following_error_window_counts"] /
                          np.array([c.counts_per_mm for c in result.cfg.carriage_list])))
    assert s["following_max_mm"] < 0.05 * window, s
    # over every cycle, the stalled ones included (the summary's max leaves out cycles without all TPDOs)
    comp = np.asarray(result.stats.record.residual_comp_mm)
    assert float(np.nanmax(comp)) < 0.5 * result.cfg.fk["residual_alarm_mm"], s
    assert s["residual_comp_max_mm"] <= float(np.nanmax(comp))
    assert result.stats.record.sent[-1] is False   # ended at rest, holding


@pytest.fixture(scope="module")
def long_stall_run():
    def ours(result, state) -> bool:
        done = state[0]
        return bool(done) and result.stats.trip_cycle is not None and result.stats.trip_cycle >= done[0]

    result, lines, (done, sup) = _once_more_on_host_stall(_long_stall_once, ours)
    return result, lines, done, sup


def _long_stall_once():
    cfg = load_config(None)
    traj = demo_stride(cfg, 3.0, T)
    done: list[int] = []
    sups: list = []

    def hook(rig, runner, k):
        if not sups:
            sups.append(runner.sup)
        if not done and runner.tau_s - runner.null_offset_until_s > 1.0:
            done.append(k)
            time.sleep(0.060)       # the cycle thread stalls ~6 SYNC periods mid-stride

    result, rig, lines = run_on_rig(cfg, traj, mode="threaded", rig_hooks=[hook], handle_signals=False)
    return result, lines, (done, sups[0])


def test_a_long_master_stall_is_named_as_the_cause(long_stall_run) -> None:
    result, lines, done, sup = long_stall_run
    st = result.stats
    assert len(done) == 1
    assert result.exit_code != 0, lines[-3:]
    reason = result.reason
    assert reason is not None and reason.cause == "sync_stall", str(reason)
    assert "the master stalled" in reason.detail and "no SYNC for" in reason.detail, reason.detail
    # the stall is the only fault (no following_error / fk_residual consequences), no carriage pinned
    assert [f.cause for f in sup.faults] == ["sync_stall"], [str(f) for f in sup.faults]
    assert st.pinned_nodes == []
    # tripped at the first SYNC after the stall, ramp-down begins within 2 periods and reaches rest
    assert done[0] <= st.trip_cycle <= done[0] + 1, (done, st.trip_cycle)
    assert st.ramp_start_cycle is not None and st.ramp_start_cycle - st.trip_cycle <= 2
    rate = np.array(st.record.rate)
    assert rate[st.trip_cycle] <= 1.0 and rate[-1] == 0.0
    assert np.all(np.diff(rate[st.ramp_start_cycle:]) <= 1e-12)   # decelerating, never speeding up again
    assert st.record.sent[-1] is False
    # the drives followed the ramp-down: the measured positions converge on the last targets
    final_dev = np.abs(st.record.positions_mm[-1] - st.record.targets_mm[-1])
    assert float(final_dev.max()) < 0.05, final_dev


def test_model_checks_off_skips_following_and_residual_but_not_drive_reports() -> None:
    from bridge.safety import SafetyLimits, SafetyMonitor, sync_stall_fault
    from drivers.cia402 import SW_CSP_FOLLOWING_ERROR, State

    n = 4
    lim = SafetyLimits(rope_max_speed_mm_s=800.0, carriage_vmax_mm_s=np.full(n, 250.0),
                       carriage_amax_mm_s2=np.full(n, 5000.0), travel_lo_mm=np.zeros(n),
                       travel_hi_mm=np.full(n, 400.0), following_window_mm=np.full(n, 1.0), residual_alarm_mm=0.03)
    mon = SafetyMonitor([11, 12, 13, 14], lim, T)
    states = [State.OPERATION_ENABLED] * n
    sw = np.full(n, 0x1237, dtype=np.int64)
    ok = np.ones(n, dtype=bool)
    meas, pred = np.array([209.64, 100.0, 100.0, 100.0]), np.array([211.788, 100.0, 100.0, 100.0])
    on = mon.check_feedback(states, sw, ok, meas, pred, 0.5, ok, 7, 0.07)
    assert sorted(f.cause for f in on) == ["fk_residual", "following_error"]
    assert mon.check_feedback(states, sw, ok, meas, pred, 0.5, ok, 7, 0.07, model_checks=False) == []
    sw[2] |= SW_CSP_FOLLOWING_ERROR        # the drive's own report still counts
    off = mon.check_feedback(states, sw, ok, meas, pred, 0.5, ok, 7, 0.07, model_checks=False)
    assert [(f.cause, f.node) for f in off] == [("following_error", 13)]
    f = sync_stall_fault(0.0483, T, 9, 0.09, "bound 4.5 periods")
    assert f.cause == "sync_stall" and "48.3 ms (4.8 periods)" in f.detail and f.node is None


@pytest.mark.parametrize("at", [280, 289, 300])    # carriages at 201, 223 (the peak) and 166 mm/s
def test_a_late_sync_whose_tpdos_were_lost_is_decided_by_the_next_ones(at: int) -> None:
    """Lockstep (deterministic): mid-stride SYNC `at` comes 25 ms late, so the drives run a period on their
    own holding their last target, and every TPDO1 of that SYNC is lost. The model cannot tell then how
    many periods they ran; the next TPDO1s (each node's only one, while it owed one) decide it: no
    following error, no fault. Before, the guess at the late SYNC (none) stood and every drive was a
    period ahead of its model from then on (`following_error` or `fk_residual` at the next SYNC; a
    0.42 mm `following_error` in the demo on a busy host). 25 ms is below the drives' own SYNC watch."""
    cfg = load_config(None)

    def hook(rig, runner, k):
        if k == at:
            rig.clock.advance(0.025)               # the master stalled before this SYNC
            for d in rig.net.fleet:
                d.tpdo_silent = True               # ... and none of its TPDO1s arrive
        elif k == at + 1:
            for d in rig.net.fleet:
                d.tpdo_silent = False

    result, rig, lines = run_on_rig(cfg, demo_stride(cfg, 4.0, T), mode="lockstep", rig_hooks=[hook],
                                    handle_signals=False)
    s = result.summary
    assert result.reason is None, lines[-3:]
    assert s["missing_tpdo_cycles"] == 1 and s["late_starts"] == 1, s
    assert s["drives_ahead_cycles"] >= 1, s         # the period they ran alone was found
    window = float(np.min(result.cfg.drives["following_error_window_counts"] /
                          np.array([c.counts_per_mm for c in result.cfg.carriage_list])))
    assert s["following_max_mm"] < 0.1 * window, s
    speed = np.abs(np.diff(np.asarray(result.stats.record.targets_mm), axis=0)).max(axis=1) / T
    assert speed[at - 2:at + 2].min() > 100.0, speed[at - 2:at + 2]   # it was moving fast there


def _mid_fleet_stall_once():
    """The threaded demo rig; mid-stride the simulator's thread stalls 20 ms between drive 10's and drive
    11's handling of one SYNC (the master keeps time). Returns (result, lines, stalled cycle)."""
    cfg = load_config(None)
    at: list[int] = []

    def hook(rig, runner, k):
        d = _stallable(rig.net.fleet[10])    # drives 1-10 have the SYNC, 11-16 get it 20 ms later
        if not at and runner.tau_s - runner.null_offset_until_s > 1.2:
            at.append(k)
            d._stall_next = 0.020

    result, rig, lines = run_on_rig(cfg, demo_stride(cfg, 3.0, T), mode="threaded", rig_hooks=[hook],
                                    handle_signals=False)
    return result, lines, at


def test_a_simulator_stall_in_the_middle_of_a_sync_is_missed_cycles_not_a_fault() -> None:
    """The simulated drives are hardware: each sees a SYNC when it was on the bus, however late the
    simulator's thread gets to it (drivers/sim/network.py `SimNetwork._at_frame`). Before, the drives
    that had the stalled SYNC ran two periods of their own before the next one, which was on the bus in
    time: the master took that as a stall of them all, and the six others were 2 mm off their model
    (`fk_residual`, a false alarm on a busy host)."""
    result, lines, at = _once_more_on_host_stall(_mid_fleet_stall_once, lambda result, at: False)
    s = result.summary
    assert at, "the stall was not injected"
    assert result.reason is None, lines[-3:]
    assert s["missing_tpdo_cycles"] >= 1, s                 # the six late answers were seen as late
    window = float(np.min(result.cfg.drives["following_error_window_counts"] /
                          np.array([c.counts_per_mm for c in result.cfg.carriage_list])))
    assert s["following_max_mm"] < 0.05 * window, s
