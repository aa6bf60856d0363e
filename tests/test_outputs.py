"""Output files (.rrd, CAN logs) of `cdpr run`, `cdpr demo` and `cdpr replay`: never one of the inputs,
never replaced by a run that did not move, never put in place when incomplete (a full disk), and a
telemetry child that hangs costs a bounded wait and leaves no process behind."""
from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import rerun as rr

from bridge.canlog import CanLogWriter, write_log
from bridge.config import load_config
from bridge.errors import UserError
from bridge.telemetry import SinkSpec
from bridge.telemetry.process import CLOSE_BOUND_S, TelemetryProcess
from tests.test_telemetry import NODES, geometry, make_samples  # noqa: F401 - the fixture
from tools.bench.bench_telemetry import synthetic_run
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
FILE_LIMIT = 200_000   # bytes: RLIMIT_FSIZE of a child, a "full disk" below the size of any recording here


@pytest.fixture(scope="module")
def log_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A decodable candump log (60 cycles of 16 drives): its recording is about 400 kB."""
    recs, _ = synthetic_run(load_config("config/skatebot.yaml"), 60)
    path = tmp_path_factory.mktemp("outputs") / "source.log"
    write_log(path, recs, channel="vcan0")
    return path


def _one_line(capsys: pytest.CaptureFixture[str], argv: list[str], code: int, *needles: str) -> str:
    rc = main(argv)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == code, err
    assert len(err) == 1 and "Traceback" not in err[0], err
    for n in needles:
        assert n in err[0], err[0]
    return err[0]


def _limited_file_size() -> None:
    """preexec_fn: files this process (and its children) write stop growing at FILE_LIMIT bytes
    (EFBIG, as ENOSPC on a full disk; Python ignores SIGXFSZ)."""
    resource.setrlimit(resource.RLIMIT_FSIZE, (FILE_LIMIT, resource.RLIM_INFINITY))


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _known_bytes(path: Path, n: int = 1 << 20) -> bytes:
    data = os.urandom(n)
    path.write_bytes(data)
    return data


# --------------------------------------------------------------------------- an output is never an input

@pytest.mark.parametrize("how", ["same path", "output is a symlink to the log", "log is a symlink to the output",
                                 "hard link", "--rrd spelling", "output's .part is the log"])
def test_replay_refuses_an_output_that_is_its_input(tmp_path: Path, log_file: Path, capsys, how: str) -> None:
    log = tmp_path / "demo.log"
    shutil.copy(log_file, log)
    before = log.read_bytes()
    src, out, flag = log, log, "-o"
    if how == "output is a symlink to the log":
        out = tmp_path / "view.rrd"
        out.symlink_to(log.name)
    elif how == "log is a symlink to the output":
        src = tmp_path / "link.log"
        src.symlink_to(log.name)
    elif how == "hard link":
        out = tmp_path / "hard.rrd"
        os.link(log, out)
    elif how == "--rrd spelling":
        flag = "--rrd"
    elif how == "output's .part is the log":
        log.rename(tmp_path / "x.rrd.part")
        src = log = tmp_path / "x.rrd.part"
        out = tmp_path / "x.rrd"
    line = _one_line(capsys, ["replay", str(src), flag, str(out), "--no-progress"], 2, "same file", "input LOG")
    assert str(src) in line
    assert log.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted({log.name, src.name, out.name} - {"x.rrd"})


def test_run_refuses_outputs_that_clash(tmp_path: Path, capsys) -> None:
    csv = tmp_path / "path.csv"
    csv.write_text("t,x,y,z,alpha,beta,gamma\n0,0,0,1500,0,0,0\n1,0,0,1510,0,0,0\n")
    before = csv.read_bytes()
    _one_line(capsys, ["run", "--interface", "virtual", "--channel", "clash", "--trajectory", str(csv),
                       "--rrd", str(csv)], 2, f"--rrd {csv}", "same file", "--trajectory")
    assert csv.read_bytes() == before
    both = tmp_path / "both.out"
    _one_line(capsys, ["run", "--interface", "virtual", "--channel", "clash", "--rrd", str(both),
                       "--can-log", str(both)], 2, "--rrd", "--can-log", "same file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["path.csv"]


@pytest.mark.parametrize("argv", [["run", "--rrd", ""], ["run", "--can-log", ""], ["replay", "LOG", "-o", ""]])
def test_empty_output_name_is_refused(capsys, log_file: Path, argv: list[str]) -> None:
    argv = [str(log_file) if a == "LOG" else a for a in argv]
    _one_line(capsys, argv, 2, "'': expected a file name")


# --------------------------------------------------------------------------- outputs that cannot be created

def _sysfs() -> Path:
    """A folder where no file can be created, not even by root (sysfs)."""
    folder = Path("/sys/kernel")
    if not folder.is_dir():
        pytest.skip("no /sys here")
    try:
        (folder / "cdpr-probe").open("w").close()
    except OSError:
        return folder
    pytest.skip("/sys takes new files here")


def test_replay_into_a_folder_that_takes_no_file_is_one_line(capsys, log_file: Path) -> None:
    out = _sysfs() / "replay.rrd"
    _one_line(capsys, ["replay", str(log_file), "-o", str(out), "--no-progress"], 2, str(out), "cannot create")


def test_replay_rerun_refusing_the_file_is_one_line(capsys, log_file: Path, tmp_path: Path, monkeypatch) -> None:
    """The folder passed the check, then Rerun cannot open the file (e.g. the disk went read-only)."""
    out = tmp_path / "replay.rrd"

    def refuse(self: rr.RecordingStream, *sinks: object, **kw: object) -> None:
        raise RuntimeError(f"Failed to create file: Read-only file system (os error 30), path: {out}.part")

    monkeypatch.setattr(rr.RecordingStream, "set_sinks", refuse)
    _one_line(capsys, ["replay", str(log_file), "-o", str(out), "--no-progress"], 1, str(out), "Read-only file system")
    assert not out.exists()


def test_run_can_log_that_cannot_be_opened_is_one_line_and_closes_the_bus(tmp_path: Path) -> None:
    out = _sysfs() / "run.log"
    p = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--interface", "virtual", "--channel", "nolog",
                        "--can-log", str(out), "--no-progress"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(err) == 1 and str(out) in err[0], p.stderr
    assert "not properly shut down" not in p.stderr


def test_run_closes_the_bus_when_the_outputs_fail_to_open(monkeypatch, capsys) -> None:
    import bridge.canbus
    import tools.cli_run

    opened: list = []
    real_open = bridge.canbus.open_bus

    def open_bus(*a: object, **kw: object):
        opened.append(real_open(*a, **kw))
        return opened[-1]

    def fail(*a: object, **kw: object):
        raise UserError("run.log.part: cannot write CAN log: No space left on device", 2)

    monkeypatch.setattr(bridge.canbus, "open_bus", open_bus)
    monkeypatch.setattr(tools.cli_run, "_open_logs", fail)
    _one_line(capsys, ["run", "--interface", "virtual", "--channel", "nolog2", "--no-progress"], 2, "No space left")
    assert len(opened) == 1 and opened[0]._is_shutdown


# --------------------------------------------------------------------------- a run that never moved replaces nothing

def test_run_refused_in_preflight_leaves_existing_outputs_byte_identical(tmp_path: Path, capsys) -> None:
    rrd, log = tmp_path / "demo.rrd", tmp_path / "run.log"
    old_rrd, old_log = _known_bytes(rrd), _known_bytes(log)
    csv = tmp_path / "fast.csv"   # 5 m in 1 s: far beyond the rope speed limit
    csv.write_text("t,x,y,z,alpha,beta,gamma\n0,0,0,1500,0,0,0\n1,5000,0,1500,0,0,0\n")
    rc = main(["run", "--interface", "virtual", "--channel", f"preflight{os.getpid()}", "--trajectory", str(csv),
               "--rrd", str(rrd), "--can-log", str(log), "--no-progress"])
    err = capsys.readouterr().err
    assert rc != 0 and "pre-flight refused" in err.splitlines()[-1], err
    assert rrd.read_bytes() == old_rrd and log.read_bytes() == old_log
    assert not list(tmp_path.glob("*.part")), "nothing of the run was written: its .part files are removed"


def test_demo_interrupted_in_preflight_leaves_existing_outputs_byte_identical(tmp_path: Path) -> None:
    rrd, log = tmp_path / "demo.rrd", tmp_path / "demo.log"
    old_rrd, old_log = _known_bytes(rrd), _known_bytes(log)
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "demo", "--out", str(tmp_path), "--duration", "3",
                             "--no-progress"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = []
        assert proc.stderr is not None
        for line in proc.stderr:   # the session's first line comes before the pre-flight
            seen.append(line)
            if "bus load" in line:
                proc.send_signal(signal.SIGINT)
                break
        _, rest = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, "".join(seen) + rest
    assert rrd.read_bytes() == old_rrd and log.read_bytes() == old_log
    assert not list(tmp_path.glob("*.part"))


def test_can_log_not_finalised_leaves_file_and_keeps_part(tmp_path: Path) -> None:
    path = tmp_path / "run.log"
    old = _known_bytes(path, 1000)
    victim = tmp_path / "victim.txt"
    victim.write_text("not a log")
    (tmp_path / "run.log.part").symlink_to(victim.name)   # a stale .part leading elsewhere
    w = CanLogWriter(path, channel="vcan0")
    w.log(1.0, 0x181, b"\x01\x02")
    assert w.close(finalise=False) is None
    assert path.read_bytes() == old and victim.read_text() == "not a log"
    assert w.part_path.read_text().strip() == "(0000000001.000000) vcan0 181#0102"


def test_a_second_can_log_on_the_same_file_is_refused_and_the_first_keeps_every_frame(tmp_path: Path) -> None:
    """Two runs into one output: the second is refused in one line (exit 2) before it truncates or
    removes anything, and the first run's log is whole when it ends; after it, the name is free."""
    path = tmp_path / "run.log"
    first = CanLogWriter(path, channel="vcan0")
    first.log(1.0, 0x181, b"\x01")
    assert first.flush()
    with pytest.raises(UserError) as exc:
        CanLogWriter(path, channel="vcan0")
    assert exc.value.exit_code == 2 and "another process is writing the CAN log" in str(exc.value)
    assert str(first.part_path) in str(exc.value) and "\n" not in str(exc.value)
    first.log(2.0, 0x182, b"\x02")
    assert first.close() == path
    assert path.read_text().splitlines() == ["(0000000001.000000) vcan0 181#01", "(0000000002.000000) vcan0 182#02"]
    again = CanLogWriter(path, channel="vcan0")   # the claim ended with the rename
    assert again.close(finalise=False) is None


