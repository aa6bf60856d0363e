"""`cdpr run` / `cdpr demo` from the command line: bad arguments give one-line errors; a short demo
writes demo.rrd and demo.log and prints the summary table."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.host_stall import host_stop
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _one_line_error(capsys, argv, code, *needles):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == code, err
    assert len(err) == 1 and "Traceback" not in err[0], err
    for n in needles:
        assert n in err[0], err[0]


@pytest.mark.parametrize("argv,needles", [
    (["demo", "--sync-ms", "0"], ("--sync-ms 0",)),
    (["demo", "--duration", "-5"], ("--duration -5",)),
    (["demo", "--duration", "2"], ("at least 3 s",)),
    (["demo", "--out", "/dev/null/dir"], ("--out /dev/null/dir", "cannot create the folder")),
    (["demo", "--out", ""], ("--out ''",)),
    (["run", "--trajectory", "zigzag"], ("--trajectory 'zigzag'",)),
    (["run", "--trajectory", "missing.csv"], ("missing.csv", "not found")),
    (["run", "--config", "nosuch"], ("nosuch", "not found")),
    (["run", "--rrd", "/nonexistent/dir/x.rrd"], ("--rrd",)),
    (["demo", "--rt-priority", "99"], ("--rt-priority 99", "0 (off) to 98")),
    (["run", "--rt-priority", "-1"], ("--rt-priority -1", "0 (off) to 98")),
])
def test_bad_arguments_one_line(capsys, argv, needles) -> None:
    _one_line_error(capsys, argv, 2, *needles)


@pytest.mark.parametrize("body,needles", [
    ("t,x,y\n0,1,2\n", ("row 1", "header")),
    ("t,x,y,z,alpha,beta,gamma\n0,0,0,1500,0,0,0\n1,0,0,abc,0,0,0\n", ("row 3", "column z", "'abc'")),
    ("t,x,y,z,alpha,beta,gamma\n0,0,0,1500,0,0,0\n0,0,0,1500,0,0\n", ("row 3", "expected 7 values")),
    ("t,x,y,z,alpha,beta,gamma\n1,0,0,1500,0,0,0\n0.5,0,0,1500,0,0,0\n", ("row 3", "column t", "not after")),
])
def test_bad_csv_names_file_row_column(capsys, tmp_path, body, needles) -> None:
    f = tmp_path / "path.csv"
    f.write_text(body)
    _one_line_error(capsys, ["run", "--trajectory", str(f)], 2, str(f), *needles)


def test_run_unopenable_bus_is_one_line(capsys) -> None:
    _one_line_error(capsys, ["run", "--interface", "socketcan", "--channel", "nosuchcan7"], 2,
                    "nosuchcan7", "cannot open")


def test_demo_end_to_end_writes_both_files(tmp_path) -> None:
    """The demo into a folder that does not exist yet, with CAN_* pointing at a real bus: it stays on its
    own in-process virtual bus, creates the folder and says which bus it used."""
    out_dir = tmp_path / "new" / "out"
    env = {**os.environ, "CAN_INTERFACE": "socketcan", "CAN_CHANNEL": "can0", "CAN_BITRATE": "500000"}
    for attempt in (1, 2):   # a host stall (tests/host_stall.py): once more; a second one's files as they are
        p = subprocess.run([sys.executable, "-m", "tools.cli", "demo", "--out", str(out_dir), "--duration", "3",
                            "--no-progress"], cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
        stall = host_stop(p.returncode, p.stdout + p.stderr)
        if not stall:
            break
        print(f"test_run_cli: the demo stopped on a host stall ({stall}): "
              + ("once more" if attempt == 1 else "its files are checked as they are"))
    assert p.returncode == 0 or stall, p.stderr
    assert "bus" in p.stdout and "virtual:cdpr in-process" in p.stdout, p.stdout
    tmp_path = out_dir
    assert (tmp_path / "demo.rrd").stat().st_size > 0 and (tmp_path / "demo.log").stat().st_size > 0
    assert not list(tmp_path.glob("*.part"))
    out = p.stdout
    for row in ("cycles", "missed cycles", "pose tracking error", "FK residual", "following error",
                "rope tension", "bus load", "simulated drives"):
        assert row in out, out
    assert "result" in out and "ok" in out
    lines = (tmp_path / "demo.log").read_text().splitlines()
    assert lines[0].startswith("(") and "#" in lines[0]
    # start-up events (boot-ups, 402 transitions, homing) are in the recording, on the run's time base
    from bridge.telemetry.readback import read_rrd

    rrd = read_rrd(tmp_path / "demo.rrd")
    t_ev, text = rrd.column("events", "TextLog:text", timeline="time")
    t_cyc, _ = rrd.scalars("bus/cycle_time", timeline="time")
    joined = " ".join(str(x) for x in text).lower()
    for needle in ("bootup", "operation enabled", "homed", "trajectory start"):
        assert needle in joined, (needle, joined[:500])
    assert len(t_cyc) and np.all(np.asarray(t_ev) >= 0.0) and np.all(np.asarray(t_ev) <= float(np.max(t_cyc)) + 5.0)
    assert float(np.min(t_ev)) < float(np.min(t_cyc))  # start-up comes before the first cycle
