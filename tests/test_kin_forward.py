"""Forward kinematics: IK→FK round trips (warm, batched, cold), the numpy reference, noise, bad input, cache."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings, strategies as st

from kinematics.forward import (
    FKBatchResult,
    cold_start_seeds,
    forward_kinematics,
    forward_kinematics_batch,
    forward_kinematics_cold,
)
from kinematics.forward_numpy import forward_kinematics_numpy
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

ROOT = Path(__file__).resolve().parent.parent
LO = np.array([-300, -400, 1200, -0.25, -0.25, -0.25])
HI = np.array([300, 400, 1800, 0.25, 0.25, 0.25])


def _config(name: str) -> dict:
    return yaml.safe_load((ROOT / "config" / f"{name}.yaml").read_text())


def _geometry(name: str) -> Geometry:
    return Geometry.from_dict(_config(name)["geometry"])


def _poses(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(LO, HI, (n, 6))


def _warm_starts(q: np.ndarray, seed: int) -> np.ndarray:
    """The previous cycle's pose: within 5 mm and 5 mrad of the true one."""
    return q + np.random.default_rng(seed).uniform(-1, 1, q.shape) * [5, 5, 5, 0.005, 0.005, 0.005]


@pytest.fixture(scope="module")
def skatebot() -> Geometry:
    return _geometry("skatebot")


def test_warm_round_trip_10000_poses(skatebot: Geometry) -> None:
    q = _poses(10_000, 11)
    lengths = inverse_kinematics(skatebot, q)
    q0 = _warm_starts(q, 12)
    pos_err = ang_err = 0.0
    iters = []
    for n in range(len(q)):
        r = forward_kinematics(skatebot, lengths[n], q0[n])
        assert r.converged, (n, r)
        pos_err = max(pos_err, np.abs(r.pose[:3] - q[n, :3]).max())
        ang_err = max(ang_err, np.abs(r.pose[3:] - q[n, 3:]).max())
        iters.append(r.iterations)
    assert pos_err <= 1e-9
    assert ang_err <= 1e-12
    assert max(iters) <= 8


def test_batch_round_trip_warm_chain(skatebot: Geometry) -> None:
    q = _poses(10_000, 13)
    res = forward_kinematics_batch(skatebot, inverse_kinematics(skatebot, q), q[0] + [3.0, 3.0, 3.0, 3.0, 3.0, 3.0])
    assert isinstance(res, FKBatchResult) and len(res) == 10_000
    assert res.converged.all()
    assert np.abs(res.pose[:, :3] - q[:, :3]).max() <= 1e-9
    assert np.abs(res.pose[:, 3:] - q[:, 3:]).max() <= 1e-12
    assert res[5].pose.shape == (6,) and res[5].converged


@pytest.mark.parametrize("name", ["skatebot", "paper"])
def test_cold_start_finds_true_pose_and_never_lies(name: str) -> None:
    geom = _geometry(name)
    q = _poses(10_000, 14)
    res = forward_kinematics_cold(geom, inverse_kinematics(geom, q), workspace=_config(name)["workspace"])
    err = np.maximum(np.abs(res.pose[:, :3] - q[:, :3]).max(1), 1000 * np.abs(res.pose[:, 3:] - q[:, 3:]).max(1))
    found = err < 1e-6
    assert found.mean() >= 0.999
    assert not (res.converged & ~found).any()     # converged only at the true pose
    assert (res.converged == found).all()


def test_lengths_no_pose_fits_are_not_converged(skatebot: Geometry) -> None:
    q = _poses(500, 15)
    lengths = inverse_kinematics(skatebot, q)
    lengths[:, 2] += 20.0                          # one rope 20 mm off: no pose fits
    cold = forward_kinematics_cold(skatebot, lengths)
    assert not cold.converged.any()
    assert (cold.residual_mm > 1.0).all()
    warm = forward_kinematics(skatebot, lengths[0], q[0])
    assert not warm.converged and warm.residual_mm > 1.0


def test_numba_kernel_matches_numpy_reference(skatebot: Geometry) -> None:
    q = _poses(200, 16)
    lengths = inverse_kinematics(skatebot, q)
    lengths += np.random.default_rng(17).uniform(-0.05, 0.05, lengths.shape)   # inconsistent: real least squares
    q0 = _warm_starts(q, 18)
    for n in range(len(q)):
        a = forward_kinematics(skatebot, lengths[n], q0[n])
        b = forward_kinematics_numpy(skatebot, lengths[n], q0[n])
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-8)
        assert a.residual_mm == pytest.approx(b.residual_mm, rel=1e-6, abs=1e-12)
        assert a.converged == b.converged
        assert abs(a.iterations - b.iterations) <= 1


def test_lm_fallback_from_far_start(skatebot: Geometry) -> None:
    """From 400 mm and 0.5 rad away plain Gauss–Newton may overshoot; the damped fallback still lands."""
    q = np.array([100.0, -200.0, 1400.0, 0.2, -0.1, 0.15])
    r = forward_kinematics(skatebot, inverse_kinematics(skatebot, q),
                           np.array([-300.0, 200.0, 1750.0, -0.3, 0.3, -0.35]), max_iter=100)
    assert r.converged
    np.testing.assert_allclose(r.pose, q, atol=1e-8)


