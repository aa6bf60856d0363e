"""Telemetry writer: .rrd files read back with RrdReader must hold the logged entities and values."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import yaml

from bridge.errors import UserError
from bridge.telemetry import (
    CycleColumns,
    CycleSample,
    Event,
    SceneGeometry,
    SinkSpec,
    TelemetryWriter,
    read_rrd,
    statusword_state,
)
from bridge.telemetry.scene import decimate, quaternions_xyzw, rope_strips, rotation_matrices

ROOT = Path(__file__).resolve().parents[1]
NODES = list(range(1, 17))


@pytest.fixture(autouse=True)
def _strict_rerun() -> None:
    """Make Rerun raise on unloggable data instead of warning, so tests see every mistake."""
    rr.set_strict_mode(True)


@pytest.fixture(scope="module")
def geometry() -> SceneGeometry:
    cfg = yaml.safe_load((ROOT / "config" / "skatebot.yaml").read_text())
    return SceneGeometry.from_config(cfg)


def make_samples(n: int, seed: int = 0, *, tension_every: int = 2, ferr_every: int = 10,
                 dt: float = 0.01) -> list[CycleSample]:
    """Synthetic cycles with random but reproducible values in every field."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        pose = np.array([0.0, 0.0, 1500.0, 0.0, 0.0, 0.0]) + rng.normal(size=6) * [50, 50, 50, 0.05, 0.05, 0.05]
        state: list[str | int] = [0x0040 if k < n // 2 else 0x0627] * 16
        out.append(CycleSample(
            cycle=k + 7, time_s=(k + 7) * dt, pose=pose, pose_target=pose + rng.normal(size=6) * 1e-3,
            lengths=rng.uniform(700, 2900, 8), lengths_target=rng.uniform(700, 2900, 8),
            positions_mm=rng.uniform(0, 400, 16), targets_mm=rng.uniform(0, 400, 16),
            tensions=rng.uniform(20, 2000, 8) if k % tension_every == 0 else None,
            following_error_mm=rng.normal(size=16) * 0.1 if k % ferr_every == 0 else None,
            drive_states=state, bus_load=0.3 + 0.01 * rng.random(), cycle_time_s=dt + 1e-5 * rng.random(),
            fk_residual_mm=1e-4 * rng.random()))
    return out


def write_live(path: Path, geometry: SceneGeometry, samples: list[CycleSample], **kw: object) -> TelemetryWriter:
    w = TelemetryWriter(geometry, SinkSpec(rrd=path), node_ids=NODES, flush_period_s=0.02,
                        meta={"config_hash": "deadbeef", "program_version": "0.1.0",
                              "drive_identities": {"1": {"vendor_id": 0xCDA}}}, **kw)
    for s in samples:
        w.log_cycle(s)
    w.log_event(Event(time_s=samples[3].time_s, cycle=samples[3].cycle, node=5, kind="EMCY",
                      text="0x8611 following error"))
    w.log_event(Event(time_s=samples[4].time_s, cycle=samples[4].cycle, node=None, kind="NMT", text="start all"))
    w.close()
    return w


def test_pose_and_rope_scalars_round_trip_exactly(tmp_path: Path, geometry: SceneGeometry) -> None:
    samples = make_samples(120)
    write_live(tmp_path / "a.rrd", geometry, samples)
    rec = read_rrd(tmp_path / "a.rrd")
    idx, pose = rec.scalars("platform/pose")
    assert idx.tolist() == [s.cycle for s in samples]
    np.testing.assert_allclose(pose, np.array([s.pose for s in samples]), rtol=0, atol=1e-12)
    assert pose.dtype == np.float64
    _, target = rec.scalars("platform/pose_target")
    np.testing.assert_allclose(target, np.array([s.pose_target for s in samples]), rtol=0, atol=1e-12)
    t_idx, _ = rec.scalars("platform/pose", timeline="time")
    np.testing.assert_allclose(t_idx, [s.time_s for s in samples], atol=1e-9)
    for i in range(8):
        _, length = rec.scalars(f"cables/{i + 1}/length")
        np.testing.assert_array_equal(length[:, 0], [s.lengths[i] for s in samples])
        _, tgt = rec.scalars(f"cables/{i + 1}/target")
        np.testing.assert_array_equal(tgt[:, 0], [s.lengths_target[i] for s in samples])
    for j, node in enumerate(NODES):
        _, pos = rec.scalars(f"drives/{node}/position")
        np.testing.assert_array_equal(pos[:, 0], [s.positions_mm[j] for s in samples])
    _, load = rec.scalars("bus/load")
    np.testing.assert_array_equal(load[:, 0], [s.bus_load for s in samples])


def test_every_design_entity_is_present_on_both_timelines(tmp_path: Path, geometry: SceneGeometry) -> None:
    write_live(tmp_path / "a.rrd", geometry, make_samples(60))
    rec = read_rrd(tmp_path / "a.rrd")
    expected = {"world/anchors", "world/cables", "world/platform", "world/platform_target", "platform/pose",
                "platform/pose_target", "platform/fk_residual", "bus/load", "bus/cycle_time", "events", "meta"}
    expected |= {f"cables/{i}/{q}" for i in range(1, 9) for q in ("length", "target", "tension")}
    expected |= {f"drives/{n}/{q}" for n in NODES for q in ("position", "target", "following_error", "state")}
    missing = expected - rec.entity_paths()
    assert not missing, f"missing entities: {sorted(missing)}"
    for entity in expected - {"world/anchors", "meta"}:
        assert rec.timelines(entity) == {"cycle", "time"}, entity
    assert "Transform3D:translation" in rec.components("world/platform")
    assert "Boxes3D:half_sizes" in rec.components("world/platform")
    assert "Boxes3D:half_sizes" in rec.components("world/platform_target")
    assert "LineStrips3D:strips" in rec.components("world/cables")
    got = np.asarray(rec.static_value("world/anchors", "Points3D:positions"), dtype=float)
    np.testing.assert_allclose(got, geometry.frame_anchors, atol=1e-3)
    assert rec.blueprint_count == 1


def test_meta_and_events(tmp_path: Path, geometry: SceneGeometry) -> None:
    samples = make_samples(20)
    write_live(tmp_path / "a.rrd", geometry, samples)
    rec = read_rrd(tmp_path / "a.rrd")
    assert rec.static_value("meta", "config_hash") == ["deadbeef"]
    assert rec.static_value("meta", "program_version") == ["0.1.0"]
    assert '"vendor_id": 3290' in rec.static_value("meta", "drive_identities")[0]
    cyc, text = rec.column("events", "TextLog:text")
    _, level = rec.column("events", "TextLog:level")
    assert cyc.tolist() == [samples[3].cycle, samples[4].cycle]
    assert text == [["[EMCY] node 5: 0x8611 following error"], ["[NMT]: start all"]]
    assert level == [["ERROR"], ["INFO"]]


def test_optional_quantities_only_on_the_cycles_that_have_them(tmp_path: Path, geometry: SceneGeometry) -> None:
    samples = make_samples(50, tension_every=3, ferr_every=10)
    write_live(tmp_path / "a.rrd", geometry, samples)
    rec = read_rrd(tmp_path / "a.rrd")
    idx, ten = rec.scalars("cables/2/tension")
    with_t = [s for s in samples if s.tensions is not None]
    assert idx.tolist() == [s.cycle for s in with_t]
    np.testing.assert_array_equal(ten[:, 0], [s.tensions[1] for s in with_t])
    idx, fe = rec.scalars("drives/16/following_error")
    with_f = [s for s in samples if s.following_error_mm is not None]
    assert idx.tolist() == [s.cycle for s in with_f]
    np.testing.assert_array_equal(fe[:, 0], [s.following_error_mm[15] for s in with_f])


def test_drive_state_logged_on_change_with_statusword_decoded(tmp_path: Path, geometry: SceneGeometry) -> None:
    samples = make_samples(40)
    write_live(tmp_path / "a.rrd", geometry, samples)
    cyc, state = read_rrd(tmp_path / "a.rrd").column("drives/4/state", "StateChange:state")
    assert cyc.tolist() == [samples[0].cycle, samples[20].cycle]
    assert state == [["switch on disabled"], ["operation enabled"]]


def test_statusword_states_follow_the_design_table() -> None:
    assert statusword_state(0x0640) == "switch on disabled"
    assert statusword_state(0x0637) == "operation enabled"
    assert statusword_state(0x0221) == "ready to switch on"
    assert statusword_state(0x0008) == "fault"
    assert statusword_state(0x0007) == "quick stop active"
    assert statusword_state(0x0001) == "unknown 0x0001"


def test_scene_is_decimated_and_live_equals_batch(tmp_path: Path, geometry: SceneGeometry) -> None:
    samples = make_samples(300)  # 3 s at 100 Hz
    write_live(tmp_path / "live.rrd", geometry, samples)
    with TelemetryWriter(geometry, SinkSpec(rrd=tmp_path / "batch.rrd"), node_ids=NODES) as w:
        w.write_batch(samples)
    live, batch = read_rrd(tmp_path / "live.rrd"), read_rrd(tmp_path / "batch.rrd")
    live_cyc, _ = live.column("world/cables", "LineStrips3D:strips")
    batch_cyc, _ = batch.column("world/cables", "LineStrips3D:strips")
    assert 85 <= len(live_cyc) <= 92  # 30 Hz over 3 s
    assert live_cyc.tolist() == batch_cyc.tolist()
    assert np.all(np.diff(np.array([s.time_s for s in samples if s.cycle in set(live_cyc.tolist())])) > 1 / 30 - 0.011)
    for entity in ("platform/pose", "cables/3/tension", "drives/9/following_error"):
        li, lv = live.scalars(entity)
        bi, bv = batch.scalars(entity)
        np.testing.assert_array_equal(li, bi)
        np.testing.assert_array_equal(lv, bv)
    assert (live.entity_paths() - {"meta", "events"}) == batch.entity_paths()


def test_cable_strips_end_at_the_rotated_platform_points(tmp_path: Path, geometry: SceneGeometry) -> None:
    samples = make_samples(10)
    with TelemetryWriter(geometry, SinkSpec(rrd=tmp_path / "a.rrd"), node_ids=NODES, scene_hz=0) as w:
        w.write_batch(samples)
    rec = read_rrd(tmp_path / "a.rrd")
    cyc, strips = rec.column("world/cables", "LineStrips3D:strips")
    assert cyc.tolist() == [s.cycle for s in samples]
    k = 6
    got = np.asarray(strips[k], dtype=float)          # (8, 2, 3)
    pose = samples[k].pose
    rot = rotation_matrices(pose[None, 3:])[0]
    np.testing.assert_allclose(got[:, 0], geometry.frame_anchors, atol=1e-3)
    np.testing.assert_allclose(got[:, 1], pose[:3] + geometry.platform_points @ rot.T, atol=2e-3)
    _, trans = rec.column("world/platform", "Transform3D:translation")
    np.testing.assert_allclose(trans[k][0], pose[:3], atol=1e-3)
    _, quat = rec.column("world/platform", "Transform3D:quaternion")
    np.testing.assert_allclose(np.abs(np.dot(quat[k][0], quaternions_xyzw(pose[None, 3:])[0])), 1.0, atol=1e-6)


def test_quaternion_matches_rotation_matrix() -> None:
    rng = np.random.default_rng(3)
    ang = rng.uniform(-0.5, 0.5, size=(20, 3))
    q = quaternions_xyzw(ang)
    x, y, z, w = q.T
    r = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)
    np.testing.assert_allclose(r, rotation_matrices(ang), atol=1e-12)
    strips = rope_strips(np.zeros((1, 6)), np.ones((8, 3)), np.eye(8, 3))
    np.testing.assert_array_equal(strips[0, :, 1], np.eye(8, 3))


