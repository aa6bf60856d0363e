"""Rotation, geometry, IK and the Jacobian / structure matrix checked against finite differences."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings, strategies as st

from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics, rope_vectors, unit_rope_vectors
from kinematics.jacobian import length_jacobian, structure_matrix
from kinematics.rotation import euler_rate_matrix, rot_x, rot_y, rot_z, rotation_derivatives, rotation_matrix

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

CONFIG = Path(__file__).resolve().parent.parent / "config"
angles = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3)


def _geometry(name: str) -> Geometry:
    return Geometry.from_dict(yaml.safe_load((CONFIG / f"{name}.yaml").read_text())["geometry"])


def _poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-300, -400, 1200, -0.25, -0.25, -0.25], [300, 400, 1800, 0.25, 0.25, 0.25], (n, 6))


@given(angles)
def test_rotation_is_rz_ry_rx_and_orthonormal(ang: list[float]) -> None:
    r = rotation_matrix(ang)
    expected = rot_z(ang[2]) @ rot_y(ang[1]) @ rot_x(ang[0])
    np.testing.assert_allclose(r, expected, atol=1e-14)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)


@given(angles)
@settings(max_examples=50)
def test_rotation_derivatives_match_finite_differences(ang: list[float]) -> None:
    d = rotation_derivatives(ang)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (rotation_matrix(np.add(ang, e)) - rotation_matrix(np.subtract(ang, e))) / (2 * h)
        np.testing.assert_allclose(d[k], fd, atol=1e-8)


@given(angles)
@settings(max_examples=50)
def test_euler_rate_matrix_gives_angular_velocity(ang: list[float]) -> None:
    r = rotation_matrix(ang)
    d = rotation_derivatives(ang)
    rates = np.array([0.3, -0.7, 0.2])
    rdot = np.einsum("k,kij->ij", rates, d)
    w = rdot @ r.T                                  # skew(ω)
    omega = np.array([w[2, 1], w[0, 2], w[1, 0]])
    np.testing.assert_allclose(euler_rate_matrix(ang) @ rates, omega, atol=1e-12)


def test_rotation_batched_shapes() -> None:
    a = np.zeros((4, 5, 3))
    assert rotation_matrix(a).shape == (4, 5, 3, 3)
    assert rotation_derivatives(a).shape == (4, 5, 3, 3, 3)
    with pytest.raises(ValueError, match="angles"):
        rotation_matrix([1.0, 2.0])


def test_geometry_from_config_and_errors() -> None:
    g = _geometry("skatebot")
    assert g.frame_anchors.shape == (8, 3) and g.platform_points.shape == (8, 3)
    assert g.top_face_mm == 334.0 and g.mass_kg == 8.0
    section = yaml.safe_load((CONFIG / "skatebot.yaml").read_text())["geometry"]
    bad = dict(section, frame_anchors=[list(r) for r in section["frame_anchors"]])
    bad["frame_anchors"][3] = [1.0, 2.0]
    with pytest.raises(ValueError, match=r"^geometry.frame_anchors\[3\]: expected 3 numbers, got 2$"):
        Geometry.from_dict(bad)
    bad["frame_anchors"][3] = [1.0, float("nan"), 3.0]
    with pytest.raises(ValueError, match=r"geometry.frame_anchors\[3\]\[1\]: expected a finite number"):
        Geometry.from_dict(bad)
    with pytest.raises(ValueError, match=r"geometry.platform_points: expected 8 points, got 7"):
        Geometry.from_dict(dict(section, platform_points=section["platform_points"][:7]))
    with pytest.raises(ValueError, match=r"geometry.platform.mass_kg: missing"):
        Geometry.from_dict(dict(section, platform={"size_mm": [1, 1, 1], "com_mm": [0, 0, 0]}))
    with pytest.raises(ValueError, match=r"geometry.platform.size_mm\[0\]: expected a number"):
        Geometry.from_dict(dict(section, platform=dict(section["platform"], size_mm=["a", 1, 1])))
    with pytest.raises(ValueError, match="read-only"):
        g.frame_anchors[0, 0] = 1.0


def test_inverse_kinematics_matches_definition_and_shapes() -> None:
    g = _geometry("skatebot")
    q = _poses(50, 1)
    lengths = inverse_kinematics(g, q)
    assert lengths.shape == (50, 8) and inverse_kinematics(g, q[0]).shape == (8,)
    n = 7
    r = rot_z(q[n, 5]) @ rot_y(q[n, 4]) @ rot_x(q[n, 3])
    for i in range(8):
        li = q[n, :3] + r @ g.platform_points[i] - g.frame_anchors[i]
        assert lengths[n, i] == pytest.approx(np.linalg.norm(li), abs=1e-9)
    np.testing.assert_allclose(np.linalg.norm(unit_rope_vectors(g, q), axis=-1), 1.0, atol=1e-14)
    np.testing.assert_allclose(rope_vectors(g, q[n]), rope_vectors(g, q)[n])


def test_paper_table2_rows_2_to_5_reproduced() -> None:
    """The paper's Table 1 poses give its Table 2 lengths (rows 2–5, l6 excluded: the column is wrong)."""
    g = _geometry("paper")
    table1 = np.array([[279, -361, 1342, 0.181, 0.239, 0.171], [-299, 182, 1538, 0.117, 0.144, 0.253],
                       [152, 203, 1603, 0.214, 0.233, 0.190], [141, -179, 1751, 0.142, 0.214, 0.167]])
    table2 = np.array([[1462.81, 1502.81, 1559.41, 1511.98, 2184.82, 1657.32, 1395.08, 1943.89],
                       [1066.41, 1347.79, 1392.46, 1132.10, 1823.23, 2076.31, 2076.31, 1851.99],
                       [1054.36, 1192.07, 1324.08, 1186.53, 2140.25, 1842.08, 1842.08, 2145.51],
                       [1002.05, 1056.10, 1101.71, 1046.45, 2330.23, 1860.59, 1860.59, 2191.79]])
    dev = np.abs(inverse_kinematics(g, table1) - table2)
    keep = [0, 1, 2, 3, 4, 6, 7]
    assert dev[:, keep].max() <= 3.0
    assert dev[1:, 5].max() > 30.0          # l6 of rows 3–5 copies l7: the paper's error, not ours


