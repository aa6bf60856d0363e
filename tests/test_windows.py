"""The model checks' windows derived from the identified fit and the speed, their caps from what a rope
tolerates (bridge/windows.py, docs/windows.md); `cdpr run` refusing a model it does not fit (another SYNC
period, other drives, a drive that follows later than its model in the ramp-in); the feed-forward of the
drives' response (bridge/feedforward.py): pose tracking at stride speed, the sent targets pre-flighted,
the spread of the leads; a 1 mm encoder jump at the fastest point of the stride; the drives' own reports
never enter the residual. Lockstep rig, stepped clock."""
from __future__ import annotations

import dataclasses
import itertools
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from test_faults_triggers import _check_stop, _rope_error_at_rest

from bridge.allocation import Allocator
from bridge.canlog import CanLogWriter, load_log
from bridge.config import Config, default_config_path, load_config
from bridge.demo import run_on_rig
from bridge.feedforward import FeedForward, response_coefficients
from bridge.preflight import preflight
from bridge.session import EXIT_FAULT
from bridge.summary import format_summary
from bridge.trajectories import demo_stride
from bridge.windows import (
    PRIOR_WORST_MM,
    ROPE_EA_N,
    Caps,
    TimingCheck,
    WindowError,
    check_held_targets,
    derive_windows,
    mismatch_line,
    null_space_part,
    path_caps,
    reference_caps,
)
from drivers.drive_model import DriveModel
from drivers.sim import FaultSpec
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.jacobian import length_jacobian

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

SHIPPED = load_config(None)
GEOM = Geometry.from_dict(SHIPPED.geometry)
JUMP_COUNTS = 13107          # 1 mm of carriage: 2 mm of rope
JUMP_SYNCS = 1               # a jump is caught by the TPDO1 of the SYNC it happens before, at most one later
FIX = "run cdpr commission identify"


def identified(cfg: Config, **section: object) -> Config:
    """`cfg` with an `identification:` section (the shape `cdpr commission identify` writes)."""
    ident = {"sync_period_ms": 10.0, **section}
    if "identification" in {f.name for f in dataclasses.fields(cfg)}:
        return dataclasses.replace(cfg, identification=ident)
    out = dataclasses.replace(cfg)
    object.__setattr__(out, "identification", ident)
    return out


def model_config(folder: Path, **drive: object) -> Config:
    """The shipped YAML with every carriage's drive model set to `drive`."""
    doc = yaml.safe_load(default_config_path().read_text())
    doc["carriages"]["defaults"].update(drive)
    path = folder / "model.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return load_config(path)


def nothing_sent(path: Path) -> bool:
    """No RPDO (no target) in a CAN log."""
    recs, _ = load_log(path)
    return not any(0x201 <= r.arbitration_id <= 0x27F for r in recs)


# --------------------------------------------------------------------------- windows and caps

