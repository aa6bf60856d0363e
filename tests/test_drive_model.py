"""The CSP drive model (drivers/drive_model.py) end to end: the simulated drive's sampled response for
every structure (interpolation none/linear × delay 0/1/2 × τ 0/5/20 ms, with and without velocity
feed-forward, at 10 and 40 ms SYNC) matches an independent closed form; the lag model with the same
structure predicts what the simulator reports along a stride; a stride on drives unlike the shipped
model runs clean when the YAML describes them (without feed-forward: their leads are too far apart for
it) and is stopped in the ramp-in when it does not; the YAML keys, the
`--dynamics` SPEC and their errors."""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import yaml

import drivers.sim.objects as ob
from bridge.allocation import Allocator
from bridge.config import default_config_path, load_config, parse_config
from bridge.demo import run_on_rig
from bridge.errors import ConfigError
from bridge.residual import LagModel
from bridge.trajectories import demo_stride
from bridge.windows import WindowError
from drivers import cia402 as c, protocol as p
from drivers.cia402 import State
from drivers.drive_model import DriveModel
from drivers.sim.dynamics import DynamicsSpec
from drivers.sim.testing import COUNTS_PER_MM, Rig, default_params
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from tools.cli import main

STRUCTURES = [DriveModel(lag_s=tau, delay_periods=d, interpolation=i)
              for i, d, tau in itertools.product(("none", "linear"), (0, 1, 2), (0.0, 0.005, 0.02))]
VMAX_MM_S, AMAX_MM_S2 = 250.0, 5000.0


# --------------------------------------------------------------------------- independent reference

def _step(s: np.ndarray, tau: float) -> np.ndarray:
    """Response of τ·ẋ + x = u to a unit step of u at s = 0 (0 at s <= 0: sampled before it acts)."""
    if tau == 0:
        return (s > 1e-12).astype(float)
    return np.where(s > 0, 1.0 - np.exp(-np.maximum(s, 0.0) / tau), 0.0)


def _ramp(s: np.ndarray, tau: float, T: float) -> np.ndarray:
    """Response to u rising linearly from 0 to 1 over [0, T] and staying there (difference of two ramps)."""
    def r(x: np.ndarray) -> np.ndarray:
        x = np.maximum(x, 0.0)
        return (x - tau * (1.0 - np.exp(-x / tau))) / T if tau > 0 else x / T
    return r(s) - r(s - T)


def reference(targets: np.ndarray, T: float, m: DriveModel) -> np.ndarray:
    """Positions sampled at SYNC k = 0..n−1 by superposition of each target step's closed-form response:
    target i (latched at SYNC i) moves the demand over [(i+d)·T, (i+d+1)·T]; with feed-forward the loop
    also gets τ·(its velocity Δ/T) over that period. At rest at targets[0] before."""
    n = len(targets)
    delta = np.diff(targets, prepend=targets[0])                    # Δ_i, i = 0..n−1
    t = np.arange(n)[:, None] * T                                   # sample times
    start = (np.arange(n)[None, :] + m.delay_periods) * T           # where target i's period starts
    s = t - start
    demand = _ramp(s, m.lag_s, T) if m.linear else _step(s, m.lag_s)
    if m.velocity_feed_forward:
        demand = demand + m.lag_s / T * (_step(s, m.lag_s) - _step(s - T, m.lag_s))
    return targets[0] + demand @ delta


# --------------------------------------------------------------------------- the simulator

def _rig(models: list[DriveModel], T: float) -> Rig:
    params = default_params(range(1, len(models) + 1))
    for n, m in enumerate(models, start=1):
        params[n].with_model(m)
    rig = Rig(params, sync_period=T)
    for d in rig.drives.values():            # what the master configures: 0x60C2 = the SYNC period
        d.interp_mantissa, d.interp_exponent = int(round(T * 1e3)), -3
        d.following_error_window = 0xFFFFFFFF
    return rig


def _run_sim(rig: Rig, targets: np.ndarray) -> np.ndarray:
    """Enable CSP on every drive, then latch targets[k] (counts, one column per node) at SYNC k and
    return what each TPDO1 reports at that SYNC (counts)."""
    nodes = sorted(rig.drives)
    for d in rig.drives.values():
        assert d.write_value(ob.ENTRIES[(0x6060, 0)], 8) == 0          # modes of operation: CSP
    rig.nmt(p.NmtCommand.START)
    pos = {n: rig.drives[n].position_actual for n in nodes}
    rig.sync({n: (c.CW_SHUTDOWN, pos[n]) for n in nodes})
    rig.sync({n: (c.CW_ENABLE_OPERATION, pos[n]) for n in nodes})
    out = np.empty(targets.shape)
    for k, row in enumerate(targets):
        replies = rig.tpdo1(rig.sync({n: (c.CW_ENABLE_OPERATION, int(row[j])) for j, n in enumerate(nodes)}))
        for j, n in enumerate(nodes):
            sw, out[k, j] = replies[n]
            assert c.decode_statusword(sw) is State.OPERATION_ENABLED
    return out