def test_a_stale_part_is_taken_over_and_a_fifo_part_does_not_block(tmp_path: Path) -> None:
    """A `.part` a killed run left (nobody holds it) is emptied and reused; a FIFO in its place is
    replaced by a file instead of blocking the open."""
    path = tmp_path / "run.log"
    (tmp_path / "run.log.part").write_text("(0000000009.000000) vcan0 7FF#FF\n" * 100)
    w = CanLogWriter(path, channel="vcan0")
    w.log(1.0, 0x181, b"")
    assert w.close() == path and path.read_text() == "(0000000001.000000) vcan0 181#\n"
    os.mkfifo(tmp_path / "b.log.part")
    w = CanLogWriter(tmp_path / "b.log", channel="vcan0")
    assert w.part_path.is_file() and w.close() == tmp_path / "b.log"


def test_a_second_recording_on_the_same_file_is_refused(tmp_path: Path) -> None:
    """The same for the `.rrd`: Rerun opens FILE.part by name, the claim on it stays with the writer."""
    from bridge.telemetry.sinks import OpenRecording

    spec = SinkSpec(rrd=tmp_path / "run.rrd")
    first = OpenRecording(spec, application_id="t", recording_id="a", blueprint=None)
    with pytest.raises(UserError) as exc:
        OpenRecording(spec, application_id="t", recording_id="b", blueprint=None)
    assert exc.value.exit_code == 2 and "another process is writing the recording" in str(exc.value)
    first.stream.log("x", rr.Scalars(1.0))
    assert first.close() == tmp_path / "run.rrd" and (tmp_path / "run.rrd").stat().st_size > 0
    OpenRecording(spec, application_id="t", recording_id="c", blueprint=None).close(finalise=False)


