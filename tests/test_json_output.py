"""`--json` on `cdpr run`, `cdpr commission …` and the summary behind them: one JSON document on stdout
that parses, carries the same rows and figures as the text, and nothing else on stdout."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from bridge.summary import RunSummary, format_summary
from bridge.supervisor import Fault, FaultCause
from tests.test_commission import SimBus, run
from tools.cli import main


def figures(**changes: object) -> dict[str, object]:
    """A run's figures as `Session._summary` gives them (the numbers made up, the keys real)."""
    s: dict[str, object] = {
        "cycles": 2000, "missed_cycles": 1, "late_starts": 1, "overruns": 0, "missing_tpdo_cycles": 0,
        "track_max_mm": 0.5, "track_rms_mm": 0.1, "track_max_mrad": 0.2, "track_rms_mrad": 0.05,
        "bound_mm": 3.0, "bound_mrad": 1.0, "residual_max_mm": math.nan, "residual_comp_max_mm": 0.001,
        "residual_comp_p99_mm": 0.0005, "residual_excluded_cycles": 2, "following_max_mm": 0.02,
        "tension_min_n": 100.0, "tension_max_n": 900.0, "margin_min_n": 50.0, "bus_load": 0.55,
        "peak_carriage_fraction": 0.9, "work_mean_ms": 0.4, "work_max_ms": 2.0, "rt_note": "",
        "safety_overrides": "", "bus_errors": "", "quick_stop_text": "0x6085 every SYNC",
    }
    return {**s, **changes}


def test_the_json_rows_are_the_text_rows_and_non_finite_figures_are_null() -> None:
    stop = Fault(FaultCause.FK_RESIDUAL, "5 mm", node=None, cycle=1500, time_s=15.0)
    summary = RunSummary(figures(), stop)
    doc = json.loads(json.dumps(summary.as_json("cdpr run summary"), allow_nan=False))
    text = format_summary(figures(), stop)
    assert [ln.split("  ")[1].strip() for ln in text.splitlines()] == list(doc["rows"])
    for label, value in doc["rows"].items():
        assert f"{label}  " in text and value in text
    assert doc["result"] == "stopped" and doc["fault"]["cause"] == "fk_residual" and doc["fault"]["cycle"] == 1500
    assert doc["rows"]["result"].startswith("STOPPED: fk_residual")
    assert doc["figures"]["residual_max_mm"] is None and doc["figures"]["cycles"] == 2000
    assert doc["rows"]["drives' own quick stop"] == "0x6085 every SYNC"
    assert RunSummary(figures()).as_json("t")["result"] == "ok" and RunSummary(figures()).result == "ok"
    unmoved = RunSummary({}, stop).as_json("t")   # stopped before it moved: a document, no rows
    assert unmoved["rows"] == {} and unmoved["figures"] == {} and unmoved["fault"]["cause"] == "fk_residual"


def test_run_json_is_one_document_on_stdout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sim = SimBus()
    try:
        code = main(["run", "--interface", "virtual", "--channel", sim.channel, "--duration", "3",
                     "--no-progress", "--json", "--rrd", str(tmp_path / "run.rrd")])
    finally:
        sim.close()
    out, err = capsys.readouterr()
    doc = json.loads(out)
    assert doc["exit_code"] == code and doc["moved"] is True and doc["title"] == "cdpr run summary"
    assert doc["result"] == ("ok" if code == 0 else "stopped"), err
    assert doc["figures"]["cycles"] > 100 and doc["rows"]["cycles"] == str(doc["figures"]["cycles"])
    assert "cdpr run summary:" in err and f"wrote {tmp_path / 'run.rrd'}" in doc["notes"]


def test_run_refused_before_motion_still_writes_its_document(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "fast.csv"   # 5 m in 1 s: the pre-flight refuses it
    csv.write_text("t,x,y,z,alpha,beta,gamma\n0,0,0,1500,0,0,0\n1,5000,0,1500,0,0,0\n")
    code = main(["run", "--interface", "virtual", "--channel", "json-refused", "--trajectory", str(csv),
                 "--no-progress", "--json"])
    out, err = capsys.readouterr()
    assert code != 0 and "pre-flight refused" in err
    if out:   # a refusal the session reports (a fault) has its document; a user error has none
        doc = json.loads(out)
        assert doc["moved"] is False and doc["exit_code"] == code and doc["rows"] == {}


@pytest.fixture()
def sim() -> SimBus:
    s = SimBus()
    yield s
    s.close()


def test_commission_scan_json_has_a_row_per_drive(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, *sim.args("scan", "--json"))
    doc = json.loads(out)
    assert code == 0 and doc["command"] == "scan" and doc["result"] == "ok" and doc["exit_code"] == 0
    rows = doc["tables"]["drives"]
    assert [r["node"] for r in rows] == list(range(1, 17)) and {r["result"] for r in rows} == {"ok"}
    assert "16 of 16 expected drives ok" in " ".join(doc["lines"]) and "16 of 16 expected drives ok" in err


def test_commission_verify_json_has_the_pose_as_numbers(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, *sim.args("verify", "--json"))
    doc = json.loads(out)
    assert doc["exit_code"] == code and len(doc["pose"]) == 6 and len(doc["tables"]["ropes"]) == 8
    assert doc["fk_residual_mm"] <= doc["residual_alarm_mm"] and code == 0


def test_commission_monitor_json_keeps_every_refresh(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, *sim.args("monitor", "--seconds", "1.5", "--nodes", "1-2", "--json"))
    doc = json.loads(out)
    rows = doc["tables"]["monitor"]
    assert code == 0 and {r["node"] for r in rows} == {1, 2} and len(rows) >= 2
    assert all(isinstance(r["t (s)"], float | int) for r in rows)


def test_commission_json_error_is_one_line_and_no_document(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, "scan", "--interface", "virtual", "--channel", "json-none", "--nodes", "99",
                         "--json")
    assert code == 2 and out == "" and "--nodes 99" in err and "Traceback" not in err
