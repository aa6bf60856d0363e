"""The run's record in bounded memory (bridge/runstats.py): a preallocated ring of per-cycle rows that reads
like the lists it replaced, dropping the oldest rows beyond its capacity, and running statistics that give
the summary's whole-run figures: equal to the figures computed from the rows, on a run and beyond the ring."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

import bridge.runstats as rs
from bridge.config import load_config
from bridge.demo import run_on_rig
from bridge.runstats import PREFAULT_CYCLES, CycleRecord, LogHistogram
from bridge.summary import format_summary
from bridge.trajectories import demo_stride
from drivers.sim import FaultSpec

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

T = 0.01
EXACT = ("track_max_mm", "track_max_mrad", "residual_max_mm", "residual_comp_max_mm", "residual_excluded_cycles",
         "following_max_mm", "tension_min_n", "tension_max_n", "margin_min_n", "work_max_ms")
SUMS = ("track_rms_mm", "track_rms_mrad", "work_mean_ms")     # running sums: equal to ~1e-12
P99 = "residual_comp_p99_mm"                                  # the histogram's resolution: 0.28 %


def array_figures(r: dict[str, np.ndarray]) -> dict[str, float]:
    """The summary's figures as the session computed them from the whole record's arrays."""
    pose, tgt = r["pose"], r["pose_target"]
    dp = np.linalg.norm(pose[:, :3] - tgt[:, :3], axis=1)
    da = np.linalg.norm(pose[:, 3:] - tgt[:, 3:], axis=1) * 1e3
    tens = r["tension_n"]
    tens = tens[np.isfinite(tens).all(axis=1)]
    ok = r["all_in"].astype(bool)
    raw, comp = r["residual_mm"][ok], r["residual_comp_mm"][ok]
    return {
        "track_max_mm": float(dp.max()), "track_rms_mm": float(np.sqrt(np.mean(dp ** 2))),
        "track_max_mrad": float(da.max()), "track_rms_mrad": float(np.sqrt(np.mean(da ** 2))),
        "residual_max_mm": float(np.max(raw)) if raw.size else math.nan,
        "residual_comp_max_mm": float(np.max(comp)) if comp.size else math.nan,
        "residual_comp_p99_mm": float(np.percentile(comp, 99)) if comp.size else math.nan,
        "residual_excluded_cycles": int(len(ok) - np.count_nonzero(ok)),
        "following_max_mm": float(np.nanmax(r["following_mm"])),
        "tension_min_n": float(tens[:, 0].min()) if tens.size else math.nan,
        "tension_max_n": float(tens[:, 1].max()) if tens.size else math.nan,
        "margin_min_n": float(np.nanmin(r["margin_n"])),
        "work_max_ms": float(np.max(r["work_s"]) * 1e3), "work_mean_ms": float(np.mean(r["work_s"]) * 1e3),
    }


def assert_figures(got: dict[str, float], want: dict[str, float], *, exact_sums: bool) -> None:
    for k in EXACT:
        assert got[k] == want[k], (k, got[k], want[k])
    for k in SUMS:
        assert got[k] == want[k] if exact_sums else got[k] == pytest.approx(want[k], rel=1e-12, abs=0), k
    assert got[P99] == want[P99] if exact_sums else abs(got[P99] / want[P99] - 1) < 0.0028, (got[P99], want[P99])


def synthetic(rec: CycleRecord, cycles: int, seed: int = 1) -> None:
    """Rows like the cycle's: a tension vector every 10th cycle, a margin every 5th, some cycles without
    every TPDO1 (their following error NaN now and then), the supervisor's state strings."""
    rng = np.random.default_rng(seed)
    nan2 = np.array([math.nan, math.nan])
    for k in range(cycles):
        q = rng.normal(size=6)
        all_in = bool(rng.random() > 0.1)
        rec.add(k * T, k * T * 0.9, 1.0, q, q + rng.normal(scale=0.01, size=6), rng.normal(size=16),
                rng.normal(size=16), float(rng.lognormal(-3, 1)), float(rng.lognormal(-9, 1.5)),
                float(rng.normal(300, 50)) if k % 5 == 0 else math.nan,
                np.array(sorted(rng.uniform(20, 2000, size=2))) if k % 10 == 0 else nan2,
                float(rng.random()) if all_in or k % 3 else math.nan, np.full(16, 15 + k % 2, dtype=np.int64),
                k % 7 != 0, "moving" if k < cycles - 20 else "stopping", float(rng.uniform(1e-4, 2e-3)),
                float(rng.normal(0, 1e-5)), all_in, not all_in)


