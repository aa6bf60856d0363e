"""Drives on more than one CAN bus: `buses:` in the YAML, the bus group, each bus's load, and a run
on two buses whose CAN log replays to the live poses."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from bridge.buslinks import links_of, parse_nodes, split_evenly
from bridge.busload import bus_load, check_bus_load
from bridge.canlog import CanLogWriter, read_log
from bridge.config import Config, load_config, parse_config
from bridge.demo import SimRig, run_on_rig, split_over_buses
from bridge.errors import ConfigError, UserError
from bridge.replay import LogReplayer, replay_log
from bridge.summary import format_summary
from bridge.telemetry import SinkSpec, TelemetryWriter
from bridge.trajectories import demo_stride
from drivers.busgroup import BusGroup, node_of
from drivers.busproxy import ProxyBus
from tests.host_stall import host_stop
from tests.test_demo_replay import check, compare

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "config" / "skatebot.yaml"
TWO = ("buses:\n  - {interface: socketcan, channel: can0, nodes: \"1-8\"}\n"
       "  - {interface: socketcan, channel: can1, bitrate: 500000, nodes: [9, 10, 11, 12, 13, 14, 15, 16]}\n")


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config(None)


def _parse(extra: str) -> Config:
    return parse_config(SHIPPED.read_text() + extra, "robot.yaml")


# --------------------------------------------------------------------------- the YAML

def test_two_links_with_a_range_and_a_list() -> None:
    links = links_of(_parse(TWO))
    assert [(x.name, x.bitrate, x.nodes) for x in links] == [
        ("socketcan:can0", 1_000_000, tuple(range(1, 9))), ("socketcan:can1", 500_000, tuple(range(9, 17)))]


def test_without_buses_one_link_holds_every_drive(cfg: Config) -> None:
    (link,) = links_of(cfg)
    assert link.nodes == tuple(cfg.nodes) and link.interface == ""


@pytest.mark.parametrize("extra, where, says", [
    (TWO.replace('"1-8"', '"1-7"'), "buses:", "node 8 on no bus"),
    (TWO.replace('"1-8"', '"1-9"'), "buses[1]:", "node 9 is on socketcan:can0 too"),
    (TWO.replace('"1-8"', '"1-8, 17"'), "buses[0]:", "node 17 is not a drive"),
    (TWO.replace("channel: can1", "channel: can0"), "buses[1]:", "named twice"),
    (TWO.replace('"1-8"', '"1-x"'), "buses[0].nodes:", "expected node ids and ranges"),
    (TWO.replace('"1-8"', '"8-1"'), "buses[0].nodes:", "runs backwards"),
    (TWO.replace('"1-8"', '"1-8, 3"'), "buses[0].nodes:", "node 3 is named twice"),
    (TWO.replace("bitrate: 500000", "bitrate: 5"), "buses[1].bitrate:", ""),
    (TWO.replace("interface: socketcan, channel: can0, ", ""), "buses[0].interface:", "missing"),
    ("buses: {interface: socketcan}\n", "buses:", "expected a list"),
])
def test_a_bad_link_is_one_line_naming_it(extra: str, where: str, says: str) -> None:
    with pytest.raises(ConfigError) as e:
        _parse(extra)
    text = str(e.value)
    assert "\n" not in text and f"robot.yaml: {where}" in text and says in text, text


def test_buses_beside_a_bus_that_names_its_interface_is_refused() -> None:
    text = SHIPPED.read_text().replace("bus:\n", "bus:\n  interface: socketcan\n  channel: can0\n", 1)
    with pytest.raises(ConfigError, match="name the links in buses: or in bus:, not in both"):
        parse_config(text + TWO, "robot.yaml")


def test_node_texts() -> None:
    def fail(problem: str) -> Exception:
        return ValueError(problem)
    assert parse_nodes("1-4, 9-12", fail, (1, 127)) == (1, 2, 3, 4, 9, 10, 11, 12)
    assert parse_nodes([5], fail, (1, 127)) == (5,)
    for bad in ("", [], [True], "0-3", 7):
        with pytest.raises(ValueError):
            parse_nodes(bad, fail, (1, 127))
    assert split_evenly(list(range(1, 17)), 3) == [tuple(range(1, 7)), tuple(range(7, 12)), tuple(range(12, 17))]
    from drivers.protocol import node_range  # one range of the command line's and `cdpr sim --dynamics`'s
    assert node_range(" 9-16") == (9, 16) and node_range("5") == (5, 5)
    for bad, says in (("x", "is not a node id"), ("9-", "is not a node id"), ("12-3", "low to high"), ("0", "1..127")):
        with pytest.raises(ValueError, match=says):
            node_range(bad)


# --------------------------------------------------------------------------- the bus group

def _group(tag: str) -> tuple[BusGroup, list[can.BusABC]]:
    """A group over two fresh virtual channels (nodes 1-2 on A, 3-4 on B) and a listener on each."""
    names = [f"grp-{tag}-a", f"grp-{tag}-b"]
    group = BusGroup([can.Bus(interface="virtual", channel=n) for n in names], names, [(1, 2), (3, 4)])
    return group, [can.Bus(interface="virtual", channel=n) for n in names]


def _drain(bus: can.BusABC) -> list[int]:
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(m.arbitration_id)
    return out


def test_a_node_frame_goes_to_its_bus_and_a_broadcast_to_every_bus() -> None:
    group, (a, b) = _group("route")
    try:
        for cob_id in (0x603, 0x201, 0x000, 0x080, 0x7E5, 0x77F, 0x609):   # 0x609: node 9 is on no bus
            group.send(can.Message(arbitration_id=cob_id, data=b"\0\0", is_extended_id=False))
        assert _drain(a) == [0x201, 0x000, 0x080, 0x7E5, 0x77F, 0x609]
        assert _drain(b) == [0x603, 0x000, 0x080, 0x7E5, 0x77F, 0x609]
        assert node_of(0x183) == 3 and node_of(0x080) == 0
    finally:
        group.shutdown()
        a.shutdown()
        b.shutdown()


def test_every_bus_is_read_and_each_frame_names_its_bus() -> None:
    group, (a, b) = _group("recv")
    try:
        for i in range(20):   # a busy bus A must not starve bus B
            a.send(can.Message(arbitration_id=0x181, data=bytes([i]), is_extended_id=False))
        b.send(can.Message(arbitration_id=0x183, data=b"\x01", is_extended_id=False))
        first = [group.recv(0.1) for _ in range(3)]
        assert [m.channel for m in first].count("grp-recv-b") == 1, [m.channel for m in first]
        got = first + [group.recv(0.1) for _ in range(18)]
        assert sorted(m.arbitration_id for m in got) == [0x181] * 20 + [0x183]
        assert group.recv(0.01) is None
    finally:
        group.shutdown()
        a.shutdown()
        b.shutdown()


def test_the_group_reports_its_worst_member_and_shuts_every_member_down() -> None:
    class Passive(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="p")
            self.closed = False

        @property
        def state(self) -> can.BusState:
            return can.BusState.PASSIVE

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            pass

        def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
            return None, False

        def shutdown(self) -> None:
            super().shutdown()
            self.closed = True

    ok = can.Bus(interface="virtual", channel="grp-state")
    passive = Passive()
    group = BusGroup([ok, passive], ["ok", "p"], [(1,), (2,)])
    assert group.state == can.BusState.PASSIVE
    group.shutdown()
    assert passive.closed and ok._is_shutdown
    with pytest.raises(ValueError, match="node 1 is on a and b"):
        BusGroup([ok, passive], ["a", "b"], [(1,), (1,)])


def test_a_simulated_drive_hears_only_its_own_buss_sync(cfg: Config) -> None:
    """The master sends a SYNC on every bus; a drive must take only its own bus's, or it would run two
    periods per cycle. A SYNC on bus 2 alone: only nodes 9-16 answer, each once, on bus 2."""
    rig = SimRig(split_over_buses(cfg, 2, "seg"), mode="lockstep")
    try:
        rig.start()
        rig.master_bus.send(can.Message(arbitration_id=0x000, data=b"\x01\x00", is_extended_id=False))
        rig.net.step(0.001)
        while rig.master_bus.recv(0.0) is not None:   # the boot-ups
            pass
        rig.master_bus.buses[1].send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        rig.net.step(0.001)
        answers = []
        while (m := rig.master_bus.recv(0.0)) is not None:
            answers.append((m.arbitration_id, m.channel))
        tpdo1 = sorted(a for a in answers if 0x181 <= a[0] <= 0x190)
        assert tpdo1 == [(0x180 + n, "seg-2") for n in range(9, 17)], answers
    finally:
        rig.close()


# --------------------------------------------------------------------------- each bus's load

def test_each_bus_has_its_own_load_and_the_gate_names_the_bus_it_refuses(cfg: Config) -> None:
    one = bus_load(cfg, sync_period_s=0.004)
    two = dataclasses.replace(cfg, buses=tuple(
        {"interface": "socketcan", "channel": f"can{i}", "bitrate": 1_000_000, "nodes": list(g)}
        for i, g in enumerate(split_evenly(cfg.nodes, 2))))
    load = check_bus_load(two, real_bus=True, sync_period_s=0.004)
    assert [b.nodes for b in load.buses] == [8, 8] and load.link in ("socketcan:can0", "socketcan:can1")
    # SYNC and the master's heartbeat are on each bus: more than half, less than the one bus's
    assert one.fraction / 2 < load.fraction < one.fraction
    assert "2 buses: socketcan:can0" in load.describe()
    with pytest.raises(UserError, match="above the 80 % limit at a 4 ms SYNC .* for 16 drives") as e:
        check_bus_load(cfg, real_bus=True, sync_period_s=0.004)   # the same drives on one bus: refused
    assert "split the drives over more buses" in str(e.value)
    lopsided = dataclasses.replace(two, buses=(
        {"interface": "socketcan", "channel": "can0", "bitrate": 1_000_000, "nodes": list(range(1, 15))},
        {"interface": "socketcan", "channel": "can1", "bitrate": 1_000_000, "nodes": [15, 16]}))
    with pytest.raises(UserError, match=r"limit on socketcan:can0 at a 4 ms SYNC \(--sync-ms\) for 14 drives"):
        check_bus_load(lopsided, real_bus=True, sync_period_s=0.004)


# --------------------------------------------------------------------------- a run on two buses

def test_a_lockstep_run_on_two_buses_replays_to_the_live_pose(tmp_path: Path, cfg: Config) -> None:
    """One master cycle over two buses: the stride ends ok, the CAN log names each frame's bus (every
    SYNC once per bus), and `cdpr replay` of it rebuilds the live pose at every cycle."""
    two = split_over_buses(cfg, 2, "lock2")
    log = CanLogWriter(tmp_path / "run.log", channel="unused")
    tel = TelemetryWriter.for_config(cfg, SinkSpec(rrd=tmp_path / "live.rrd"))
    try:
        result, rig, lines = run_on_rig(two, demo_stride(cfg, 4.0, 0.01), mode="lockstep", can_log=log,
                                        telemetry=tel, handle_signals=False)
    finally:
        tel.close()
        log.close()
    assert result.exit_code == 0, lines
    assert rig.channels == ["lock2-1", "lock2-2"]
    recs = list(read_log(tmp_path / "run.log")[0])
    channels = {r.channel for r in recs}
    assert channels == {"lock2-1", "lock2-2"}, channels
    syncs = [r.channel for r in recs if r.arbitration_id == 0x080]
    assert syncs.count("lock2-1") == syncs.count("lock2-2") > 300
    for r in recs:   # a drive's own frames are on its bus only
        node = r.arbitration_id & 0x7F
        if r.arbitration_id >= 0x180 and 1 <= node <= 16:
            assert r.channel == ("lock2-1" if node <= 8 else "lock2-2"), r
    _, _, res = LogReplayer(cfg).run(iter(recs))
    assert res.buses == ("lock2-1", "lock2-2") and res.cycles == syncs.count("lock2-1")
    # the skew is wall time between two sends (a busy host widens it, lockstep or not): the replay's is
    # the log's largest, over every SYNC (start-up's too), so at least the live run's over its cycles
    first, log_skew = 0.0, 0.0
    for r in recs:
        if r.arbitration_id == 0x080:
            first = r.timestamp if r.channel == "lock2-1" else first
            log_skew = max(log_skew, r.timestamp - first)
    assert res.sync_skew_max_s == pytest.approx(log_skew, abs=1e-9), (res.sync_skew_max_s, log_skew)
    live_skew = result.stats.sync_skew_max_s
    assert live_skew > 0.0 and res.sync_skew_max_s >= live_skew - 2e-6, (res.sync_skew_max_s, live_skew)
    rep = replay_log(tmp_path / "run.log", cfg, SinkSpec(rrd=tmp_path / "replay.rrd"), progress=False)
    assert rep.skipped == 0 and rep.fk_not_converged == 0, rep.report()
    assert "2 buses (lock2-1, lock2-2)" in rep.report()
    c = compare(tmp_path / "live.rrd", tmp_path / "replay.rrd", cfg)
    assert c.estimated == c.disturbed == 0 and c.common == c.live_cycles == c.run_cycles, c
    check(c, max_estimated=0.0)


def test_cdpr_demo_on_two_buses(tmp_path: Path) -> None:
    """`cdpr demo --buses 2`: the split is said, each bus's load is in the start-up lines, and demo.log
    names each frame's bus; once more if the host stopped it (tests/host_stall.py)."""
    for attempt in (1, 2):
        p = subprocess.run([sys.executable, "-m", "tools.cli", "demo", "--out", str(tmp_path), "--duration", "3",
                            "--no-progress", "--buses", "2"], cwd=ROOT, capture_output=True, text=True,
                           timeout=180)
        stall = host_stop(p.returncode, p.stdout + p.stderr)
        if not stall:
            break
        print(f"test_buses: the demo stopped on a host stall ({stall}): "
              + ("once more" if attempt == 1 else "its files are checked as they are"))
    assert p.returncode == 0 or stall, p.stdout + p.stderr
    assert "2 python-can virtual buses (cdpr-1: nodes 1-8, cdpr-2: nodes 9-16)" in p.stdout + p.stderr
    assert "bus load: 2 buses: virtual:cdpr-1" in p.stderr and "result" in p.stdout
    heads = {line.split()[1] for line in (tmp_path / "demo.log").read_text().splitlines()}
    assert heads == {"cdpr-1", "cdpr-2"}, heads
    # the replay's bus load is each cycle's busiest bus (8 drives: about 23 %), not the two buses' sum (about 45 %)
    cols, _, _ = LogReplayer(load_config(None)).run(read_log(tmp_path / "demo.log")[0])
    load = float(np.nanmedian(np.asarray(cols.bus_load)))
    assert 0.12 < load < 0.35, load


