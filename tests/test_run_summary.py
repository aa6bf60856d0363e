"""The run summary's FK residual maxima leave out cycles in which a TPDO1 was missing (a model
estimate stood in for the position, so the residual of that mix is stale), and say how many."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.config import load_config
from bridge.demo import run_on_rig
from bridge.session import EXIT_FAULT
from bridge.summary import format_summary
from bridge.trajectories import demo_stride
from drivers.sim import FaultSpec

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

T = 0.01
INJECT_S = 1.3   # path time after the start-up ramp: mid-stride


@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


@pytest.fixture(scope="module")
def silenced(cfg):
    """A 3 s stride whose node 12 stops sending TPDOs mid-stride (tpdo_missing stops the run)."""
    state: dict[str, int | None] = {"k": None}

    def hook(rig, runner, k):
        if state["k"] is None and k > 0 and runner.tau_s >= INJECT_S + runner.null_offset_until_s:
            state["k"] = k
            rig.net.inject(FaultSpec.parse("node=12,kind=silence"))
    result, rig, lines = run_on_rig(cfg, demo_stride(cfg, 3.0, T), rig_hooks=[hook])
    return result, state["k"], lines


def test_residual_maxima_exclude_cycles_without_all_tpdos(silenced) -> None:
    result, k, lines = silenced
    assert result.exit_code == EXIT_FAULT and result.reason.cause == "tpdo_missing", lines
    s, st = result.summary, result.stats
    rec = st.record.arrays()
    # node 12 is silent from cycle k to the end: every later cycle lacks its TPDO1
    assert s["residual_excluded_cycles"] == st.cycles - k == st.missing_tpdo_cycles > 0
    # the stale cycles do have larger residuals (else this test would prove nothing) ...
    assert rec["residual_mm"][k:].max() > 1.5 * rec["residual_mm"][:k].max()
    assert rec["residual_comp_mm"][k:].max() > 100 * rec["residual_comp_mm"][:k].max()
    # ... and the summary shows those of the cycles with every TPDO1 in
    assert s["residual_max_mm"] == pytest.approx(rec["residual_mm"][:k].max())
    assert s["residual_comp_max_mm"] == pytest.approx(rec["residual_comp_mm"][:k].max())
    assert s["residual_comp_p99_mm"] == pytest.approx(np.percentile(rec["residual_comp_mm"][:k], 99))
    assert s["residual_comp_max_mm"] < 0.01


def test_summary_rows_say_how_many_cycles_were_excluded(silenced) -> None:
    result, k, _ = silenced
    n = result.stats.cycles - k
    text = format_summary(result.summary, result.reason)
    rows = {line.split("  ")[1].strip(): line for line in text.splitlines()}
    raw = next(v for key, v in rows.items() if key.startswith("FK residual (raw)"))
    comp = next(v for key, v in rows.items() if key.startswith("FK residual (lag-compensated)"))
    assert f"max {result.summary['residual_max_mm']:.4f} mm ({n} cycles without all TPDOs excluded)" in raw
    assert f"({n} cycles without all TPDOs excluded)" in comp


def _summary(**kw):
    s = {"cycles": 10, "missed_cycles": 0, "late_starts": 0, "overruns": 0, "missing_tpdo_cycles": 0,
         "track_max_mm": 1.0, "track_rms_mm": 0.5, "bound_mm": 2.0, "track_max_mrad": 1.0, "track_rms_mrad": 0.5,
         "bound_mrad": 2.0, "residual_max_mm": 0.147, "residual_comp_max_mm": 0.0002, "residual_comp_p99_mm": 0.0001,
         "following_max_mm": 0.0, "tension_min_n": 100.0, "tension_max_n": 200.0, "margin_min_n": 50.0,
         "bus_load": 0.33, "peak_carriage_fraction": 0.88, "work_max_ms": 1.0, "work_mean_ms": 0.5}
    s.update(kw)
    return format_summary(s, None)


def test_summary_without_exclusions_and_with_all_excluded() -> None:
    clean = _summary(residual_excluded_cycles=0)
    assert "excluded" not in clean and "max 0.1470 mm" in clean
    one = _summary(residual_excluded_cycles=1)
    assert "(1 cycle without all TPDOs excluded)" in one
    none_left = _summary(residual_excluded_cycles=10, residual_max_mm=math.nan, residual_comp_max_mm=math.nan,
                         residual_comp_p99_mm=math.nan)
    assert "nan" not in none_left
    assert none_left.count("none: no cycle with all TPDOs (10 cycles without all TPDOs excluded)") == 2