# --------------------------------------------------------------------------- the ring

def test_the_ring_keeps_the_last_rows_in_order_and_reads_like_lists() -> None:
    rec = CycleRecord(capacity=50)
    synthetic(rec, 137)
    assert (rec.cycles, rec.rows, rec.dropped, rec.first_cycle) == (137, 50, 87, 87)
    a = rec.arrays()
    assert list(a) == [name for name, _ in rs.COLUMNS]
    assert {k: v.shape[0] for k, v in a.items()} == {k: 50 for k in a}
    assert a["pose"].shape == (50, 6) and a["controlwords"].dtype == np.int64 and a["sent"].dtype == bool
    np.testing.assert_array_equal(a["time_s"], np.arange(87, 137) * T)        # oldest first: cycles 87 … 136
    np.testing.assert_array_equal(a["sent"], [k % 7 != 0 for k in range(87, 137)])
    assert rec.sent[-1] is (136 % 7 != 0) and rec.missed[0] is bool(a["missed"][0])
    assert rec.time_s[-1] == pytest.approx(1.36) and rec.state[-1] == "stopping" and len(rec.tau_s) == 50
    assert rec.time_s[:2] == [0.87, 0.88] and max(rec.tau_s) == a["tau_s"].max()
    assert str(a["state"].dtype) == "<U8" and set(a["state"]) == {"moving", "stopping"}
    np.testing.assert_array_equal(rec.positions_mm[-1], a["positions_mm"][-1])
    np.testing.assert_array_equal(np.asarray(rec.residual_comp_mm), a["residual_comp_mm"])
    with pytest.raises(IndexError):
        rec.time_s[50]
    full = rec.nbytes
    assert full == 50 * rec.row_bytes
    rec.trim()                                   # full already: nothing to shrink, same rows
    np.testing.assert_array_equal(rec.arrays()["time_s"], a["time_s"])
    short = CycleRecord(capacity=50)
    synthetic(short, 20)
    assert short.nbytes == 50 * short.row_bytes and short.dropped == 0
    short.trim()
    assert short.nbytes == 20 * short.row_bytes and short.rows == 20
    synthetic(short, 45)                          # a trimmed record that goes on is a ring again
    assert (short.rows, short.dropped) == (50, 15) and short.nbytes == 50 * short.row_bytes
    assert short.time_s[0] == pytest.approx(15 * T) and short.time_s[-1] == pytest.approx(44 * T)


def test_an_empty_record_reads_as_empty_lists() -> None:
    rec = CycleRecord()
    assert len(rec.time_s) == 0 and not rec.sent and rec.nbytes == 0
    assert all(v.shape == (0,) for v in rec.arrays().values())


def test_the_ring_is_allocated_up_front_and_its_pages_written_within_the_prefault_cycles() -> None:
    """Flat memory: after PREFAULT_CYCLES rows, 20,000 more cost no resident memory (they would cost
    20,000 × ~580 B = 11.6 MB if the ring's pages were written only as the rows come)."""
    def rss_mb() -> float:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    rec = CycleRecord()
    synthetic(rec, PREFAULT_CYCLES, seed=2)
    assert rec.nbytes == rec.capacity * rec.row_bytes > 20_000 * 500
    before = rss_mb()
    synthetic(rec, 20_000, seed=3)
    assert rss_mb() - before < 2.0
    assert rec.rows == min(rec.capacity, PREFAULT_CYCLES + 20_000)


# --------------------------------------------------------------------------- running figures