@pytest.mark.parametrize("n", ["0", "9", "x"])
def test_demo_buses_out_of_range_is_one_line(n: str) -> None:
    p = subprocess.run([sys.executable, "-m", "tools.cli", "demo", "--buses", n], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "--buses" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) <= 2, p.stderr   # argparse's usage line, then the error


# --------------------------------------------------------------------------- the SYNC skew between buses

def test_the_skew_widens_the_later_buses_windows_and_the_residual_alarm(cfg: Config) -> None:
    from bridge.windows import derive_windows

    win = derive_windows(cfg)
    v = np.full(16, 200.0)
    skewed = np.array([n > 8 for n in cfg.nodes])
    base = win.following_mm(v)
    wide = win.with_skew_mm(base, v, 100e-6, skewed)
    np.testing.assert_allclose(wide[~skewed], base[~skewed])
    np.testing.assert_allclose(wide[skewed], np.minimum(base[skewed] + 0.02, win.caps.following_mm))
    # ropes 5-8 on the later bus, both carriages each: per rope 2·(0.02 + 0.02) mm, over √8
    assert win.skew_residual_mm(v, 100e-6, skewed) == pytest.approx(np.linalg.norm([0.08] * 4) / np.sqrt(8))
    assert win.skew_residual_mm(v, 0.0, skewed) == 0.0