def test_windows_follow_the_formulas() -> None:
    cfg = SHIPPED
    caps = Caps(margin_n=600.0, rope_min_mm=1200.0)
    k = ROPE_EA_N / 1200.0
    assert caps.stiffness_n_per_mm == pytest.approx(k)
    assert caps.rope_mm == pytest.approx(600.0 / k)
    assert caps.following_mm == pytest.approx(600.0 / k / 4)
    assert caps.residual_mm == pytest.approx(600.0 / k / math.sqrt(8))
    count = 1.0 / cfg.carriage_list[0].counts_per_mm
    # the prior: worst 5 µm (≥ 3 × rms 1.5 µm) + 1 count; δt = 65 µs + 135 bits at 1 Mbit/s
    prior = derive_windows(cfg, caps=caps)
    assert prior.worst_mm == pytest.approx(np.full(16, PRIOR_WORST_MM + count))
    assert prior.jitter_s == pytest.approx(65e-6 + 135e-6)
    v = np.linspace(0.0, 250.0, 16)
    assert prior.following_mm(v) == pytest.approx(PRIOR_WORST_MM + count + v * 200e-6)
    assert prior.following_mm(v, late_s=0.004)[-1] == caps.following_mm          # capped
    # the residual: ‖2·(w_a + w_b)‖/√8 below the YAML's floor fk.residual_alarm_mm
    assert prior.residual_fit_mm == pytest.approx(4 * (PRIOR_WORST_MM + count))
    assert prior.residual_mm == cfg.fk["residual_alarm_mm"]
    # an identification: per node max(worst, 3 rms) + 1 count; a node it lacks keeps the prior
    fit = {"sync_period_ms": 10, "fit_rms_mm": {n: 0.01 for n in range(1, 16)} | {"3": 0.02},
           "worst_at_speed_mm": {n: 0.02 for n in range(1, 16)}, "sync_jitter_ms": 0.1}
    w = derive_windows(cfg, [c.drive for c in cfg.carriage_list], fit, caps=caps)
    assert w.worst_mm[0] == pytest.approx(0.03 + count) and w.worst_mm[2] == pytest.approx(0.06 + count)
    assert w.worst_mm[15] == pytest.approx(PRIOR_WORST_MM + count)
    assert w.jitter_s == pytest.approx(1e-4)
    per_rope = np.array([2 * (w.worst_mm[2 * i] + w.worst_mm[2 * i + 1]) for i in range(8)])
    assert w.residual_fit_mm == pytest.approx(np.linalg.norm(per_rope) / math.sqrt(8))
    assert w.residual_mm == pytest.approx(max(w.residual_fit_mm, cfg.fk["residual_alarm_mm"]))
    assert w.timing_allowance_s(np.full(16, 200.0))[0] == pytest.approx(1e-4 + (0.03 + count) / 200.0)


def test_reference_caps_at_the_home_pose_and_the_shipped_figures() -> None:
    caps = reference_caps(SHIPPED)
    geom = Geometry.from_dict(SHIPPED.geometry)
    home = np.array(SHIPPED.carriages["home_pose"])
    assert caps.rope_min_mm == pytest.approx(float(inverse_kinematics(geom, home).min()))
    assert 800.0 < caps.margin_n < 1000.0          # 878 N: athlete set at the home pose
    assert 0.25 < caps.following_mm < 0.4 and 0.35 < caps.residual_mm < 0.55
    print(f"home pose: {caps.describe()}; caps {caps.following_mm:.4f} / {caps.residual_mm:.4f} mm")


def test_a_fit_over_its_cap_is_refused_naming_node_and_figure() -> None:
    caps = reference_caps(SHIPPED)
    fit = {"sync_period_ms": 10, "fit_rms_mm": {9: 0.05}, "worst_at_speed_mm": {9: 0.3}}
    with pytest.raises(WindowError) as info:
        derive_windows(SHIPPED, None, fit, caps=caps)
    err = info.value
    assert err.node == 9 and err.figure_mm == pytest.approx(0.3 + 1 / 13107.2 + 250.0 * 200e-6)
    assert err.cap_mm == pytest.approx(caps.following_mm)
    assert str(err).startswith("node 9 (rope 5): model check window 0.35") and "exceeds its cap" in str(err)
    # the residual's own cap: a YAML floor the ropes cannot take
    loose = dataclasses.replace(SHIPPED, fk={**SHIPPED.fk, "residual_alarm_mm": 0.5})
    with pytest.raises(WindowError, match=r"^fk.residual_alarm_mm 0.5000 mm .* exceeds its cap"):
        derive_windows(loose, caps=caps)
    # within the caps: no refusal, at the speed given
    assert derive_windows(SHIPPED, None, fit, caps=caps, speed_mm_s=np.zeros(16)).worst_mm[8] > 0.3


def test_cdpr_run_refuses_windows_over_their_caps_before_any_frame(tmp_path: Path) -> None:
    cfg = identified(SHIPPED, fit_rms_mm={12: 0.05}, worst_at_speed_mm={12: 0.4})
    log = CanLogWriter(tmp_path / "refused.log", channel="vcan0")
    with pytest.raises(WindowError, match=r"^node 12 \(rope 6\): model check window"):
        run_on_rig(cfg, demo_stride(cfg, 3.0, 0.01), can_log=log)
    log.close()
    assert load_log(tmp_path / "refused.log")[0] == []


