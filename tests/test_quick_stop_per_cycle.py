"""The quick-stop deceleration written every SYNC (`drives.quick_stop_decel: per_cycle`): 0x6085 in
RPDO2, in proportion to each carriage's velocity over the coming period, so that a stop the drives
make on their own takes every carriage to rest in one time; the fallback to the fixed decelerations
where a drive cannot map it; and the campaign row it makes consistent."""
from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import can
import numpy as np
import pytest
from other_vendor import EDS as OTHER_EDS

from bridge.assembly import master_settings
from bridge.config import default_config_path, load_config
from bridge.quickstop import FOLLOW_FLOOR, StopDecel, follow_decels, stop_positions
from drivers import od as odlib
from drivers.cycle import CyclicExchange
from drivers.errors import TargetError
from drivers.events import EventStream
from drivers.pdo import RPDO2_MAP, default_layout, map_entry
from drivers.protocol import RPDO_BASES
from tools.faults.campaign import Env
from tools.faults.matrix import select_rows
from tools.faults.report import run_campaign

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

SHIPPED = load_config(None)
AMAX = np.array([5000.0, 5000.0, 2500.0, 5000.0])


def test_every_carriage_stops_in_one_time_the_slowest_at_its_limit() -> None:
    v = np.array([220.0, -110.0, 50.0, 0.0])
    d, t = follow_decels(v, AMAX)
    stop = np.abs(v) / d
    assert t.shape == (1,) and float(t[0]) == pytest.approx(220.0 / 5000.0)
    np.testing.assert_allclose(stop[:3], float(t[0]))          # one stop time for the moving ones
    assert d[0] == pytest.approx(AMAX[0]) and np.all(d <= AMAX + 1e-9)
    assert d[3] == pytest.approx(FOLLOW_FLOOR * AMAX[3])        # at rest: the floor, never 0
    # the positions after the stop lie on the line of the velocity: one shape, scaled
    s_end = stop_positions(np.zeros((1, 4)), v[None, :], d, float(t[0]))
    np.testing.assert_allclose(s_end[0, :3], v[:3] * float(t[0]) / 2.0, rtol=1e-12)
    # rows: one stop time each; all at rest: every deceleration the floor
    d2, t2 = follow_decels(np.array([[10.0, 20.0, 5.0, 0.0], [0.0, 0.0, 0.0, 0.0]]), AMAX)
    assert t2[1, 0] == 0.0 and np.allclose(d2[1], FOLLOW_FLOOR * AMAX)
    np.testing.assert_allclose(np.array([10.0, 20.0, 5.0]) / d2[0, :3], t2[0, 0])


def test_the_counts_per_cycle_are_whole_u32_above_zero() -> None:
    sd = StopDecel(AMAX * 13107.0, 0.01)
    prev = np.array([0, 0, 0, 0], dtype=np.int64)
    out = sd.step(np.array([28835, -14418, 6554, 0], dtype=np.int64), prev)   # 220, -110, 50, 0 mm/s
    assert out.dtype == np.int64 and np.all(out >= 1) and np.all(out <= 0xFFFFFFFF)
    assert out[0] == int(np.ceil(AMAX[0] * 13107.0))
    assert out[1] / out[0] == pytest.approx(14418 / 28835, rel=1e-6)
    # the cycle's few operations give follow_decels' numbers, rounded up
    want, _ = follow_decels(np.array([28835, -14418, 6554, 0]) / 0.01, AMAX * 13107.0)
    assert np.all(out >= want) and np.all(out - want < 1.0 + 1e-6)
    assert np.all(sd.step(prev, prev) == np.ceil(FOLLOW_FLOOR * AMAX * 13107.0))   # at rest: the floor


def _exchange(layouts) -> tuple[CyclicExchange, can.BusABC, can.BusABC]:
    chan = f"qs-{id(layouts)}"
    bus = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    peer = can.Bus(interface="virtual", channel=chan)
    nodes = sorted(layouts)
    ex = CyclicExchange(bus, nodes, {n: (-10**6, 10**6) for n in nodes}, lambda msg, now: None, EventStream(),
                        deadline_s=0.001)
    ex.use_layouts(layouts)
    return ex, bus, peer


