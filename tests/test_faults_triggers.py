"""Every safety trigger injected mid-stride on the lockstep rig: the path ramps down
within 2 SYNC periods of the fault becoming detectable, the ropes stay consistent during the stop,
no motion targets follow standstill, the reason is logged and the exit code is non-zero."""
from __future__ import annotations

import can
import numpy as np
import pytest

from bridge.config import load_config
from bridge.demo import run_on_rig
from bridge.session import EXIT_FAULT
from bridge.trajectories import demo_stride
from drivers.sim import FaultSpec

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

T = 0.01
INJECT_S = 1.3          # path time after the start-up ramp: mid-stride, carriages near full speed


@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


@pytest.fixture(scope="module")
def traj(cfg):
    return demo_stride(cfg, 3.0, T)


def _at(spec_or_fn):
    """A rig hook that fires once, at the first cycle whose path time passes the injection time
    (counted after the start-up ramp, whose length is the runner's split-blend time)."""
    state = {"k": None}

    def hook(rig, runner, k):
        if state["k"] is None and k > 0 and runner.tau_s >= INJECT_S + runner.null_offset_until_s:
            state["k"] = k
            if callable(spec_or_fn):
                spec_or_fn(rig)
            else:
                rig.net.inject(FaultSpec.parse(spec_or_fn))
    hook.state = state
    return hook


def _run(cfg, traj, injector):
    hook = _at(injector)
    result, rig, lines = run_on_rig(cfg, traj, rig_hooks=[hook])
    return result, rig, lines, hook.state["k"]


def _check_stop(result, k_inject, detect_cycles, cause, node=None):
    st = result.stats
    assert result.exit_code == EXIT_FAULT
    causes = cause if isinstance(cause, tuple) else (cause,)
    assert result.reason is not None and result.reason.cause in causes, result.reason
    if node is not None:
        assert result.reason.node == node
    assert k_inject is not None
    k_trip = st.trip_cycle
    # detectable at k_inject + detect_cycles; tripped within one cycle of that
    assert k_inject <= k_trip <= k_inject + detect_cycles + 1, (k_inject, k_trip)
    rec = st.record.arrays()
    rate = rec["rate"]
    # within 2 SYNC periods of the trip every target follows the ramp (path rate < 1 and falling)
    assert rate[k_trip + 2] < 1.0
    assert np.all(np.diff(rate[k_trip:]) <= 1e-12)
    assert rate[-1] == 0.0 or st.quick_stop_fallback
    return rec, k_trip


def _check_consistent_stop(result, rec, k_trip, healthy_cols, rig=None, skip_ropes=()):
    st = result.stats
    stop = slice(k_trip, st.rest_cycle)
    # ropes consistent while stopping: raw residual within 1.1 mm (a drive that stops on its own ramp
    # leaves its rope off until the partner, reporting a period after each target, has caught up, a
    # few cycles), tensions feasible, and at rest every rope within 0.05 mm of the IK of the last
    # commanded pose
    assert np.max(rec["residual_mm"][stop]) < 1.1
    assert np.nanmin(rec["margin_n"][stop]) > 0.0
    # healthy carriages: target speed decelerates to zero along the path
    s = rec["targets_mm"][:, healthy_cols]
    v = np.abs(np.diff(s, axis=0)) / T
    assert np.max(v[st.rest_cycle:]) == 0.0  # no further motion targets after standstill
    assert not any(rec["sent"][st.rest_cycle + 1:])
    err = np.abs(_rope_error_at_rest(result.cfg, rec, rig))
    err[list(skip_ropes)] = 0.0
    assert np.max(err) < 0.05, err


def _rope_error_at_rest(cfg, rec, rig=None):
    """Rope lengths l0 + K·s at rest minus IK of the last commanded pose, mm (8,); s from the drives'
    own position actual when the rig is given (ground truth even for silent nodes), else the record."""
    from bridge.allocation import Allocator
    from kinematics.geometry import Geometry
    from kinematics.inverse import inverse_kinematics

    alloc = Allocator.from_config(cfg)
    if rig is not None:
        s = np.array([rig.net.drives[n].position_actual / c.counts_per_mm
                      for n, c in zip(cfg.nodes, cfg.carriage_list)])
    else:
        s = rec["positions_mm"][-1]
    return (alloc.lengths_from_carriages(s)
            - inverse_kinematics(Geometry.from_dict(cfg.geometry), rec["pose_target"][-1]))


