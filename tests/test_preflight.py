"""Pre-flight of whole trajectories (bridge/preflight.py): a good stride passes, each failure kind is caught
at its first failing SYNC sample, which an independent per-sample loop finds too."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from bridge.allocation import AllocationError, Allocator
from bridge.config import Config, default_config_path, load_config
from bridge.errors import UserError
from bridge.preflight import PreflightError, preflight
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.tension import TensionLimits, gated_load_set, load_sets, wrench_feasibility
from kinematics.trajectory import PosePath, SkatingStride
from kinematics.workspace import rope_clearances

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

T = 0.01
CENTRE = (0.0, 0.0, 1500.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


@pytest.fixture(scope="module")
def geom(cfg: Config) -> Geometry:
    return Geometry.from_dict(cfg.geometry)


@pytest.fixture(scope="module")
def stride() -> SkatingStride:
    return SkatingStride(strides=1)            # 6 s, 601 samples at 10 ms


def config_with(tmp_path: Path, edit: Any) -> Config:
    """The default YAML after `edit(doc)`, written to a temp file and loaded like a user's file."""
    doc = yaml.safe_load(default_config_path().read_text())
    edit(doc)
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return load_config(path)


def grid(traj: Any, period: float = T) -> np.ndarray:
    """SYNC times 0, T, … up to the end (the oracle's own grid)."""
    n = int(np.ceil(traj.duration / period - 1e-9)) + 1
    return np.minimum(np.arange(n) * period, traj.duration)


def first_time(times: np.ndarray, fails: Any) -> float | None:
    """Oracle: the first time for which fails(k) is true, one sample at a time."""
    for k in range(len(times)):
        if fails(k):
            return float(times[k])
    return None


class ConstantVelocityZ:
    """A test trajectory moving straight up at `speed` mm/s from its first sample to its last."""

    def __init__(self, speed: float, duration: float = 1.0) -> None:
        self.speed, self.duration = speed, duration

    def sample(self, t: np.ndarray) -> np.ndarray:
        t = np.clip(np.atleast_1d(t), 0, self.duration)
        q = np.tile(np.array([0.0, 0.0, 1400.0, 0, 0, 0]), (len(t), 1))
        q[:, 2] += self.speed * t
        return q

    def sample_velocity(self, t: np.ndarray) -> np.ndarray:
        v = np.zeros((len(np.atleast_1d(t)), 6))
        v[:, 2] = self.speed
        return v


# --------------------------------------------------------------------------- a good stride

def test_good_stride_passes_with_figures_in_range(cfg: Config, stride: SkatingStride) -> None:
    r = preflight(cfg, stride, T)
    assert r.ok and r.failure is None and r.first_failures == {}
    r.raise_if_failed()
    assert r.samples == r.samples_checked == len(grid(stride))
    assert 0 < r.peak_rope_speed_mm_s <= cfg.ropes["max_speed_mm_s"]
    assert 0 < r.peak_carriage_speed_fraction <= 1 and 0 < r.peak_carriage_accel_fraction <= 1
    assert set(r.carriage_speed_by_node) == set(cfg.nodes)
    assert max(r.carriage_speed_fraction_by_node.values()) == pytest.approx(r.peak_carriage_speed_fraction)
    assert r.min_gate_margin_n > 0 and all(r.min_margin_n[s] > 0 for s in r.gated_sets)
    assert "gravity" in r.gated_sets and "push" in r.min_margin_n and "push" not in r.gated_sets
    assert r.min_clearance_mm >= cfg.clearance_mm
    assert r.exact_checks >= len(grid(stride)) // 5 and r.exact_vs_fast_n < 1e-3
    assert r.seconds > 0 and "passed" in r.summary()


def test_stride_figures_agree_with_analytic_speeds(cfg: Config, geom: Geometry, stride: SkatingStride) -> None:
    """Finite differences at the SYNC period match the analytic (Jacobian) speeds: no carriage saturates
    on the stride, so each carriage moves at a quarter of its rope's speed."""
    r = preflight(cfg, stride, T)
    lo, hi = cfg.carriage_list[0].travel_mm
    assert all(lo < a and b < hi for a, b in r.travel_used_mm.values())
    assert r.peak_carriage_speed_mm_s == pytest.approx(r.peak_rope_speed_mm_s / 4, rel=2e-3)
    assert r.carriage_speed_fd_vs_analytic_mm_s < 0.1
    # the rope speed peak, found independently by central differences of IK
    t = grid(stride)
    h = 1e-4
    l_dot = (inverse_kinematics(geom, stride.sample(t + h)) - inverse_kinematics(geom, stride.sample(t - h))) / (2 * h)
    assert r.peak_rope_speed_mm_s == pytest.approx(np.abs(l_dot).max(), rel=1e-3)


