"""`cdpr sim`: argument errors are one line with exit 2; a run on a virtual bus ends cleanly (0),
also when signalled."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tools.cli import main
from tools.cli_sim import parse_nodes

ROOT = Path(__file__).resolve().parent.parent


def test_parse_nodes() -> None:
    assert parse_nodes("1-16") == list(range(1, 17))
    assert parse_nodes("1,3,5-7") == [1, 3, 5, 6, 7]
    for bad in ("0", "5-3", "a", "1,,2", "1-200"):
        with pytest.raises(ValueError, match="--nodes"):
            parse_nodes(bad)


@pytest.mark.parametrize("argv,needle", [
    (["--nodes", "x"], "--nodes 'x'"),
    (["--nodes", "17-20"], "not carriages"),
    (["--fault", "kind=melt"], "--fault"),
    (["--nodes", "1-4", "--fault", "node=9,kind=stuck"], "node 9 is not simulated"),
])
def test_bad_arguments_exit_2_with_one_line(capsys, argv: list[str], needle: str) -> None:
    code = main(["sim", "--interface", "virtual", "--channel", "cli-bad", *argv])
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err and err.count("\n") == 1


def test_runs_and_exits_0_after_duration(capsys) -> None:
    code = main(["sim", "--interface", "virtual", "--channel", "cli-run", "--nodes", "1-4", "--duration", "0.2",
                 "--fault", "node=2,kind=emcy,code=0x8611,at=0.05", "-v"])
    err = capsys.readouterr().err
    assert code == 0
    assert "4 drives (nodes 1-4)" in err and "0x8611" in err and "stopped" in err


def test_sigterm_stops_cleanly() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "sim", "--interface", "virtual", "--channel", "x"],
                            cwd=ROOT, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        line = proc.stderr.readline()
        assert "16 drives" in line
        time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert "stopped" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
