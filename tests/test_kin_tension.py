"""Tensions and wrench feasibility: load sets, exact linprog vs the per-cycle null-space LP, workspace figures."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from kinematics.geometry import GRAVITY_M_S2, Geometry
from kinematics.jacobian import structure_matrix
from kinematics.tension import (
    TensionCheck,
    TensionLimits,
    gated_load_set,
    load_sets,
    tension_distribution,
    wrench_feasibility,
)
from kinematics.workspace import (
    analyse_workspace,
    box_corners,
    format_report,
    rope_clearances,
    sample_poses,
    segment_distances,
)

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

ROOT = Path(__file__).resolve().parent.parent


def _config(name: str) -> dict:
    return yaml.safe_load((ROOT / "config" / f"{name}.yaml").read_text())


def _setup(name: str) -> tuple[dict, Geometry, TensionLimits]:
    cfg = _config(name)
    return cfg, Geometry.from_dict(cfg["geometry"]), TensionLimits.from_dict(cfg["tension"])


def test_load_sets_from_config() -> None:
    cfg, geom, _ = _setup("skatebot")
    sets = load_sets(geom, cfg["loads"])
    assert list(sets) == ["gravity", "athlete", "push"]
    assert [s.gate for s in sets.values()] == [True, True, False]
    q = np.array([0.0, 0.0, 1500.0, 0.0, 0.0, 0.0])
    w_g = sets["gravity"].wrenches(q)
    np.testing.assert_allclose(w_g, [[0, 0, -8 * GRAVITY_M_S2, 0, 0, 0]], atol=1e-9)
    w_a = sets["athlete"].wrenches(q)
    assert w_a.shape == (2, 6) and w_a[1, 2] == pytest.approx(-88 * GRAVITY_M_S2)
    w_p = sets["push"].wrenches(q)
    assert w_p.shape == (5, 6)
    np.testing.assert_allclose(w_p[1, :3] - w_p[0, :3], [500, 0, 0])
    assert w_p[1, 4] == pytest.approx(334 * 500)       # +x push at the top face: moment about y
    tilted = sets["athlete"].wrenches([0, 0, 1500, 0.2, 0, 0])
    assert tilted[1, 3] == pytest.approx((334 + 1000) * np.sin(0.2) * 80 * GRAVITY_M_S2
                                         + 167 * np.sin(0.2) * 8 * GRAVITY_M_S2, rel=1e-9)
    assert len(gated_load_set(sets).forces_n) == 2        # gravity counted once


@pytest.mark.parametrize("loads, match", [
    ({"athlete": {"mass_kg": -1, "com_above_top_mm": 1000}}, r"loads.athlete.mass_kg: expected a finite number >= 0"),
    ({"athlete": {"mass_kg": 80}}, r"loads.athlete.com_above_top_mm: missing"),
    ({"push": {"force_n": 500, "directions": ["+x", "up"]}}, r"loads.push.directions\[1\]: expected one of"),
    ({"push": {"force_n": 500, "at": "bottom"}}, r"loads.push.at: expected 'top_face'"),
    ({"wind": {}}, r"loads.wind: unknown load"),
])
def test_bad_loads_name_the_key(loads: dict, match: str) -> None:
    geom = _setup("skatebot")[1]
    with pytest.raises(ValueError, match=match):
        load_sets(geom, loads)


def test_bad_tension_section() -> None:
    with pytest.raises(ValueError, match=r"tension.max_n: missing"):
        TensionLimits.from_dict({"min_n": 20})
    with pytest.raises(ValueError, match=r"tension: expected 0 <= min_n < max_n"):
        TensionLimits.from_dict({"min_n": 30, "max_n": 20})


@pytest.mark.parametrize("name", ["skatebot", "paper"])
def test_fast_check_equals_linprog(name: str) -> None:
    cfg, geom, limits = _setup(name)
    poses = sample_poses(cfg["workspace"], 150, seed=3)
    for ls in load_sets(geom, cfg["loads"]).values():
        check = TensionCheck(geom, ls, limits)
        fast = check.margins(poses)
        for q, m in zip(poses, fast):
            exact = wrench_feasibility(geom, q, ls, limits)
            assert m == pytest.approx(exact.margin_n, abs=1e-6)
            assert (m >= 0) == exact.feasible


def test_tensions_balance_the_wrench_and_respect_the_margin() -> None:
    cfg, geom, limits = _setup("skatebot")
    ls = gated_load_set(load_sets(geom, cfg["loads"]))
    q = np.array([100.0, -150.0, 1450.0, 0.1, -0.05, 0.12])
    a = structure_matrix(geom, q)
    w = ls.wrenches(q)
    for res in (wrench_feasibility(geom, q, ls, limits), TensionCheck(geom, ls, limits).check(q)):
        assert res.feasible and res.margin_n > 50
        for k in range(len(w)):
            np.testing.assert_allclose(a @ res.tensions_n[k], -w[k], atol=1e-6)
        assert res.tensions_n.min() >= limits.min_n + res.margin_n - 1e-6
        assert res.tensions_n.max() <= limits.max_n - res.margin_n + 1e-6


def test_infeasible_pose_has_negative_margin() -> None:
    """The paper's Table 1 pose 2 cannot be held with straight routing (docs/kinematics.md)."""
    cfg, geom, limits = _setup("paper")
    q = np.array([279, -361, 1342, 0.181, 0.239, 0.171])
    ls = load_sets(geom, cfg["loads"])["gravity"]
    assert not wrench_feasibility(geom, q, ls, limits).feasible
    assert TensionCheck(geom, ls, limits).margin(q) < 0