# --------------------------------------------------------------------------- a model that does not fit

def test_a_model_identified_at_another_period_is_refused_before_motion(tmp_path: Path) -> None:
    cfg = identified(SHIPPED, sync_period_ms=20)
    log = CanLogWriter(tmp_path / "period.log", channel="vcan0")
    with pytest.raises(WindowError) as info:
        run_on_rig(cfg, demo_stride(cfg, 3.0, 0.01), can_log=log)
    log.close()
    assert str(info.value) == (f"the drive model was identified at a 20 ms SYNC, this run's is 10 ms: {FIX} at 10 ms")
    assert load_log(tmp_path / "period.log")[0] == []


def test_other_drives_than_the_identified_ones_are_refused_before_motion(tmp_path: Path) -> None:
    # the simulated drives' serial number (0x1018:4) is their node id; node 7 was identified as 4711
    cfg = identified(SHIPPED, serial_numbers={n: (4711 if n == 7 else n) for n in SHIPPED.nodes})
    log = CanLogWriter(tmp_path / "serials.log", channel="vcan0")
    with pytest.raises(WindowError) as info:
        run_on_rig(cfg, demo_stride(cfg, 3.0, 0.01), can_log=log)
    log.close()
    assert str(info.value) == (f"node 7: serial number 7 read at boot, the drive model was identified on serial number "
                               f"4711: {FIX}")
    assert info.value.node == 7
    assert nothing_sent(tmp_path / "serials.log")
    # the right drives run
    ok = identified(SHIPPED, serial_numbers={n: n for n in SHIPPED.nodes})
    res, _, lines = run_on_rig(ok, demo_stride(ok, 3.0, 0.01))
    assert res.exit_code == 0, lines[-2:]


@pytest.mark.parametrize("T,expect_ms", [(0.01, 27.0), (0.04, 57.0)])
def test_ramp_in_refuses_drives_that_follow_later_than_their_model(tmp_path: Path, T: float, expect_ms: float) -> None:
    # the YAML says τ 8 ms, no delay; the drives have one period of delay and τ 25 ms: they follow
    # (2T + 25) − (T + 8) = T + 17 ms later than their model
    cfg = model_config(tmp_path, lag_s=0.008)
    res, rig, lines = run_on_rig(cfg, demo_stride(cfg, 3.0, T), period_s=T, dynamics="tau_ms=25,delay=1")
    assert res.exit_code == EXIT_FAULT and res.reason is not None
    assert res.reason.cause == "model_mismatch", str(res.reason)
    line = res.reason.detail
    node = res.reason.node
    assert line.startswith(f"node {node} follows ") and line.endswith(f" ms later than its model: {FIX}"), line
    ms = float(line.split(" follows ")[1].split(" ms")[0])
    assert abs(ms - expect_ms) <= 0.2 * expect_ms, line
    rec = res.stats.record
    assert max(rec.tau_s) < res.ramp_s               # never into the trajectory: stopped in the ramp-in
    assert res.stats.pinned_nodes == []               # healthy drives: stopped on the path like the others
    assert any(f"stopped: model_mismatch on node {node}" in x for x in lines)
    print(f"T = {T * 1e3:g} ms: {line}")


def test_ramp_in_names_the_one_drive_that_differs(tmp_path: Path) -> None:
    cfg = model_config(tmp_path, lag_s=0.008)
    res, _, _ = run_on_rig(cfg, demo_stride(cfg, 3.0, 0.01), dynamics="tau_ms=8;7:tau_ms=14")
    assert res.reason is not None and res.reason.cause == "model_mismatch" and res.reason.node == 7
    assert res.reason.detail == f"node 7 follows 6 ms later than its model: {FIX}"


