"""Telemetry: events land on the run's own `time` timeline; ropes coloured by carried tension, else lag error."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from bridge.config import Config, load_config
from bridge.telemetry import (
    CycleColumns,
    CycleSample,
    Event,
    SinkSpec,
    TelemetryWriter,
    length_error_scale_mm,
    read_rrd,
)

MASTER_CLOCK_S = 1671.25     # a perf_counter reading: the master's clock, not the run's


@pytest.fixture(autouse=True)
def _strict_rerun() -> None:
    rr.set_strict_mode(True)


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config("config/skatebot.yaml")


def samples(cfg: Config, n: int, *, first: int = 40, t0: float = 0.5, dt: float = 0.01,
            error_mm: float = 0.0, tension_at: tuple[int, ...] = ()) -> list[CycleSample]:
    """n cycles numbered from `first` at t0 + k·dt, rope length error `error_mm`, tensions at some rows."""
    rng = np.random.default_rng(3)
    out = []
    for k in range(n):
        pose = np.array([0.0, 0.0, 1500.0, 0.0, 0.0, 0.0]) + rng.normal(size=6) * [5, 5, 5, 0.01, 0.01, 0.01]
        lengths = rng.uniform(900, 2800, 8)
        out.append(CycleSample(
            cycle=first + k, time_s=t0 + k * dt, pose=pose, pose_target=pose.copy(), lengths=lengths,
            lengths_target=lengths - error_mm, positions_mm=rng.uniform(0, 400, 16),
            targets_mm=rng.uniform(0, 400, 16),
            tensions=np.full(8, float(cfg.tension["max_n"])) if k in tension_at else None))
    return out


def events_of(path: Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    rec = read_rrd(path)
    cyc, text = rec.column("events", "TextLog:text", "cycle")
    t, _ = rec.column("events", "TextLog:text", "time")
    return cyc, t, [x[0] for x in text]


def test_live_event_with_a_cycle_lands_on_that_cycles_time(tmp_path: Path, cfg: Config) -> None:
    run = samples(cfg, 30)
    w = TelemetryWriter.for_config(cfg, SinkSpec(rrd=tmp_path / "a.rrd"), flush_period_s=0.01)
    for s in run[:10]:
        w.log_cycle(s)
    w.flush()
    # logged before its cycle's sample, stamped with the master's monotonic clock
    w.log_event(Event(time_s=MASTER_CLOCK_S, cycle=run[20].cycle, node=3, kind="402", text="enabled"))
    w.flush()
    for s in run[10:]:
        w.log_cycle(s)
    w.log_event(Event(time_s=MASTER_CLOCK_S + 0.01, cycle=run[5].cycle, node=4, kind="EMCY", text="0x8611"))
    w.log_event(Event(time_s=0.625, cycle=None, node=None, kind="INFO", text="no cycle"))
    w.log_event(Event(time_s=0.75, cycle=run[-1].cycle + 100, node=None, kind="WARN", text="never logged"))
    w.close()
    cyc, t, text = events_of(tmp_path / "a.rrd")
    got = {x.split(": ", 1)[1]: (int(c), float(tt)) for c, tt, x in zip(cyc, t, text)}
    assert got["enabled"] == (run[20].cycle, pytest.approx(run[20].time_s, abs=1e-9))
    assert got["0x8611"] == (run[5].cycle, pytest.approx(run[5].time_s, abs=1e-9))
    # no cycle: keeps its own time, shown at the last cycle logged by then
    assert got["no cycle"] == (run[12].cycle, pytest.approx(0.625, abs=1e-9))
    # a cycle that never came: keeps its own time
    assert got["never logged"] == (run[-1].cycle + 100, pytest.approx(0.75, abs=1e-9))
    assert all(tt < 1.0 for tt in t), "an event stayed on the master's clock"


def test_replay_path_stamps_events_on_their_cycle(tmp_path: Path, cfg: Config) -> None:
    run = samples(cfg, 12, first=1, t0=0.125)
    cols = CycleColumns.from_samples(run, 8, 16)
    evs = [Event(time_s=run[3].time_s + 0.004, cycle=run[3].cycle, node=2, kind="NMT", text="between SYNCs"),
           Event(time_s=0.01, cycle=0, node=None, kind="NMT", text="before the first SYNC")]
    with TelemetryWriter.for_config(cfg, SinkSpec(rrd=tmp_path / "r.rrd")) as w:
        w.write_columns(cols, evs)
    cyc, t, text = events_of(tmp_path / "r.rrd")
    got = {x.split(": ", 1)[1]: (int(c), float(tt)) for c, tt, x in zip(cyc, t, text)}
    assert got["between SYNCs"] == (run[3].cycle, pytest.approx(run[3].time_s, abs=1e-9))
    assert got["before the first SYNC"] == (0, pytest.approx(0.01, abs=1e-9))


def _rgb(colours: list) -> np.ndarray:
    """(scenes, ropes, 3) RGB from Rerun's packed RGBA u32."""
    c = np.asarray(colours, dtype=np.uint64)
    return np.stack([(c >> 24) & 0xFF, (c >> 16) & 0xFF, (c >> 8) & 0xFF], axis=-1).astype(int)


def test_normal_drive_lag_is_not_red_before_the_first_tension(tmp_path: Path, cfg: Config) -> None:
    scale = length_error_scale_mm(cfg)
    lag = max(c.lag_s for c in cfg.carriage_list)
    assert scale == pytest.approx(cfg.ropes["max_speed_mm_s"] * (lag + cfg.bus["sync_period_ms"] / 1e3))
    # 0.1 s apart: every row is a scene; no tension in the first 3, then one at row 3
    typical = samples(cfg, 5, dt=0.1, error_mm=0.07 * scale, tension_at=(3,))   # ~2 mm on skatebot
    beyond = samples(cfg, 2, first=100, t0=5.0, dt=0.1, error_mm=1.2 * scale)
    with TelemetryWriter.for_config(cfg, SinkSpec(rrd=tmp_path / "a.rrd")) as w:
        w.write_batch(typical)
    with TelemetryWriter.for_config(cfg, SinkSpec(rrd=tmp_path / "b.rrd")) as w:
        w.write_batch(beyond)
    rgb = _rgb(read_rrd(tmp_path / "a.rrd").column("world/cables", "LineStrips3D:colors")[1])
    assert rgb.shape == (5, 8, 3)
    assert np.all(rgb[:3, :, 1] > 180) and np.all(rgb[:3, :, 0] < 100)      # green: lag within its bound
    assert np.all(rgb[3:, :, 0] == 255) and np.all(rgb[3:, :, 1] < 100)     # max tension, carried to row 4
    far = _rgb(read_rrd(tmp_path / "b.rrd").column("world/cables", "LineStrips3D:colors")[1])
    assert np.all(far[..., 0] == 255) and np.all(far[..., 1] < 100)         # beyond the lag bound: red