def _probe_targets(T: float, n: int, start: float) -> np.ndarray:
    """A small step at SYNC 5, then a smooth bell within the speed and acceleration limits (counts)."""
    k = np.arange(n)
    step = np.where(k >= 5, 2000.0, 0.0)
    t = np.clip((k - 25) * T, 0.0, None)
    w = 2 * np.pi / 1.2
    bell = np.where(t < 1.2, 0.5 * (1 - np.cos(w * t)), 0.0) * 0.9 * VMAX_MM_S * COUNTS_PER_MM / w * 2
    return np.rint(start + step + bell)


@pytest.mark.parametrize("vff", [False, True], ids=["vff-off", "vff-on"])
@pytest.mark.parametrize("T", [0.01, 0.04], ids=["10ms", "40ms"])
def test_sim_sampled_response_matches_the_closed_form(T: float, vff: bool) -> None:
    models = [DriveModel(m.lag_s, m.delay_periods, m.interpolation, vff) for m in STRUCTURES]
    with _rig(models, T) as rig:
        start = rig.drives[1].position_actual
        n = 25 + int(round(1.6 / T))
        tgt = np.tile(_probe_targets(T, n, start)[:, None], (1, len(models)))
        got = _run_sim(rig, tgt)
    worst = 0.0
    for j, m in enumerate(models):
        ref = reference(tgt[:, j], T, m)
        # the step latched at SYNC 5 shows first at SYNC 5 + d + 1, never at SYNC 5 itself
        first = int(np.flatnonzero(got[:, j] != start)[0])
        assert first == 5 + m.delay_periods + 1, (m.describe(), first)
        err = np.abs(got[:, j] - ref)
        worst = max(worst, float(err.max()))
        assert err.max() <= 0.5 + 1e-6, (m.describe(), int(err.argmax()), float(err.max()))
        # and the model's own step response is the same closed form
        sr = m.step_response(T, 8)
        np.testing.assert_allclose(sr, reference(np.r_[0.0, np.ones(9)], T, m)[1:], atol=1e-12)
    print(f"T {T * 1e3:g} ms vff {vff}: sim vs closed form max {worst:.3f} counts (rounding)")


def test_set_model_changes_a_running_drive() -> None:
    with _rig([DriveModel()], 0.01) as rig:
        start = rig.drives[1].position_actual
        rig.drives[1].set_model(DriveModel(0.0, 2, "none"))
        got = _run_sim(rig, np.r_[np.full(3, start), np.full(6, start + 500)][:, None])[:, 0]
    assert got.tolist() == [start] * 6 + [start + 500] * 3      # latched at SYNC 3, shown at 3 + 2 + 1


# --------------------------------------------------------------------------- the lag model

def _stride_targets_mm(T: float) -> np.ndarray:
    """Carriage targets of the demo stride (IK + allocation, 16 columns), relative to its start, then a
    15 mm step that runs into the speed limit, held 0.5 s."""
    cfg = load_config(None)
    traj = demo_stride(cfg, 3.0, T)
    t = np.arange(0.0, traj.duration, T)
    s = Allocator.from_config(cfg).allocate(inverse_kinematics(Geometry.from_dict(cfg.geometry), traj.sample(t)))
    s = s - s[0]
    hold = np.repeat(s[-1:] + 15.0, int(round(0.5 / T)), axis=0)
    return np.vstack((s, hold))