# --------------------------------------------------------------------------- an incomplete recording is an error

def test_replay_on_a_full_disk_exits_1_and_keeps_the_part(tmp_path: Path, log_file: Path) -> None:
    out = tmp_path / "replay.rrd"
    p = subprocess.run([sys.executable, "-m", "tools.cli", "replay", str(log_file), "-o", str(out), "--no-progress"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120, preexec_fn=_limited_file_size)
    last = p.stderr.strip().splitlines()[-1]
    assert p.returncode == 1, p.stderr
    assert "no recording written" in last and "no RRD footer" in last and f"{out}.part" in last, last
    assert "wrote" not in p.stderr
    assert not out.exists() and (tmp_path / "replay.rrd.part").stat().st_size <= FILE_LIMIT


CHILD_SCRIPT = """
import json, sys, time
from pathlib import Path
sys.path.insert(0, {root!r})
from bridge.telemetry import SinkSpec
from bridge.telemetry.process import TelemetryProcess
from tests.test_telemetry import NODES, make_samples
import yaml
from bridge.telemetry import SceneGeometry
geometry = SceneGeometry.from_config(yaml.safe_load(Path({root!r}, "config", "skatebot.yaml").read_text()))
p = TelemetryProcess(geometry, SinkSpec(rrd=Path({out!r})), node_ids=NODES, flush_period_s=0.02)
"""


def test_telemetry_process_on_a_full_disk_reports_the_recording_not_written(tmp_path: Path) -> None:
    out = tmp_path / "demo.rrd"
    script = CHILD_SCRIPT.format(root=str(ROOT), out=str(out)) + textwrap.dedent("""
        for s in make_samples(600):
            p.log_cycle(s)
        time.sleep(1.0)
        st = p.close()
        print(json.dumps({"rrd": st.rrd and str(st.rrd), "why": getattr(st, "write_error", None),
                          "sent": st.cycles_sent}))
    """)
    p = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=180,
                       preexec_fn=_limited_file_size)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["rrd"] is None and not out.exists(), res
    assert res["why"] and "no RRD footer" in res["why"] and f"{out}.part" in res["why"], res
    assert (tmp_path / "demo.rrd.part").exists()