class _LateSync(ProxyBus):
    """A member bus that takes each SYNC `delay_s` of wall time late (a slow second adapter)."""

    def __init__(self, inner: can.BusABC, delay_s: float) -> None:
        super().__init__(inner)
        self.delay_s = delay_s

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == 0x080:
            time.sleep(self.delay_s)
        self.inner.send(msg, timeout)


@pytest.mark.parametrize("delay_ms, over", [(1.0, False), (6.0, True)])
def test_the_run_measures_the_skew_and_counts_one_above_half_a_period(cfg: Config, delay_ms: float,
                                                                      over: bool) -> None:
    """A second bus that takes every SYNC 1 ms (or 6 ms) after the first: the summary states the skew, and
    a skew above T/2 counts every cycle as missed. (Lockstep: the simulated drives see no skew.)"""
    two = split_over_buses(cfg, 2, f"skew{delay_ms:g}")

    def slow_second_bus(rig: SimRig, runner: object, k: int) -> None:
        if k == 0:
            group = rig.master_bus
            group.buses[1] = _LateSync(group.buses[1], delay_ms * 1e-3)

    result, _, lines = run_on_rig(two, demo_stride(cfg, 3.0, 0.01), mode="lockstep", rig_hooks=[slow_second_bus],
                                  handle_signals=False)
    assert result.exit_code == 0, lines
    st = result.stats
    assert st.buses == 2 and delay_ms * 1e-3 <= st.sync_skew_max_s < delay_ms * 1e-3 + 0.5, st.sync_skew_max_s
    assert (st.sync_skew_over > 0.9 * st.cycles) == over and (st.missed_cycles >= st.sync_skew_over)
    assert "SYNC skew between buses" in format_summary(result.summary, None)