def test_running_figures_equal_the_arrays_figures_and_the_record_gives_the_exact_ones() -> None:
    rec = CycleRecord(capacity=10_000)
    synthetic(rec, 6_000)
    want = array_figures(rec.arrays())
    assert want["residual_excluded_cycles"] > 0 and math.isfinite(want["tension_min_n"])
    assert_figures(rec.running.figures(), want, exact_sums=False)
    assert_figures(rec.figures(), want, exact_sums=True)          # the ring holds every cycle: from the rows
    small = CycleRecord(capacity=500)                              # the same rows through a small ring
    synthetic(small, 6_000)
    assert small.dropped == 5_500
    assert_figures(small.figures(), want, exact_sums=False)        # the whole run's, not the last 500 rows'
    assert small.figures()["track_max_mm"] != array_figures(small.arrays())["track_max_mm"]


def test_the_histograms_percentile_is_within_its_resolution() -> None:
    rng = np.random.default_rng(4)
    for x in (rng.lognormal(-9, 2, size=20_000), rng.uniform(0, 1e-3, size=777), np.array([3e-5]),
              np.r_[np.zeros(50), rng.lognormal(-6, 1, size=500)]):
        h = LogHistogram()
        for v in x:
            h.add(float(v))
        for p in (50.0, 99.0, 100.0):
            exact = float(np.percentile(x, p))
            assert abs(h.percentile(p) - exact) <= 0.0028 * exact, (p, h.percentile(p), exact)
    h = LogHistogram()
    assert math.isnan(h.percentile(99.0))
    h.add(1e-4)
    h.add(math.nan)
    assert math.isnan(h.percentile(99.0))                        # as np.percentile: NaN in, NaN out


# --------------------------------------------------------------------------- a run

@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


def silenced_run(cfg):
    """A 3 s stride whose node 12 stops sending TPDOs mid-stride: cycles without every TPDO1, then the stop."""
    state: dict[str, int | None] = {"k": None}

    def hook(rig, runner, k):
        if state["k"] is None and k > 0 and runner.tau_s >= 1.3 + runner.null_offset_until_s:
            state["k"] = k
            rig.net.inject(FaultSpec.parse("node=12,kind=silence"))
    result, _, _ = run_on_rig(cfg, demo_stride(cfg, 3.0, T), rig_hooks=[hook])
    return result


@pytest.fixture(scope="module")
def whole(cfg):
    return silenced_run(cfg)


def test_a_runs_summary_is_the_arrays_figures(whole) -> None:
    st = whole.stats
    rec = st.record
    assert rec.dropped == 0 and rec.rows == st.cycles and rec.nbytes == st.cycles * rec.row_bytes   # trimmed
    want = array_figures(rec.arrays())
    assert want["residual_excluded_cycles"] > 0
    assert_figures(rec.running.figures(), want, exact_sums=False)
    assert_figures(whole.summary, want, exact_sums=True)
    assert whole.summary["record_rows_dropped"] == 0


def test_beyond_the_capacity_the_summary_stays_the_whole_runs(cfg, whole,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(rs, "RECORD_CAPACITY", 120)
    small = silenced_run(cfg)
    st, rec = small.stats, small.stats.record
    assert st.cycles == whole.stats.cycles > 300
    assert rec.capacity == 120 and rec.rows == 120 and rec.dropped == st.cycles - 120
    mine, theirs = rec.arrays(), whole.stats.record.arrays()
    for k in mine:                         # the last 120 rows of the same (deterministic) run
        if k != "time_s":                  # (the run's t = 0 follows the wall time of the start-up)
            np.testing.assert_array_equal(mine[k], theirs[k][-120:], err_msg=k)
    np.testing.assert_allclose(np.diff(mine["time_s"]), np.diff(theirs["time_s"][-120:]), atol=1e-9)
    assert_figures(small.summary, whole.summary, exact_sums=False)
    assert small.summary["record_rows_dropped"] == st.cycles - 120
    tail = array_figures(mine)             # the last rows' own figures are not the run's
    assert small.summary["residual_max_mm"] > 1.5 * tail["residual_max_mm"]
    assert small.summary["track_rms_mm"] < 0.8 * tail["track_rms_mm"]
    rows = {line.split("  ")[1].strip() for line in format_summary(small.summary, small.reason).splitlines()}
    assert rows == {line.split("  ")[1].strip() for line in format_summary(whole.summary, whole.reason).splitlines()}