def test_the_exchange_sends_each_deceleration_in_its_rpdo_before_the_sync() -> None:
    ex, bus, peer = _exchange({1: default_layout(1, decel=True), 2: default_layout(2), 3: default_layout(3, True)})
    try:
        assert ex.decel_nodes == [1, 3]
        ex.exchange([0x0F] * 3, [10, 20, 30], 0.0, decels=[1000, 2000, 3000])
        frames = []
        while (m := peer.recv(0.05)) is not None:
            frames.append(m)
        ids = [m.arbitration_id for m in frames]
        assert ids[-1] == 0x080, ids                        # the SYNC last: the decelerations latch with it
        got = {m.arbitration_id: struct.unpack("<I", m.data)[0] for m in frames if len(m.data) == 4}
        assert got == {RPDO_BASES[1] + 1: 1000, RPDO_BASES[1] + 3: 3000}   # node 2 maps none: sends none
        # without decelerations (hold cycles) no RPDO2 goes out
        ex.exchange([0x0F] * 3, [10, 20, 30], 0.01)
        later = []
        while (m := peer.recv(0.05)) is not None:
            later.append(m.arbitration_id)
        assert RPDO_BASES[1] + 1 not in later and 0x080 in later
        for bad in ([0, 1, 1], [1, -5, 1], [1, 2**32, 1]):
            with pytest.raises(TargetError, match="quick-stop deceleration"):
                ex.exchange([0x0F] * 3, [10, 20, 30], 0.02, decels=bad)
        with pytest.raises(TargetError, match="integer decelerations"):
            ex.exchange([0x0F] * 3, [10, 20, 30], 0.02, decels=np.array([1.0, np.nan, 1.0]))
    finally:
        ex.close()
        bus.shutdown()
        peer.shutdown()


def _plan(cfg, eds: Path | None):
    s = master_settings(cfg, 0.01)
    od = odlib.load_od(eds)
    plan, probs = odlib.plan_node(s, 5, od, od.default_maps() if od.maps_fixed else None)
    assert plan is not None, probs
    return plan


def test_the_remap_maps_0x6085_in_rpdo2_where_the_eds_lets_it() -> None:
    plan = _plan(SHIPPED, None)
    assert plan.layout.decel is not None and plan.layout.decel.entries == RPDO2_MAP
    got = {(w.index, w.sub): w.value for w in plan.writes}
    assert got[(0x1601, 1)] == map_entry(0x6085, 0, 32) and got[(0x1601, 0)] == 1
    assert got[(0x1401, 1)] == RPDO_BASES[1] + 5 and got[(0x1401, 2)] == 1       # valid, synchronous
    assert (0x6085, 0) in got                                # the fixed value too: what a hold cycle leaves


def test_fixed_or_a_drive_that_cannot_map_it_keeps_the_fixed_deceleration(tmp_path: Path) -> None:
    fixed = dataclasses.replace(SHIPPED, drives={**SHIPPED.drives, "quick_stop_decel": "fixed"})
    plan = _plan(fixed, None)
    assert plan.layout.decel is None and (0x1601, 1) not in {(w.index, w.sub) for w in plan.writes}
    # the other vendor's drive runs on its own (read-only) maps, none of which carries 0x6085
    other = _plan(SHIPPED, OTHER_EDS)
    assert other.layout.fixed and other.layout.decel is None
    # an EDS that does not let 0x6085 be mapped
    text = odlib.DEFAULT_EDS.read_text()
    head = text.index("[6085]")
    text = text[:head] + text[head:].replace("PDOMapping=1", "PDOMapping=0", 1)
    eds = tmp_path / "no_6085_map.eds"
    eds.write_text(text)
    assert not odlib.decel_mappable(odlib.load_od(eds)) and odlib.decel_mappable(odlib.load_od(None))
    assert _plan(SHIPPED, eds).layout.decel is None


def _yaml_with(tmp_path: Path, mode: str) -> Path:
    text = default_config_path().read_text().replace("quick_stop_decel: per_cycle", f"quick_stop_decel: {mode}")
    assert f"quick_stop_decel: {mode}" in text
    p = tmp_path / f"qs_{mode}.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("mode", ["per_cycle", "fixed"])
def test_the_drives_own_stop_at_the_ramp_in_stays_one_pose_only_per_cycle(tmp_path: Path, mode: str) -> None:
    """The send-failure row at the ramp-in (the master cannot send; each drive stops on its own SYNC
    watch and quick-stop ramp, from the velocity of the last period): with 0x6085 per cycle the healthy
    ropes stay within the campaign's bound; with the fixed decelerations (from the path's peak speeds,
    which the carriages do not have at the ramp-in) they leave it (stated by the row, which does not gate
    the drives' own stop)."""
    cfg = load_config(_yaml_with(tmp_path, mode))
    env = Env.create(tmp_path / "out", rrd_rows="none")
    env = dataclasses.replace(env, cfg=cfg)
    (row,), _ = run_campaign(select_rows("send-failure/-/ramp-in"), env, recovery=False)
    assert row.detected and row.residual_mm is not None
    if mode == "per_cycle":
        assert row.ok, (row.failures, row.residual_mm)
        assert row.residual_mm < 0.1 * env.residual_bound_mm
    else:
        # the drives' own stop: the campaign states it (not gated) and says it left the bound
        assert row.ropes_stated and row.residual_mm > env.residual_bound_mm, row.residual_mm
        assert any("stated, not gated" in n for n in row.notes), row.notes