def test_t0_starts_the_check_later(cfg: Config, stride: SkatingStride) -> None:
    """From t0 = 2 s the stride is already moving: a step from rest there is refused, unless the
    caller says the platform is already moving with it (from_rest=False)."""
    r = preflight(cfg, stride, T, t0=2.0, from_rest=False)
    assert r.ok and r.t0 == 2.0
    assert r.samples == round((stride.duration - 2.0) / T) + 1
    moving = preflight(cfg, stride, T, t0=2.0)
    assert moving.failure is not None and moving.failure[0] == 2.0 and "accel" in moving.failure[1]


# --------------------------------------------------------------------------- failures, first time each

def test_pose_leaving_the_workspace(cfg: Config) -> None:
    path = PosePath([CENTRE, (450.0, 0, 1500.0, 0, 0, 0)], dwell_s=0.2)
    t = grid(path)
    expected = first_time(t, lambda k: path.sample(t[k])[0, 0] > cfg.workspace["x_mm"][1])
    r = preflight(cfg, path, T)
    assert not r.ok and expected is not None and 0.2 < expected
    assert r.failure[0] == pytest.approx(expected)
    assert r.failure[1].startswith(f"t={expected:.3f} s: pose x=")
    assert "outside workspace x_mm [-300, 300]" in r.failure[1]
    assert r.samples_checked == round(expected / T)


def test_pose_outside_at_start_names_the_key(cfg: Config) -> None:
    r = preflight(cfg, PosePath([(450.0, 0, 1500.0, 0, 0, 0)], dwell_s=0.5), T)
    assert r.failure == (0.0, "t=0.000 s: pose x=450.0 mm outside workspace x_mm [-300, 300]")
    with pytest.raises(PreflightError) as err:
        r.raise_if_failed()
    assert isinstance(err.value, UserError) and err.value.time_s == 0.0
    assert "\n" not in str(err.value) and "x=450.0 mm" in str(err.value)


def test_tilt_outside_the_angle_limit(cfg: Config) -> None:
    path = PosePath([CENTRE, (0, 0, 1500.0, 0, 0.4, 0)], dwell_s=0.2, max_rate_rad_s=0.5)
    t = grid(path)
    expected = first_time(t, lambda k: path.sample(t[k])[0, 4] > cfg.workspace["angle_rad"])
    r = preflight(cfg, path, T)
    assert r.failure[0] == pytest.approx(expected)
    a = cfg.workspace["angle_rad"]
    assert "pose beta=" in r.failure[1] and f"angle_rad [{-a:g}, {a:g}]" in r.failure[1]


def test_rope_too_fast(cfg: Config, geom: Geometry) -> None:
    path = PosePath([(0, 0, 1250.0, 0, 0, 0), (0, 0, 1750.0, 0, 0, 0)], dwell_s=0.2, max_speed_mm_s=1500.0)
    t = grid(path)
    h = 1e-5
    def speed(k: int) -> np.ndarray:
        return np.abs(inverse_kinematics(geom, path.sample(t[k] + h))
                      - inverse_kinematics(geom, path.sample(t[k] - h))) / (2 * h)
    limit = cfg.ropes["max_speed_mm_s"]
    expected = first_time(t, lambda k: speed(k).max() > limit)
    r = preflight(cfg, path, T)
    assert expected is not None and r.failure[0] == pytest.approx(expected)
    rope = int(np.argmax(speed(round(expected / T)))) + 1
    assert f"rope {rope} speed" in r.failure[1] and r.failure[1].endswith(f"mm/s > {limit:g} mm/s")
    assert list(r.first_failures) == ["rope_speed"]


def _carriage_steps(cfg: Config, geom: Geometry, traj: Any) -> tuple[np.ndarray, np.ndarray]:
    """Oracle: times and carriage targets, allocated one sample at a time."""
    t = grid(traj)
    alloc = Allocator.from_config(cfg)
    s = np.array([alloc.allocate(inverse_kinematics(geom, traj.sample(tk)[0])) for tk in t])
    return t, s