def test_cables_coloured_by_tension_carried_to_cycles_without_one(tmp_path: Path, geometry: SceneGeometry) -> None:
    samples = make_samples(3, tension_every=10)
    samples[0].tensions = np.full(8, 2000.0)                       # max tension → red
    for k, s in enumerate(samples):
        s.time_s = samples[0].time_s + k                            # one scene per sample
    samples[1].lengths_target = samples[1].lengths.copy()          # zero length error, but no tension:
    with TelemetryWriter(geometry, SinkSpec(rrd=tmp_path / "a.rrd"), node_ids=NODES) as w:
        w.write_batch(samples[:2])                                   # the last tension vector still rules
        w.write_batch(samples[2:])                                   # ... across batches too
    _, colours = read_rrd(tmp_path / "a.rrd").column("world/cables", "LineStrips3D:colors")
    assert len(colours) == 3
    for c in colours:
        assert (c[0] >> 24) & 0xFF == 255 and (c[0] >> 16) & 0xFF < 100       # RGBA packed as u32: red


def test_rrd_is_written_atomically(tmp_path: Path, geometry: SceneGeometry) -> None:
    out = tmp_path / "run.rrd"
    w = TelemetryWriter(geometry, SinkSpec(rrd=out), node_ids=NODES)
    w.write_batch(make_samples(5))
    assert not out.exists() and (tmp_path / "run.rrd.part").exists()
    stats = w.close()
    assert out.exists() and not (tmp_path / "run.rrd.part").exists()
    assert stats.rrd == out and stats.cycles_sent == 5