# --------------------------------------------------------------------------- one bus of two lost

def test_bus_off_on_one_of_two_buses_silences_that_bus_and_quick_stops_the_other(cfg: Config) -> None:
    """Bus-off on bus 2 mid-stride: nothing more of the master's goes on bus 2, whose drives hold their last
    target and stop on their own watches; bus 1 still carries the master's quick stop (0x605A), each drive
    on the 0x6085 it had (none sent after: from targets that stand still it would be the slowest there is,
    and they would coast). The ropes, from the drives' own positions, stay within 3 mm of one pose."""
    from bridge.allocation import allocator_for
    from drivers.cia402 import State as S
    from kinematics.forward import forward_kinematics
    from tests.test_can_error_tiers import CAN_ERR_BUSOFF, err

    two = split_over_buses(cfg, 2, "off2")
    alloc = allocator_for(cfg)
    state: dict = {"k": None, "after": ([], []), "residual": []}

    def hook(rig: SimRig, runner: object, k: int) -> None:
        if "b" not in state:
            state["b"] = [can.Bus(interface="virtual", channel=c) for c in rig.channels]
        for i, b in enumerate(state["b"]):
            while (msg := b.recv(0.0)) is not None:
                if state["k"] is not None:
                    state["after"][i].append((msg.arbitration_id, bytes(msg.data)))
        if state["k"] is not None:   # the ropes as the drives hold them (the master reads bus 1 only)
            s = alloc.counts_to_mm(np.array([rig.net.drives[n].position_actual for n in cfg.nodes]))
            fk = forward_kinematics(runner.geom, alloc.lengths_from_carriages(s), state["q"])
            state["q"] = fk.pose
            state["residual"].append(fk.residual_mm)
        if state["k"] is None and k > 0 and runner.tau_s >= 1.3 + runner.null_offset_until_s:
            state["k"], state["q"] = k, runner._q_star
            state["b"][1].send(err(CAN_ERR_BUSOFF))

    try:
        result, rig, lines = run_on_rig(two, demo_stride(cfg, 3.0, 0.01), rig_hooks=[hook], handle_signals=False)
    finally:
        for b in state.get("b", []):
            b.shutdown()
    st = result.stats
    assert result.reason is not None and result.reason.cause == "bus_off", lines
    assert "off2-2" in str(result.reason) and st.quick_stop_fallback, result.reason
    master_ids = {0x000, 0x080, 0x77F, *range(0x201, 0x211), *range(0x301, 0x311), *range(0x601, 0x611)}
    on1, on2 = ({a for a, _ in x if a in master_ids} for x in state["after"])
    assert on2 == set(), sorted(on2)                              # bus 2: not one frame of the master's
    assert 0x080 in on1 and on1 & set(range(0x201, 0x209)), sorted(on1)   # bus 1: SYNC and its drives' RPDOs
    first = next(i for i, (a, d) in enumerate(state["after"][0]) if 0x201 <= a <= 0x208 and d[0] & 0x07 == 0x02)
    quick = {a - 0x200 for a, d in state["after"][0][first:] if 0x201 <= a <= 0x208 and d[0] & 0x07 == 0x02}
    assert quick == set(range(1, 9)), quick                       # the quick-stop command (controlword xxxx x01x)
    late = [a for a, _ in state["after"][0][first:] if 0x301 <= a <= 0x308]
    assert late == [], late                                       # and no 0x6085 (RPDO2) once stopping
    states = {n: d.state for n, d in rig.net.drives.items()}
    assert all(states[n] in (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED) for n in range(1, 9)), states
    assert all(states[n] in (S.QUICK_STOP_ACTIVE, S.FAULT, S.SWITCH_ON_DISABLED) for n in range(9, 17)), states
    worst, at_rest = max(state["residual"]), state["residual"][-1]
    print(f"test_buses: bus 2 lost mid-stride: ropes {worst:.3f} mm from one pose at worst, {at_rest:.3f} mm at rest")
    assert worst < 3.0 and at_rest < 1.5, (worst, at_rest)
    assert "off2-2: 1 error frame" in format_summary(result.summary, result.reason).replace("frames", "frame")
    assert "one bus lost" in format_summary(result.summary, result.reason)
    assert "bus lost                         off2-2: bus_off" in format_summary(result.summary, result.reason)
    # at the end the drives of bus 1 no longer watch the master's heartbeat; bus 2's, not reached, still do
    watch = {n: int(rig.net.drives[n].od.get((0x1016, 1), 0)) for n in cfg.nodes}
    assert all(watch[n] == 0 for n in range(1, 9)) and all(watch[n] != 0 for n in range(9, 17)), watch
    assert any("heartbeat watch left set on off2-2" in line for line in lines), lines