@pytest.mark.parametrize("name", ["skatebot", "paper"])
def test_length_jacobian_matches_finite_differences(name: str) -> None:
    g = _geometry(name)
    for q in _poses(20, 2):
        jac = length_jacobian(g, q)
        h = 1e-5
        fd = np.stack([(inverse_kinematics(g, q + h * e) - inverse_kinematics(g, q - h * e)) / (2 * h)
                       for e in np.eye(6)], axis=1)
        np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-6)
    assert length_jacobian(g, _poses(5, 3)).shape == (5, 8, 6)


def test_structure_matrix_is_minus_jacobian_transpose_in_twist_coordinates() -> None:
    """Virtual work: A = −(J·B⁻¹)ᵀ where q̇ = B⁻¹·[ṗ; ω], B = blockdiag(I, E)."""
    g = _geometry("skatebot")
    for q in _poses(10, 4):
        a = structure_matrix(g, q)
        b = np.eye(6)
        b[3:, 3:] = euler_rate_matrix(q[3:])
        np.testing.assert_allclose(a, -(length_jacobian(g, q) @ np.linalg.inv(b)).T, atol=1e-9)


def test_structure_matrix_static_balance() -> None:
    """Tensions t balancing a wrench w (A·t = −w) give forces and moments that sum to −w by hand."""
    g = _geometry("skatebot")
    q = np.array([50.0, -80.0, 1500.0, 0.1, -0.05, 0.2])
    a = structure_matrix(g, q)
    t = np.linspace(100.0, 800.0, 8)
    b = q[:3, None] + rotation_matrix(q[3:]) @ g.platform_points.T   # platform points, world (3,8)
    force = np.zeros(3)
    moment = np.zeros(3)
    for i in range(8):
        u = g.frame_anchors[i] - b[:, i]
        fi = t[i] * u / np.linalg.norm(u)
        force += fi
        moment += np.cross(b[:, i] - q[:3], fi)
    np.testing.assert_allclose(a @ t, np.concatenate([force, moment]), rtol=1e-12, atol=1e-7)


def test_the_kernels_rotation_is_the_numpy_one() -> None:
    """One R = Rz(γ)·Ry(β)·Rx(α): the numba kernels' (FK, tension check) and the telemetry scene's
    are kinematics.rotation's."""
    from bridge.telemetry.scene import rotation_matrices
    from kinematics._rotation_kernel import rotation_kernel
    from kinematics.rotation import rotation_matrix

    rng = np.random.default_rng(7)
    angles = rng.uniform(-3.2, 3.2, size=(50, 3))
    want = rotation_matrix(angles)
    r = np.empty((3, 3))
    for a, w in zip(angles, want):
        rotation_kernel(np.concatenate([[1.0, 2.0, 3.0], a]), r)
        np.testing.assert_allclose(r, w, atol=1e-15)
    np.testing.assert_array_equal(rotation_matrices(angles), want)
