"""TelemetryProcess: the live writer in a child process gives the same recording as the in-process
writer, keeps the parent's counters, survives SIGINT, and never presents a broken run as whole."""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.errors import UserError
from bridge.telemetry import Event, SinkSpec, TelemetryWriter, read_rrd
from bridge.telemetry.process import TelemetryProcess
from tests.test_telemetry import NODES, geometry, make_samples  # noqa: F401 - the fixture

META = {"config_hash": "deadbeef", "program_version": "0.1.0"}


def feed(w: TelemetryWriter | TelemetryProcess, samples: list, pause_every: int = 0) -> None:
    for k, s in enumerate(samples):
        w.log_cycle(s)
        if k == 3:
            w.log_event(Event(time_s=s.time_s, cycle=s.cycle, node=5, kind="EMCY", text="0x8611 following error"))
        if pause_every and k % pause_every == 0:
            time.sleep(0.01)   # several batches, as live
    w.log_event(Event(time_s=samples[-1].time_s, cycle=samples[-1].cycle + 1, node=None, kind="NMT",
                      text="event naming a cycle never sent"))


def test_same_recording_as_the_in_process_writer(tmp_path: Path, geometry) -> None:  # noqa: F811
    samples = make_samples(150)
    a, b = tmp_path / "thread.rrd", tmp_path / "process.rrd"
    w = TelemetryWriter(geometry, SinkSpec(rrd=a), node_ids=NODES, meta=META, flush_period_s=0.02)
    feed(w, samples, pause_every=20)
    w.close()
    p = TelemetryProcess(geometry, SinkSpec(rrd=b), node_ids=NODES, meta=META, flush_period_s=0.02)
    feed(p, samples, pause_every=20)
    st = p.close()
    assert (st.cycles_queued, st.cycles_sent, st.cycles_dropped, st.cycles_rejected) == (150, 150, 0, 0)
    assert st.rrd == b and b.exists() and not (tmp_path / "process.rrd.part").exists()
    assert st.events_sent == 2 and st.scenes_sent > 0 and st.first_error is None
    ra, rb = read_rrd(a), read_rrd(b)
    assert ra.entity_paths() == rb.entity_paths()
    for entity in ("platform/pose", "cables/3/tension", "drives/7/following_error", "bus/load"):
        ia, va = ra.scalars(entity)
        ib, vb = rb.scalars(entity)
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(va, vb)
    (ca, ta), (cb, tb) = ra.column("events", "TextLog:text"), rb.column("events", "TextLog:text")
    assert ca.tolist() == cb.tolist() and ta == tb and len(tb) == 2
    assert rb.static_value("meta", "config_hash") == ["deadbeef"]


def test_malformed_sample_rejected_in_the_parent(tmp_path: Path, geometry) -> None:  # noqa: F811
    samples = make_samples(6)
    samples[2].lengths = np.zeros(7)
    with TelemetryProcess(geometry, SinkSpec(rrd=tmp_path / "a.rrd"), node_ids=NODES, flush_period_s=0.01) as p:
        for s in samples:
            p.log_cycle(s)
    st = p.close()
    assert st.cycles_rejected == 1 and st.cycles_sent == 5
    assert st.first_error is not None and f"cycle {samples[2].cycle}: lengths" in st.first_error


def test_missing_directory_is_a_one_line_user_error(tmp_path: Path, geometry) -> None:  # noqa: F811
    with pytest.raises(UserError, match=r"--rrd .*: directory .* does not exist"):
        TelemetryProcess(geometry, SinkSpec(rrd=tmp_path / "no" / "a.rrd"), node_ids=NODES)


def test_sigint_does_not_reach_the_child(tmp_path: Path, geometry) -> None:  # noqa: F811
    p = TelemetryProcess(geometry, SinkSpec(rrd=tmp_path / "a.rrd"), node_ids=NODES, flush_period_s=0.01)
    feed(p, make_samples(30))
    time.sleep(0.5)
    assert p.pid is not None
    os.kill(p.pid, signal.SIGINT)      # as a Ctrl-C to the whole process group would
    os.kill(p.pid, signal.SIGTERM)
    time.sleep(0.3)
    st = p.close()
    assert st.cycles_sent == 30 and st.rrd is not None and st.rrd.exists()


def test_dead_child_drops_and_leaves_no_whole_file(tmp_path: Path, geometry) -> None:  # noqa: F811
    out = tmp_path / "a.rrd"
    p = TelemetryProcess(geometry, SinkSpec(rrd=out), node_ids=NODES, flush_period_s=0.01)
    samples = make_samples(40)
    feed(p, samples[:20])
    deadline = time.monotonic() + 60
    while not (tmp_path / "a.rrd.part").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert p.pid is not None
    os.kill(p.pid, signal.SIGKILL)
    time.sleep(0.3)
    for s in samples[20:]:
        p.log_cycle(s)
    t0 = time.monotonic()
    st = p.close()
    assert time.monotonic() - t0 < 10
    assert st.rrd is None and not out.exists()
    assert st.cycles_dropped >= 20 and st.cycles_queued == 40
    assert st.first_error is not None and "telemetry process ended" in st.first_error
