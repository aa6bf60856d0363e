"""Telemetry memory: live cycles to an .rrd go out `chunk_s` at a time (few Rerun chunks, whose footer
metadata Rerun's file sink keeps until close), the recording is the same as sending every drain, and
the python side holds a bounded amount whatever the run's length."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bridge.telemetry import CycleColumns, Event, SinkSpec, TelemetryWriter, read_rrd
from bridge.telemetry.columns import CycleTimes
from bridge.telemetry.writer import RRD_CHUNK_S, HeldColumns, default_chunk_s
from tests.test_telemetry import NODES, geometry, make_samples  # noqa: F401 - the fixture

BATCH = 10   # cycles per drain: a 0.1 s flush period at a 10 ms cycle, as the telemetry process sends


def test_default_chunk_span_follows_the_sinks(tmp_path: Path, geometry, monkeypatch) -> None:  # noqa: F811
    import bridge.telemetry.writer as wr

    assert default_chunk_s(SinkSpec(rrd=tmp_path / "a.rrd")) == RRD_CHUNK_S > 1.0
    monkeypatch.setattr(wr, "RRD_BATCHING", False)
    assert default_chunk_s(SinkSpec(rrd=tmp_path / "a.rrd")) == 0.0     # batching off (RRD_BATCHING)
    monkeypatch.setattr(wr, "RRD_BATCHING", True)
    assert default_chunk_s(SinkSpec(rrd=tmp_path / "a.rrd", spawn=True)) == 0.0      # a viewer watches live
    assert default_chunk_s(SinkSpec(rrd=tmp_path / "a.rrd", connect="rerun+http://127.0.0.1:1/proxy")) == 0.0
    assert default_chunk_s(SinkSpec()) == 0.0
    with TelemetryWriter(geometry, SinkSpec(rrd=tmp_path / "b.rrd"), node_ids=NODES, threaded=False) as w:
        assert w.chunk_s == RRD_CHUNK_S


def _columns(first: int, n: int, dt: float = 0.01) -> CycleColumns:
    samples = make_samples(n)
    for k, s in enumerate(samples):
        s.cycle, s.time_s = first + k, (first + k) * dt
    return CycleColumns.from_samples(samples, 8, 16)


def test_held_columns_are_bounded_and_given_back_in_order() -> None:
    held = HeldColumns(span_s=1000.0, max_rows=100)
    for b in range(30):
        held.add(_columns(b * BATCH, BATCH))
        assert held.rows <= 100
        if held.due():
            assert held.rows == 100
            cols = held.take()
            assert cols is not None and cols.cycle.tolist() == list(range(b * BATCH - 90, (b + 1) * BATCH))
            assert held.rows == 0 and held.take() is None
    span = HeldColumns(span_s=0.5)
    for b in range(5):
        span.add(_columns(b * BATCH, BATCH))                # 10 ms apart: 0.49 s after 50 rows
        assert span.due() is False
    span.add(_columns(50, BATCH))
    assert span.due() is True
    zero = HeldColumns(span_s=0.0)
    zero.add(_columns(0, 1))
    assert zero.due() is True


def test_concat_fills_optional_columns_absent_from_some_parts() -> None:
    a, b = _columns(0, 3), _columns(3, 2)
    b.tensions = b.drive_states = b.bus_load = None
    a.fk_residual_mm = None
    out = CycleColumns.concat([a, b])
    out.validate(8, 16)
    assert out.cycle.tolist() == [0, 1, 2, 3, 4]
    assert out.tensions is not None and np.isnan(out.tensions[3:]).all()
    np.testing.assert_array_equal(out.tensions[:3], a.tensions)
    assert out.drive_states is not None and (out.drive_states[3:] == "").all()
    assert out.bus_load is not None and np.isnan(out.bus_load[3:]).all()
    assert out.fk_residual_mm is not None and np.isnan(out.fk_residual_mm[:3]).all()
    c = _columns(5, 1)
    c.tensions = None
    assert CycleColumns.concat([c, c]).tensions is None


def _write(path: Path, geometry, samples: list, chunk_s: float) -> TelemetryWriter:  # noqa: F811
    """The telemetry child's path: write_drained of BATCH cycles at a time, events on the way, close."""
    w = TelemetryWriter(geometry, SinkSpec(rrd=path), node_ids=NODES, threaded=False, chunk_s=chunk_s,
                        meta={"config_hash": "deadbeef"})
    for b in range(0, len(samples), BATCH):
        part = samples[b:b + BATCH]
        events = []
        if b == 100:
            events = [Event(time_s=part[2].time_s, cycle=part[2].cycle, node=5, kind="EMCY", text="with its cycle"),
                      Event(time_s=samples[0].time_s + 0.404, cycle=None, node=None, kind="INFO", text="no cycle"),
                      Event(time_s=0.0, cycle=samples[250].cycle, node=2, kind="402", text="cycle still to come"),
                      Event(time_s=0.5, cycle=samples[-1].cycle + 99, node=None, kind="WARN", text="never sent")]
        w.write_drained(CycleColumns.from_samples(part, 8, 16), events)
    w.close()
    return w


