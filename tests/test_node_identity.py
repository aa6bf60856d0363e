"""Which drive answers at a node id: `drives.nodes.N.serial_number` (and revision_number) checked at the
start-up of `cdpr run` and every commission command that brings the drives up, and by `commission
scan`. Two drives whose node ids were swapped are refused, naming both nodes and both serials."""
from __future__ import annotations

import re
from pathlib import Path

import can
import pytest
import yaml
from test_commission import ROOT, SimBus, run

from tools.cli import main

SWAPPED = (3, 4)


def table_config(tmp_path: Path, **extra: int) -> str:
    """skatebot.yaml with drives.nodes: {N: {serial_number: N}} (the simulated serial is the node id)."""
    doc = yaml.safe_load((ROOT / "config" / "skatebot.yaml").read_text())
    doc["drives"]["nodes"] = {n: {"serial_number": n, **extra} for n in range(1, 17)}
    doc["drives"]["timeouts_ms"]["boot"] = 500
    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(p)


@pytest.fixture()
def swapped() -> SimBus:
    a, b = SWAPPED
    s = SimBus()
    s.net.drives[a].params.serial, s.net.drives[b].params.serial = b, a   # 0x1018:4 after the next boot
    yield s
    s.close()


def _names_both(text: str) -> None:
    a, b = SWAPPED
    assert f"serial number {b}, the YAML expects {a}: the YAML gives serial number {b} to node {b}" in text, text
    assert f"serial number {a}, the YAML expects {b}: the YAML gives serial number {a} to node {a}" in text, text


def test_scan_names_both_swapped_nodes(swapped: SimBus, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, *swapped.args("scan", "--config", table_config(tmp_path)))
    assert code == 1
    rows = {int(ln.split()[0]): ln for ln in out.splitlines() if re.match(r"^\d+\s+(yes|no)\s", ln)}
    for n in SWAPPED:
        assert "WRONG drive" in rows[n], rows[n]
    _names_both(rows[SWAPPED[0]] + rows[SWAPPED[1]])
    assert all(rows[n].endswith("ok") for n in range(1, 17) if n not in SWAPPED)
    assert "14 of 16 expected drives ok" in out


def test_commission_that_brings_drives_up_refuses(swapped: SimBus, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, *swapped.args("enable", "--config", table_config(tmp_path)))
    assert code == 1 and "Traceback" not in err
    _names_both(err)


def test_run_refuses_before_motion(swapped: SimBus, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", "--config", table_config(tmp_path), "--interface", "virtual", "--channel", swapped.channel,
                 "--trajectory", "stride", "--duration", "3", "--no-progress"])
    out, err = capsys.readouterr()
    assert code != 0 and "Traceback" not in err
    _names_both(out + err)
    assert all(d.state.value != "operation enabled" for d in swapped.net.drives.values())   # nothing enabled


def test_the_right_drives_pass_and_a_wrong_revision_is_named(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    s = SimBus()
    try:
        code, out, _ = run(capsys, *s.args("scan", "--config", table_config(tmp_path)))
        assert code == 0 and "16 of 16 expected drives ok" in out
        code, out, _ = run(capsys, *s.args("scan", "--config", table_config(tmp_path, revision_number=0x20000)))
        assert code == 1 and "0x1018:3 revision 0x00010000, the YAML expects 0x00020000" in out
    finally:
        s.close()


def test_run_refuses_a_drive_of_another_revision_before_motion(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """Node 11 has another firmware revision than drives.nodes.11 says: `cdpr run` refuses at start-up,
    naming node, object and both values, and nothing is enabled."""
    s = SimBus()
    try:
        s.net.drives[11].params.revision = 0x00010002                  # 0x1018:3 after the next boot
        reached: list[object] = []       # every 402 state a drive takes (the hook sees `commission enable`'s)
        for d in s.net.drives.values():
            d._take = (lambda new, number, take=d._take: (reached.append(new), take(new, number))[1])
        code = main(["run", "--config", table_config(tmp_path, revision_number=0x00010000), "--interface",
                     "virtual", "--channel", s.channel, "--trajectory", "stride", "--duration", "3", "--no-progress"])
        out, err = capsys.readouterr()
        assert code != 0 and "Traceback" not in err
        assert "node 11: 0x1018:3 revision 0x00010002, the YAML expects 0x00010000" in out + err
        assert "node 10:" not in out + err                                # only the one that differs
        assert reached == []       # refused before any 402 transition: nothing was even switched on
    finally:
        s.close()


def test_the_table_is_validated(tmp_path: Path) -> None:
    from bridge.config import ConfigError, load_config

    doc = yaml.safe_load((ROOT / "config" / "skatebot.yaml").read_text())
    doc["drives"]["nodes"] = {3: {"serial_number": -1}}
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=r"drives\.nodes\.3\.serial_number"):
        load_config(p)


def test_scan_of_one_node_resets_only_that_node(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`scan --nodes 3`: NMT reset communication addressed to node 3 only (the other drives of the bus
    go on undisturbed); the whole scan broadcasts it."""
    s = SimBus()
    listener = can.Bus(interface="virtual", channel=s.channel)
    try:
        code, out, _ = run(capsys, *s.args("scan", "--nodes", "3", "--config", table_config(tmp_path)))
        assert code == 0, out
        nmt = []
        while (m := listener.recv(0.0)) is not None:
            if m.arbitration_id == 0:
                nmt.append(bytes(m.data))
        assert nmt == [bytes([0x82, 3])], nmt
        code, out, _ = run(capsys, *s.args("scan", "--config", table_config(tmp_path)))
        while (m := listener.recv(0.0)) is not None:
            if m.arbitration_id == 0:
                nmt.append(bytes(m.data))
        assert nmt[1:] == [bytes([0x82, 0])], nmt
    finally:
        listener.shutdown()
        s.close()