def test_carriage_too_fast(tmp_path: Path, geom: Geometry, stride: SkatingStride) -> None:
    cfg = config_with(tmp_path, lambda d: d["carriages"]["defaults"].update(max_speed_mm_s=150.0))
    t, s = _carriage_steps(cfg, geom, stride)
    v = np.vstack([np.zeros((1, 16)), np.diff(s, axis=0) / T])
    expected = first_time(t, lambda k: np.abs(v[k]).max() > 150.0)
    r = preflight(cfg, stride, T)
    assert expected is not None and r.failure[0] == pytest.approx(expected)
    node = cfg.nodes[int(np.argmax(np.abs(v[round(expected / T)])))]
    assert f"carriage node {node} speed" in r.failure[1] and r.failure[1].endswith("> 150 mm/s")


def test_carriage_accel_too_high(tmp_path: Path, geom: Geometry, stride: SkatingStride) -> None:
    cfg = config_with(tmp_path, lambda d: d["carriages"]["defaults"].update(max_accel_mm_s2=500.0))
    t, s = _carriage_steps(cfg, geom, stride)
    a = np.zeros_like(s)
    a[1:-1] = (s[2:] - 2 * s[1:-1] + s[:-2]) / T**2
    expected = first_time(t, lambda k: np.abs(a[k]).max() > 500.0)
    r = preflight(cfg, stride, T)
    assert expected is not None and r.failure[0] == pytest.approx(expected)
    assert "accel" in r.failure[1] and r.failure[1].endswith("> 500 mm/s²")


def test_limits_at_the_measured_peak_are_no_false_alarm(tmp_path: Path, cfg: Config, stride: SkatingStride) -> None:
    """A limit equal to the trajectory's own peak passes (rounding gives no false alarm); 1 % below fails."""
    r = preflight(cfg, stride, T)
    v, a = r.peak_carriage_speed_mm_s, r.peak_carriage_accel_mm_s2

    def limits(vmax: float, amax: float) -> Config:
        return config_with(tmp_path,
                           lambda d: d["carriages"]["defaults"].update(max_speed_mm_s=vmax, max_accel_mm_s2=amax))
    assert preflight(limits(v, a), stride, T).ok
    assert list(preflight(limits(0.99 * v, a), stride, T).first_failures) == ["carriage_speed"]
    assert list(preflight(limits(v, 0.99 * a), stride, T).first_failures) == ["carriage_accel"]


def test_start_in_motion_is_an_accel_step(cfg: Config) -> None:
    """A trajectory already moving at t0 makes the drives jump from rest: refused at t=0 unless from_rest=False."""
    traj = ConstantVelocityZ(300.0)
    r = preflight(cfg, traj, T)
    assert r.failure is not None and r.failure[0] == 0.0 and "accel" in r.failure[1]
    assert preflight(cfg, traj, T, from_rest=False).ok


def test_travel_limit_of_a_carriage_pair(tmp_path: Path, cfg: Config, geom: Geometry, stride: SkatingStride) -> None:
    # rope 2's carriages (nodes 3, 4) get a travel that holds the centre but not the whole stride
    l2 = inverse_kinematics(geom, stride.sample(grid(stride)))[:, 1]
    need = 0.5 * (cfg.ropes["l0_mm"][1] - l2)                   # s3 + s4 each sample needs
    hi = float(need.min() + 0.6 * (need.max() - need.min())) / 2

    def short(d: dict) -> None:
        d["carriages"]["overrides"] = {3: {"travel_mm": [0.0, hi]}, 4: {"travel_mm": [0.0, hi]}}
    cfg2 = config_with(tmp_path, short)
    alloc = Allocator.from_config(cfg2)
    t = grid(stride)

    def refused(k: int) -> bool:
        try:
            alloc.allocate(inverse_kinematics(geom, stride.sample(t[k])[0]))
        except AllocationError:
            return True
        return False
    expected = first_time(t, refused)
    r = preflight(cfg2, stride, T)
    assert expected is not None and r.failure[0] == pytest.approx(expected)
    assert "rope 2 length" in r.failure[1] and "carriages 3 and 4" in r.failure[1]


def test_one_short_carriage_is_covered_by_its_partner(tmp_path: Path, stride: SkatingStride) -> None:
    """With only node 3 short, node 4 takes the rest: no travel failure, node 3 used up to its limit."""
    cfg2 = config_with(tmp_path, lambda d: d["carriages"].update(overrides={3: {"travel_mm": [0.0, 150.0]}}))
    r = preflight(cfg2, stride, T)
    assert "travel" not in r.first_failures
    assert r.travel_used_mm[3][1] == pytest.approx(150.0)
    assert r.travel_used_mm[4][1] > 150.0