def test_tension_distribution_balances_gravity() -> None:
    cfg, geom, limits = _setup("skatebot")
    q = np.array([0.0, 100.0, 1500.0, 0.05, 0.0, 0.1])
    t = tension_distribution(geom, q, limits)
    w = load_sets(geom, None)["gravity"].wrenches(q)[0]
    np.testing.assert_allclose(structure_matrix(geom, q) @ t, -w, atol=1e-6)
    assert np.all(t >= limits.min_n) and np.all(t <= limits.max_n)


def test_tension_distribution_nan_where_no_tension_holds() -> None:
    _, geom, limits = _setup("paper")
    t = tension_distribution(geom, [279, -361, 1342, 0.181, 0.239, 0.171], limits)
    assert np.isnan(t).all()


def test_segment_distance_cases() -> None:
    z = np.zeros(3)
    x = np.array([1.0, 0, 0])
    y = np.array([0, 1.0, 0])
    # crossing at distance 2 (skew lines), parallel, and endpoint-clamped
    assert segment_distances(-x, x, -y + [0, 0, 2], y + [0, 0, 2]) == pytest.approx(2.0)
    assert segment_distances(z, x, y, x + y) == pytest.approx(1.0)
    assert segment_distances(z, x, 3 * x + y, 4 * x + y) == pytest.approx(np.hypot(2, 1))
    rng = np.random.default_rng(5)
    p = rng.normal(size=(200, 4, 3))
    d = segment_distances(p[:, 0], p[:, 1], p[:, 2], p[:, 3])
    s = np.linspace(0, 1, 201)
    a = p[:, None, None, 0] + s[None, :, None, None] * (p[:, None, None, 1] - p[:, None, None, 0])
    b = p[:, None, None, 2] + s[None, None, :, None] * (p[:, None, None, 3] - p[:, None, None, 2])
    brute = np.linalg.norm(a - b, axis=-1).min(axis=(1, 2))
    assert np.all(d <= brute + 1e-12) and np.all(brute - d < 0.02)


def test_workspace_sampling_is_seeded_and_corners_are_the_box() -> None:
    ws = _config("skatebot")["workspace"]
    np.testing.assert_array_equal(sample_poses(ws, 10, 1), sample_poses(ws, 10, 1))
    assert not np.array_equal(sample_poses(ws, 10, 1), sample_poses(ws, 10, 2))
    c = box_corners(ws)
    assert c.shape == (64, 6) and len(np.unique(c, axis=0)) == 64
    assert set(np.unique(c[:, 2])) == {1200.0, 1800.0}
    with pytest.raises(ValueError, match=r"workspace.z_mm: expected \[min, max\]"):
        sample_poses(dict(ws, z_mm=[1200]), 5)


def test_clearances_default_geometry() -> None:
    cfg, geom, _ = _setup("skatebot")
    c = rope_clearances(geom, sample_poses(cfg["workspace"], 200, 0))
    assert c.shape == (200, 28) and c.min() > cfg["clearance_mm"]


@pytest.mark.parametrize("name, gravity_lo, gravity_hi, athlete_lo",
                         [("skatebot", 0.99, 1.0, 0.98), ("paper", 0.02, 0.07, 0.0)])
def test_workspace_fractions_10000_samples(name: str, gravity_lo: float, gravity_hi: float, athlete_lo: float) -> None:
    """The workspace figures of docs/kinematics.md (≥ 10,000 samples, fast enough to stay unmarked)."""
    cfg, geom, _ = _setup(name)
    rep = analyse_workspace(geom, cfg["workspace"], cfg["loads"], cfg["tension"], samples=10_000, seed=0,
                            clearance_mm=cfg["clearance_mm"])
    assert gravity_lo <= rep.load_sets["gravity"].fraction <= gravity_hi
    assert rep.load_sets["athlete"].fraction >= athlete_lo
    assert rep.load_sets["push"].fraction <= rep.load_sets["athlete"].fraction <= rep.load_sets["gravity"].fraction
    assert len(rep.load_sets["gravity"].margins_n) == 10_000 and len(rep.load_sets["gravity"].corner_margins_n) == 64
    assert np.all(rep.length_min_mm < rep.length_max_mm)
    text = format_report(rep, name)
    assert "gravity" in text and "corners" in text and "closest approach" in text
    if name == "skatebot":
        assert rep.clearance_min_mm > cfg["clearance_mm"]
        assert rep.load_sets["gravity"].corner_fraction < rep.load_sets["gravity"].fraction


def test_workspace_reproducible() -> None:
    cfg, geom, _ = _setup("skatebot")
    a = analyse_workspace(geom, cfg["workspace"], cfg["loads"], cfg["tension"], samples=300, seed=7)
    b = analyse_workspace(geom, cfg["workspace"], cfg["loads"], cfg["tension"], samples=300, seed=7)
    np.testing.assert_array_equal(a.load_sets["athlete"].margins_n, b.load_sets["athlete"].margins_n)
    with pytest.raises(ValueError, match="samples"):
        analyse_workspace(geom, cfg["workspace"], cfg["loads"], cfg["tension"], samples=0)