# --------------------------------------------------------------------------- drives lost on the second bus

def test_one_drive_lost_on_bus_2_stops_every_healthy_drive_on_the_synchronised_ramp(cfg: Config) -> None:
    """Node 12's heartbeat stops mid-stride (bus 2): the path ramps down on both buses, as on one bus."""
    from tests.test_faults_triggers import _check_consistent_stop, _check_stop, _run

    two = split_over_buses(cfg, 2, "hb2")
    result, rig, lines, k = _run(two, demo_stride(cfg, 3.0, 0.01), "node=12,kind=heartbeat_stop")
    rec, k_trip = _check_stop(result, k, 26, "heartbeat_lost", node=12)
    assert not result.stats.quick_stop_fallback          # one drive: the path's ramp, not the quick stop
    _check_consistent_stop(result, rec, k_trip, [j for j in range(16) if j not in (10, 11)], rig)


@pytest.mark.parametrize("kind, at_rest_mm", [("silence", 1.5), ("power_off", 6.0)])
def test_every_drive_of_bus_2_gone_quick_stops_the_others(cfg: Config, kind: str, at_rest_mm: float) -> None:
    """All 8 drives of bus 2 gone at once (their TPDOs stop: a link down, or their power off): that bus is
    lost, nothing more goes on it, and the drives on bus 1 quick stop (not the path's slower ramp, which
    left the ropes 4.1 mm (silent) and 6.1 mm (power off) from one pose at rest). The FK residual of the
    drives' own positions at rest: 0.86 mm and 4.8 mm measured."""
    from bridge.allocation import allocator_for
    from drivers.sim import FaultSpec
    from kinematics.forward import forward_kinematics
    from tests.test_faults_triggers import _at

    two = split_over_buses(cfg, 2, f"gone-{kind}")
    hook = _at(lambda rig: [rig.net.inject(FaultSpec.parse(f"node={n},kind={kind}")) for n in range(9, 17)])
    result, rig, lines = run_on_rig(two, demo_stride(cfg, 3.0, 0.01), rig_hooks=[hook], handle_signals=False)
    assert result.reason is not None and result.reason.cause == "tpdo_missing", lines
    assert result.stats.quick_stop_fallback, lines
    assert rig.master_bus.silenced == {1}                 # bus 2: nothing more sent there
    assert f"bus lost                         gone-{kind}-2: every drive's TPDO1 gone" in format_summary(
        result.summary, result.reason)
    alloc = allocator_for(cfg)
    s = np.array([rig.net.drives[n].position_actual / c.counts_per_mm for n, c in zip(cfg.nodes, cfg.carriage_list)])
    fk = forward_kinematics(rig_geometry(cfg), alloc.lengths_from_carriages(s),
                            result.stats.record.arrays()["pose_target"][-1])
    print(f"test_buses: bus 2 gone ({kind}): ropes {fk.residual_mm:.3f} mm from one pose at rest")
    assert fk.residual_mm < at_rest_mm, fk.residual_mm