def test_a_jump_in_the_ramp_in_stays_an_encoder_fault() -> None:
    fired: dict[str, int] = {}

    def jump(rig, runner, k):
        if "k" not in fired and runner.tau_s >= 0.6:            # in the ramp's leg (it starts at 0.2 s)
            fired["k"] = k
            rig.net.inject(FaultSpec.parse(f"node=5,kind=jump,counts={JUMP_COUNTS}"))
    res, _, _ = run_on_rig(SHIPPED, demo_stride(SHIPPED, 3.0, 0.01), rig_hooks=[jump])
    assert res.reason is not None and res.reason.cause in ("fk_residual", "following_error"), str(res.reason)
    assert res.reason.node == 5 and res.stats.trip_cycle - fired["k"] <= JUMP_SYNCS
    assert max(res.stats.record.tau_s) < res.ramp_s


def test_timing_check_least_squares() -> None:
    T = 0.01
    tc = TimingCheck(4, T)
    t = np.arange(0.0, 1.0, T)
    v = 100.0 * np.sin(np.pi * t) ** 2                       # a rest-to-rest move
    a = np.gradient(v, T)
    for i, (vk, ak) in enumerate(zip(v, a)):
        jump = 0.6 * 0.61 ** (i - 60) if i >= 60 else 0.0    # an encoder jump at 0.6 s, pulled back by the loop
        tc.add(np.array([-0.006 * vk + 1e-5 * ak, 0.002 * vk, 0.0, jump]), np.array([vk, vk, 0.0, vk]),
               np.ones(4, dtype=bool))
    off = tc.offsets_s()
    assert off[0] == pytest.approx(0.006, rel=0.02) and off[1] == pytest.approx(-0.002, rel=0.02)
    assert math.isnan(off[2])                                  # never moved: no verdict
    share = tc.explained()
    assert share[0] > 0.99 and share[1] > 0.99 and share[3] < 0.5   # a jump is no timing offset
    assert mismatch_line(7, 0.006) == f"node 7 follows 6 ms later than its model: {FIX}"
    assert mismatch_line(3, -0.0004) == f"node 3 follows 0.40 ms earlier than its model: {FIX}"


# --------------------------------------------------------------------------- feed-forward

STRUCTURES = [DriveModel(tau, d, interp, vff) for tau, d, interp, vff in
              itertools.product((0.0, 0.005, 0.02, 0.08), (0, 1, 2), ("linear", "none"), (False, True))]


@pytest.mark.parametrize("T", [0.01, 0.04])
def test_feed_forward_is_the_exact_inverse_of_every_structure(T: float) -> None:
    t = np.arange(0.0, 3.0, T)
    path = 100.0 + 50.0 * np.sin(3.0 * t) * np.clip(t - 0.5, 0.0, 1.0) ** 3
    for m in STRUCTURES:
        ff = FeedForward([m], T, [-1e9], [1e9])
        u = ff.apply(path[:, None])[:, 0]
        a = m.delay_periods + 1
        # target k shows first at SYNC k + d + 1, where the path is: reported = path at every SYNC
        assert np.max(np.abs(m.respond(u, T)[a:] - path[a:])) < 1e-9, m.describe()
        alpha, beta, k = (float(x[0]) for x in response_coefficients([m], T))
        assert abs(beta / alpha) < 1.0 and alpha + beta + k == pytest.approx(1.0)   # stable, unit gain


def test_path_clock_peek_is_its_own_future() -> None:
    from bridge.pathclock import PathClock

    pc = PathClock(period_s=0.01)
    for i in range(40):
        if i == 17:
            pc.stop(0.1)              # the lead follows the slowing path
        ahead = pc.peek(3)
        clone = PathClock(period_s=0.01, tau_s=pc.tau_s, rate=pc.rate, stop_duration_s=pc.stop_duration_s,
                          _stop_elapsed_s=pc._stop_elapsed_s)
        assert ahead == [clone.advance() for _ in range(3)]   # the same sums: equal, not close
        pc.advance()
    assert pc.at_rest and pc.peek(2) == [pc.tau_s, pc.tau_s]


