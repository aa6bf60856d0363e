"""Which bus a command opens (flags, then a YAML that names an interface, then CAN_* in the
environment; never python-can's config files), the socketcan bitrate check over netlink, and the
one-line refusals — from `bridge/canbus.py` and end to end through `cdpr commission scan`."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from bridge.canbus import NO_BUS, check_link_bitrate, choose_bus, ip_link_details, open_bus, resolve_bus
from bridge.config import load_config
from bridge.errors import UserError
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = load_config(None)


def with_bus(**bus: Any) -> Any:
    """The shipped config with bus keys added (a robot's own YAML that names its bus)."""
    return dataclasses.replace(SHIPPED, bus={**SHIPPED.bus, **bus})


def test_shipped_config_names_no_interface_and_nothing_else_refuses() -> None:
    assert "interface" not in SHIPPED.bus and "channel" not in SHIPPED.bus
    with pytest.raises(UserError) as e:
        choose_bus(SHIPPED, environ={})
    assert str(e.value) == NO_BUS and e.value.exit_code == 2
    for way in ("--interface", "bus.interface", "CAN_INTERFACE"):
        assert way in NO_BUS


def test_environment_counts_when_the_yaml_names_no_interface() -> None:
    c = choose_bus(SHIPPED, environ={"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "x", "CAN_BITRATE": "500000"})
    assert (c.interface, c.channel, c.bitrate) == ("virtual", "x", 500000)
    assert dict(c.sources) == {"interface": "CAN_INTERFACE", "channel": "CAN_CHANNEL", "bitrate": "CAN_BITRATE"}
    assert "virtual:x" in c.describe() and "all from CAN_INTERFACE" not in c.describe()


def test_flag_beats_yaml_and_environment() -> None:
    env = {"CAN_INTERFACE": "socketcan", "CAN_CHANNEL": "can9"}
    c = choose_bus(with_bus(interface="socketcan", channel="can0"), "virtual", "flagged", 250000, env)
    assert (c.interface, c.channel, c.bitrate) == ("virtual", "flagged", 250000)
    assert c.describe().endswith("(all from --interface)") is False  # three flags, three names
    assert dict(c.sources) == {"interface": "--interface", "channel": "--channel", "bitrate": "--bitrate"}
    partial = choose_bus(SHIPPED, channel="y", environ={"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "x"})
    assert (partial.interface, partial.channel) == ("virtual", "y")
    assert dict(partial.sources)["channel"] == "--channel"


def test_yaml_that_names_an_interface_beats_the_environment() -> None:
    env = {"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "x", "CAN_BITRATE": "125000"}
    c = choose_bus(with_bus(interface="socketcan", channel="can0"), environ=env)
    assert (c.interface, c.channel, c.bitrate) == ("socketcan", "can0", 1_000_000)
    assert dict(c.sources)["interface"] == "bus.interface in skatebot.yaml"


@pytest.mark.parametrize("env,needle", [
    ({"CAN_INTERFACE": "virtual"}, "has no channel"),
    ({"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "x", "CAN_BITRATE": "fast"}, "CAN_BITRATE 'fast'"),
    ({"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "x", "CAN_BITRATE": "5000000"}, "10000 to 1000000"),
])
def test_incomplete_or_bad_environment_is_one_line(env: dict[str, str], needle: str) -> None:
    with pytest.raises(UserError, match=needle):
        choose_bus(SHIPPED, environ=env)


def _link(kind: str, bitrate: int | None = None) -> dict[str, Any]:
    data: dict[str, Any] = {"ifname": "can0", "linkinfo": {"info_kind": kind}}
    if bitrate is not None:
        data["linkinfo"]["info_data"] = {"bittiming": {"bitrate": bitrate, "sample_point": "0.875"}, "restart_ms": 0}
    return data


def test_socketcan_bitrate_mismatch_refuses_naming_both_values() -> None:
    c = choose_bus(with_bus(interface="socketcan", channel="can0"), environ={})
    with pytest.raises(UserError) as e:
        check_link_bitrate(c, lambda ch: _link("can", 500000))
    msg = str(e.value)
    assert e.value.exit_code == 2 and "\n" not in msg
    assert "500000" in msg and "1000000" in msg and "can0" in msg and "bus.bitrate in skatebot.yaml" in msg


def test_socketcan_bitrate_match_and_vcan_skip_are_said() -> None:
    c = choose_bus(with_bus(interface="socketcan", channel="can0"), environ={})
    ok = check_link_bitrate(c, lambda ch: _link("can", 1_000_000))
    assert "confirmed" in ok.link_note and "confirmed" in ok.describe()
    v = check_link_bitrate(c, lambda ch: _link("vcan"))
    assert "vcan" in v.link_note and "no bitrate" in v.describe()
    with pytest.raises(UserError, match="reports no bitrate"):
        check_link_bitrate(c, lambda ch: _link("can"))
    with pytest.raises(UserError, match="not a CAN link"):
        check_link_bitrate(c, lambda ch: _link("veth"))
    virtual = choose_bus(SHIPPED, "virtual", "v", environ={})
    assert check_link_bitrate(virtual, lambda ch: pytest.fail("virtual has no link")) == virtual


def test_ip_link_details_parses_the_real_answer_and_names_a_missing_device() -> None:
    if subprocess.run(["ip", "-json", "link", "show", "lo"], capture_output=True).returncode != 0:
        pytest.skip("iproute2 `ip` with -json not available here")
    lo = ip_link_details("lo")
    assert lo["ifname"] == "lo"
    with pytest.raises(UserError, match="nosuchcan4: cannot open the CAN bus"):
        ip_link_details("nosuchcan4")


def test_resolve_bus_puts_the_effective_bus_into_the_config() -> None:
    args = SimpleNamespace(interface="virtual", channel="rb", bitrate=500000)
    cfg, choice = resolve_bus(SHIPPED, args, environ={})
    assert cfg.bus["interface"] == "virtual" and cfg.bus["channel"] == "rb" and cfg.bus["bitrate"] == 500000
    assert choice.virtual and SHIPPED.bus.get("interface") is None


def test_open_bus_ignores_python_can_config_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A stray ~/.canrc naming a real bus and odd options changes nothing about the bus we open."""
    (tmp_path / ".canrc").write_text("[default]\ninterface = socketcan\nchannel = can7\nreceive_own_messages = True\n")
    monkeypatch.setenv("HOME", str(tmp_path))
    bus = open_bus(choose_bus(SHIPPED, "virtual", "rc-test", environ={}))
    try:
        assert bus.channel_info.endswith("rc-test") or "rc-test" in str(bus.channel_id)
        assert bus.receive_own_messages is False
    finally:
        bus.shutdown()


def test_commission_scan_takes_the_environment_and_names_its_channel(capsys: pytest.CaptureFixture[str],
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """`CAN_INTERFACE=virtual CAN_CHANNEL=x cdpr commission scan`: virtual:x, named in its message."""
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "x-empty-bus")
    code = main(["commission", "scan"])
    out, err = capsys.readouterr()
    assert code != 0
    assert out.startswith("bus: virtual:x-empty-bus") and "CAN_CHANNEL" in out.splitlines()[0]
    assert len(err.strip().splitlines()) == 1 and "no drive answers on virtual:x-empty-bus" in err


def test_commission_without_any_bus_refuses_with_the_three_ways(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["commission", "scan"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"cdpr: {NO_BUS}"] or (len(err) == 1 and NO_BUS in err[0]), err


def test_run_and_sim_refuse_without_a_bus_in_a_subprocess_with_a_stray_canrc(tmp_path: Path) -> None:
    """Fresh process, ~/.canrc naming virtual: still refused (files never count), one line, exit 2."""
    (tmp_path / ".canrc").write_text("[default]\ninterface = virtual\nchannel = from-canrc\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env.update(HOME=str(tmp_path), PYTHONPATH=str(ROOT))
    for cmd in (["run", "--duration", "3"], ["sim", "--duration", "0"]):
        p = subprocess.run([sys.executable, "-m", "tools.cli", *cmd], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, (cmd, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and NO_BUS in lines[0], (cmd, lines)


def test_ip_link_json_shape_of_a_can_link_is_what_we_read() -> None:
    """The field names we read are iproute2's (`ip -details -json link show` of a CAN link)."""
    sample = json.loads('[{"ifname":"can0","linkinfo":{"info_kind":"can","info_data":{"state":"ERROR-ACTIVE",'
                        '"restart_ms":0,"bittiming":{"bitrate":500000,"sample_point":"0.875","tq":125}}}}]')
    c = choose_bus(with_bus(interface="socketcan", channel="can0", bitrate=500000), environ={})
    assert "confirmed" in check_link_bitrate(c, lambda ch: sample[0]).link_note


def test_a_link_that_restarts_itself_after_bus_off_is_refused_unless_allowed() -> None:
    c = choose_bus(with_bus(interface="socketcan", channel="can0"), environ={})
    auto = _link("can", 1_000_000)
    auto["linkinfo"]["info_data"]["restart_ms"] = 100
    with pytest.raises(UserError) as e:
        check_link_bitrate(c, lambda ch: auto)
    assert "restarts itself 100 ms after bus-off" in str(e.value) and "CAP_NET_ADMIN" in str(e.value)
    assert "confirmed" in check_link_bitrate(c, lambda ch: auto, allow_auto_restart=True).link_note
    cfg = with_bus(interface="socketcan", channel="can0", restart_after_bus_off=True)
    _, ok = resolve_bus(cfg, SimpleNamespace(interface=None, channel=None, bitrate=None), read_link=lambda ch: auto,
                        environ={})
    assert ok.channel == "can0"


def test_restart_link_runs_ip_and_names_a_missing_capability() -> None:
    from bridge.canbus import restart_link

    c = choose_bus(with_bus(interface="socketcan", channel="can0"), environ={})
    calls = []

    def ok(argv, **kw):
        calls.append(argv)
        return SimpleNamespace(returncode=0, stderr="")

    assert "restarted" in restart_link(c, run=ok) and calls == [["ip", "link", "set", "dev", "can0", "type", "can",
                                                                   "restart"]]

    def eperm(argv, **kw):
        return SimpleNamespace(returncode=2, stderr="RTNETLINK answers: Operation not permitted\n")

    with pytest.raises(UserError, match="Operation not permitted.*CAP_NET_ADMIN"):
        restart_link(c, run=eperm)
    assert "no controller" in restart_link(choose_bus(SHIPPED, "virtual", "v", environ={}))
    with pytest.raises(UserError, match="no restart for interface pcan"):
        restart_link(choose_bus(SHIPPED, "pcan", "PCAN_USBBUS1", environ={}))


def test_commission_bus_restart_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["commission", "bus-restart", "--interface", "virtual", "--channel", "v"]) == 0
    assert "virtual bus has no controller" in capsys.readouterr().out