def rig_geometry(cfg: Config):
    from kinematics.geometry import Geometry

    return Geometry.from_dict(cfg.geometry)


# --------------------------------------------------------------------------- which links a command opens

def test_the_links_come_from_buses_and_the_flags_override_them_in_order() -> None:
    from bridge.canbus import choose_bus

    cfg = _parse(TWO)
    env = {"CAN_INTERFACE": "pcan", "CAN_CHANNEL": "PCAN_USBBUS1"}   # one bus's variables: not for two
    c = choose_bus(cfg, environ=env)
    assert [(x.name, x.bitrate, x.nodes) for x in c.links] == [
        ("socketcan:can0", 1_000_000, tuple(range(1, 9))), ("socketcan:can1", 500_000, tuple(range(9, 17)))]
    assert not c.virtual and c.name == "socketcan:can0+socketcan:can1" and "nodes 9-16" in c.describe()
    c = choose_bus(cfg, "virtual", ["a", "b"], 250_000, environ=env)
    assert [(x.name, x.bitrate) for x in c.links] == [("virtual:a", 250_000), ("virtual:b", 250_000)] and c.virtual
    assert "channel from --channel" in c.links[1].describe()
    with pytest.raises(UserError, match="--channel given 1 time for the 2 buses in robot.yaml: give one per bus"):
        choose_bus(cfg, channel=["a"], environ=env)
    with pytest.raises(UserError, match="--channel given 2 times, and .* has one bus"):
        choose_bus(load_config(None), "virtual", ["a", "b"], environ={})


def test_cdpr_sim_serves_one_link_of_buses(tmp_path: Path) -> None:
    robot = tmp_path / "two.yaml"
    robot.write_text(SHIPPED.read_text() + TWO.replace("socketcan", "virtual"))
    p = subprocess.run([sys.executable, "-m", "tools.cli", "sim", "--config", str(robot), "--bus", "2",
                        "--duration", "0.2", "--rt-priority", "0"], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    says = "8 drives (nodes 9-16) on virtual:can1 at 500000 bit/s (all from buses[1]"
    assert p.returncode == 0 and says in p.stderr, p.stderr
    for args, says in ((["--bus", "3"], "--bus 3: "), (["--bus", "1", "--nodes", "12"], "--nodes: [12] not on bus 1")):
        q = subprocess.run([sys.executable, "-m", "tools.cli", "sim", "--config", str(robot), *args], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
        assert q.returncode == 2 and says in q.stderr and "Traceback" not in q.stderr, q.stderr