@pytest.mark.parametrize("vff", [False, True], ids=["vff-off", "vff-on"])
@pytest.mark.parametrize("T", [0.01, 0.04], ids=["10ms", "40ms"])
def test_lag_model_predicts_the_simulator_along_a_stride(T: float, vff: bool) -> None:
    models = [DriveModel(m.lag_s, m.delay_periods, m.interpolation, vff) for m in STRUCTURES]
    s = _stride_targets_mm(T)
    cols = np.arange(len(models)) % s.shape[1]
    with _rig(models, T) as rig:
        start = rig.drives[1].position_actual
        tgt = np.rint(start + s[:, cols] * COUNTS_PER_MM)
        got = _run_sim(rig, tgt) / COUNTS_PER_MM
    lag = LagModel.for_drives(models, T, np.full(len(models), VMAX_MM_S), np.full(len(models), AMAX_MM_S2))
    lag.reset(np.full(len(models), start / COUNTS_PER_MM))
    pred = np.array([lag.step(row / COUNTS_PER_MM).copy() for row in tgt])
    err = np.abs(pred - got).max(axis=0)
    speed = np.abs(np.diff(tgt, axis=0)).max() / COUNTS_PER_MM / T
    assert speed > VMAX_MM_S        # the step asks for more than the limit: the limiter is in the test
    for j, m in enumerate(models):
        assert err[j] < 0.001, (m.describe(), float(err[j]))
    print(f"T {T * 1e3:g} ms vff {vff}: lag model vs sim per structure max "
          + ", ".join(f"{m.interpolation[0]}{m.delay_periods}/{m.lag_s * 1e3:g}ms {e * 1e3:.3f} µm"
                      for m, e in zip(models, err)))


def test_lag_model_identifies_periods_drives_of_any_structure_ran_alone() -> None:
    """A SYNC gap mid-motion: the simulated drives run interpolation periods of their own (holding the
    last target, their queue of pending targets moving on); `step_after_gap` finds how many, per drive."""
    T = 0.01
    models = STRUCTURES
    n = len(models)
    with _rig(models, T) as rig:
        start = rig.drives[1].position_actual
        ramp = np.rint(start + np.minimum(np.arange(60), 40)[:, None] * 0.8 * np.linspace(0.5, 1.0, n) * COUNTS_PER_MM)
        got = _run_sim(rig, ramp[:30]) / COUNTS_PER_MM
        lag = LagModel.for_drives(models, T, np.full(n, VMAX_MM_S), np.full(n, AMAX_MM_S2))
        lag.reset(np.full(n, start / COUNTS_PER_MM))
        for row in ramp[:30]:
            lag.step(row / COUNTS_PER_MM)
        np.testing.assert_allclose(lag.actual, got[-1], atol=1e-3)
        t_before = {node: d.motion_time for node, d in rig.drives.items()}
        rig.step(3.5 * T)                    # no SYNC for 4.5 periods: the drives run alone
        ran = [round((rig.drives[node].motion_time - t_before[node]) / T) for node in sorted(rig.drives)]
        nodes = sorted(rig.drives)
        replies = rig.tpdo1(rig.sync({node: (c.CW_ENABLE_OPERATION, int(ramp[30, j])) for j, node in enumerate(nodes)}))
        meas = np.array([replies[node][1] for node in nodes]) / COUNTS_PER_MM
    pred = lag.step_after_gap(ramp[30] / COUNTS_PER_MM, 6, meas, np.ones(n, dtype=bool))
    assert set(ran) == {3}, ran
    # with a lag the count shows in the position; a pure delay has caught up after d + 1 of them (any
    # larger count predicts the same: the fewest is kept)
    lagging = np.array([m.lag_s > 0 for m in models])
    assert (lag.extra_periods[lagging] == 3).all(), lag.extra_periods
    assert (lag.extra_periods[~lagging] <= np.array([m.delay_periods for m in models])[~lagging] + 1).all()
    assert np.abs(pred - meas).max() < 0.001


def test_lag_model_snapshot_restore_takes_a_step_back() -> None:
    m = LagModel.for_drives([DriveModel(0.01, 2, "none", True), DriveModel(0.02, 0)], 0.01, [250.0] * 2, [5e3] * 2)
    m.reset(np.zeros(2))
    for k in range(5):
        m.step(np.full(2, 0.3 * k))
    snap = m.snapshot()
    a = m.step(np.full(2, 2.0)).copy()
    m.step(np.full(2, 9.0))
    m.restore(snap)
    np.testing.assert_array_equal(m.step(np.full(2, 2.0)), a)
    assert len(m.history) == 4


# --------------------------------------------------------------------------- a session on the rig

SPEC = "tau_ms=8..25,delay=1,interp=linear,vff=off;9-16:interp=none,delay=2"