def test_preflight_checks_the_targets_as_sent() -> None:
    traj = demo_stride(SHIPPED, 3.0, 0.01)
    assert preflight(SHIPPED, traj, 0.01).ok

    def spiked(s: np.ndarray) -> np.ndarray:
        out = s.copy()
        out[150, 4] += 0.5          # a 0.5 mm target spike on node 5 at t = 1.5 s
        return out
    rep = preflight(SHIPPED, traj, 0.01, sent=spiked)
    assert not rep.ok and rep.failure is not None
    assert (rep.failure[1].startswith("t=1.490 s: carriage node 5 speed")
            or "carriage node 5" in rep.failure[1]), rep.failure


def _held(models: list[DriveModel], T: float, fraction: float = 0.88) -> tuple[Any, Any, Any]:
    """Pre-flight of a 3 s stride with these drives' feed-forward: (report, caps, leads)."""
    cl = SHIPPED.carriage_list
    traj = demo_stride(SHIPPED, 3.0, T, target_fraction=fraction)
    ff = FeedForward(models, T, [c.travel_mm[0] for c in cl], [c.travel_mm[1] for c in cl],
                     [c.max_speed_mm_s for c in cl], [c.max_accel_mm_s2 for c in cl])
    rep = preflight(SHIPPED, traj, T, sent=ff.apply, sent_lead_s=float(np.mean(ff.leads_s)))
    return rep, path_caps(GEOM, traj, T, rep.min_gate_margin_n), ff.leads_s


def test_null_space_part_keeps_only_what_no_pose_explains() -> None:
    q = np.array(SHIPPED.carriages["home_pose"], dtype=float)[None, :]
    jac = length_jacobian(GEOM, q)
    dq = np.array([[3.0, -2.0, 1.0, 0.01, -0.02, 0.005]])
    assert np.max(np.abs(null_space_part(jac, np.einsum("nij,nj->ni", jac, dq)))) < 1e-9
    u, _, _ = np.linalg.svd(jac[0])
    n = u[:, 6]                                   # a direction no pose change gives
    assert np.allclose(null_space_part(jac, n[None, :]), n[None, :], atol=1e-12)


@pytest.mark.parametrize("T", [0.01, 0.04])
def test_a_lead_common_to_every_drive_holds_one_pose(T: float) -> None:
    """Pure delays alike: the held targets are the path's pose one lead ahead."""
    rep, caps, leads = _held([DriveModel(lag_s=0.0, delay_periods=1, interpolation="none")] * 16, T)
    assert rep.ok and rep.held is not None and rep.held.inconsistency_mm < 1e-6, rep.held
    check_held_targets(rep.held, caps, leads)


def test_held_targets_of_unlike_drives_are_refused_naming_the_speed_that_passes() -> None:
    """τ 8–25 ms, one period of delay, at 10 ms: the leads differ by 17 ms, the last targets on a master
    loss are mm of rope from one pose. The line names the rope and a speed fraction; at it, it passes."""
    T = 0.01
    models = [DriveModel(lag_s=0.008 + 0.017 * j / 15, delay_periods=1) for j in range(16)]
    rep, caps, leads = _held(models, T)
    assert rep.held is not None and rep.held.inconsistency_mm > 3 * caps.rope_mm, rep.held
    with pytest.raises(WindowError) as ei:
        check_held_targets(rep.held, caps, leads)
    msg = str(ei.value)
    m = re.match(r"feed-forward leads 28.0–45.0 ms: on a master loss the drives' last targets are [0-9.]+ mm of rope "
                 r"from one pose \(rope \d, t = [0-9.]+ s\), more than the [0-9.]+ mm a rope tolerates \(.*\): "
                 r"slow the path to at most (\d+) % of its speed", msg)
    assert m, msg
    slower, _, _ = _held(models, T, 0.88 * int(m.group(1)) / 100)
    assert slower.held is not None and slower.held.inconsistency_mm <= caps.rope_mm, (slower.held, caps.rope_mm)