def _first_infeasible(cfg: Config, geom: Geometry, traj: Any, period: float) -> float | None:
    """Oracle: first sample the gated load sets cannot hold, by linprog one sample at a time."""
    gate = gated_load_set(load_sets(geom, cfg.loads))
    limits = TensionLimits.from_dict(cfg.tension)
    t = grid(traj, period)
    return first_time(t, lambda k: not wrench_feasibility(geom, traj.sample(t[k])[0], gate, limits).feasible)


@pytest.mark.parametrize("mass_kg", [600.0, 1000.0])
def test_heavy_athlete_is_infeasible(tmp_path: Path, geom: Geometry, stride: SkatingStride, mass_kg: float) -> None:
    cfg2 = config_with(tmp_path, lambda d: d["loads"]["athlete"].update(mass_kg=mass_kg))
    expected = _first_infeasible(cfg2, geom, stride, T)
    r = preflight(cfg2, stride, T)
    assert expected is not None and r.failure[0] == pytest.approx(expected)
    assert "load set athlete not wrench-feasible" in r.failure[1]
    with pytest.raises(PreflightError, match="athlete"):
        r.raise_if_failed()
    if r.samples_checked:                   # before the failure every gated set held
        assert r.min_gate_margin_n >= 0 and r.min_margin_n["gravity"] > 0


def test_huge_tilt_is_infeasible(tmp_path: Path, geom: Geometry) -> None:
    """With the angle limit opened up (past its safety range: a deliberate override), a 0.9 rad pitch
    fails on tensions, not on the workspace box."""
    cfg2 = config_with(tmp_path, lambda d: (d["workspace"].update(angle_rad=1.2),
                                            d.update(overrides_safety=["workspace.angle_rad"])))
    path = PosePath([CENTRE, (0, 0, 1500.0, 0, 0.9, 0)], dwell_s=0.2, max_rate_rad_s=0.5)
    period = 0.02
    expected = _first_infeasible(cfg2, geom, path, period)
    r = preflight(cfg2, path, period)
    assert expected is not None and r.failure[0] == pytest.approx(expected)
    assert "not wrench-feasible" in r.failure[1] and list(r.first_failures) == ["tension"]
    assert r.min_gate_margin_n >= 0                         # over the samples before the failure


def test_rope_clearance(tmp_path: Path, geom: Geometry, stride: SkatingStride) -> None:
    t = grid(stride)
    per_sample = np.array([rope_clearances(geom, stride.sample(tk)).min() for tk in t])
    limit = float(np.percentile(per_sample, 30))          # some samples closer than this, not the first
    cfg2 = config_with(tmp_path, lambda d: d.update(clearance_mm=limit))
    expected = first_time(t, lambda k: per_sample[k] < limit)
    r = preflight(cfg2, stride, T)
    assert expected is not None and r.failure[0] == pytest.approx(expected)
    assert " mm apart < clearance_mm " in r.failure[1]
    assert r.min_clearance_mm >= limit


def test_earliest_failure_wins(tmp_path: Path, stride: SkatingStride) -> None:
    """Two problems: the reported one is whichever comes first in time."""
    cfg2 = config_with(tmp_path,
                       lambda d: (d["carriages"]["defaults"].update(max_speed_mm_s=150.0, max_accel_mm_s2=500.0)))
    r = preflight(cfg2, stride, T)
    assert {"carriage_speed", "carriage_accel"} <= set(r.first_failures)
    first = min(r.first_failures.values(), key=lambda tv: tv[0])
    assert r.failure == first
    # with only the later problem left, the report moves to its time
    later = max(r.first_failures.values(), key=lambda tv: tv[0])
    if later[0] > first[0]:
        limits = {"max_speed_mm_s": 150.0, "max_accel_mm_s2": 500.0}
        key = "max_speed_mm_s" if " speed " in first[1] else "max_accel_mm_s2"
        limits[key] = 1e6   # no limit at all: past the safety range, so a deliberate override
        cfg3 = config_with(tmp_path, lambda d: (d["carriages"]["defaults"].update(**limits),
                                                d.update(overrides_safety=[f"carriages.defaults.{key}"])))
        only = preflight(cfg3, stride, T)
        assert only.failure == later


# --------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("period", [0.0, -0.01, float("nan")])
def test_bad_period(cfg: Config, stride: SkatingStride, period: float) -> None:
    with pytest.raises(UserError, match="SYNC period"):
        preflight(cfg, stride, period)


def test_t0_past_the_end(cfg: Config, stride: SkatingStride) -> None:
    with pytest.raises(UserError, match="t0"):
        preflight(cfg, stride, T, t0=stride.duration + 1)