def test_full_queue_drops_are_counted_and_cycle_never_blocks(tmp_path: Path, geometry: SceneGeometry) -> None:
    samples = make_samples(30)
    w = TelemetryWriter(geometry, SinkSpec(rrd=tmp_path / "a.rrd"), node_ids=NODES, queue_size=5,
                        flush_period_s=30.0)
    t0 = time.perf_counter()
    for s in samples:
        w.log_cycle(s)
    assert time.perf_counter() - t0 < 1.0
    stats = w.close()
    assert (stats.cycles_dropped, stats.cycles_sent) == (25, 5)
    idx, _ = read_rrd(tmp_path / "a.rrd").scalars("platform/pose")
    assert idx.tolist() == [s.cycle for s in samples[:5]]


def test_malformed_sample_rejected_live_and_refused_in_batch(tmp_path: Path, geometry: SceneGeometry) -> None:
    samples = make_samples(6)
    samples[2].lengths = np.zeros(7)
    w = TelemetryWriter(geometry, SinkSpec(rrd=tmp_path / "a.rrd"), node_ids=NODES, flush_period_s=0.01)
    for s in samples:
        w.log_cycle(s)
    stats = w.close()
    assert stats.cycles_rejected == 1 and stats.cycles_sent == 5
    assert stats.first_error is not None and f"cycle {samples[2].cycle}: lengths" in stats.first_error
    with TelemetryWriter(geometry, SinkSpec(rrd=tmp_path / "b.rrd"), node_ids=NODES) as w2:
        with pytest.raises(ValueError, match=r"cycle \d+: lengths: expected 8 numbers, got shape \(7,\)"):
            w2.write_batch(samples)