@pytest.mark.parametrize("T", [0.01, 0.04])
def test_stride_tracks_the_path_with_the_shipped_model(T: float) -> None:
    res, rig, lines = run_on_rig(SHIPPED, demo_stride(SHIPPED, 3.0, T), period_s=T)
    s = res.summary
    assert res.exit_code == 0 and res.reason is None, lines[-2:]
    assert s["peak_carriage_fraction"] >= 0.8
    assert s["track_max_mm"] <= 2.0 and s["track_max_mrad"] <= 1.0, s
    assert s["bound_mm"] > 35.0             # what it was without: (τ + (d + 1)·T)·v
    assert s["residual_comp_max_mm"] < 0.01 and s["following_max_mm"] < 0.001
    text = format_summary(s, res.reason)
    for label in ("pose tracking error, position", "model check window", "FK residual alarm", "feed-forward",
                  "drive timing vs model (ramp-in)"):
        assert f"  {label}  " in text, text
    assert "no-feed-forward bound (τ+(d+1)·T)·v" in text and text.splitlines()[-1].split() == ["result", "ok"]
    print(f"T = {T * 1e3:g} ms: tracking max {s['track_max_mm']:.4f} mm / {s['track_max_mrad']:.4f} mrad "
          f"(without feed-forward up to {s['bound_mm']:.1f} mm)")


@pytest.mark.parametrize("T", [0.01, 0.04])
def test_stride_tracks_the_path_on_other_drives_with_their_model(tmp_path: Path, T: float) -> None:
    cfg = model_config(tmp_path, lag_s=0.012, delay_periods=1, interpolation="none")
    res, rig, lines = run_on_rig(cfg, demo_stride(cfg, 3.0, T), period_s=T, dynamics="tau_ms=12,delay=1,interp=none")
    s = res.summary
    assert res.exit_code == 0 and res.reason is None, lines[-2:]
    assert s["track_max_mm"] <= 2.0 and s["residual_comp_max_mm"] < 0.01 and s["following_max_mm"] < 0.001, s


def test_without_feed_forward_the_stride_lags_by_the_bound() -> None:
    res, rig, lines = run_on_rig(SHIPPED, demo_stride(SHIPPED, 3.0, 0.01), feed_forward=False)
    s = res.summary
    assert res.exit_code == 0, lines[-2:]
    assert 0.8 * s["bound_mm"] < s["track_max_mm"] <= s["bound_mm"]
    assert "(bound (τ+(d+1)·T)·v" in format_summary(s, None) and "  feed-forward  " not in format_summary(s, None)


# --------------------------------------------------------------------------- an encoder jump at speed

def _fastest(cfg: Config, traj: object, node: int, T: float) -> float:
    """Path time of the stride (after the ramp) at which `node`'s carriage moves fastest."""
    geom, alloc = Geometry.from_dict(cfg.geometry), Allocator.from_config(cfg)
    t = np.arange(0.0, traj.duration, T)
    s = alloc.allocate(inverse_kinematics(geom, traj.sample(t)))[:, cfg.nodes.index(node)]
    return float(t[int(np.argmax(np.abs(np.diff(s)))) + 1])


