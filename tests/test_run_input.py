"""What a new user types into `cdpr run`/`demo`/`ik`: a bus load no wire can carry names where its SYNC
period and bitrate came from (exit 2; a warning on `virtual`); a CSV with a byte-order mark reads; huge
numbers are echoed short; a path the pre-flight cannot hold is refused up front, and one it can holds
~1 kB a sample; a second Ctrl-C never skips the controlled stop or the summary (exit 130, 143)."""
from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import pytest
import yaml

from tests.host_stall import host_stop
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
SKATEBOT = ROOT / "config" / "skatebot.yaml"
MEMORY_CAP = 3 << 30     # a subprocess that tries to hold what it cannot fails fast instead of eating the machine


def _one_line(capsys, argv: list[str], code: int) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == code and len(err) == 1 and "Traceback" not in err[0], (rc, err)
    return err[0]


def _config(tmp_path: Path, **bus: object) -> Path:
    doc = yaml.safe_load(SKATEBOT.read_text())
    doc["bus"].update(bus)
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _capped(*argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))
    return subprocess.run([sys.executable, "-m", "tools.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, preexec_fn=cap)


# --------------------------------------------------------------------------- bus load

def test_low_bitrate_on_a_real_interface_names_the_key(tmp_path: Path, capsys) -> None:
    """Refused before the bus is opened (the slcan channel does not exist): 4800 % at 10
    kbit/s (RPDO2 with 0x6085 included, spread over 2 SYNCs as the crowded bus asks)."""
    path = _config(tmp_path, bitrate=10_000)
    line = _one_line(capsys, ["run", "--config", str(path), "--interface", "slcan", "--channel", "/dev/no-such-cdpr"],
                     2)
    assert "bus load 4800 % (worst case" in line and "above the 80 % limit" in line, line
    assert "(bus.sync_period_ms in robot.yaml)" in line and "(bus.bitrate in robot.yaml)" in line, line
    assert "the heartbeats alone need 110 % of it: use a higher bitrate" in line, line


def test_short_sync_on_a_real_interface_names_the_argument(capsys) -> None:
    line = _one_line(capsys, ["run", "--sync-ms", "1", "--interface", "slcan", "--channel", "/dev/no-such-cdpr"], 2)
    assert "bus load 470 %" in line and "at a 1 ms SYNC (--sync-ms)" in line, line
    # at 6 ms RPDO2 goes on one SYNC in 2 (the busiest cycle would be above 60 %), and the average fits
    assert "use a SYNC period of at least 6 ms (--sync-ms)" in line, line


def test_virtual_bus_above_100_percent_warns_and_goes_on(tmp_path: Path) -> None:
    from bridge.config import load_config
    from tools.cli_run import _bus_load_gate

    cfg = load_config(None)
    warning = _bus_load_gate(cfg, 0.001, False, "--sync-ms", "bus.bitrate")
    assert warning is not None and "\n" not in warning
    assert warning.startswith("warning: bus load 470 % (worst case; 389 % nominal) at a 1 ms SYNC (--sync-ms)")
    assert "going on, the bus is virtual" in warning
    assert _bus_load_gate(cfg, 0.010, False, "--sync-ms", "bus.bitrate") is None     # 56 %: nothing to say
    slow = load_config(_config(tmp_path, bitrate=10_000))
    assert "4800 %" in _bus_load_gate(slow, 0.010, False, "bus.sync_period_ms", "bus.bitrate")


# --------------------------------------------------------------------------- CSV and echoed numbers

def test_csv_with_a_byte_order_mark_reads(tmp_path: Path, capsys) -> None:
    from bridge.trajectories import load_csv_path

    f = tmp_path / "bom.csv"
    f.write_bytes(b"\xef\xbb\xbft,x,y,z,alpha,beta,gamma\r\n0,0,0,1400,0,0,0\r\n2,50,0,1400,0,0,0\r\n")
    path = load_csv_path(f)
    assert path.duration == 2.0 and path.poses[1, 0] == 50.0
    poses = tmp_path / "poses.csv"
    poses.write_bytes(b"\xef\xbb\xbfx,y,z,alpha,beta,gamma\n0,0,1500,0,0,0\n")
    out = tmp_path / "lengths.csv"
    assert main(["ik", "--input", str(poses), "--output", str(out)]) == 0, capsys.readouterr().err
    assert out.read_text().startswith("l1,l2,")


def test_a_huge_pose_is_echoed_short(capsys) -> None:
    line = _one_line(capsys, ["ik", "--pose", "1e308", "0", "1500", "0", "0", "0"], 2)
    assert line == "cdpr ik: error: --pose 1e+308 0 1500 0 0 0: rope lengths overflow (not finite)", line


def test_a_huge_csv_value_is_echoed_short_by_the_preflight(tmp_path: Path, capsys) -> None:
    f = tmp_path / "far.csv"
    f.write_text("t,x,y,z,alpha,beta,gamma\n0,1e308,0,1500,0,0,0\n1,0,0,1500,0,0,0\n")
    rc = main(["run", "--trajectory", str(f), "--interface", "virtual", "--channel", "far", "--no-progress"])
    err = capsys.readouterr().err
    line = err.strip().splitlines()[-1]
    assert rc == 1 and "Traceback" not in err and "Warning" not in err, err
    assert line.endswith("pre-flight refused the trajectory: t=0.000 s: pose x=1e+308 mm outside workspace x_mm "
                         "[-300, 300]"), line
    assert len(line) < 200


def test_a_long_text_cell_is_cut(tmp_path: Path, capsys) -> None:
    f = tmp_path / "text.csv"
    f.write_text("t,x,y,z,alpha,beta,gamma\n0," + "x" * 5000 + ",0,1500,0,0,0\n")
    line = _one_line(capsys, ["run", "--trajectory", str(f), "--interface", "virtual", "--channel", "txt"], 2)
    assert "row 2, column x: 'xxxx" in line and "(5000 characters) is not a number" in line and len(line) < 250, line


# --------------------------------------------------------------------------- how long a path may be

def test_a_stride_longer_than_the_preflight_holds_is_refused_up_front() -> None:
    started = time.perf_counter()
    p = _capped("run", "--duration", "1e5", "--interface", "virtual", "--channel", "long")
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1, p.stderr[-2000:]
    assert err[0] == ("cdpr run: error: --duration 100000: a stride that long is past the longest path: the "
                      "pre-flight holds at most 2,000,000 SYNC samples of a path in memory: 20000 s at 10 ms"), err
    assert time.perf_counter() - started < 30


def test_a_csv_time_past_the_longest_path_names_its_row(tmp_path: Path) -> None:
    f = tmp_path / "late.csv"
    f.write_text("t,x,y,z,alpha,beta,gamma\n0,0,0,1400,0,0,0\n1e9,50,0,1400,0,0,0\n")
    p = _capped("run", "--trajectory", str(f), "--interface", "virtual", "--channel", "late")
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1, p.stderr[-2000:]
    assert f"{f}: row 3, column t: 1e+09 s is past the longest path, 20000 s" in err[0], err


def test_preflight_memory_grows_about_a_kilobyte_a_sample() -> None:
    """Was ~10 kB a sample (rope clearances of the whole path at once): 100 s of path took 113 MB."""
    from bridge.config import load_config
    from bridge.preflight import preflight
    from kinematics.trajectory import SkatingStride

    cfg = load_config(None)
    preflight(cfg, SkatingStride(strides=1), 0.01, exact_every_s=1e6)      # compiled and warm

    def peak(strides: int) -> tuple[int, int]:
        tracemalloc.start()
        try:
            r = preflight(cfg, SkatingStride(strides=strides), 0.01, exact_every_s=1e6)
            return r.samples, tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    (n1, m1), (n2, m2) = peak(10), peak(80)
    per_sample = (m2 - m1) / (n2 - n1)
    assert per_sample < 2500, f"{per_sample:.0f} B a sample"


# --------------------------------------------------------------------------- Ctrl-C, twice

def _demo_signalled_twice(sig: int, out: Path) -> tuple[int, str, str]:
    """`cdpr demo --duration 6`, the signal twice 0.3 s apart once motion has started."""
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "demo", "--duration", "6", "--out", str(out)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(p.stderr), daemon=True)   # stderr, line by line
    reader.start()
    try:
        deadline = time.monotonic() + 90
        while not any(line.startswith("cycle ") for line in err) and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.05)
        if p.poll() is not None and not any(line.startswith("cycle ") for line in err):
            out_text = p.stdout.read()   # ended before it moved (the host refused its identification, say)
            reader.join(5)
            return p.returncode, out_text, "".join(err)
        assert any(line.startswith("cycle ") for line in err), "".join(err)
        time.sleep(0.5)                        # on the start-up ramp: moving
        p.send_signal(sig)
        time.sleep(0.3)
        p.send_signal(sig)
        out_text = p.stdout.read()
        p.wait(timeout=60)
        reader.join(5)
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, out_text, "".join(err)


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_a_second_signal_keeps_the_controlled_stop_and_the_summary(tmp_path: Path, sig: int, code: int) -> None:
    """Ctrl-C (or SIGTERM) twice mid-run: the controlled stop and the summary stay, exit 128 + signal. A demo
    the host stopped before the signals (tests/host_stall.py: `sync_stall` once in CI, 4.6 periods) is
    said and runs once more, which must then pass; so is a demo that ended before it moved because the host
    made its drive identification refuse (`… late SYNC(s) …: run it again`, once in CI)."""
    rc, out, err = _demo_signalled_twice(sig, tmp_path)
    stall = host_stop(rc, out + err)
    if stall:
        print(f"test_run_input: the demo stopped on a host stall ({stall}) before the signals: once more")
        tmp_path = tmp_path / "again"
        tmp_path.mkdir()
        rc, out, err = _demo_signalled_twice(sig, tmp_path)
    name = signal.Signals(sig).name
    assert rc == code, (rc, out[-1500:], err[-1500:])
    assert "cdpr demo summary:" in out and "safety overrides" in out, out
    assert "STOPPED: interrupted" in out and f"{name}: controlled stop requested" in out, out
    assert "Traceback" not in err and "interrupted\n" not in err.replace("STOPPED: interrupted", ""), err[-1500:]
    assert (tmp_path / "demo.rrd").is_file() and (tmp_path / "demo.log").is_file()


def test_stop_signals_before_and_after_the_session() -> None:
    from tools.cli_run import Interrupted, StopSignals

    class Sess:
        asked: list[int] = []

        def request_stop(self, signum: int) -> None:
            self.asked.append(signum)

    with StopSignals() as s:
        with pytest.raises(Interrupted) as info:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.5)
        assert info.value.exit_code == 143
        os.kill(os.getpid(), signal.SIGINT)          # on the way out: only counted
        time.sleep(0.1)
        assert s.count == 2 and s.exit_code(0) == 143 and s.exit_code(3) == 3
    sess = Sess()
    with StopSignals() as s:
        s.hold(sess)
        for _ in range(2):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.1)
        assert sess.asked == [signal.SIGINT, signal.SIGINT] and s.exit_code(0) == 130