def test_columns_validate_shapes() -> None:
    cols = CycleColumns.from_samples(make_samples(4), 8, 16)
    cols.validate(8, 16)
    cols.pose = cols.pose[:, :5]
    with pytest.raises(ValueError, match=r"pose: expected shape \(4, 6\)"):
        cols.validate(8, 16)


def test_disabled_writer_accepts_everything_and_writes_nothing(tmp_path: Path, geometry: SceneGeometry) -> None:
    w = TelemetryWriter(geometry, SinkSpec(), node_ids=NODES)
    for s in make_samples(10):
        w.log_cycle(s)
    stats = w.close()
    assert stats.rrd is None and stats.cycles_sent == 10 and not list(tmp_path.iterdir())


def test_sink_spec_errors_are_one_line() -> None:
    with pytest.raises(UserError, match="--connect 'localhost:9876': expected a URL starting with rerun://"):
        SinkSpec(connect="localhost:9876")
    with pytest.raises(UserError, match="directory .*nope does not exist"):
        TelemetryWriter(SceneGeometry(np.ones((8, 3)), np.ones((8, 3)), np.ones(3)),
                        SinkSpec(rrd=Path("/nonexistent/nope/x.rrd")))


def test_geometry_errors_name_the_field() -> None:
    with pytest.raises(ValueError, match=r"frame_anchors: expected \(n, 3\) numbers, got shape \(8, 2\)"):
        SceneGeometry(np.ones((8, 2)), np.ones((8, 3)), np.ones(3))
    with pytest.raises(ValueError, match="box_size_mm: expected 3 positive numbers"):
        SceneGeometry(np.ones((8, 3)), np.ones((8, 3)), [1.0, 0.0, 2.0])


def test_decimate_carries_across_batches() -> None:
    t = np.arange(100) * 0.01
    keep_all, _ = decimate(t, 30.0, None)
    k1, last = decimate(t[:37], 30.0, None)
    k2, _ = decimate(t[37:], 30.0, last)
    assert np.concatenate([k1, k2 + 37]).tolist() == keep_all.tolist()
    assert len(keep_all) == 30


def test_rerun_cli_verifies_the_file(tmp_path: Path, geometry: SceneGeometry) -> None:
    write_live(tmp_path / "a.rrd", geometry, make_samples(30))
    rerun_bin = Path(sys.executable).with_name("rerun")
    env = dict(os.environ, CI="true")  # no analytics
    res = subprocess.run([str(rerun_bin), "rrd", "verify", str(tmp_path / "a.rrd")], capture_output=True,
                         text=True, env=env, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "verified without error" in (res.stdout + res.stderr)


def test_event_from_a_bus_event() -> None:
    from drivers.events import Event as BusEvent, EventKind

    ev = Event.from_bus_event(BusEvent(1.5, 4, EventKind.DRIVE_FAULT, "statusword 0x0008"), cycle=150)
    assert (ev.cycle, ev.node, ev.kind, ev.level) == (150, 4, "FAULT", "ERROR")
    assert ev.line() == "[FAULT] node 4: statusword 0x0008"
    info = Event.from_bus_event(BusEvent(2.0, None, EventKind.INFO, "hello"), cycle=200)
    assert (info.kind, info.level, info.line()) == ("INFO", "INFO", "[INFO]: hello")
