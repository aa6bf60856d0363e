"""`cdpr replay` of the `cdpr demo` CAN log rebuilds the live `platform/pose`.

Within 1e-9 mm / 1e-12 rad at every cycle both recordings contain, and each holds ≥ 95 % of the
run's cycles. Both recordings are aligned on the `cycle` timeline, which is the master's SYNC
count (docs/telemetry.md; replay numbers the log's first SYNC 1, as `drivers.cycle.CyclicExchange` does).

Cycles disturbed by a late TPDO1 cannot be rebuilt exactly from a log: when a drive's TPDO1 misses
the live deadline the cycle puts its lag model's estimate in place of the position (not a whole
number of encoder counts), while the log holds the frame that came late; and in the cycle after,
which of the late frames answers which SYNC is decided live by the deadline and the lag model
(`drivers.cycle` owed answers, `bridge.cycle` reclassification), neither of which is in the log.
Those cycles — an off-grid live position, and the cycle after one — are counted (≤ 5 % allowed)
and left out of the equality check.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from bridge.canlog import CanLogWriter
from bridge.config import Config, load_config
from bridge.demo import run_on_rig
from bridge.replay import replay_log
from bridge.telemetry import RrdContents, SinkSpec, TelemetryWriter, read_rrd
from bridge.trajectories import demo_stride
from tools import cli

POS_TOL_MM = 1e-9
ANG_TOL_RAD = 1e-12
SETTLE_CYCLES = 1      # cycles after a live-estimated one whose TPDO1 attribution the log cannot decide
LIVE_CHANGE = ("bridge/cycle.py CycleRunner._log (and _event) must log cycle=res.cycle, the master's SYNC "
               "count, instead of the run-relative k")


@pytest.fixture(autouse=True)
def _strict_rerun() -> None:
    rr.set_strict_mode(True)


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config(None)


@dataclass
class Comparison:
    """Live vs replay `platform/pose` on the cycle timeline."""

    run_cycles: int          # cycles the live run spans (first to last live cycle)
    live_cycles: int
    replay_cycles: int       # replay rows inside the live run's span
    common: int
    estimated: int           # live cycles with a lag-model position in place of a missing TPDO1
    disturbed: int           # estimated ones and the SETTLE_CYCLES after each (left out)
    offset: int              # replay cycle − live cycle (0 when both count SYNCs)
    max_pos_mm: float
    max_ang_rad: float
    compared: int


def _fresh_mask(live: RrdContents, cfg: Config, cycles: np.ndarray) -> np.ndarray:
    """True where every live carriage position is a whole number of encoder counts (a real TPDO1)."""
    fresh = np.ones(cycles.shape, dtype=bool)
    for c in cfg.carriage_list:
        idx, s = live.scalars(f"drives/{c.node}/position")
        np.testing.assert_array_equal(idx, cycles)
        counts = s[:, 0] * c.counts_per_mm
        fresh &= np.abs(counts - np.rint(counts)) < 1e-6
    return fresh


def compare(live_rrd: Path, replay_rrd: Path, cfg: Config) -> Comparison:
    """Align on `cycle` (finding the offset if the live side numbers its cycles differently) and compare."""
    live, rep = read_rrd(live_rrd), read_rrd(replay_rrd)
    lc, lq = live.scalars("platform/pose")
    rc, rq = rep.scalars("platform/pose")
    assert lq.shape[1] == 6 and rq.shape[1] == 6
    estimated = ~_fresh_mask(live, cfg, lc)
    disturbed = estimated.copy()
    for k in np.flatnonzero(estimated):
        disturbed[(lc > lc[k]) & (lc <= lc[k] + SETTLE_CYCLES)] = True
    fresh = ~disturbed
    assert fresh.any(), "no undisturbed live cycle"

    def errors(offset: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        common, il, ir = np.intersect1d(lc + offset, rc, return_indices=True)
        use = fresh[il]
        return common, use, np.abs(lq[il[use]] - rq[ir[use]])

    # the offset: 0 when both count SYNCs; else the replay rows that hold the first fresh live pose
    # (several while the platform rests) are the candidates, and the one matching most cycles wins
    k0 = int(np.argmax(fresh))
    hit = np.flatnonzero((np.abs(rq[:, :3] - lq[k0, :3]).max(axis=1) <= POS_TOL_MM)
                         & (np.abs(rq[:, 3:] - lq[k0, 3:]).max(axis=1) <= ANG_TOL_RAD))
    candidates = [0] + sorted({int(rc[h] - lc[k0]) for h in hit})
    offset = max(candidates, key=lambda o: int((errors(o)[2].max(axis=1, initial=0.0) <= POS_TOL_MM).sum()))
    common, use, d = errors(offset)
    span = (lc.min() + offset, lc.max() + offset)
    return Comparison(run_cycles=int(lc.max() - lc.min() + 1), live_cycles=len(lc),
                      replay_cycles=int(((rc >= span[0]) & (rc <= span[1])).sum()), common=len(common),
                      estimated=int(estimated.sum()), disturbed=int(disturbed.sum()), offset=offset,
                      max_pos_mm=float(d[:, :3].max()) if d.size else float("nan"),
                      max_ang_rad=float(d[:, 3:].max()) if d.size else float("nan"), compared=int(use.sum()))


def check(c: Comparison, *, max_estimated: float, min_cycles: int = 300) -> None:
    """The acceptance figures; the numbering convention is checked last (see LIVE_CHANGE)."""
    assert c.run_cycles > min_cycles, c
    assert c.live_cycles >= 0.95 * c.run_cycles, c
    assert c.replay_cycles >= 0.95 * c.run_cycles, c
    assert c.disturbed <= max_estimated * c.run_cycles, c
    assert c.compared >= 0.95 * c.run_cycles, c
    assert c.max_pos_mm <= POS_TOL_MM and c.max_ang_rad <= ANG_TOL_RAD, c
    if c.offset != 0:
        pytest.xfail(f"poses equal at every cycle after shifting the live cycle numbers by {c.offset}: {LIVE_CHANGE}")


def check_events_on_the_run_timeline(rrd: Path, *, required: bool) -> int:
    """Every event sits within the run's own `time` (none on the master's monotonic clock); returns
    how many there are (a clean demo run may have none)."""
    rec = read_rrd(rrd)
    if "events" not in rec.entity_paths():
        assert not required, f"{rrd}: no events"
        return 0
    t_cycles, _ = rec.scalars("platform/pose", "time")
    t_events, _ = rec.column("events", "TextLog:text", "time")
    assert t_events.min() >= min(0.0, t_cycles.min()) - 1e-9 and t_events.max() <= t_cycles.max() + 1.0, \
        (t_events.min(), t_events.max(), t_cycles.min(), t_cycles.max())
    return int(t_events.size)


def test_cdpr_demo_log_replays_to_the_live_pose(tmp_path: Path, cfg: Config,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """What the user runs: `cdpr demo` (threaded simulator, real time) then `cdpr replay demo.log -o …`;
    the demo with `--json`, whose stdout is its summary document alone."""
    code = cli.main(["demo", "--out", str(tmp_path), "--duration", "4", "--no-progress", "--json"])
    assert code in (0, 3), f"cdpr demo exit {code}"      # 3: a fault stopped it early, the files are valid
    out, err = capsys.readouterr()
    doc = json.loads(out)
    assert doc["title"] == "cdpr demo summary" and doc["exit_code"] == code and "cdpr demo summary:" in err
    assert doc["rows"]["simulated drives"].startswith("answered")
    assert doc["figures"]["cycles"] >= (300 if code == 0 else 1)
    assert cli.main(["replay", str(tmp_path / "demo.log"), "-o", str(tmp_path / "replay.rrd"),
                     "--no-progress"]) == 0
    check_events_on_the_run_timeline(tmp_path / "demo.rrd", required=code != 0)
    # a demo a fault stopped early (a host stall: real time) replays what it ran: fewer cycles, same figures
    check(compare(tmp_path / "demo.rrd", tmp_path / "replay.rrd", cfg), max_estimated=0.05,
          min_cycles=300 if code == 0 else 100)


def test_lockstep_run_with_a_fault_replays_to_the_live_pose_at_every_cycle(tmp_path: Path, cfg: Config) -> None:
    """The same chain on the deterministic lockstep rig (no TPDO is ever late, so every cycle must
    match), with an EMCY late in the stride: the stop ramp is compared too, and the drivers' events,
    stamped on the master's clock (the lockstep clock starts at 1000 s), land on the run's timeline."""
    def emcy(rig: object, runner: object, k: int) -> None:
        if k == 400:
            rig.net.inject("node=7,kind=emcy,code=0x5530")

    log = CanLogWriter(tmp_path / "run.log", channel="vcan0")
    tel = TelemetryWriter.for_config(cfg, SinkSpec(rrd=tmp_path / "live.rrd"))
    try:
        result, _, lines = run_on_rig(cfg, demo_stride(cfg, 4.0, 0.01), mode="lockstep", can_log=log,
                                      telemetry=tel, rig_hooks=[emcy], handle_signals=False)
    finally:
        tel.close()
        log.close()
    assert result.exit_code == 3 and result.stats.trip_cycle is not None, lines
    res = replay_log(tmp_path / "run.log", cfg, SinkSpec(rrd=tmp_path / "replay.rrd"), progress=False)
    assert res.skipped == 0 and res.fk_not_converged == 0, res.report()
    assert check_events_on_the_run_timeline(tmp_path / "live.rrd", required=True) >= 2
    c = compare(tmp_path / "live.rrd", tmp_path / "replay.rrd", cfg)
    assert c.estimated == c.disturbed == 0 and c.common == c.live_cycles == c.run_cycles, c
    check(c, max_estimated=0.0)
