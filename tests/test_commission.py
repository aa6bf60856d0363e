"""`cdpr commission …` in-process against 16 simulated drives on python-can `virtual` (a SimNetwork thread
on its own bus object of the same channel, real time, as on the field bus): scan, check/write, home,
jog, enable/disable/fault-reset, verify, monitor, and the one-line errors."""
from __future__ import annotations

import re
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
import yaml

from bridge.config import load_config
from bridge.homing import home_offsets_counts, home_positions_mm
from drivers.master import Master
from drivers.sim import SimNetwork, drive_params_from_mm
from tools.cli import main
from tools.commission.connect import commission_settings

ROOT = Path(__file__).resolve().parents[1]
CFG = load_config(None)
CPM = CFG.carriage_list[0].counts_per_mm


class SimBus:
    """Simulated drives parked at a valid pose on a fresh virtual channel, served by their own thread."""

    def __init__(self, nodes: list[int] | None = None, product: dict[int, int] | None = None) -> None:
        self.channel = f"cm-{uuid.uuid4().hex[:10]}"
        park = home_positions_mm(CFG)
        d = CFG.carriage_list[0]
        nodes = list(CFG.nodes) if nodes is None else nodes
        ov = {n: {"initial_mm": float(park[(n - 1) % 16])} for n in nodes}
        self.params = drive_params_from_mm(nodes, counts_per_mm=d.counts_per_mm, max_speed_mm_s=d.max_speed_mm_s,
                                           max_accel_mm_s2=d.max_accel_mm_s2, lag_s=d.lag_s, overrides=ov)
        for n, code in (product or {}).items():
            self.params[n].product_code = code
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.net = SimNetwork(self.bus, self.params)
        self.net.start()

    def args(self, *extra: str) -> list[str]:
        """--interface/--channel of this bus, after `extra`."""
        return [*extra, "--interface", "virtual", "--channel", self.channel]

    def position(self, node: int) -> int:
        """Position actual (counts) of a simulated drive."""
        return int(self.net.drives[node].read_value((0x6064, 0)))

    def close(self) -> None:
        self.net.stop()
        self.bus.shutdown()


