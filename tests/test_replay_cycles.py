"""Replay follows the live master's cycle: SYNC numbering, first TPDO1 per SYNC, no pose before positions, tensions."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from bridge.allocation import allocator_for
from bridge.canlog import CanRecord
from bridge.config import Config, load_config
from bridge.replay import TENSION_EVERY, LogReplayer, iter_summary
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.tension import TensionCheck, TensionLimits, gated_load_set, load_sets

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

T = 0.01


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config("config/skatebot.yaml")


def _log(cfg: Config, n: int, *, silent_until: dict[int, int] | None = None,
         late: tuple[int, int] | None = None, dup: tuple[int, int] | None = None) -> tuple[list[CanRecord], np.ndarray]:
    """n SYNC cycles of a slow sway: RPDO1s, SYNC, TPDO1s. `silent_until[node] = c`: that node sends
    no TPDO1 before SYNC c. `late = (node, c)`: that node's TPDO1 of SYNC c arrives after SYNC c+1,
    just before its TPDO1 of SYNC c+1. `dup = (node, c)`: a second, different TPDO1 follows that node's
    TPDO1 of SYNC c. Returns the records and the counts sent per SYNC (n, 16)."""
    alloc = allocator_for(cfg)
    geom = Geometry.from_dict(cfg.geometry)
    silent_until = silent_until or {}
    recs: list[CanRecord] = []
    sent = np.zeros((n, len(cfg.nodes)), dtype=np.int64)
    t = 100.0
    held: CanRecord | None = None
    for c in range(1, n + 1):
        q = np.array([30 * np.sin(0.5 * c * T), 0.0, 1500.0, 0.0, 0.0, 0.02 * np.sin(0.3 * c * T)])
        counts = alloc.mm_to_counts(alloc.allocate(inverse_kinematics(geom, q)))
        sent[c - 1] = counts
        for j, node in enumerate(cfg.nodes):
            recs.append(CanRecord(t + 1e-4 * j, "vcan0", 0x200 + node, False, False,
                                  struct.pack("<Hi", 0x0F, int(counts[j]))))
        t += 0.002
        recs.append(CanRecord(t, "vcan0", 0x080, False, False, b""))
        for j, node in enumerate(cfg.nodes):
            rec = CanRecord(t + 1e-4 * (j + 1), "vcan0", 0x180 + node, False, False,
                            struct.pack("<Hi", 0x0627, int(counts[j])))
            if c < silent_until.get(node, 0):
                continue
            if late == (node, c):
                held = rec
                continue
            if held is not None and late == (node, c - 1):
                recs.append(held)
                held = None
            recs.append(rec)
            if dup == (node, c):
                recs.append(CanRecord(rec.timestamp + 1e-5, "vcan0", rec.arbitration_id, False, False,
                                      struct.pack("<Hi", 0x0627, int(counts[j]) + 5000)))
        t += T - 0.002
    return recs, sent


def test_cycles_are_numbered_by_sync_and_start_once_every_drive_reported(cfg: Config) -> None:
    recs, sent = _log(cfg, 30, silent_until={5: 4, 11: 3})
    cols, _, res = LogReplayer(cfg).run(iter(recs))
    # SYNCs 1-3 have no position from node 5 yet: skipped; numbering keeps the SYNC count
    assert res.cycles == 30 and res.cycles_written == 27 and cols.cycle.tolist() == list(range(4, 31))
    counts_per_mm = np.array([c.counts_per_mm for c in cfg.carriage_list])
    np.testing.assert_allclose(cols.positions_mm, sent[3:] / counts_per_mm, rtol=0, atol=1e-12)
    assert np.isfinite(cols.pose).all() and cols.fk_residual_mm is not None
    assert np.max(cols.fk_residual_mm) < 1e-3          # exact lengths from whole counts


def test_late_and_duplicate_tpdo1_are_attributed_like_the_master(cfg: Config) -> None:
    recs, sent = _log(cfg, 20, late=(6, 10), dup=(6, 15))
    cols, _, res = LogReplayer(cfg).run(iter(recs))
    j = cfg.nodes.index(6)
    cpm = cfg.carriage(6).counts_per_mm
    row = {int(c): r for r, c in enumerate(cols.cycle)}
    d = res.drives[6]
    assert (d.missing_tpdo1, d.late_tpdo1, d.duplicate_tpdo1) == (1, 1, 1)
    assert cols.positions_mm[row[10], j] == sent[8, j] / cpm       # SYNC 10 unanswered in its window: held
    assert cols.positions_mm[row[11], j] == sent[10, j] / cpm      # the late answer is skipped, 11's own used
    assert cols.positions_mm[row[15], j] == sent[14, j] / cpm      # a duplicate: the first one counts
    assert sent[9, j] != sent[10, j] and sent[8, j] != sent[9, j]
    header, *lines = list(iter_summary(res))
    assert "late" in header and "dup" in header
    assert lines[j].split()[:5] == ["6", str(21 - 2), "1", "1", "1"]   # 21 frames: 19 used


def test_only_late_answers_in_a_window_the_last_one_is_used(cfg: Config) -> None:
    # node 9 silent for SYNCs 5-7, then its three late answers arrive after SYNC 8 with nothing newer
    recs, sent = _log(cfg, 12)
    j = cfg.nodes.index(9)
    tpdo = [r for r in recs if r.arbitration_id == 0x189]
    syncs = [r for r in recs if r.arbitration_id == 0x080]
    late = [tpdo[4], tpdo[5], tpdo[6]]
    keep = [r for r in recs if r not in (tpdo[4], tpdo[5], tpdo[6], tpdo[7])]
    at = keep.index(syncs[7]) + 1
    keep[at:at] = late
    cols, _, res = LogReplayer(cfg).run(iter(keep))
    row = {int(c): r for r, c in enumerate(cols.cycle)}
    cpm = cfg.carriage(9).counts_per_mm
    assert res.drives[9].missing_tpdo1 == 3 and res.drives[9].late_tpdo1 == 3
    assert cols.positions_mm[row[8], j] == sent[6, j] / cpm        # the last late answer (SYNC 7's)
    assert cols.positions_mm[row[9], j] == sent[8, j] / cpm        # back in step


def test_tensions_on_every_tenth_cycle_as_the_live_cycle_computes_them(cfg: Config) -> None:
    recs, _ = _log(cfg, 45)
    cols, _, _ = LogReplayer(cfg).run(iter(recs))
    assert cols.tensions is not None
    have = np.isfinite(cols.tensions).all(axis=1)
    assert cols.cycle[have].tolist() == [c for c in cols.cycle.tolist() if c % TENSION_EVERY == 0]
    geom = Geometry.from_dict(cfg.geometry)
    check = TensionCheck(geom, gated_load_set(load_sets(geom, cfg.loads)), TensionLimits.from_dict(cfg.tension))
    r = int(np.flatnonzero(have)[-1])
    np.testing.assert_allclose(cols.tensions[r], check.check(cols.pose[r]).tensions_n[0], rtol=0, atol=1e-9)
    assert np.all(cols.tensions[have] >= cfg.tension["min_n"] - 1e-6)
    cols0, _, _ = LogReplayer(cfg, tension_every=0).run(iter(recs))
    assert cols0.tensions is None


def test_a_log_cut_mid_run_has_no_target_before_every_drive_s_first_rpdo(cfg: Config, tmp_path) -> None:
    # the log starts at SYNC 1 itself (its RPDO1s were before the cut): no target for cycle 1, not 0 counts
    from bridge.canlog import write_log
    from bridge.replay import replay_log
    from bridge.telemetry import SinkSpec

    recs, sent = _log(cfg, 6)
    first_sync = next(i for i, r in enumerate(recs) if r.arbitration_id == 0x080)
    cut = recs[first_sync:]
    cols, _, res = LogReplayer(cfg).run(iter(cut))
    assert res.cycles == 6 and cols.cycle.tolist() == [1, 2, 3, 4, 5, 6]
    assert np.isnan(cols.pose_target[0]).all() and np.isnan(cols.targets_mm[0]).all()
    cpm = np.array([c.counts_per_mm for c in cfg.carriage_list])
    np.testing.assert_allclose(cols.targets_mm[1:], sent[1:] / cpm, rtol=0, atol=1e-12)
    assert np.isfinite(cols.pose_target[1:]).all() and np.isfinite(cols.pose).all()
    np.testing.assert_allclose(cols.pose_target[1:], cols.pose[1:], atol=1e-6)   # the drives report the targets
    # the NaN target row goes through the recording writer
    log = tmp_path / "cut.log"
    write_log(log, cut)
    out = replay_log(log, cfg, SinkSpec(rrd=tmp_path / "cut.rrd"), progress=False)
    assert out.rrd is not None and out.rrd.stat().st_size > 0 and out.cycles_written == 6