def test_long_chunks_give_the_same_recording_in_far_fewer_chunks(tmp_path: Path, geometry) -> None:  # noqa: F811
    samples = make_samples(600, tension_every=25, ferr_every=10)   # some drains have no tension at all
    every, held = tmp_path / "every.rrd", tmp_path / "held.rrd"
    _write(every, geometry, samples, chunk_s=0.0)
    w = _write(held, geometry, samples, chunk_s=2.0)
    assert w.stats().cycles_sent == 600 and w.stats().events_sent == 4 and w.stats().rrd == held
    a, b = read_rrd(every), read_rrd(held)
    assert a.entity_paths() == b.entity_paths()
    assert set(a.static) == set(b.static)
    compared = 0
    for entity in sorted(a.temporal):
        assert a.components(entity) == b.components(entity), entity
        for comp in sorted(a.components(entity) - set(a.static.get(entity, {}))):
            for timeline in ("cycle", "time"):
                ia, va = a.column(entity, comp, timeline)
                ib, vb = b.column(entity, comp, timeline)
                np.testing.assert_array_equal(ia, ib, err_msg=f"{entity} {comp} {timeline}")
                assert va == vb, f"{entity} {comp} {timeline}"
                compared += 1
    assert compared > 150
    # 60 drains of ~80 entities each vs one batch per 2 s of cycles (3 batches, the last at close)
    assert len(a.temporal["platform/pose"]) == 60 and len(b.temporal["platform/pose"]) == 3
    assert sum(map(len, b.temporal.values())) * 10 < sum(map(len, a.temporal.values()))
    cyc, text = b.column("events", "TextLog:text")
    got = {t[0].split(": ", 1)[1]: int(c) for c, t in zip(cyc, text)}
    assert got == {"with its cycle": samples[102].cycle, "no cycle": samples[40].cycle,
                   "cycle still to come": samples[250].cycle, "never sent": samples[-1].cycle + 99}


def test_the_child_path_sends_what_it_held_on_close(tmp_path: Path, geometry) -> None:  # noqa: F811
    samples = make_samples(40)
    w = TelemetryWriter(geometry, SinkSpec(rrd=tmp_path / "a.rrd"), node_ids=NODES, threaded=False, chunk_s=60.0)
    for b in range(0, 40, BATCH):
        w.write_drained(CycleColumns.from_samples(samples[b:b + BATCH], 8, 16),
                        [Event(time_s=samples[b].time_s, cycle=samples[b].cycle, node=1, kind="NMT", text=f"e{b}")])
    assert (w.sender.rows_sent, w._held.rows, w.sender.events_sent, len(w._pending)) == (0, 40, 0, 4)
    with pytest.raises(ValueError, match="lengths"):   # a malformed batch fails alone: the held rows stay
        bad = CycleColumns.from_samples(samples[:2], 8, 16)
        bad.lengths = np.zeros((2, 7))
        w.write_drained(bad, [])
    assert w._held.rows == 40
    st = w.close()   # as the child does when its parent is gone, without a final write_drained
    assert (st.cycles_sent, st.events_sent, st.rrd) == (40, 4, tmp_path / "a.rrd")
    idx, _ = read_rrd(tmp_path / "a.rrd").scalars("platform/pose")
    assert idx.tolist() == [s.cycle for s in samples]


def test_cycle_times_for_stamping_stay_in_fixed_arrays() -> None:
    times = CycleTimes(size=1000)
    for b in range(0, 50_000, 500):
        cyc = np.arange(b, b + 500, dtype=np.int64)
        times.add(cyc, cyc * 0.01)
    assert len(times) == 1000 and times._cycle.shape == (1000,)
    assert times.time_of(49_999) == pytest.approx(499.99) and times.time_of(48_999) is None
    assert times.last_at_or_before(495.004) == 49_500 and times.last_at_or_before(1.0) is None
    times.add(np.arange(0, 3000, dtype=np.int64), np.arange(3000) * 0.01)   # more rows than it keeps
    assert times.time_of(2000) == pytest.approx(20.0) and times.time_of(1999) is None
