"""Replay of CAN logs: same poses as the live cycle computed, tolerant of corrupt logs, CLI behaviour."""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from bridge.canlog import CanRecord, write_log
from bridge.config import Config, load_config
from bridge.replay import LogReplayer, iter_summary, replay_log
from bridge.telemetry import SceneGeometry, SinkSpec, TelemetryWriter, read_rrd
from drivers import sdo_codec as sc
from tools import cli
from tools.bench.bench_telemetry import synthetic_run

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

N_CYCLES = 200


@pytest.fixture(autouse=True)
def _strict_rerun() -> None:
    rr.set_strict_mode(True)


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config("config/skatebot.yaml")


@pytest.fixture(scope="module")
def run(cfg: Config, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[CanRecord], list]:
    recs, live = synthetic_run(cfg, N_CYCLES, emcy_at=50)
    path = tmp_path_factory.mktemp("replay") / "run.log"
    write_log(path, recs, channel="vcan0")
    return path, recs, live


def test_replayed_pose_equals_the_live_pose_at_every_cycle(cfg: Config, run: tuple, tmp_path: Path) -> None:
    log, _, live = run
    with TelemetryWriter(SceneGeometry.from_config(cfg), SinkSpec(rrd=tmp_path / "live.rrd"), node_ids=cfg.nodes) as w:
        w.write_batch(live)
    res = replay_log(log, cfg, SinkSpec(rrd=tmp_path / "replay.rrd"), progress=False)
    assert res.rrd == tmp_path / "replay.rrd" and res.skipped == 0
    a, b = read_rrd(tmp_path / "live.rrd"), read_rrd(tmp_path / "replay.rrd")
    ia, qa = a.scalars("platform/pose")
    ib, qb = b.scalars("platform/pose")
    common, ka, kb = np.intersect1d(ia, ib, return_indices=True)
    assert len(common) >= 0.95 * N_CYCLES and len(ia) >= 0.95 * N_CYCLES and len(ib) >= 0.95 * N_CYCLES
    np.testing.assert_allclose(qb[kb, :3], qa[ka, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(qb[kb, 3:], qa[ka, 3:], rtol=0, atol=1e-12)
    for entity in ("drives/7/position", "drives/7/target", "cables/4/length", "drives/2/following_error"):
        i1, v1 = a.scalars(entity)
        i2, v2 = b.scalars(entity)
        np.testing.assert_array_equal(i1, i2)
        np.testing.assert_allclose(v2, v1, rtol=0, atol=1e-12)
    _, states = b.column("drives/1/state", "StateChange:state")
    assert [s[0] for s in states] == ["switch on disabled", "ready to switch on", "switched on", "operation enabled"]
    shared = a.entity_paths() & b.entity_paths()
    assert {"world/cables", "world/platform", "world/platform_target", "platform/pose_target"} <= shared


def test_events_are_decoded(cfg: Config, run: tuple) -> None:
    log, _, _ = run
    _, events, res = LogReplayer(cfg).run(iter(run[1]))
    texts = [e.line() for e in events]
    assert any("[EMCY] node 5: 0x8611" in t for t in texts)
    assert any(t == "[NMT]: start all nodes" for t in texts)
    assert any(t.startswith("[NMT] node 3: heartbeat: pre-operational") for t in texts)
    assert any("NMT state pre-operational → operational" in t for t in texts)
    assert any("[402] node 16: switched on → operation enabled" in t for t in texts)
    assert any("[SDO] node 1: write 0x1A00:1 = " in t for t in texts)
    assert res.drives[5].emcy == 1 and res.drives[1].tpdo1 == N_CYCLES and res.drives[1].tpdo2 == N_CYCLES // 10


def _pdo_log(cfg: Config, remap: bool) -> list[CanRecord]:
    """Node 1's TPDO1 remapped to position (i32) first, then statusword (u16), by SDO."""
    recs: list[CanRecord] = []
    t = 100.0
    if remap:
        writes = [(0x1800, 1, struct.pack("<I", 0x80000181)), (0x1A00, 0, b"\0"),
                  (0x1A00, 1, struct.pack("<I", 0x60640020)), (0x1A00, 2, struct.pack("<I", 0x60410010)),
                  (0x1A00, 0, b"\x02"), (0x1800, 1, struct.pack("<I", 0x181))]
        for idx, sub, data in writes:
            t += 0.001
            recs.append(CanRecord(t, "can0", 0x601, False, False, sc.expedited_download(idx, sub, data)))
    for k in range(3):
        t += 0.01
        recs.append(CanRecord(t, "can0", 0x080, False, False, b""))
        for n in cfg.nodes:
            payload = (struct.pack("<iH", 131072 * (k + 1), 0x0627) if (remap and n == 1)
                       else struct.pack("<Hi", 0x0627, 131072 * (k + 1)))
            recs.append(CanRecord(t + 1e-4 * n, "can0", 0x180 + n, False, False, payload))
    return recs


def test_pdo_remap_written_by_sdo_is_followed(cfg: Config) -> None:
    cols, _, res = LogReplayer(cfg).run(iter(_pdo_log(cfg, remap=True)))
    counts_per_mm = cfg.carriage(1).counts_per_mm
    np.testing.assert_allclose(cols.positions_mm[:, 0], [131072 * (k + 1) / counts_per_mm for k in range(3)])
    np.testing.assert_allclose(cols.positions_mm[:, 0], cols.positions_mm[:, 5])
    assert res.undecodable == {}
    assert cols.drive_states is not None and cols.drive_states[0, 0] == "operation enabled"


def test_missing_tpdo_holds_the_last_position_and_is_counted(cfg: Config) -> None:
    recs = [r for r in _pdo_log(cfg, remap=False)
            if not (r.arbitration_id == 0x183 and 100.025 < r.timestamp < 100.035)]
    cols, _, res = LogReplayer(cfg).run(iter(recs))
    assert res.drives[3].missing_tpdo1 == 1 and res.drives[4].missing_tpdo1 == 0
    assert cols.positions_mm[2, 2] == cols.positions_mm[1, 2] != cols.positions_mm[2, 3]


def _corrupt(lines: list[str]) -> tuple[list[str], dict[str, int]]:
    """Insert every kind of damage; return the lines and how many of each were put in."""
    out: list[str] = []
    injected = {"truncated": 0, "bad hex": 0, "unknown id": 0, "wrong dlc": 0, "out of order": 0}
    for k, line in enumerate(lines):
        out.append(line)
        if k == 1000:
            out.append("\x00\x01\xfe\xff binary blob \x89PNG\r\x1a" * 5)
        if k % 401 == 7:
            out.append(line[: len(line) // 2])
            injected["truncated"] += 1
        if k % 503 == 11:
            out.append(line.split("#")[0] + "#ZZ00GG")
            injected["bad hex"] += 1
        if k % 607 == 13:
            out.append("(1797187290.000000) vcan0 7A0#0102")
            injected["unknown id"] += 1
        if k % 709 == 17 and "#" in line and line.split(" ")[2].startswith("18"):
            out.append(line.split("#")[0] + "#0627")
            injected["wrong dlc"] += 1
        if k % 811 == 19:
            out.append("(1000000000.000000) vcan0 701#05")
            injected["out of order"] += 1
    return out, injected


def test_corrupted_log_is_survived_with_counts(cfg: Config, run: tuple, tmp_path: Path) -> None:
    log, _, _ = run
    lines, injected = _corrupt(log.read_text().splitlines())
    bad = tmp_path / "bad.log"
    bad.write_bytes(("\n".join(lines) + "\n").encode("latin-1"))
    clean = replay_log(log, cfg, write=False, progress=False)
    res = replay_log(bad, cfg, SinkSpec(rrd=tmp_path / "bad.rrd"), progress=False)
    assert res.cycles == clean.cycles == N_CYCLES
    assert res.undecodable["unknown COB-ID"] == injected["unknown id"] > 0
    assert res.undecodable["PDO with wrong length"] >= injected["wrong dlc"] > 0
    assert res.log.bad_lines >= injected["truncated"] + injected["bad hex"] + 1
    assert res.log.out_of_order >= injected["out of order"] > 0
    idx, pose = read_rrd(tmp_path / "bad.rrd").scalars("platform/pose")
    assert len(idx) == N_CYCLES and np.isfinite(pose).all()
    assert cli.main(["replay", str(bad), "-o", str(tmp_path / "cli.rrd"), "--no-progress"]) == 0
    assert (tmp_path / "cli.rrd").exists()


def test_nothing_decodable_exits_1_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.log"
    junk.write_text("hello\n(12.000000) can0 7A0#01\nnot a frame\n")
    assert cli.main(["replay", str(junk), "--rrd", str(tmp_path / "j.rrd")]) == 1
    err = capsys.readouterr().err
    assert "nothing could be decoded" in err and "unknown COB-ID 1" in err
    assert not list(tmp_path.glob("j.rrd*"))


def test_time_window_and_summary(cfg: Config, run: tuple, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log, _, _ = run
    res = replay_log(log, cfg, SinkSpec(rrd=tmp_path / "w.rrd"), t_from=0.5, t_to=1.0, progress=False)
    t_idx, _ = read_rrd(tmp_path / "w.rrd").scalars("platform/pose", timeline="time")
    assert res.cycles == N_CYCLES and 45 <= res.cycles_written == len(t_idx) <= 52
    assert t_idx.min() >= 0.5 and t_idx.max() <= 1.0
    assert cli.main(["replay", str(log), "--summary", "--from", "0.5", "--to", "1.0"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[:3] == ["node", "TPDO1", "missing"] and len(out) == 1 + len(cfg.nodes)
    row = out[1].split()
    assert row[0] == "1" and 45 <= int(row[1]) <= 52
    assert not list(Path.cwd().glob("*.rrd.part"))
    lines = list(iter_summary(res))
    assert len(lines) == 17


def test_cli_argument_errors(run: tuple, capsys: pytest.CaptureFixture[str]) -> None:
    log, _, _ = run
    assert cli.main(["replay", str(log), "--from", "2", "--to", "1", "--summary"]) == 2
    assert "--to 1.0 is before --from 2.0" in capsys.readouterr().err
    assert cli.main(["replay", str(log)]) == 2
    assert "nothing to write" in capsys.readouterr().err
    assert cli.main(["replay", str(log) + ".missing", "-o", "x.rrd"]) == 1
    assert "no such CAN log file" in capsys.readouterr().err


def test_impossible_positions_from_a_corrupt_frame_do_not_stop_replay(cfg: Config) -> None:
    recs = _pdo_log(cfg, remap=False)
    k = next(i for i, r in enumerate(recs) if r.arbitration_id == 0x181 and r.timestamp > 100.025)
    recs[k] = recs[k]._replace(data=struct.pack("<Hi", 0x0627, 2**31 - 1))   # 163,840 mm of carriage
    cols, _, res = LogReplayer(cfg).run(iter(recs))
    assert np.isnan(cols.pose[2]).all() and np.isfinite(cols.pose[:2]).all()
    assert res.cycles_written == 3
