"""The pre-flight in blocks (bridge/preflight.py `_Pass`): the same report, field for field, whatever the
block size, as the whole path checked in one block (passing, failing at each stage, fed forward, the
whole-path branches forced); and its memory bounded by the block, not by the path's length."""
from __future__ import annotations

import dataclasses
import math
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

import bridge.preflight as pf
from bridge.config import Config, default_config_path, load_config
from bridge.feedforward import FeedForward
from bridge.preflight import preflight
from bridge.trajectories import demo_stride
from kinematics.geometry import Geometry
from kinematics.tension import TensionCheck, TensionLimits, load_sets
from kinematics.trajectory import PosePath, SkatingStride
from kinematics.workspace import rope_clearances

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

T = 0.01
ONE_BLOCK = 10 ** 9
SIZES = (7, 64)      # blocks far smaller than the paths: many block boundaries, lookahead across them


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


def config_with(tmp_path: Path, edit: Any) -> Config:
    doc = yaml.safe_load(default_config_path().read_text())
    edit(doc)
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return load_config(path)


def feed_forward(cfg: Config) -> FeedForward:
    cl = cfg.carriage_list
    return FeedForward([c.drive for c in cl], T, [c.travel_mm[0] for c in cl], [c.travel_mm[1] for c in cl],
                       [c.max_speed_mm_s for c in cl], [c.max_accel_mm_s2 for c in cl])


