"""MasterSettings from the YAML sections: every bad value is a one-line error naming its key; derived numbers."""
from __future__ import annotations

import copy

import pytest

from drivers.errors import SettingsError
from drivers.pdo import config_plan, frame_bits
from drivers.settings import MasterSettings
from tests.master_rig import LIMITS, NODES, yaml_sections

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)


def _make(bus=None, drives=None, nodes=NODES, limits=LIMITS):
    b, d = yaml_sections()
    return MasterSettings.from_sections(bus if bus is not None else b, drives if drives is not None else d, nodes,
                                        limits)


def test_both_shipped_configs_give_settings() -> None:
    for name in ("skatebot.yaml", "paper.yaml"):
        b, d = yaml_sections(name)
        s = MasterSettings.from_sections(b, d, NODES, LIMITS)
        assert s.heartbeat_timeout_s == pytest.approx(2.5 * d["heartbeat_ms"] / 1000)
        assert s.sdo_timeout_s == pytest.approx(d["timeouts_ms"]["sdo"] / 1000)
        assert s.interpolation_period() == (b["sync_period_ms"], -3)


@pytest.mark.parametrize("path,value,msg", [
    ("drives.timeouts_ms.sdo", -1, "drives.timeouts_ms.sdo: expected > 0"),
    ("drives.heartbeat_ms", "fast", "drives.heartbeat_ms: expected a whole number, got 'fast'"),
    ("bus.sync_period_ms", float("nan"), "bus.sync_period_ms: expected a number, got nan"),
    ("bus.master_node_id", 200, "bus.master_node_id: expected <= 127, got 200"),
    ("drives.expect_identity.vendor_id", -5, "drives.expect_identity.vendor_id: expected a u32, got -5"),
])
def test_bad_values_name_their_key(path: str, value, msg: str) -> None:
    b, d = yaml_sections()
    b, d = copy.deepcopy(b), copy.deepcopy(d)
    sect, *keys = path.split(".")
    cur = b if sect == "bus" else d
    for k in keys[:-1]:
        cur = cur[k]
    cur[keys[-1]] = value
    with pytest.raises(SettingsError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        _make(b, d)


def test_missing_key_and_bad_nodes() -> None:
    b, d = yaml_sections()
    d = {k: v for k, v in d.items() if k != "timeouts_ms"}
    with pytest.raises(SettingsError, match="timeouts_ms.sdo: missing"):
        _make(drives=d)
    with pytest.raises(SettingsError, match="soft_limits: no software limits for node 17"):
        _make(nodes=(*NODES, 17))
    with pytest.raises(SettingsError, match=r"soft_limits\[1\]: need int32 min < max"):
        _make(limits={**LIMITS, 1: (10, 10)})


def test_plan_and_frame_bits_match_design_numbers() -> None:
    s = _make()
    plan = config_plan(s, 4)
    idx = [(w.index, w.sub) for w in plan]
    # remap order (CiA 301): disable (bit 31), sub0 = 0, entries, sub0 = n, enable
    i = idx.index((0x1A00, 0))
    assert plan[i - 1].index == 0x1800 and plan[i - 1].value == 0x80000184
    assert [w.value for w in plan[i:i + 4]] == [0, 0x60410010, 0x60640020, 2]
    assert plan[i + 5].value == 0x184
    assert frame_bits(6) == 95 and frame_bits(6, worst_case=True) == 115
