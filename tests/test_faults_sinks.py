"""A sink of the run's record that fails mid-stride is a fault, `log_write_failed`, never an abort of the
cycle thread: the CAN log's disk fills up (ENOSPC) or hangs, the telemetry child dies or its queue
fills. Each time the path ramps down (all 16 targets together), the drives are disabled, the drives'
0x1016 watch on the master is released, the reason and the summary are there, exit code 3."""
from __future__ import annotations

import builtins
import errno
import os
import signal
import threading
import time
from pathlib import Path

import pytest

import bridge.canlog.writer
from bridge.assembly import master_settings
from bridge.canlog import CanLogWriter
from bridge.config import load_config
from bridge.demo import run_on_rig
from bridge.session import EXIT_FAULT
from bridge.summary import format_summary
from bridge.trajectories import demo_stride
from tests.test_faults_triggers import T, _at, _check_consistent_stop, _check_stop


@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


@pytest.fixture(scope="module")
def traj(cfg):
    return demo_stride(cfg, 3.0, T)


class SickFile:
    """The CAN log's file: its writes and flushes fail with ENOSPC once `full` is set; writes wait while
    `hung` is clear (a disk that stopped answering)."""

    def __init__(self, f) -> None:
        self.f = f
        self.full = False
        self.hung = threading.Event()
        self.hung.set()
        self.lines = 0

    def write(self, s: str) -> int:
        self.hung.wait(30.0)
        self._check()
        self.lines += s.count("\n")
        return self.f.write(s)

    def flush(self) -> None:
        self._check()      # a full disk shows where the buffered lines reach the OS
        self.f.flush()

    def _check(self) -> None:
        if self.full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self.f, name)


def _sick_log(path: Path, monkeypatch) -> tuple[CanLogWriter, SickFile]:
    with monkeypatch.context() as mp:
        mp.setattr(bridge.canlog.writer, "open", lambda *a, **kw: SickFile(builtins.open(*a, **kw)), raising=False)
        log = CanLogWriter(path, channel="cdpr")
    return log, log._file


def _check_safe_end(result, rig, lines, cfg) -> None:
    """Drives disabled, 0x1016 released, the `stopped:` reason and the summary, exit 3."""
    assert result.exit_code == EXIT_FAULT
    assert any(line.startswith("stopped: log_write_failed") for line in lines), lines
    assert "STOPPED: log_write_failed" in format_summary(result.summary, result.reason)
    master_id = master_settings(cfg, T).master_node_id
    for d in rig.net.drives.values():
        assert d.state.value == "switch on disabled" and d.nmt.name == "PREOPERATIONAL"
        assert master_id not in d.consumer_nodes()


def test_can_log_disk_full_mid_stride(cfg, traj, tmp_path, monkeypatch) -> None:
    log, f = _sick_log(tmp_path / "run.log", monkeypatch)

    def disk_full(rig):
        f.full = True
        log.flush(5.0)            # the writer thread meets ENOSPC now, in this cycle
        assert log.error is not None
    hook = _at(disk_full)
    try:
        result, rig, lines = run_on_rig(cfg, traj, rig_hooks=[hook], can_log=log)
    finally:
        with pytest.raises(Exception, match="No space left"):
            log.close()
    k = hook.state["k"]
    assert result.reason.cause == "log_write_failed" and "No space left on device" in result.reason.detail
    rec, k_trip = _check_stop(result, k, 0, "log_write_failed")
    _check_consistent_stop(result, rec, k_trip, list(range(16)), rig)
    _check_safe_end(result, rig, lines, cfg)
    assert rig.bus.unlogged > 0 and f.lines > 0     # frames after the failure: counted, never raised


def test_can_log_that_cannot_keep_up(cfg, traj, tmp_path, monkeypatch) -> None:
    log, f = _sick_log(tmp_path / "run.log", monkeypatch)

    def disk_hangs(rig):
        # from now on ≈ 10 cycles of frames (about 49 a cycle with RPDO2); the start-up's burst of SDO
        # frames (configure: about 1,700) came with the default bound
        log.max_backlog = 500
        f.hung.clear()
    hook = _at(disk_hangs)
    try:
        result, rig, lines = run_on_rig(cfg, traj, rig_hooks=[hook], can_log=log)
    finally:
        f.hung.set()
        log.close()
    k = hook.state["k"]
    assert result.reason.cause == "log_write_failed" and "cannot keep up" in result.reason.detail
    # the writer may still have been writing its last batch when the disk hung: within 2 batches of frames
    rec, k_trip = _check_stop(result, k, 25, "log_write_failed")
    _check_consistent_stop(result, rec, k_trip, list(range(16)), rig)
    _check_safe_end(result, rig, lines, cfg)
    assert rig.bus.unlogged == 0          # nothing dropped: the log is whole once the disk is back
    assert (tmp_path / "run.log").exists()


def test_telemetry_child_dies_mid_stride(cfg, traj, tmp_path) -> None:
    from bridge.telemetry import Event, SceneGeometry, SinkSpec
    from bridge.telemetry.process import TelemetryProcess

    rrd = tmp_path / "run.rrd"
    tel = TelemetryProcess(SceneGeometry.from_config(cfg), SinkSpec(rrd=rrd), node_ids=cfg.nodes,
                           flush_period_s=0.02)
    deadline = time.monotonic() + 60
    while not (tmp_path / "run.rrd.part").exists() and time.monotonic() < deadline:
        time.sleep(0.05)              # the child is ready: it opened its file

    def kill_child(rig):
        os.kill(tel.pid, signal.SIGKILL)
        tel._proc.join(10.0)
        tel.log_event(Event(time_s=0.0, cycle=None, node=None, kind="INFO", text="child killed"))
        end = time.monotonic() + 10.0
        while tel._failed is None and time.monotonic() < end:   # the feed thread meets the broken pipe
            time.sleep(0.01)
    hook = _at(kill_child)
    try:
        result, rig, lines = run_on_rig(cfg, traj, rig_hooks=[hook], telemetry=tel)
    finally:
        st = tel.close()
    k = hook.state["k"]
    assert result.reason.cause == "log_write_failed" and "telemetry" in result.reason.detail
    rec, k_trip = _check_stop(result, k, 0, "log_write_failed")
    _check_consistent_stop(result, rec, k_trip, list(range(16)), rig)
    _check_safe_end(result, rig, lines, cfg)
    assert st.rrd is None and not rrd.exists()


def test_telemetry_that_cannot_keep_up(cfg, traj) -> None:
    from bridge.telemetry.writer import LiveQueue

    tel = LiveQueue(20, 8, 16)       # the cycle's side of telemetry; the test drains it until mid-stride
    state = {"draining": True}

    def drain(runner, k):
        if state["draining"]:
            tel.take_stacked()

    def writer_stalls(rig):
        state["draining"] = False
    hook = _at(writer_stalls)
    result, rig, lines = run_on_rig(cfg, traj, hooks=[drain], rig_hooks=[hook], telemetry=tel)
    k = hook.state["k"]
    assert result.reason.cause == "log_write_failed" and "cannot keep up" in result.reason.detail
    rec, k_trip = _check_stop(result, k, 21, "log_write_failed")
    assert k_trip >= k + 19            # not before the queue was full
    _check_consistent_stop(result, rec, k_trip, list(range(16)), rig)
    _check_safe_end(result, rig, lines, cfg)
    assert "(1 dropped)" in result.reason.detail   # the first cycle that did not fit stops the run