def test_a_viewer_that_is_gone_does_not_cost_the_file(tmp_path: Path, geometry) -> None:  # noqa: F811
    """--rrd and --connect to nothing: the viewer's flush times out, the file is still finished whole."""
    from bridge.telemetry.rrdfile import incomplete_reason
    from bridge.telemetry.writer import TelemetryWriter

    out = tmp_path / "both.rrd"
    w = TelemetryWriter(geometry, SinkSpec(rrd=out, connect="rerun+http://127.0.0.1:1/proxy"), node_ids=NODES,
                        threaded=False)
    w.write_batch(make_samples(50))
    st = w.close()
    assert st.rrd == out and out.exists() and incomplete_reason(out, None) is None, st


def test_a_file_that_stops_growing_is_found_at_close_without_waiting_out_the_bound(tmp_path: Path) -> None:
    """60 s batching holds the cycles back until close; a "full disk" then shows only there. The file
    sink's watched flush says so (the child's answer, not the parent's "did not finish" after its wait),
    and close() returns within its bound (CLOSE_BOUND_S: the wait and the child's exit), not Rerun's 60 s."""
    from bridge.telemetry.process import CLOSE_BOUND_S

    out = tmp_path / "held.rrd"
    script = CHILD_SCRIPT.format(root=str(ROOT), out=str(out)) + textwrap.dedent("""
        from bridge.telemetry.writer import RRD_BATCHING
        assert RRD_BATCHING
        for s in make_samples(600):
            p.log_cycle(s)
        time.sleep(1.0)
        t0 = time.monotonic()
        st = p.close()
        print(json.dumps({"why": st.write_error, "took": time.monotonic() - t0}))
    """)
    p = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=180,
                       preexec_fn=_limited_file_size)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["why"] and "stopped growing" in res["why"], res
    assert res["took"] < CLOSE_BOUND_S, res