def test_noise_gives_bounded_position_error(skatebot: Geometry) -> None:
    """±0.1 mm uniform noise on every length → ≤ 0.3 mm rms position error (the kinematics' accuracy target)."""
    q = _poses(3000, 19)
    noisy = inverse_kinematics(skatebot, q) + np.random.default_rng(20).uniform(-0.1, 0.1, (3000, 8))
    res = forward_kinematics_batch(skatebot, noisy, q[0])
    rms = np.sqrt(np.mean(np.sum((res.pose[:, :3] - q[:, :3]) ** 2, axis=1)))
    assert rms <= 0.3
    assert (res.residual_mm < 0.1).all()
    np.testing.assert_array_equal(res.converged, res.residual_mm <= 0.01)   # default gate flags most noisy rows
    assert res.converged.mean() < 0.1
    loose = forward_kinematics_batch(skatebot, noisy, q[0], residual_tol_mm=0.25)
    assert loose.converged.all()
    np.testing.assert_array_equal(loose.pose, res.pose)

def test_residual_threshold_is_configurable(skatebot: Geometry) -> None:
    q = np.array([0.0, 0.0, 1500.0, 0.0, 0.0, 0.0])
    lengths = inverse_kinematics(skatebot, q) + np.array([0.5, -0.5, 0.5, -0.5, 0.5, -0.5, 0.5, -0.5])
    strict = forward_kinematics(skatebot, lengths, q)
    loose = forward_kinematics(skatebot, lengths, q, residual_tol_mm=1.0)
    assert strict.residual_mm == pytest.approx(loose.residual_mm)
    assert 0.01 < strict.residual_mm < 1.0
    assert not strict.converged and loose.converged


@given(st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6), st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6))
@settings(max_examples=200, deadline=None)
def test_property_warm_fk_inverts_ik(u: list[float], d: list[float]) -> None:
    geom = _geometry("skatebot")
    q = LO + (HI - LO) * np.array(u)
    q0 = q + np.array(d) * [20, 20, 20, 0.02, 0.02, 0.02]
    r = forward_kinematics(geom, inverse_kinematics(geom, q), q0)
    assert r.converged
    np.testing.assert_allclose(r.pose, q, atol=1e-9)
    assert r.residual_mm < 1e-9


@pytest.mark.parametrize("lengths, q0, match", [
    ([1.0] * 7, [0.0] * 6, r"lengths: expected shape \(8,\) or \(N,8\), got \(7,\)"),
    ([1000.0] * 7 + [float("nan")], [0.0] * 6, r"lengths\[7\]: expected a finite number, got nan"),
    ([1000.0] * 7 + [float("inf")], [0.0] * 6, r"lengths\[7\]: expected a finite number"),
    ([1000.0] * 7 + [-5.0], [0.0] * 6, r"lengths\[7\]: expected a positive length"),
    ([1000.0] * 8, [0.0, float("nan"), 0, 0, 0, 0], r"q0\[1\]: expected a finite number"),
    ([1000.0] * 8, [0.0] * 5, r"q0: expected shape \(6,\)"),
    ([[1000.0] * 8] * 2, [0.0] * 6, r"lengths: expected shape \(8,\), got \(2, 8\)"),
])
def test_bad_input_is_a_clear_value_error(skatebot: Geometry, lengths: list, q0: list, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        forward_kinematics(skatebot, lengths, q0)
    with pytest.raises(ValueError, match=match):     # the ndarray fast path names the same problem
        forward_kinematics(skatebot, np.asarray(lengths, dtype=float), np.asarray(q0, dtype=float))


def test_bad_batch_input_names_row_and_column(skatebot: Geometry) -> None:
    rows = np.full((5, 8), 1500.0)
    rows[3, 4] = np.nan
    with pytest.raises(ValueError, match=r"lengths\[3, 4\]: expected a finite number"):
        forward_kinematics_batch(skatebot, rows, np.zeros(6))
    with pytest.raises(ValueError, match=r"lengths\[3, 4\]"):
        forward_kinematics_cold(skatebot, rows)
    with pytest.raises(ValueError, match="residual_tol_mm"):
        forward_kinematics_batch(skatebot, np.full((2, 8), 1500.0), np.zeros(6), residual_tol_mm=-1)


def test_cold_start_seeds_start_at_workspace_centre(skatebot: Geometry) -> None:
    seeds = cold_start_seeds(skatebot, _config("skatebot")["workspace"])
    np.testing.assert_allclose(seeds[0], [0, 0, 1500, 0, 0, 0])
    assert seeds.shape == (15, 6) and len(np.unique(seeds, axis=0)) == 15


def _run_child(code: str, env_extra: dict[str, str]) -> str:
    env = dict(os.environ, **env_extra)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


CHILD = """
import numpy as np, yaml
from kinematics import _fk_kernel as k
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.forward import forward_kinematics
g = Geometry.from_dict(yaml.safe_load(open('config/skatebot.yaml'))['geometry'])
q = np.array([10.0, 20.0, 1500.0, 0.1, 0.05, -0.1])
r = forward_kinematics(g, inverse_kinematics(g, q), q + 1.0 * np.array([1, 1, 1, 1e-3, 1e-3, 1e-3]))
assert r.converged and np.abs(r.pose - q).max() < 1e-9
print(sum(k.fk_solve_one.stats.cache_hits.values()))
"""


def test_numba_cache_is_used_in_a_fresh_process() -> None:
    _run_child(CHILD, {})                       # make sure the cache is filled
    assert int(_run_child(CHILD, {}).splitlines()[-1]) >= 1


def test_read_only_cache_dir_still_works() -> None:
    """No writable cache location at all (simulated: numba's writability probe fails): FK still runs."""
    patch = ("import numba.core.caching as c\n"
             "def _ro(self): raise PermissionError('read-only')\n"
             "c._CacheLocator.ensure_cache_path = _ro\n"
             "import warnings; warnings.simplefilter('ignore')\n")
    assert _run_child(patch + CHILD, {}).splitlines()[-1] == "0"
