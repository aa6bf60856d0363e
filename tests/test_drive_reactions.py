"""What a drive does on its own (drivers/reactions.py, bridge/quickstop.py): the option codes the master
writes where the EDS has them, refusals of a drive that would lose torque without a ramp, the holding
brake as a YAML fact, the simulated drive's abort-connection reaction, and the per-carriage quick-stop
decelerations with the rope-length inconsistency of that stop."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from other_vendor import EDS as OTHER_EDS
from test_sim_drive import Rig, enable_csp, sdo_write

from bridge.assembly import master_settings
from bridge.canbus import HOLDING_BRAKE_REFUSAL
from bridge.config import ConfigError, default_config_path, load_config
from bridge.demo import run_on_rig
from bridge.preflight import preflight
from bridge.quickstop import DECEL_FLOOR, quick_stop_decels, stop_positions
from bridge.trajectories import demo_stride
from drivers import od as odlib, protocol as p
from drivers.cia402 import State
from drivers.errors import EdsError
from drivers.reactions import OPTIONAL, reaction_table, unknown_reactions

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = load_config(None)


def _plan_values(eds: Path | None, node: int = 1) -> dict[tuple[int, int], int]:
    s = master_settings(SHIPPED, 0.01)
    od = odlib.load_od(eds)
    plan, probs = odlib.plan_node(s, node, od, od.default_maps() if od.maps_fixed else None)
    assert plan is not None, probs
    return {(w.index, w.sub): w.value for w in plan.writes}


def test_the_master_writes_every_reaction_the_eds_has() -> None:
    got = _plan_values(None)
    for r in OPTIONAL:
        assert got[(r.index, r.sub)] == r.value, r.key
    assert got[(0x605A, 0)] == 6 and got[(0x6085, 0)] > 0
    assert (0x605B, 0) in got and got[(0x605E, 0)] == 2 and got[(0x6007, 0)] == 3


def test_a_drive_whose_eds_lacks_them_is_reported_not_written() -> None:
    got = _plan_values(OTHER_EDS)
    assert (0x6007, 0) not in got and (0x1029, 1) not in got and got[(0x605E, 0)] == 2
    lines = unknown_reactions(odlib.load_od(OTHER_EDS))
    assert [x.split(" ")[0] for x in lines] == ["0x1029:1", "0x6007:0"] or \
        sorted(x.split(" ")[0] for x in lines) == ["0x1029:1", "0x6007:0"], lines
    rows = dict(reaction_table(odlib.load_od(OTHER_EDS), 6))
    assert rows["on a lost master (0x1016)"].endswith("not in its EDS: the drive's own behaviour, unknown")
    assert rows["on a fault"] == "0x605E:0 2 (quick-stop ramp, then torque off)"


def _eds_with(tmp_path: Path, index: int, access: str, default: int) -> Path:
    """The simulated drive's EDS with one object's access and default changed."""
    text = odlib.DEFAULT_EDS.read_text()
    sec = f"[{index:04X}]"
    head, rest = text.split(sec, 1)
    body, tail = rest.split("\n[", 1)
    body = re.sub(r"AccessType=\w+", f"AccessType={access}", body)
    body = re.sub(r"DefaultValue=.*", f"DefaultValue={default}", body)
    out = tmp_path / "drive.eds"
    out.write_text(head + sec + body + "\n[" + tail)
    return out


@pytest.mark.parametrize("index,value", [(0x605B, 0), (0x605C, 0), (0x605E, 0), (0x6007, 2)])
def test_a_read_only_reaction_that_drops_torque_is_refused_naming_node_and_object(tmp_path: Path, index: int,
                                                                                   value: int) -> None:
    eds = _eds_with(tmp_path, index, "ro", value)
    s = master_settings(SHIPPED, 0.01)
    plan, probs = odlib.plan_node(s, 7, odlib.load_od(eds))
    assert plan is None and len(probs) == 1, probs
    node, text = probs[0]
    assert node == 7 and text.startswith(f"0x{index:04X}:0 ") and f"is {value} (" in text, text
    assert "read-only in the EDS" in text and "would lose torque without a ramp first" in text
    with pytest.raises(EdsError, match=f"node 7: 0x{index:04X}:0"):
        odlib.raise_problems(probs)
    # read-only with a ramp first: accepted, and shown as such
    ok = _eds_with(tmp_path, index, "ro", 1 if index != 0x6007 else 3)
    plan, probs = odlib.plan_node(s, 7, odlib.load_od(ok))
    assert plan is not None and not probs, probs


# --------------------------------------------------------------------------- the holding brake

def _config_text(**drives: object) -> str:
    doc = yaml.safe_load(default_config_path().read_text())
    for k, v in drives.items():
        if v is None:
            doc["drives"].pop(k, None)
        else:
            doc["drives"][k] = v
    return yaml.safe_dump(doc, sort_keys=False)


def test_holding_brake_is_a_required_fact(tmp_path: Path) -> None:
    path = tmp_path / "robot.yaml"
    path.write_text(_config_text(holding_brake=None))
    with pytest.raises(ConfigError, match=r"drives\.holding_brake"):
        load_config(path)
    path.write_text(_config_text(holding_brake="yes"))
    with pytest.raises(ConfigError, match=r"drives\.holding_brake"):
        load_config(path)
    assert SHIPPED.drives["holding_brake"] is True


@pytest.mark.parametrize("argv", [
    ["run", "--interface", "socketcan", "--channel", "vcan-none", "--trajectory", "stride", "--duration", "3"],
    ["commission", "check", "--interface", "socketcan", "--channel", "vcan-none"],
])
def test_no_holding_brake_is_refused_on_a_real_bus_before_it_is_opened(tmp_path: Path, argv: list[str]) -> None:
    path = tmp_path / "robot.yaml"
    path.write_text(_config_text(holding_brake=False))
    p_ = subprocess.run([sys.executable, "-m", "tools.cli", *argv, "--config", str(path)], cwd=ROOT,
                        capture_output=True, text=True, timeout=120)
    assert p_.returncode == 2, (p_.stdout, p_.stderr)
    assert HOLDING_BRAKE_REFUSAL in p_.stderr and "Traceback" not in p_.stderr, p_.stderr
    # on python-can virtual (a test bench, no platform) it runs
    res, _, lines = run_on_rig(load_config(path), demo_stride(SHIPPED, 3.0, 0.04), period_s=0.04)
    assert res.exit_code == 0, lines[-2:]


# --------------------------------------------------------------------------- the simulated drive

@pytest.mark.parametrize("option,state", [(1, State.FAULT), (2, State.SWITCH_ON_DISABLED),
                                          (3, State.QUICK_STOP_ACTIVE), (0, State.OPERATION_ENABLED)])
def test_sim_abort_connection_follows_0x6007(option: int, state: State) -> None:
    rig = Rig()
    assert sdo_write(rig, 4, 0x605A, 0, "<h", 6)[0] == 0x60     # quick stop: the ramp, then hold
    assert sdo_write(rig, 4, 0x6007, 0, "<h", option)[0] == 0x60
    assert sdo_write(rig, 4, 0x1016, 1, "<I", p.encode_consumer_heartbeat(127, 250))[0] == 0x60
    pos = enable_csp(rig, [4])[4]
    d = rig.drives[4]
    for _ in range(10):
        rig.send(0x77F, b"\x05")
        for _ in range(10):
            rig.sync({4: (0x0F, pos)})
    rig.frames()
    for _ in range(40):          # the master goes silent
        rig.step(0.01)
    assert d.state is state, d.state
    assert [p.decode_emcy(x).code for cob, x in rig.frames() if cob == 0x084] == [0x8130]
    assert d.nmt == p.NmtState.OPERATIONAL          # 0x1029:1 = 1 by default: no NMT change


def test_sim_error_behaviour_goes_pre_operational() -> None:
    rig = Rig()
    assert sdo_write(rig, 4, 0x1029, 1, "<B", 0)[0] == 0x60
    assert sdo_write(rig, 4, 0x1016, 1, "<I", p.encode_consumer_heartbeat(127, 250))[0] == 0x60
    enable_csp(rig, [4])
    rig.send(0x77F, b"\x05")
    for _ in range(40):
        rig.step(0.01)
    assert rig.drives[4].nmt == p.NmtState.PREOPERATIONAL


@pytest.mark.parametrize("index", [0x605B, 0x605C])
def test_sim_shutdown_and_disable_operation_ramp_first_with_option_1(index: int) -> None:
    """A moving carriage told shutdown (0x06, transition 8) or disable operation (0x07, transition 5):
    with 0x605B / 0x605C = 1 the drive stays operation enabled on its slow-down ramp (0x6084) until it
    stands, then takes the transition; with 0 it takes it at once and the carriage stops where it is."""
    cw = 0x06 if index == 0x605B else 0x07
    after = State.READY_TO_SWITCH_ON if index == 0x605B else State.SWITCHED_ON
    stops = {}
    for option in (1, 0):
        rig = Rig()
        assert sdo_write(rig, 4, index, 0, "<h", option)[0] == 0x60
        assert sdo_write(rig, 4, 0x6084, 0, "<I", 1_310_720)[0] == 0x60   # 100 mm/s² at 13107.2 counts/mm
        pos = enable_csp(rig, [4])[4]
        d = rig.drives[4]
        for k in range(1, 41):                                           # 40 SYNCs at 2621 counts/period
            rig.sync({4: (0x0F, pos + 2621 * k)})
        v0 = d.axis.velocity
        assert v0 > 200_000
        start = d.axis.demand
        rig.sync({4: (cw, pos + 2621 * 41)})
        if option == 0:
            assert d.state is after and d.axis.velocity == 0.0
        else:
            assert d.state is State.OPERATION_ENABLED and d.slow_down is not None
            k = 0
            while d.state is State.OPERATION_ENABLED and k < 400:
                rig.sync({4: (cw, pos + 2621 * 41)})
                k += 1
            assert d.state is after and d.axis.velocity == 0.0
            # v²/(2a) of slow-down travel of the demand, within a period's travel
            assert d.axis.demand - start == pytest.approx(v0 ** 2 / (2 * 1_310_720), abs=2621)
        stops[option] = d.axis.demand - start
    assert stops[1] > 10 * max(stops[0], 1)


# --------------------------------------------------------------------------- the quick stop

def test_quick_stop_decelerations_stop_every_carriage_in_one_time() -> None:
    T = 0.01
    pre = preflight(SHIPPED, demo_stride(SHIPPED, 20.0, T), T)
    qs = pre.quick_stop
    assert qs is not None
    peaks = pre.carriage_speed_by_node
    a = {c.node: c.max_accel_mm_s2 for c in SHIPPED.carriage_list}
    for n, d in qs.decel_mm_s2.items():
        assert d <= a[n] + 1e-9 and d >= DECEL_FLOOR * a[n] - 1e-9
        if d > DECEL_FLOOR * a[n] + 1e-9:
            assert peaks[n] / d == pytest.approx(qs.stop_s, rel=0.02), n
    assert max(qs.decel_mm_s2.values()) == pytest.approx(max(a.values()))
    # the worst stop is stated; one deceleration for all is no better (both far above what a rope holds)
    assert 0.0 < qs.inconsistency_mm < 10.0 and 1 <= qs.rope <= 8
    decel, stop = quick_stop_decels(SHIPPED)
    assert stop == pytest.approx(250.0 / 5000.0)


def test_stop_positions_ramp_each_carriage_to_rest() -> None:
    s = np.zeros((1, 3))
    v = np.array([[100.0, -50.0, 0.0]])
    d = np.array([1000.0, 1000.0, 1000.0])
    end = stop_positions(s, v, d, 1.0)
    np.testing.assert_allclose(end, [[5.0, -1.25, 0.0]])
    np.testing.assert_allclose(stop_positions(s, v, d, 0.05), [[3.75, -1.25, 0.0]])


def test_the_summary_states_the_drives_own_stop() -> None:
    """Per cycle (shipped): the drives that take 0x6085 every SYNC and the worst stop of that kind;
    fixed: the decelerations from the path's peaks and their (larger) worst stop."""
    import dataclasses

    fixed_cfg = dataclasses.replace(SHIPPED, drives={**SHIPPED.drives, "quick_stop_decel": "fixed"})
    worst = {}
    for cfg in (SHIPPED, fixed_cfg):
        res, _, _ = run_on_rig(cfg, demo_stride(cfg, 3.0, 0.04), period_s=0.04)
        assert res.exit_code == 0
        text = res.summary["quick_stop_text"]
        per_cycle = cfg is SHIPPED
        head = (r"0x6085 every SYNC \(RPDO2\) on 16 drives: every carriage stops in one time from its speed at that "
                r"SYNC" if per_cycle else r"0x6085 \d+–\d+ mm/s², every carriage stops in \d+ ms from its peak speed")
        m = re.match(head + r"; the ropes ([\d.]+) mm from one pose at worst \(rope \d, t = [\d.]+ s\) "
                     r"\(a rope tolerates [\d.]+ mm\)", text)
        assert m, text
        worst[per_cycle] = float(m.group(1))
    assert worst[True] < 0.5 * worst[False], worst
