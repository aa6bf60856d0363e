"""Tests of bridge.allocation: K, the bounded minimum-norm split (properties with hypothesis),
saturation handed to the partner carriage, refusal of infeasible targets, and mm ↔ counts."""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import given, settings, strategies as st

from bridge.allocation import AllocationError, Allocator, ScalingError, allocate, lengths_from_carriages
from bridge.config import load_config

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

REPO = Path(__file__).resolve().parent.parent
SKATEBOT = REPO / "config" / "skatebot.yaml"


@pytest.fixture(scope="module")
def cfg():
    return load_config(SKATEBOT)


def config_with_overrides(tmp_path: Path, overrides: dict[int, dict[str, Any]]):
    doc = yaml.safe_load(SKATEBOT.read_text())
    doc = copy.deepcopy(doc)
    doc["carriages"]["overrides"] = overrides
    path = tmp_path / "unequal.yaml"
    path.write_text(yaml.safe_dump(doc))
    return load_config(path)


def test_allocator_K_layout(cfg) -> None:
    K = Allocator.from_config(cfg).K
    assert K.shape == (8, 16)
    for i in range(1, 9):                       # rope i over nodes 2i−1 and 2i (shipped mapping)
        row = np.zeros(16)
        row[[2 * i - 2, 2 * i - 1]] = -2.0
        np.testing.assert_array_equal(K[i - 1], row)
    assert np.all(np.count_nonzero(K, axis=0) == 1)


def test_equal_split_around_mid_travel(cfg) -> None:
    a = Allocator.from_config(cfg)
    l0 = np.array(cfg.ropes["l0_mm"])
    lo, hi = cfg.carriage(1).travel_mm
    mid = 0.5 * (lo + hi)
    l = l0 - 4.0 * mid + np.linspace(-100, 100, 8)   # near mid-travel on every rope
    s = a.allocate(l)
    assert s.shape == (16,)
    np.testing.assert_allclose(s[0::2], s[1::2])     # equal split between partners
    np.testing.assert_allclose(Allocator.from_config(cfg).K @ s, l - l0, atol=1e-9)
    np.testing.assert_allclose(lengths_from_carriages(cfg, s), l, atol=1e-9)
    np.testing.assert_array_equal(allocate(cfg, l), s)


def test_saturation_moves_rest_to_partner_with_unequal_travel(tmp_path: Path) -> None:
    cfg = config_with_overrides(tmp_path, {1: {"travel_mm": [0.0, 100.0]}, 4: {"travel_mm": [50.0, 300.0]}})
    a = Allocator.from_config(cfg)
    l0 = np.array(cfg.ropes["l0_mm"])
    base = l0 - 4 * 200.0                             # every rope at mid of the default travel
    # rope 1: nodes 1 [0,100] and 2 [0,400]; unconstrained split of d = 300: 75 / 225
    l = base.copy()
    l[0] = l0[0] - 2 * 300.0
    s = a.allocate(l)
    assert s[0] == pytest.approx(75.0) and s[1] == pytest.approx(225.0)
    l[0] = l0[0] - 2 * 480.0                          # d = 480 → node 1 at 100, node 2 takes 380
    s = a.allocate(l)
    assert s[0] == pytest.approx(100.0) and s[1] == pytest.approx(380.0)
    # rope 2: nodes 3 [0,400] and 4 [50,300]; small d → node 4 at its lower limit
    l[1] = l0[1] - 2 * 60.0
    s = a.allocate(l)
    assert s[3] == pytest.approx(50.0) and s[2] == pytest.approx(10.0)
    np.testing.assert_allclose(a.lengths_from_carriages(s), l, atol=1e-9)
    # both saturated → refused, naming rope, required length and range
    l[0] = l0[0] - 2 * 520.0
    with pytest.raises(AllocationError) as info:
        a.allocate(l)
    err = info.value
    assert err.rope == 1 and err.required_mm == pytest.approx(l[0])
    assert err.feasible_mm == pytest.approx((l0[0] - 2 * 500.0, l0[0]))
    msg = str(err)
    assert msg.startswith("rope 1: required length ") and f"{l[0]:.3f} mm" in msg
    assert f"[{l0[0] - 1000.0:.3f}, {l0[0]:.3f}] mm" in msg and "carriages 1 and 2" in msg


def test_batch_refusal_names_sample_and_nan(cfg) -> None:
    a = Allocator.from_config(cfg)
    l0 = np.array(cfg.ropes["l0_mm"])
    L = np.tile(l0 - 800.0, (5, 1))
    assert a.allocate(L).shape == (5, 16)
    L[3, 6] = l0[6] + 10.0                            # longer than l0: needs negative travel
    with pytest.raises(AllocationError, match=r"^sample 3: rope 7: required length"):
        a.allocate(L)
    bad = l0 - 800.0
    bad[2] = np.nan
    with pytest.raises(AllocationError, match=r"^rope 3: target length is nan"):
        a.allocate(bad)
    with pytest.raises(ValueError, match=r"shape \(8,\) or \(N, 8\), got \(7,\)"):
        a.allocate(np.zeros(7))


# --------------------------------------------------------------------------- properties

