"""`cdpr run --trajectory poses --dwell/--speed/--rate`: the options time the Table 1 poses, are refused
(one line, exit 2) for a stride or a CSV and for bad values, and a leg too fast for the carriages is
refused by the pre-flight before any frame reaches the bus."""
from __future__ import annotations

import itertools
import re
from pathlib import Path

import can
import pytest

from bridge.config import load_config
from bridge.trajectories import POSES_DWELL_S, TABLE1_POSES, build_trajectory
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
T = 0.01
_channels = itertools.count()


@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


def _config_with_rope_limit(tmp_path: Path, mm_s: float) -> Path:
    """skatebot.yaml with another rope speed limit (so the carriage check is the one that binds)."""
    text = (ROOT / "config" / "skatebot.yaml").read_text()
    new, n = re.subn(r"(?m)^(  max_speed_mm_s:\s*)1000\.0", rf"\g<1>{mm_s}", text)
    assert n == 1, "ropes.max_speed_mm_s not found in skatebot.yaml"
    if mm_s > 2000.0:   # past the key's safety range: the test means it, and says so
        new += "\noverrides_safety: [ropes.max_speed_mm_s]\n"
    p = tmp_path / "fast_ropes.yaml"
    p.write_text(new)
    return p


def _run_cli(capsys, argv):
    """`cdpr run` on a fresh python-can virtual channel with a sniffer on it: (rc, stderr lines, frames seen)."""
    ch = f"cdpr-poses-{next(_channels)}"
    sniffer = can.Bus(interface="virtual", channel=ch)
    try:
        rc = main(["run", "--interface", "virtual", "--channel", ch, "--no-progress", *argv])
        frames = []
        while (msg := sniffer.recv(0.0)) is not None:
            frames.append(msg)
    finally:
        sniffer.shutdown()
    return rc, capsys.readouterr().err.strip().splitlines(), frames


def test_dwell_lengthens_the_path_by_five_dwells(cfg) -> None:
    base, _ = build_trajectory("poses", cfg, None, T)
    long, desc = build_trajectory("poses", cfg, None, T, dwell_s=2.5)
    assert long.duration == pytest.approx(base.duration + len(TABLE1_POSES) * (2.5 - POSES_DWELL_S))
    assert long.leg_s.tolist() == base.leg_s.tolist()         # the legs are untouched
    assert long.leg_start_s[0] == pytest.approx(2.5)
    assert "2.5 s dwell" in desc and f"({long.duration:.1f} s)" in desc
    zero, _ = build_trajectory("poses", cfg, None, T, dwell_s=0.0)
    assert zero.duration == pytest.approx(float(base.leg_s.sum()))


def test_speed_and_rate_size_the_legs(cfg) -> None:
    slow, _ = build_trajectory("poses", cfg, None, T, speed_mm_s=100.0, rate_rad_s=0.1)
    fast, _ = build_trajectory("poses", cfg, None, T, speed_mm_s=400.0, rate_rad_s=1.0)
    assert (slow.leg_s > fast.leg_s).all()
    from bridge.trajectories import pose_speed_peaks

    v, w = pose_speed_peaks(slow, T)
    assert v <= 100.0 * 1.001 and w <= 0.1 * 3 ** 0.5 * 1.001   # rate is per angle: |ω| ≤ √3 · rate


@pytest.mark.parametrize("rope_limit,needle", [
    (None, "rope 5 speed"),                # the YAML's rope limit is the carriages' 4 × 250 mm/s
    (4000.0, "> 250 mm/s"),                # ropes allowed more: the carriage speed check binds
])
def test_too_fast_speed_refused_before_any_frame(capsys, tmp_path, rope_limit, needle) -> None:
    argv = ["--trajectory", "poses", "--speed", "2000"]
    if rope_limit is not None:
        argv += ["--config", str(_config_with_rope_limit(tmp_path, rope_limit))]
    rc, err, frames = _run_cli(capsys, argv)
    assert rc == 1, err
    assert frames == []                                 # refused before the first NMT frame
    last = err[-1]
    assert "pre-flight refused the trajectory: t=" in last and needle in last, last
    if rope_limit is not None:
        assert "carriage node" in last, last
    assert "Traceback" not in "\n".join(err)


def test_dwell_shifts_the_first_failing_time(capsys) -> None:
    """Through the CLI: the first leg starts after the dwell, so its refusal moves by the extra dwell."""
    times = {}
    for dwell in (1.0, 2.5):
        rc, err, frames = _run_cli(capsys, ["--trajectory", "poses", "--speed", "2000", "--dwell", str(dwell)])
        assert rc == 1 and frames == [], err
        assert any(f"{dwell:g} s dwell each" in line for line in err), err
        times[dwell] = float(re.search(r"t=([0-9.]+) s", err[-1]).group(1))
    assert times[2.5] - times[1.0] == pytest.approx(1.5, abs=1e-6)


@pytest.mark.parametrize("argv,needles", [
    (["--trajectory", "stride", "--dwell", "2"], ("--dwell", "only for --trajectory poses")),
    (["--trajectory", "stride", "--speed", "100", "--rate", "0.2"], ("--speed --rate", "only for --trajectory poses")),
    (["--trajectory", "path.csv", "--rate", "0.2"], ("--rate", "only for --trajectory poses")),
    (["--trajectory", "poses", "--speed", "0"], ("--speed 0", "> 0")),
    (["--trajectory", "poses", "--speed", "-5"], ("--speed -5",)),
    (["--trajectory", "poses", "--rate", "inf"], ("--rate inf",)),
    (["--trajectory", "poses", "--dwell", "nan"], ("--dwell nan",)),
    (["--trajectory", "poses", "--dwell", "-1"], ("--dwell -1", "≥ 0")),
    (["--trajectory", "poses", "--speed", "0.01"], ("--speed 0.01", "more than 3600 s")),
])
def test_bad_pose_options_one_line(capsys, argv, needles) -> None:
    rc = main(["run", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, err
    assert len(err) == 1 and "Traceback" not in err[0], err
    for n in needles:
        assert n in err[0], err[0]


def test_help_says_the_options_are_for_poses(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    for opt in ("--dwell S", "--speed MM_S", "--rate RAD_S"):
        assert opt in out
    assert out.count("poses only") == 3