def same(a: Any, b: Any, path: str = "report") -> None:
    """Equal field for field (NaN equal to NaN, dicts in the same order), the wall time aside."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            if f.name != "seconds":
                same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, dict):
        assert list(a) == list(b), (path, list(a), list(b))
        for k in a:
            same(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert (math.isnan(a) and math.isnan(b)) or a == b, (path, a, b)
    else:
        assert a == b, (path, a, b)


def blocked_vs_whole(monkeypatch: pytest.MonkeyPatch, *args: Any, **kw: Any) -> pf.PreflightReport:
    """The report in one block and at each of SIZES: all the same; returns the one-block report."""
    monkeypatch.setattr(pf, "BLOCK_SAMPLES", ONE_BLOCK)
    whole = preflight(*args, **kw)
    for size in SIZES:
        monkeypatch.setattr(pf, "BLOCK_SAMPLES", size)
        same(whole, preflight(*args, **kw), f"report at {size} samples a block")
    return whole


def test_a_passing_stride_fed_forward_is_the_same_in_blocks(cfg: Config, monkeypatch: pytest.MonkeyPatch) -> None:
    ff = feed_forward(cfg)
    r = blocked_vs_whole(monkeypatch, cfg, demo_stride(cfg, 3.0, T), T, sent=ff.apply,
                         sent_lead_s=float(np.mean(ff.leads_s)))
    assert r.ok and r.samples == r.samples_checked > 4 * max(SIZES)
    assert r.held is not None and r.held.inconsistency_mm > 0 and r.quick_stop is not None
    assert r.exact_checks > 0 and r.min_gate_margin_n > 0
    assert ff.u_prev is None          # the inverse's own state is left as it was


def test_first_failures_of_each_stage_are_the_same_in_blocks(tmp_path: Path, cfg: Config,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    stride = SkatingStride(strides=1)
    slow = config_with(tmp_path, lambda d: d["carriages"]["defaults"].update(max_speed_mm_s=150.0,
                                                                            max_accel_mm_s2=500.0))
    r = blocked_vs_whole(monkeypatch, slow, stride, T)
    assert {"carriage_speed", "carriage_accel"} <= set(r.first_failures) and 0 < r.samples_checked < r.samples
    r = blocked_vs_whole(monkeypatch, slow, stride, T, sent=feed_forward(slow).apply)   # the cut-off's tail
    assert not r.ok and r.held is not None
    heavy = config_with(tmp_path, lambda d: d["loads"]["athlete"].update(mass_kg=600.0))
    r = blocked_vs_whole(monkeypatch, heavy, stride, T)
    assert "tension" in r.first_failures
    geom = Geometry.from_dict(cfg.geometry)
    t = np.minimum(T * np.arange(pf._sample_count(stride.duration, T, 0.0)), stride.duration)
    limit = float(np.percentile(rope_clearances(geom, stride.sample(t)).min(axis=1), 30))   # not the first sample
    close = config_with(tmp_path, lambda d: d.update(clearance_mm=limit))
    r = blocked_vs_whole(monkeypatch, close, stride, T)
    assert "clearance" in r.first_failures and r.min_clearance_mm >= limit and r.samples_checked > 0
    out = PosePath([(0.0, 0, 1500.0, 0, 0, 0), (450.0, 0, 1500.0, 0, 0, 0)], dwell_s=0.2)
    r = blocked_vs_whole(monkeypatch, cfg, out, T)
    assert list(r.first_failures)[0] == "workspace" and r.samples_checked > 10
    r = blocked_vs_whole(monkeypatch, cfg, stride, T, t0=2.0)                  # a step from rest at t0
    assert r.failure is not None and r.failure[0] == 2.0
    assert blocked_vs_whole(monkeypatch, cfg, stride, T, t0=2.0, from_rest=False).ok


def _smallest_fast_margin(cfg: Config, traj: Any) -> tuple[int, np.ndarray]:
    geom = Geometry.from_dict(cfg.geometry)
    n = pf._sample_count(traj.duration, T, 0.0)
    q = traj.sample(np.minimum(T * np.arange(n), traj.duration))
    sets, limits = load_sets(geom, cfg.loads), TensionLimits.from_dict(cfg.tension)
    gate = np.min([TensionCheck(geom, ls, limits).margins(q) for ls in sets.values() if ls.gate], axis=0)
    k = int(np.argmin(gate))
    return k, q[k]


@pytest.mark.parametrize("exact_there", [-3.0, 0.25])
def test_the_smallest_margins_exact_check_is_in_order(cfg: Config, monkeypatch: pytest.MonkeyPatch,
                                                      exact_there: float) -> None:
    """The exact check at the path's smallest fast margin (known only at its end): a negative one stops the
    check there as in order (the blocks after it run again), a positive one is the figure."""
    traj = demo_stride(cfg, 3.0, T)
    k, qk = _smallest_fast_margin(cfg, traj)
    assert k % 5 and 0 < k < 250            # off the every-5th grid, and not the last sample: only it checks k
    real = pf.wrench_feasibility

    def forced(geom: Any, pose: Any, load_set: Any, limits: Any) -> Any:
        res = real(geom, pose, load_set, limits)
        return dataclasses.replace(res, margin_n=exact_there) if np.array_equal(np.asarray(pose), qk) else res
    monkeypatch.setattr(pf, "wrench_feasibility", forced)
    r = blocked_vs_whole(monkeypatch, cfg, traj, T)
    if exact_there < 0:
        assert r.failure is not None and r.failure[0] == pytest.approx(k * T) and r.samples_checked == k
        assert f"tension margin {exact_there:.2f} N" in r.failure[1]
    else:
        assert r.ok and r.min_gate_margin_n == exact_there


def test_memory_is_the_blocks_not_the_paths(cfg: Config, monkeypatch: pytest.MonkeyPatch) -> None:
    """Four times the path, the same peak of allocations (the whole-path pass grew with it, ~1.2 kB a sample)."""
    monkeypatch.setattr(pf, "BLOCK_SAMPLES", 128)
    monkeypatch.setattr(pf, "FINAL_BLOCK", 256)
    peaks = []
    for duration in (6.0, 24.0):
        traj = demo_stride(cfg, duration, T)
        tracemalloc.start()
        try:
            r = preflight(cfg, traj, T, exact_every_s=2.0)
            peaks.append(tracemalloc.get_traced_memory()[1])
        finally:
            tracemalloc.stop()
        assert r.ok
    growth = peaks[1] - peaks[0]
    assert growth < 0.25 * peaks[0], peaks
    assert growth < 0.2 * 1800 * 1200, peaks     # 1,800 samples more: far less than a whole-path pass's 2.2 MB