@pytest.mark.parametrize("node,T", [(3, 0.01), (4, 0.01), (13, 0.01), (10, 0.04)])
def test_an_encoder_jump_at_the_fastest_point_stops_the_run(node: int, T: float) -> None:
    """Nodes 3 and 4 carry top rope 2, 13 bottom rope 7, 10 bottom rope 5. The lag-compensated residual
    and the model check both see the jump in the cycle of its first TPDO1; the residual is reported."""
    traj = demo_stride(SHIPPED, 3.0, T)
    at = _fastest(SHIPPED, traj, node, T)
    fired: dict[str, int] = {}

    def jump(rig, runner, k):
        if "k" not in fired and k > 0 and runner.tau_s - runner.null_offset_until_s >= at:
            fired["k"] = k
            rig.net.inject(FaultSpec.parse(f"node={node},kind=jump,counts={JUMP_COUNTS}"))
    res, rig, lines = run_on_rig(SHIPPED, traj, period_s=T, rig_hooks=[jump])
    rope = SHIPPED.carriage(node).rope
    # the trip comes within JUMP_SYNCS of the injection, the ramp-down within 2 more
    rec, k_trip = _check_stop(res, fired["k"], JUMP_SYNCS - 1, "fk_residual", node=node)
    # on the synchronised ramp: tensions feasible, every healthy carriage at rest, every other rope where
    # the path put it (the jumped rope is pinned at its encoder's reading, 1 mm off: its raw residual
    # reaches ≈ 1.8 mm while the partner catches up, 2.2 mm without feed-forward)
    assert np.nanmin(rec["margin_n"][k_trip:res.stats.rest_cycle]) > 0.0
    healthy = [j for j in range(16) if j // 2 != rope - 1]
    assert np.max(np.abs(np.diff(rec["targets_mm"][res.stats.rest_cycle:, healthy], axis=0)), initial=0.0) == 0.0
    err = np.abs(_rope_error_at_rest(res.cfg, rec, rig))
    err[rope - 1] = 0.0
    assert np.max(err) < 0.05, err
    assert res.reason is not None and res.reason.cause == "fk_residual" and res.reason.node == node
    assert res.stats.trip_cycle - fired["k"] <= JUMP_SYNCS
    stop = next(x for x in lines if x.startswith("stopped: "))
    assert f"on node {node}" in stop and f"node {node}, rope {rope}" in stop, stop
    print(f"node {node} (rope {rope}) at {T * 1e3:g} ms: tripped {res.stats.trip_cycle - fired['k']} SYNC(s) after "
          f"the jump: {res.reason.detail}")


def test_the_drives_own_reports_never_enter_the_residual() -> None:
    """Lengths corrected by the drive's own view of itself (its demand 0x6062 = actual + its following error
    0x60F4) are consistent whatever the encoder does; the cycle corrects with the lag model only, so a jump
    shows. Offline on one pose, then in the cycle with every TPDO2 following error replaced by garbage."""
    geom, alloc = Geometry.from_dict(SHIPPED.geometry), Allocator.from_config(SHIPPED)
    q = np.array([20.0, -30.0, 1500.0, 0.05, 0.0, 0.02])
    s_cmd = alloc.allocate(inverse_kinematics(geom, q))
    s_meas = s_cmd.copy()
    s_meas[12] += 0.6                                         # a jump: the encoder reads 0.6 mm more
    s_drive = s_meas                                          # the drive's "prediction": demand − following error
    from kinematics.forward import forward_kinematics
    blind = forward_kinematics(geom, alloc.lengths_from_carriages(s_meas + (s_cmd - s_drive)), q).residual_mm
    seen = forward_kinematics(geom, alloc.lengths_from_carriages(s_meas + (s_cmd - s_cmd)), q).residual_mm
    assert blind < 1e-6 < 0.03 < seen

    traj = demo_stride(SHIPPED, 3.0, 0.01)
    at = _fastest(SHIPPED, traj, 13, 0.01)
    fired: dict[str, int] = {}

    def hook(rig, runner, k):
        m = runner.master
        if "wrapped" not in fired:
            fired["wrapped"] = 1
            exchange = m.exchange

            def garbled(*a, **kw):
                res = exchange(*a, **kw)
                res.following_errors = np.random.default_rng(len(fired)).integers(-10**6, 10**6, len(res.positions))
                return res
            m.exchange = garbled
        if "k" not in fired and k > 0 and runner.tau_s - runner.null_offset_until_s >= at:
            fired["k"] = k
            rig.net.inject(FaultSpec.parse(f"node=13,kind=jump,counts={JUMP_COUNTS}"))
    res, _, lines = run_on_rig(SHIPPED, traj, rig_hooks=[hook])
    assert res.reason is not None and res.reason.cause == "fk_residual" and res.reason.node == 13, lines[-1]
    assert res.stats.trip_cycle - fired["k"] <= JUMP_SYNCS
    assert np.max(np.asarray(res.stats.record.residual_comp_mm)[:fired["k"]]) < 0.001   # garbage changed nothing