def _matching_config(tmp_path: Path):
    """The shipped YAML with carriages.defaults/overrides describing the drives SPEC makes."""
    doc = yaml.safe_load(default_config_path().read_text())
    nodes = sorted(int(n) for n in doc["carriages"]["rope_of_node"])
    doc["carriages"]["defaults"].update(delay_periods=1, interpolation="linear", velocity_feed_forward=False)
    taus = [(8.0 + 17.0 * i / (len(nodes) - 1)) / 1e3 for i in range(len(nodes))]   # as SPEC spreads them
    doc["carriages"]["overrides"] = {n: {"lag_s": float(t), **({"interpolation": "none", "delay_periods": 2}
                                                               if n >= 9 else {})} for n, t in zip(nodes, taus)}
    path = tmp_path / "matching.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return load_config(path)


def test_stride_on_other_drives_runs_clean_with_their_model_and_trips_without(tmp_path: Path) -> None:
    T = 0.04
    right = _matching_config(tmp_path)
    shipped = load_config(None)
    rig_models = DynamicsSpec.parse(SPEC).apply({c.node: c.drive for c in shipped.carriage_list})
    assert all(rig_models[c.node] == c.drive for c in right.carriage_list)
    assert any(rig_models[c.node] != c.drive for c in shipped.carriage_list)

    # with feed-forward their held targets would be mm apart on a master loss: refused before motion
    with pytest.raises(WindowError, match=r"^feed-forward leads [\d.]+–[\d.]+ ms: on a master loss the drives' last "
                                         r"targets are [\d.]+ mm of rope from one pose"):
        run_on_rig(right, demo_stride(right, 3.0, T), period_s=T, dynamics=SPEC)
    res, rig, lines = run_on_rig(right, demo_stride(right, 3.0, T), period_s=T, dynamics=SPEC, feed_forward=False)
    s = res.summary
    assert res.exit_code == 0 and res.reason is None, lines[-3:]
    assert s["peak_carriage_fraction"] >= 0.8
    assert s["following_max_mm"] < 0.001 and s["residual_comp_max_mm"] < 0.01, s
    print(f"matching model: 0 alarms, following max {s['following_max_mm'] * 1e3:.3f} µm, "
          f"compensated residual max {s['residual_comp_max_mm'] * 1e3:.3f} µm")

    res, rig, lines = run_on_rig(shipped, demo_stride(shipped, 3.0, T), period_s=T, dynamics=SPEC)
    assert res.exit_code != 0 and res.reason is not None
    assert res.reason.cause == "model_mismatch" and "later than its model" in res.reason.detail, str(res.reason)
    assert max(res.stats.record.tau_s) < res.ramp_s      # stopped in the ramp-in, before the trajectory
    res, rig, lines = run_on_rig(shipped, demo_stride(shipped, 3.0, T), period_s=T, dynamics=SPEC, feed_forward=False)
    assert res.exit_code != 0 and res.reason is not None
    assert res.reason.cause in ("following_error", "fk_residual", "model_mismatch"), str(res.reason)
    print(f"shipped model: {res.reason}")


def test_shipped_model_runs_clean_at_40ms_on_the_default_drives() -> None:
    """The shipped YAML describes the default simulated drive (τ 20 ms, delay 0, linear, no
    feed-forward: a target latched at SYNC k shows at k+1) at a 40 ms SYNC too."""
    cfg = load_config(None)
    assert {c.drive for c in cfg.carriage_list} == {DriveModel()}
    res, rig, lines = run_on_rig(cfg, demo_stride(cfg, 3.0, 0.04), period_s=0.04)
    assert res.exit_code == 0 and res.reason is None, lines[-3:]
    assert res.summary["following_max_mm"] < 0.001


# --------------------------------------------------------------------------- YAML, equivalence, SPEC

def _error(tmp_path: Path, edit) -> str:
    doc = yaml.safe_load(default_config_path().read_text())
    edit(doc)
    with pytest.raises(ConfigError) as info:
        parse_config(yaml.safe_dump(doc, sort_keys=False), file="robot.yaml")
    msg = str(info.value)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize("where,key,value,needle", [
    ("defaults", "delay_periods", 3, "carriages.defaults.delay_periods: must be <= 2"),
    ("defaults", "delay_periods", -1, "carriages.defaults.delay_periods: must be >= 0"),
    ("defaults", "delay_periods", 0.5, "carriages.defaults.delay_periods: expected an integer"),
    ("defaults", "interpolation", "cubic", "carriages.defaults.interpolation: 'cubic' is not one of none, linear"),
    ("defaults", "velocity_feed_forward", "on", "carriages.defaults.velocity_feed_forward: expected true or false"),
    ("defaults", "lag_s", 0.5, "carriages.defaults.lag_s: must be <= 0.1"),
    ("overrides", "delay_periods", 7, "carriages.overrides.3.delay_periods: must be <= 2"),
    ("overrides", "interpolaton", "none", "did you mean 'interpolation'"),
])
def test_drive_model_keys_are_validated(tmp_path: Path, where: str, key: str, value, needle: str) -> None:
    def edit(doc):
        if where == "defaults":
            doc["carriages"]["defaults"][key] = value
        else:
            doc["carriages"]["overrides"] = {3: {key: value}}
    assert needle in _error(tmp_path, edit)