# --------------------------------------------------------------------------- a hung telemetry child

def test_hung_child_close_is_bounded_and_leaves_no_process(tmp_path: Path, geometry) -> None:  # noqa: F811
    out = tmp_path / "demo.rrd"
    p = TelemetryProcess(geometry, SinkSpec(rrd=out), node_ids=NODES, flush_period_s=0.01)
    pid = p.pid
    assert pid is not None
    try:
        samples = make_samples(3000)
        for s in samples[:20]:
            p.log_cycle(s)
        deadline = time.monotonic() + 60
        while not (tmp_path / "demo.rrd.part").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        os.kill(pid, signal.SIGSTOP)        # hung, as inside Rerun on a full disk: takes nothing, ignores SIGTERM
        for s in samples[20:]:
            p.log_cycle(s)
        time.sleep(0.5)                      # the feed thread is now blocked on the full pipe
        t0 = time.monotonic()
        meta = threading.Thread(target=p.set_meta, args=({"drive_identities": "x"},), daemon=True)
        meta.start()
        meta.join(2.0)
        assert not meta.is_alive(), "set_meta blocked behind the hung child"
        result: list = []
        closer = threading.Thread(target=lambda: result.append(p.close()), daemon=True)
        closer.start()
        closer.join(CLOSE_BOUND_S + 5)
        took = time.monotonic() - t0
        assert not closer.is_alive(), f"close() still waiting after {took:.1f} s"
    finally:
        if not _gone(pid):
            os.kill(pid, signal.SIGKILL)
    st = result[0]
    print(f"close() with a hung child returned in {took:.2f} s (bound {CLOSE_BOUND_S:g} s)")
    assert took <= CLOSE_BOUND_S
    assert st.rrd is None and not out.exists() and (tmp_path / "demo.rrd.part").exists()
    assert st.write_error and "telemetry process" in st.write_error, st
    assert _gone(pid), "the child is still there"


def test_exit_without_close_with_a_hung_child_does_not_hang(tmp_path: Path) -> None:
    out = tmp_path / "demo.rrd"
    script = CHILD_SCRIPT.format(root=str(ROOT), out=str(out)) + textwrap.dedent("""
        import os, signal
        for s in make_samples(20):
            p.log_cycle(s)
        while not Path(PART).exists():
            time.sleep(0.05)
        time.sleep(0.3)
        os.kill(p.pid, signal.SIGSTOP)
        print(p.pid, flush=True)
        for s in make_samples(3000):
            p.log_cycle(s)
        time.sleep(0.5)
        raise SystemExit(0)        # no close(): the run raised, the interpreter exits
    """).replace("PART", repr(f"{out}.part"))
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    assert proc.stdout is not None
    pid = int(proc.stdout.readline())
    try:
        t0 = time.monotonic()
        proc.wait(timeout=30)
        took = time.monotonic() - t0
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("the parent hangs at exit on its hung telemetry child")
    finally:
        if not _gone(pid):
            os.kill(pid, signal.SIGKILL)
            time.sleep(0.2)
    print(f"exit with a hung child took {took:.2f} s after the child was stopped")
    assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""
    deadline = time.monotonic() + 5
    while not _gone(pid) and time.monotonic() < deadline:   # reaped by its parent before it exited
        time.sleep(0.05)
    assert _gone(pid), "the child outlived its parent"
    assert not out.exists()
