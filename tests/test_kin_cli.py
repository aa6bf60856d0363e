"""`cdpr ik`, `cdpr fk`, `cdpr workspace` in-process: results, JSON, batch CSV, one-line errors and exit codes."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from tools.cli import main

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

ROOT = Path(__file__).resolve().parent.parent
GEOM = Geometry.from_dict(yaml.safe_load((ROOT / "config" / "skatebot.yaml").read_text())["geometry"])
POSE = [100.0, -120.0, 1450.0, 0.1, -0.05, 0.12]


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def _one_line_error(err: str, *words: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "error" in lines[0] and "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_ik_json_and_text(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _run(["ik", "--pose", *map(str, POSE), "--json"], capsys)
    assert rc == 0
    np.testing.assert_allclose(json.loads(out)["lengths_mm"], inverse_kinematics(GEOM, POSE), rtol=1e-15)
    rc, out, _ = _run(["ik", "--pose", *map(str, POSE)], capsys)
    assert rc == 0 and out.startswith("lengths_mm: ")
    np.testing.assert_allclose([float(v) for v in out.split(":")[1].split()], inverse_kinematics(GEOM, POSE), atol=1e-6)


def test_config_resolves_from_another_cwd(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    rc, out, _ = _run(["ik", "--pose", *map(str, POSE), "--json", "--config", "config/paper.yaml"], capsys)
    paper = Geometry.from_dict(yaml.safe_load((ROOT / "config" / "paper.yaml").read_text())["geometry"])
    assert rc == 0
    np.testing.assert_allclose(json.loads(out)["lengths_mm"], inverse_kinematics(paper, POSE))


@pytest.mark.parametrize("seed", [None, [0, 0, 1500, 0, 0, 0]])
def test_fk_json_round_trip(capsys: pytest.CaptureFixture[str], seed: list[float] | None) -> None:
    lengths = inverse_kinematics(GEOM, POSE)
    argv = (["fk", "--lengths", *(repr(float(v)) for v in lengths), "--json"]
            + ([] if seed is None else ["--seed", *map(str, seed)]))
    rc, out, _ = _run(argv, capsys)
    res = json.loads(out)
    assert rc == 0 and res["converged"] is True and res["residual_mm"] < 1e-9 and res["iterations"] >= 1
    np.testing.assert_allclose(res["pose"], POSE, atol=1e-9)


def test_fk_no_pose_fits_is_error_exit_1(capsys: pytest.CaptureFixture[str]) -> None:
    lengths = inverse_kinematics(GEOM, POSE)
    lengths[3] += 40.0
    rc, out, err = _run(["fk", "--lengths", *(repr(float(v)) for v in lengths), "--json"], capsys)
    assert rc == 1 and out == ""
    _one_line_error(err, "no pose fits")


@pytest.mark.parametrize("argv, code, words", [
    (["ik", "--pose", "1", "2", "nan", "0", "0", "0"], 2, ["--pose", "nan"]),
    (["fk", "--lengths", *["1500"] * 7, "inf"], 2, ["--lengths", "inf"]),
    (["fk", "--lengths", *["1500"] * 7, "-3"], 2, ["--lengths", "positive"]),
    (["ik"], 2, ["--pose"]),
    (["ik", "--pose", *["0"] * 6, "--input", "a.csv"], 2, ["--output"]),
    (["ik", "--pose", *["0"] * 6, "--config", "no/such.yaml"], 2, ["no/such.yaml", "not found"]),
    (["workspace", "--samples", "0"], 2, ["--samples"]),
])
def test_bad_arguments_are_one_line_errors(capsys: pytest.CaptureFixture[str], argv: list[str], code: int,
                                           words: list[str]) -> None:
    rc, out, err = _run(argv, capsys)
    assert rc == code and out == ""
    _one_line_error(err, *words)


def test_argparse_usage_error_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["ik", "--pose", "1", "2", "x", "0", "0", "0"])
    assert exc.value.code == 2
    _one_line_error(capsys.readouterr().err, "--pose")


def test_bad_geometry_in_config(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    data = yaml.safe_load((ROOT / "config" / "skatebot.yaml").read_text())
    data["geometry"]["frame_anchors"][3] = [1.0, 2.0]
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    rc, out, err = _run(["ik", "--pose", *map(str, POSE), "--config", str(bad)], capsys)
    assert rc == 2 and out == ""
    _one_line_error(err, "bad.yaml", "frame_anchors[3]")


def _write(path: Path, header: list[str], rows: list[list[object]]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def _read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_batch_ik_then_fk(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    poses = np.random.default_rng(3).uniform([-300, -400, 1200, -0.25, -0.25, -0.25],
                                             [300, 400, 1800, 0.25, 0.25, 0.25], (40, 6))
    _write(tmp_path / "poses.csv", ["x", "y", "z", "alpha", "beta", "gamma"], poses.tolist())
    rc, _, _ = _run(["ik", "--input", str(tmp_path / "poses.csv"), "--output", str(tmp_path / "lengths.csv")], capsys)
    assert rc == 0
    rows = _read(tmp_path / "lengths.csv")
    assert list(rows[0]) == [f"l{i}" for i in range(1, 9)]
    lengths = np.array([[float(r[f"l{i}"]) for i in range(1, 9)] for r in rows])
    np.testing.assert_allclose(lengths, inverse_kinematics(GEOM, poses), rtol=1e-15)
    rc, _, _ = _run(["fk", "--input", str(tmp_path / "lengths.csv"), "--output", str(tmp_path / "back.csv")], capsys)
    assert rc == 0
    back = _read(tmp_path / "back.csv")
    assert list(back[0]) == ["x", "y", "z", "alpha", "beta", "gamma", "residual_mm", "iterations", "converged"]
    pose_back = np.array([[float(r[c]) for c in ("x", "y", "z", "alpha", "beta", "gamma")] for r in back])
    np.testing.assert_allclose(pose_back, poses, atol=1e-9)
    assert all(r["converged"] == "true" for r in back)


def test_batch_fk_reports_bad_rows_and_keeps_good_ones(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    poses = np.array([POSE, [0, 0, 1500, 0, 0, 0], [-200, 300, 1700, -0.1, 0.2, -0.2]])
    lengths = inverse_kinematics(GEOM, poses)
    lengths[1, 5] += 50.0                    # row 2 has no pose
    _write(tmp_path / "l.csv", [f"l{i}" for i in range(1, 9)], lengths.tolist())
    rc, _, err = _run(["fk", "--input", str(tmp_path / "l.csv"), "--output", str(tmp_path / "p.csv")], capsys)
    assert rc == 1
    assert "row 2: no pose fits" in err and "row 1:" not in err and "row 3:" not in err
    out = _read(tmp_path / "p.csv")
    assert len(out) == 3 and [r["converged"] for r in out] == ["true", "false", "true"]
    assert out[1]["x"] == "" and float(out[1]["residual_mm"]) > 1.0          # never a wrong pose
    np.testing.assert_allclose([float(out[2][c]) for c in ("x", "y", "z")], poses[2, :3], atol=1e-9)


@pytest.mark.parametrize("header, rows, words", [
    (["x", "y", "z", "alpha", "beta"], [[0, 0, 1500, 0, 0]], ["missing column 'gamma'"]),
    (["x", "y", "z", "alpha", "beta", "gamma"], [[0, 0, 1500, 0, 0, 0], [0, "abc", 1500, 0, 0, 0]],
     ["row 2 (line 3), column y", "abc"]),
    (["x", "y", "z", "alpha", "beta", "gamma"], [[0, 0, "nan", 0, 0, 0]], ["row 1 (line 2), column z", "finite"]),
    (["x", "y", "z", "alpha", "beta", "gamma"], [[0, 0, 1500, 0, 0]], ["row 1 (line 2)", "expected 6 fields"]),
    (["x", "y", "z", "alpha", "beta", "gamma"], [], ["no data rows"]),
])
def test_bad_csv_is_one_line_naming_file_row_column(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                    header: list[str], rows: list[list[object]],
                                                    words: list[str]) -> None:
    src = tmp_path / "in.csv"
    _write(src, header, rows)
    dst = tmp_path / "out.csv"
    rc, _, err = _run(["ik", "--input", str(src), "--output", str(dst)], capsys)
    assert rc == 1
    _one_line_error(err, "in.csv", *words)
    assert not dst.exists() and list(tmp_path.iterdir()) == [src]     # nothing half-written


def test_workspace_command_prints_fractions(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _run(["workspace", "--samples", "500", "--seed", "2"], capsys)
    assert rc == 0
    for word in ("gravity", "athlete", "push", "corners", "closest approach", "l8"):
        assert word in out
    rc2, out2, _ = _run(["workspace", "--samples", "500", "--seed", "2"], capsys)
    assert out2 == out                                      # seeded, reproducible