@pytest.fixture()
def sim() -> Iterator[SimBus]:
    s = SimBus()
    yield s
    s.close()


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """`cdpr commission ARGV` in-process: (exit code, stdout, stderr)."""
    code = main(["commission", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def patched_config(tmp_path: Path, **changes: Any) -> str:
    """A copy of skatebot.yaml with `section.key.sub=value` changes (dotted keys), as a path string."""
    data = yaml.safe_load((ROOT / "config" / "skatebot.yaml").read_text())
    for dotted, value in changes.items():
        cur = data
        *head, last = dotted.split("__")
        for k in head:
            cur = cur[k]
        cur[last] = value
    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump(data))
    return str(p)


# ------------------------------------------------------------------------------------------- scan

def test_scan_finds_16_with_identities(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, *sim.args("scan"))
    assert code == 0
    rows = [ln.split() for ln in out.splitlines() if re.match(r"^\d+\s+(yes|no)\s", ln)]
    assert [int(r[0]) for r in rows] == list(range(1, 17))
    vendor = f"0x{CFG.drives['expect_identity']['vendor_id']:08X}"
    product = f"0x{CFG.drives['expect_identity']['product_code']:08X}"
    for r in rows:
        assert r[1] == "yes" and r[2] == vendor and r[3] == product and r[6] == "0x00020192" and r[-1] == "ok"
        assert int(r[5]) == int(r[0])  # the simulated serial number is the node id
    assert "16 of 16 expected drives ok" in out


def test_scan_reports_missing_wrong_and_unexpected(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    nodes = [n for n in range(1, 17) if n != 12] + [20]
    s = SimBus(nodes, product={7: 0x00001234})
    try:
        cfg = patched_config(tmp_path, drives__timeouts_ms__boot=400)
        code, out, _ = run(capsys, *s.args("scan", "--config", cfg))
    finally:
        s.close()
    assert code == 1
    lines = {int(ln.split()[0]): ln for ln in out.splitlines() if re.match(r"^\d+\s+(yes|no)\s", ln)}
    assert "MISSING" in lines[12] and lines[12].split()[1] == "no"
    assert "WRONG product" in lines[7] and "0x00001234" in lines[7]
    assert "UNEXPECTED" in lines[20]
    assert all(lines[n].endswith("ok") for n in range(1, 17) if n not in (7, 12))
    assert "14 of 16 expected drives ok" in out and "2 missing or wrong" in out


def test_no_drive_answers_names_the_bus(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    channel = f"empty-{uuid.uuid4().hex[:8]}"
    cfg = patched_config(tmp_path, drives__timeouts_ms__boot=300)
    for sub, waited in (("scan", "boot-up"), ("check", "SDO upload of 0x1000")):
        code, out, err = run(capsys, sub, "--config", cfg, "--interface", "virtual", "--channel", channel)
        assert code == 1 and out.splitlines() == [out.splitlines()[0]] and out.startswith(f"bus: virtual:{channel}")
        lines = err.strip().splitlines()
        assert len(lines) == 1 and f"virtual:{channel}" in lines[0] and "no drive answers" in lines[0]
        assert waited in lines[0]


# ------------------------------------------------------------------------------------- check / write

def test_check_diff_after_sdo_change_then_write_fixes(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, *sim.args("write"))
    assert code == 0 and "verified" in out and "not stored" in out
    code, out, _ = run(capsys, *sim.args("check"))
    assert code == 0 and "configuration matches the YAML" in out
    assert "quick-stop deceleration 0x6085: node(s) 1-16 take it in RPDO2 every SYNC" in out
    # someone changes the following-error window of node 5 behind our back (SDO from another master)
    other = can.Bus(interface="virtual", channel=sim.channel)
    try:
        m = Master(other, commission_settings(CFG, [5]))
        m.write(5, 0x6065, 0, 999, "I")
        m.close()
    finally:
        other.shutdown()
    code, out, _ = run(capsys, *sim.args("check"))
    assert code == 1
    diff = [ln.split() for ln in out.splitlines() if re.match(r"^\d+\s+0x", ln)]
    assert len(diff) == 1
    wanted = commission_settings(CFG, [5]).following_error_window
    assert diff[0][:2] == ["5", "0x6065:0"] and "999" in diff[0] and str(wanted) in diff[0]
    code, out, _ = run(capsys, *sim.args("write"))
    assert code == 0
    assert int(sim.net.drives[5].read_value((0x6065, 0))) == wanted
    code, out, _ = run(capsys, *sim.args("check"))
    assert code == 0


def test_write_store_saves_only_when_asked(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, _ = run(capsys, *sim.args("write", "--nodes", "1-2"))
    assert code == 0 and sim.net.drives[1].stored is None
    code, out, _ = run(capsys, *sim.args("write", "--store", "--nodes", "1-2"))
    assert code == 0 and "stored to non-volatile" in out
    assert sim.net.drives[1].stored is not None and sim.net.drives[3].stored is None


def test_sdo_abort_names_node_object_and_text(sim: SimBus, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = patched_config(tmp_path, drives__homing__method=1)  # the simulated drive supports 17, 18, 35, 37
    code, out, err = run(capsys, *sim.args("write", "--config", cfg, "--nodes", "4"))
    assert code == 1
    line = err.strip()
    assert "\n" not in line and "node 4" in line and "0x6098:0" in line and "abort" in line
    assert re.search(r"0x[0-9A-F]{8} \w+", line)


# ------------------------------------------------------------------------------------- home / jog

def test_home_reports_each_node_and_position(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    off = home_offsets_counts(CFG)
    for n in (1, 2, 3, 4):          # the carriages stand 50,000 counts (3.8 mm) away from their home marks
        d = sim.net.drives[n]
        d.axis.actual += 50_000
        d.axis.demand += 50_000
        d._update_outputs()
    assert all(abs(sim.position(n) - off[n]) > 40_000 for n in (1, 2, 3, 4))
    code, out, _ = run(capsys, *sim.args("home", "--nodes", "1-4"))
    assert code == 0
    rows = {int(r[0]): r for r in (ln.split() for ln in out.splitlines() if re.match(r"^\d+\s+homed", ln))}
    assert sorted(rows) == [1, 2, 3, 4]
    # method 35: position actual becomes the home offset (the carriage's position at carriages.home_pose)
    assert all(abs(int(rows[n][3]) - off[n]) <= 1 and abs(float(rows[n][2]) - off[n] / CPM) < 1e-3 for n in rows)
    assert all(abs(sim.position(n) - off[n]) <= 1 for n in (1, 2, 3, 4))
    assert abs(sim.position(5) - sim.params[5].initial_position) <= 1  # not selected: not homed
    assert "homing method 35: 4 of 4" in out


def test_jog_moves_exactly_d_mm_partner_still(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    p3, p4 = sim.position(3), sim.position(4)
    syncs = sim.net.stats["sync"]
    code, out, err = run(capsys, *sim.args("jog", "--node", "3", "--mm", "5", "--speed", "50", "--yes"))
    assert code == 0, err
    assert "platform will move" in err
    assert sim.position(3) - p3 == round(5 * CPM)       # exactly 5 mm (to the count)
    assert sim.position(4) == p4                        # the partner on rope 2 held still
    assert sim.net.stats["sync"] - syncs >= 0.19 / 0.01  # the move ran at the SYNC rate (>= 19 cycles)
    assert re.search(r"moved \+5\.0000 mm", out) and "partner node 4 moved +0.0000 mm" in out


def test_jog_refuses_leaving_travel_and_needs_yes(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    p3 = sim.position(3)
    code, out, err = run(capsys, *sim.args("jog", "--node", "3", "--mm", "300", "--yes"))
    assert code == 1
    last = err.strip().splitlines()[-1]
    assert "leaves its travel [0, 400] mm" in last and "node 3" in last
    code, _, err = run(capsys, *sim.args("jog", "--node", "3", "--mm", "1"))  # no --yes, no terminal
    assert code == 2 and "--yes" in err.strip().splitlines()[-1]
    code, _, err = run(capsys, *sim.args("jog", "--node", "3", "--mm", "1", "--speed", "1000", "--yes"))
    assert code == 2 and "above node 3's limit" in err
    assert sim.position(3) == p3


# ------------------------------------------------------------------------------ enable / faults

def test_enable_fault_reset_disable(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, *sim.args("enable", "--nodes", "1-16", "--hold", "0.1"))
    assert code == 0 and "enable: 16 drive(s) ok" in out
    sim.net.inject("node=3,kind=emcy,code=0x8611")
    code, _, err = run(capsys, *sim.args("enable"))
    assert code == 1 and "node(s) 3 in FAULT" in err and "0x8611" in err and "fault-reset" in err
    code, out, _ = run(capsys, *sim.args("fault-reset"))
    assert code == 0 and "node 3: 0x8611" in out and "fault reset: 1 drive(s) ok" in out
    code, out, _ = run(capsys, *sim.args("enable", "--nodes", "1-4"))
    assert code == 0 and "4 drive(s) ok (nodes 1-4)" in out
    code, out, _ = run(capsys, *sim.args("disable"))
    assert code == 0 and "disable: 16 drive(s) ok" in out
    # on exit the drives were left disabled with the master watch off: no heartbeat fault afterwards
    assert all(int(d.read_value((0x1016, 1))) == 0 for d in sim.net.drives.values())
    assert all(d.state.name == "SWITCH_ON_DISABLED" for d in sim.net.drives.values())


# ------------------------------------------------------------------------------------- verify

def test_verify_small_residual_then_large_after_position_jump(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, *sim.args("verify"))
    assert code == 0
    res = float(re.search(r"FK residual \(rms\): ([\d.]+) mm", out).group(1))
    assert res < 1e-3
    assert re.search(r"pose: x -?0\.0\d\d y -?0\.0\d\d z 1400\.0\d\d mm", out)
    sim.net.inject(f"node=5,kind=jump,counts={round(4 * CPM)}")  # rope 3 reads 8 mm shorter
    code, out, _ = run(capsys, *sim.args("verify"))
    assert code == 1
    res = float(re.search(r"FK residual \(rms\): ([\d.]+) mm", out).group(1))
    assert res > CFG.fk["residual_alarm_mm"]
    assert "ALARM" in out and "largest on rope 3" in out
    rope3 = next(ln for ln in out.splitlines() if ln.startswith("3 "))
    assert "<- largest" in rope3


# ------------------------------------------------------------------------------------- monitor

def test_monitor_runs_n_seconds_and_prints_rows(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, *sim.args("monitor", "--seconds", "2", "--nodes", "1-16"))
    assert code == 0
    rows = [ln.split() for ln in out.splitlines() if re.match(r"^\s*\d+\.\d\s+\d+\s", ln)]
    assert len(rows) == 32  # one line per node per second
    assert {r[0] for r in rows} == {"1.0", "2.0"}
    first = {int(r[1]): r for r in rows if r[0] == "1.0"}
    assert sorted(first) == list(range(1, 17))
    r5 = first[5]
    assert r5[2] == "operational" and r5[3] == "switch_on_disabled"
    assert abs(float(r5[4]) - sim.params[5].initial_position / CPM) < 1e-3
    assert 0 <= int(r5[7]) <= 3 * CFG.drives["heartbeat_ms"]
    m = re.search(r"monitor ended after 2\.\d s \((\d+) SYNC cycles\)", out)
    assert m and 150 <= int(m.group(1)) <= 201


# ------------------------------------------------------------------------------------- bad args

def test_bad_arguments_are_one_line_exit_2(sim: SimBus, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(capsys, *sim.args("scan", "--nodes", "1-99"))
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--nodes" in err
    code, _, err = run(capsys, *sim.args("jog", "--node", "30", "--mm", "1", "--yes"))
    assert code == 2 and "--node 30" in err
    code, _, err = run(capsys, *sim.args("monitor", "--seconds", "-1"))
    assert code == 2 and "--seconds" in err
    with pytest.raises(SystemExit) as exc:
        main(["commission", "jog", "--mm", "1"])
    assert exc.value.code == 2 and "--node" in capsys.readouterr().err


# ------------------------------------------------------------------------------ on a terminal

def test_jog_asks_on_a_terminal(sim: SimBus, capsys: pytest.CaptureFixture[str],
                                monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    p9 = sim.position(9)
    monkeypatch.setattr(sys.stdin, "isatty", lambda: True, raising=False)
    answers = iter(["n", "y"])
    monkeypatch.setattr("builtins.input", lambda prompt="": next(answers))
    code, _, err = run(capsys, *sim.args("jog", "--node", "9", "--mm", "-2", "--speed", "40"))
    assert code == 1 and "cancelled" in err and sim.position(9) == p9
    code, out, err = run(capsys, *sim.args("jog", "--node", "9", "--mm", "-2", "--speed", "40"))
    assert code == 0, err
    assert "rope 5 gets 4 mm longer" in err and sim.position(9) - p9 == -round(2 * CPM)


def test_monitor_refreshes_on_a_terminal_and_ends_on_ctrl_c(sim: SimBus, capsys: pytest.CaptureFixture[str],
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    import tools.commission.monitor as mon

    monkeypatch.setattr(sys.stdout, "isatty", lambda: True, raising=False)
    calls = {"n": 0}
    real = mon.node_rows

    def rows_then_ctrl_c(*a: Any) -> list[list[object]]:
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(*a)

    monkeypatch.setattr(mon, "node_rows", rows_then_ctrl_c)
    code, out, _ = run(capsys, *sim.args("monitor", "--nodes", "1-3"))
    assert code == 0
    assert out.count("\x1b[H\x1b[J") == 3  # redrawn in place every 0.25 s until Ctrl-C
    assert re.search(r"monitor ended after 1\.0 s", out)
    frame = out.split("\x1b[H\x1b[J")[-1]
    assert len([ln for ln in frame.splitlines() if re.match(r"^[123]\s+operational", ln)]) == 3


def _sdo_write(sim: SimBus, node: int, index: int, value: int, fmt: str) -> None:
    """An SDO download from another master on the same bus (someone changing a drive behind our back)."""
    other = can.Bus(interface="virtual", channel=sim.channel)
    try:
        m = Master(other, commission_settings(CFG, [node]))
        m.write(node, index, 0, value, fmt)
        m.close()
    finally:
        other.shutdown()


def test_check_shows_each_drives_scaling_and_refuses_an_inverted_one(sim: SimBus,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """`check` prints polarity and factor group as read (drivers/scaling.py); a drive set to invert its
    position (0x607E bit 7, behind our back) is named and the exit is 1; put back, 0."""
    code, out, _ = run(capsys, *sim.args("write"))
    assert code == 0
    code, out, _ = run(capsys, *sim.args("check"))
    assert code == 0
    assert "position scaling of nodes 1-16: 0x607E 0x00, 0x608F 131072/1, 0x6091 1/1, 0x6092 131072/1" in out
    _sdo_write(sim, 7, 0x607E, 0x80, "B")
    code, out, _ = run(capsys, *sim.args("check"))
    assert code == 1 and "refused: node 7: 0x607E polarity 0x80, the YAML expects 0x00" in out
    _sdo_write(sim, 7, 0x607E, 0, "B")
    code, out, _ = run(capsys, *sim.args("check"))
    assert code == 0
