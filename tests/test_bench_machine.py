"""tools/bench/bench_machine.py: the C floor builds and runs, its episodes and clean-run chance are right."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools.bench import bench_machine as bm


def test_episodes_group_events_closer_than_the_gap() -> None:
    assert bm.episodes([]) == []
    assert bm.episodes([25.80, 25.78, 25.79, 141.9, 295.2, 295.6]) == [(25.78, 25.80), (141.9, 141.9), (295.2, 295.6)]
    assert bm.episodes([1.0, 1.6], gap_s=0.5) == [(1.0, 1.0), (1.6, 1.6)]


def test_clean_run_chance_is_poisson() -> None:
    assert bm.p_clean(0.0, 24.0) == 1.0
    assert bm.p_clean(1 / 100, 24.0) == pytest.approx(math.exp(-0.24))


def test_report_counts_late_slow_and_episodes() -> None:
    res = {"period_ms": 10.0, "cycles": 12000, "work_ms": 1.0, "max_late_ms": 20.9, "fifo": 1, "t0_s": 0.0,
           "late": [[25.78, 9.8], [25.79, 16.5], [90.0, 6.0]], "slow": [[25.78, 11.4, 11.4]]}
    text = "\n".join(bm.report(res, 120.0, 24.0))
    assert "late wake-ups (> T/2)      3 (max lateness 20.9 ms)" in text
    assert "work > 5x its time         1 (worst 11.4 ms wall" in text
    assert "episodes                   2 (1.00 per minute)" in text
    assert f"{100 * math.exp(-2 / 120 * 24):.0f} % of runs" in text


def test_floor_builds_and_runs(tmp_path: Path) -> None:
    if bm.compiler() is None:  # .ci/run installs gcc; say so where it is missing
        pytest.skip("no C compiler on PATH: the C floor cannot be built here")
    exe = bm.build(tmp_path)
    res = bm.run_floor(exe, 10.0, 0.3, 1.0, 0)
    assert res["cycles"] == 30
    assert res["fifo"] == 0
    assert 0.0 < res["work_ms"] < 10.0
    assert res["max_late_ms"] >= 0.0
    assert all(len(x) == 2 for x in res["late"]) and all(len(x) == 3 for x in res["slow"])


def test_bad_arguments_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert bm.main(["--work-ms", "10", "--period-ms", "10"]) == 2
    assert "--work-ms must be >= 0 and below --period-ms" in capsys.readouterr().err
    assert bm.main(["--seconds", "0"]) == 2
    assert bm.main(["--rt-priority", "120"]) == 2