def test_heartbeat_loss(cfg, traj) -> None:
    result, rig, lines, k = _run(cfg, traj, "node=5,kind=heartbeat_stop")
    # consumer time 250 ms after the last heartbeat (sent every 100 ms): detectable ≤ 26 cycles later
    rec, k_trip = _check_stop(result, k, 26, "heartbeat_lost", node=5)
    assert k_trip - k >= 15
    _check_consistent_stop(result, rec, k_trip, [j for j in range(16) if j not in (4, 5)], rig)
    assert 5 in result.stats.pinned_nodes
    assert any("heartbeat_lost on node 5" in line for line in lines)


def test_emcy(cfg, traj) -> None:
    result, rig, lines, k = _run(cfg, traj, "node=7,kind=emcy,code=0x5530")
    rec, k_trip = _check_stop(result, k, 1, "emcy", node=7)
    # node 7 is in fault: its partner (node 8) takes the rest of rope 4
    _check_consistent_stop(result, rec, k_trip, [j for j in range(16) if j not in (6, 7)], rig)
    # rope 4 ends where the path put it although node 7 stopped on its own fault ramp
    assert abs(rec["positions_mm"][-1, 6] - rec["targets_mm"][-1, 6]) > 0.1
    assert rig.net.drives[7].nmt.name == "STOPPED"  # the faulty node, still answering, is NMT-stopped


def test_following_error_stuck_axis(cfg, traj) -> None:
    result, rig, lines, k = _run(cfg, traj, "node=9,kind=stuck")
    # the lag-compensated residual sees the stuck carriage at once (it deviates from the model by
    # v·T ≈ 2 mm/cycle), before the master's 1 mm following-error window and the drive's own
    rec, k_trip = _check_stop(result, k, 1, ("fk_residual", "following_error"), node=9)
    assert rig.net.drives[9].state.value != "fault"
    _check_consistent_stop(result, rec, k_trip, [j for j in range(16) if j not in (8, 9)], rig)


def test_drive_following_error_emcy(cfg, traj) -> None:
    result, rig, lines, k = _run(cfg, traj, "node=4,kind=emcy,code=0x8611")
    rec, k_trip = _check_stop(result, k, 1, "following_error", node=4)
    _check_consistent_stop(result, rec, k_trip, [j for j in range(16) if j not in (2, 3)], rig)


def test_node_reboot(cfg, traj) -> None:
    result, rig, lines, k = _run(cfg, traj, "node=11,kind=reboot")
    rec, k_trip = _check_stop(result, k, 1, "node_reboot", node=11)
    _check_consistent_stop(result, rec, k_trip, [j for j in range(16) if j not in (10, 11)], rig)


def test_tpdo_silence(cfg, traj) -> None:
    result, rig, lines, k = _run(cfg, traj, "node=12,kind=silence")
    rec, k_trip = _check_stop(result, k, 3, "tpdo_missing", node=12)
    _check_consistent_stop(result, rec, k_trip, [j for j in range(16) if j not in (10, 11)], rig)


@pytest.mark.parametrize("node,counts", [(2, 13107), (13, 13107), (6, 6554), (15, -6554)])
def test_rope_slip_trips_the_residual_alarm(cfg, traj, node, counts) -> None:
    # an encoder jump of 1 mm (13107 counts) or 0.5 mm of carriage = 2 mm or 1 mm of rope
    result, rig, lines, k = _run(cfg, traj, f"node={node},kind=jump,counts={counts}")
    rec, k_trip = _check_stop(result, k, 1, "fk_residual", node=node)
    assert k_trip - k <= 1
    assert np.max(rec["residual_comp_mm"][:k]) < 0.01   # quiet in motion before the slip
    healthy = [j for j in range(16) if j // 2 != (node - 1) // 2]
    _check_consistent_stop(result, rec, k_trip, healthy, rig, skip_ropes=[(node - 1) // 2])


def test_can_send_failure_falls_back_to_the_drives_quick_stop(cfg, traj) -> None:
    def fail(rig):
        rig.flaky.failing = True
    result, rig, lines, k = _run(cfg, traj, fail)
    st = result.stats
    assert result.exit_code == EXIT_FAULT and result.reason.cause == "can_send_failed"
    assert st.trip_cycle == k and st.quick_stop_fallback
    # nothing reached the drives after the failure: they stopped on their own SYNC-loss watchdog
    for d in rig.net.drives.values():
        assert d.state.value in ("fault", "quick stop active", "switch on disabled")
        assert d.axis.velocity == 0.0
    assert rig.flaky.refused > 0


def test_second_master(cfg, traj) -> None:
    other = {}

    def intrude(rig):
        bus = other["bus"] = rig.other_bus()
        bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    try:
        result, rig, lines, k = _run(cfg, traj, intrude)
    finally:
        if "bus" in other:
            other["bus"].shutdown()
    rec, k_trip = _check_stop(result, k, 1, "second_master")
    _check_consistent_stop(result, rec, k_trip, list(range(16)), rig)