@st.composite
def problems(draw):
    """A random allocator (per-carriage travel, shuffled rope_of_node) and feasible targets."""
    lo = np.array(draw(st.lists(st.floats(-50, 100), min_size=16, max_size=16)))
    span = np.array(draw(st.lists(st.floats(5, 500), min_size=16, max_size=16)))
    l0 = np.array(draw(st.lists(st.floats(1500, 3500), min_size=8, max_size=8)))
    perm = draw(st.permutations(list(range(16))))
    rope_of_col = np.array([1 + (p // 2) for p in perm])
    a = Allocator(l0, list(range(1, 17)), rope_of_col, lo, lo + span, np.full(16, 13107.2))
    u = np.array(draw(st.lists(st.floats(0, 1), min_size=8, max_size=8)))
    d_min = np.array([lo[rope_of_col == r].sum() for r in range(1, 9)])
    d_max = np.array([(lo + span)[rope_of_col == r].sum() for r in range(1, 9)])
    l = l0 - 2 * (d_min + u * (d_max - d_min))
    return a, l


@settings(max_examples=300, deadline=None)
@given(problems())
def test_property_exact_within_travel_minimum_norm(problem) -> None:
    a, l = problem
    s = a.allocate(l)
    K = np.zeros((8, 16))
    K[a.rope_of_col - 1, np.arange(16)] = -2.0         # K built independently of the allocator
    np.testing.assert_allclose(K @ s, l - a.l0_mm, atol=1e-8)
    assert np.all(s >= a.lo) and np.all(s <= a.hi)
    mid = 0.5 * (a.lo + a.hi)
    rng = np.random.default_rng(0)
    for r in range(1, 9):                             # no feasible split of this rope is closer to mid
        ca, cb = np.flatnonzero(a.rope_of_col == r)
        d = s[ca] + s[cb]
        t_lo, t_hi = max(a.lo[ca], d - a.hi[cb]), min(a.hi[ca], d - a.lo[cb])
        t_hi = max(t_hi, t_lo)                        # d on the edge of its range (rounding)
        t = np.concatenate([rng.uniform(t_lo, t_hi, 200), [t_lo, t_hi]])
        cost = (t - mid[ca]) ** 2 + (d - t - mid[cb]) ** 2
        best = (s[ca] - mid[ca]) ** 2 + (s[cb] - mid[cb]) ** 2
        assert best <= cost.min() + 1e-7


@settings(max_examples=200, deadline=None)
@given(problems(), st.integers(0, 7), st.floats(1e-3, 500))
def test_property_infeasible_refused(problem, rope_idx, excess) -> None:
    a, l = problem
    lo_hi = a.feasible_lengths_mm()[rope_idx]
    l = l.copy()
    l[rope_idx] = lo_hi[0] - excess                   # shorter than the carriages can make it
    with pytest.raises(AllocationError) as info:
        a.allocate(l)
    assert info.value.rope == rope_idx + 1
    assert info.value.feasible_mm[0] == pytest.approx(lo_hi[0])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 400 * 131072 // 10), min_size=16, max_size=16),
       st.floats(1.0, 40.0), st.integers(1000, 2**20))
def test_property_counts_round_trip(counts, lead_mm, counts_per_rev) -> None:
    cpm = counts_per_rev / lead_mm
    hi = 400.0
    a = Allocator(np.full(8, 2000.0), list(range(1, 17)), np.repeat(np.arange(1, 9), 2),
                  np.zeros(16), np.full(16, hi), np.full(16, cpm))
    c = np.minimum(np.array(counts), int(hi * cpm))
    mm = a.counts_to_mm(c)
    np.testing.assert_array_equal(a.mm_to_counts(mm), c)          # counts → mm → counts exact
    s = mm + np.random.default_rng(1).uniform(-0.4, 0.4, 16) / cpm
    s = np.clip(s, 0.0, hi)
    back = a.counts_to_mm(a.mm_to_counts(s))
    assert np.all(np.abs(back - s) * cpm <= 1.0)                  # mm → counts → mm within 1 count


def test_scaling_refuses_instead_of_clamping(cfg) -> None:
    a = Allocator.from_config(cfg)
    s = np.full(16, 200.0)
    counts = a.mm_to_counts(s)
    assert counts.dtype == np.int64
    np.testing.assert_array_equal(counts, np.rint(200.0 * np.array([c.counts_per_mm for c in cfg.carriage_list])))
    bad = s.copy()
    bad[5] = np.inf
    with pytest.raises(ScalingError, match=r"^node 6: target position is inf") as info:
        a.mm_to_counts(bad)
    assert info.value.node == 6
    bad = s.copy()
    hi = cfg.carriage(9).travel_mm[1]
    bad[8] = hi + 2.0 / cfg.carriage(9).counts_per_mm             # two counts past the end of travel
    with pytest.raises(ScalingError, match=rf"^node 9: target {bad[8]:.6f} mm is outside travel"):
        a.mm_to_counts(bad)
    wide = Allocator(np.full(8, 2000.0), list(range(1, 17)), np.repeat(np.arange(1, 9), 2),
                     np.zeros(16), np.full(16, 1e6), np.full(16, 13107.2))
    far = np.zeros(16)
    far[15] = 2e5                                      # 2.6e9 counts: beyond int32
    with pytest.raises(ScalingError, match=r"^node 16: .*does not fit a 32-bit target"):
        wide.mm_to_counts(far)
    with pytest.raises(ScalingError, match=r"^node 3: position counts outside the int32 range"):
        a.counts_to_mm(np.array([0] * 2 + [2**31] + [0] * 13, dtype=np.int64))
    with pytest.raises(ScalingError, match=r"^node 2: position counts must be whole numbers"):
        a.counts_to_mm(np.array([0.0, 0.5] + [0.0] * 14))