def test_drive_model_keys_default_and_override(tmp_path: Path) -> None:
    doc = yaml.safe_load(default_config_path().read_text())
    doc["carriages"]["overrides"] = {5: {"delay_periods": 2, "interpolation": "none", "velocity_feed_forward": True}}
    cfg = parse_config(yaml.safe_dump(doc, sort_keys=False), file="robot.yaml")
    assert cfg.carriage(5).drive == DriveModel(0.02, 2, "none", True)
    assert cfg.carriage(6).drive == DriveModel()
    # either structure of an equivalent pair is accepted, and they predict the same
    doc["carriages"]["defaults"].update(lag_s=0.0, interpolation="none", velocity_feed_forward=True)
    cfg0 = parse_config(yaml.safe_dump(doc, sort_keys=False), file="robot.yaml")
    assert cfg0.carriage(1).drive.equivalent(DriveModel(0.0, 0, "linear"))
    assert DriveModel(0.02, 1, "linear", True).equivalent(DriveModel(0.0, 1))
    assert not DriveModel(0.02, 1).equivalent(DriveModel(0.02, 0))
    tgt = np.r_[np.zeros(3), np.linspace(0, 5, 20), np.full(10, 5.0)]
    np.testing.assert_allclose(DriveModel(0.0, 1, "none", True).respond(tgt, 0.01),
                               DriveModel(0.0, 1, "linear").respond(tgt, 0.01), atol=1e-12)
    np.testing.assert_allclose(DriveModel(0.02, 1, "linear", True).respond(tgt, 0.01),
                               DriveModel(0.0, 1).respond(tgt, 0.01), atol=1e-12)


def test_dynamics_spec_spreads_and_overrides() -> None:
    base = {n: DriveModel() for n in range(1, 17)}
    got = DynamicsSpec.parse("tau_ms=10..25,delay=1; 3:tau_ms=12,vff=on ;9-16:interp=none").apply(base)
    assert got[1] == DriveModel(0.010, 1) and got[16].lag_s == pytest.approx(0.025)
    assert got[2].lag_s == pytest.approx(0.011)
    assert got[3] == DriveModel(0.012, 1, "linear", True)
    assert got[9].interpolation == "none" and got[8].interpolation == "linear"
    params = default_params([1, 2], dynamics="2:delay=2,interp=none")
    assert params[1].model == DriveModel() and params[2].model == DriveModel(0.02, 2, "none")


@pytest.mark.parametrize("spec,needle", [
    ("tau_ms=abc", "tau_ms 'abc' is not a number"),
    ("tau_ms=500", "must lie within 0..100 ms"),
    ("delay=3", "delay '3' must be 0..2"),
    ("interp=cubic", "interp 'cubic' must be one of none, linear"),
    ("vff=yes", "vff 'yes' must be on or off"),
    ("lag=3", "unknown key 'lag'"),
    ("3-1:delay=1", "nodes '3-1' must lie within 1..127"),
    ("delay", "'delay' is not KEY=VALUE"),
    (";", "empty SPEC"),
])
def test_bad_dynamics_spec_is_one_line(spec: str, needle: str) -> None:
    with pytest.raises(ValueError, match=None) as info:
        DynamicsSpec.parse(spec)
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_sim_cli_dynamics(capsys) -> None:
    code = main(["sim", "--interface", "virtual", "--channel", "cli-dyn", "--nodes", "1-4", "--duration", "0.05",
                 "--dynamics", "tau_ms=5..20,delay=2;4:interp=none,vff=on"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "drive model 1 τ 5 ms, delay 2, linear, vff off; 2 τ 10 ms" in err
    assert "4 τ 20 ms, delay 2, none, vff on" in err
    for argv, needle in ((["--dynamics", "delay=5"], "--dynamics 'delay=5': delay '5' must be 0..2"),
                         (["--nodes", "1-4", "--dynamics", "9:delay=1"], "node 9 is not simulated")):
        code = main(["sim", "--interface", "virtual", "--channel", "cli-dyn-bad", *argv])
        err = capsys.readouterr().err
        assert code == 2 and needle in err and err.count("\n") == 1, err
