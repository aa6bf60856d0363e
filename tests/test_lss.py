"""LSS (CiA 305): the frame codecs, the simulated drive's LSS slave, Fastscan of 16 drives at one node id,
and `cdpr commission lss scan|assign` end to end on 16 factory-fresh simulated drives (unconfigured, node
id 0xFF) on python-can `virtual`: each drive gets the node id its serial number has in drives.nodes,
refusals come before any write, `commission scan --write-config` captures the serials afterwards."""
from __future__ import annotations

import random
import re
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest
import yaml
from test_commission import CFG, ROOT, run

from bridge.config import load_config
from bridge.homing import home_positions_mm
from drivers import lss
from drivers.lss import LssAddress, LssMaster
from drivers.protocol import LSS_MASTER_COB_ID, LSS_SLAVE_COB_ID, NmtCommand
from drivers.sim import SimNetwork, at_one_node_id, drive_params_from_mm
from drivers.sim.testing import Rig, default_params
from tools.cli import main
from tools.cli_sim import factory_fleet

#: carriage node → the serial number of the drive that belongs there: not in node order, so that an
#: assignment in address (serial) order cannot pass by accident
SERIALS = dict(zip(range(1, 17), random.Random(305).sample(range(24_010_000, 24_020_000), 16)))
REVISION = 0x00010000


def table_config(tmp_path: Path, serials: dict[int, int] | None = None, name: str = "robot.yaml") -> str:
    """skatebot.yaml with drives.nodes: {N: {serial_number, revision_number}} (no table: `serials` {})."""
    doc = yaml.safe_load((ROOT / "config" / "skatebot.yaml").read_text())
    table = SERIALS if serials is None else serials
    if table:
        doc["drives"]["nodes"] = {n: {"serial_number": s, "revision_number": REVISION} for n, s in table.items()}
    doc["drives"]["timeouts_ms"]["boot"] = 500
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(p)


class FactoryBus:
    """16 simulated drives at one node id (0xFF: unconfigured) with the SERIALS, parked at the home pose,
    served by their own thread on a fresh virtual channel; `listener` records every frame sent."""

    def __init__(self, node_id: int = lss.NODE_ID_UNCONFIGURED, elsewhere: int | None = None) -> None:
        self.channel = f"lss-{uuid.uuid4().hex[:10]}"
        park = home_positions_mm(CFG)
        d = CFG.carriage_list[0]
        ov = {n: {"initial_mm": float(park[n - 1])} for n in CFG.nodes}
        params = drive_params_from_mm(CFG.nodes, counts_per_mm=d.counts_per_mm, max_speed_mm_s=d.max_speed_mm_s,
                                      max_accel_mm_s2=d.max_accel_mm_s2, lag_s=d.lag_s, overrides=ov)
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.listener = can.Bus(interface="virtual", channel=self.channel)
        fleet = at_one_node_id(params, node_id, SERIALS)
        if elsewhere is not None:                   # the first drive at another node id
            fleet[0] = (elsewhere, fleet[0][1])
        self.net = SimNetwork(self.bus, fleet)
        self.net.start()

    def args(self, *extra: str) -> list[str]:
        return [*extra, "--interface", "virtual", "--channel", self.channel]

    def lss_requests(self) -> list[int]:
        """Command specifiers of the LSS requests sent since the last call."""
        out = []
        while (m := self.listener.recv(0.0)) is not None:
            if m.arbitration_id == LSS_MASTER_COB_ID:
                out.append(m.data[0])
        return out

    def close(self) -> None:
        self.net.stop()
        self.listener.shutdown()
        self.bus.shutdown()


@pytest.fixture()
def factory() -> Iterator[FactoryBus]:
    f = FactoryBus()
    yield f
    f.close()


class LssRig:
    """An LssMaster on the stepped Rig (no threads): every request is answered before `wait` looks."""

    def __init__(self, node_id: int = lss.NODE_ID_UNCONFIGURED) -> None:
        self.rig = Rig(at_one_node_id(default_params(), node_id, SERIALS))
        self.master = LssMaster(self.rig.send, self._wait)
        self.other: list[tuple[int, bytes]] = []     # every non-LSS frame the drives sent

    def _wait(self, done: Callable[[], bool], timeout_s: float) -> bool:
        for cob_id, data in self.rig.frames():
            if cob_id == LSS_SLAVE_COB_ID:
                self.master.on_frame(data)
            else:
                self.other.append((cob_id, data))
        return done()

    def addresses(self) -> list[LssAddress]:
        return sorted(d.lss.address for d in self.rig.net.fleet)


@pytest.fixture()
def lss_rig() -> Iterator[LssRig]:
    r = LssRig()
    yield r
    r.rig.close()


# ------------------------------------------------------------------------------------------- codecs

def test_frame_codecs_round_trip_and_refuse_what_does_not_fit() -> None:
    a = LssAddress(0x00000CDA, 0x00402016, 0x00010000, 0xFFFFFFFF)
    frames = lss.encode_switch_state_selective(a)
    assert [f[0] for f in frames] == [0x40, 0x41, 0x42, 0x43] and all(len(f) == 8 for f in frames)
    assert tuple(lss.decode_u32(f)[1] for f in frames) == tuple(a)
    for args in [(0, 0x80, 0, 0), (0xDEADBEEF, 31, 3, 0), (1, 0, 2, 3)]:
        frame = lss.encode_fast_scan(*args)
        assert len(frame) == 8 and frame[0] == lss.CS_FAST_SCAN and lss.decode_fast_scan(frame) == args
    assert lss.decode_bytes(lss.encode_configure_node_id(127)) == (0x11, 127, 0)
    assert lss.decode_bytes(lss.encode_configure_node_id(0xFF))[1] == 0xFF
    assert lss.encode_switch_state_global(lss.CONFIGURATION_STATE) == bytes([0x04, 1, 0, 0, 0, 0, 0, 0])
    assert lss.decode_u32(lss.encode_u32(lss.CS_INQUIRE_SERIAL_NUMBER, 24_010_007)) == (0x5D, 24_010_007)
    assert lss.decode_bytes(b"\x5e\x07") == (0x5E, 7, 0)           # a short answer reads as zero-padded
    assert lss.fast_scan_matches(a, 0x00400000, 22, 1) and not lss.fast_scan_matches(a, 0x00400000, 4, 1)
    for bad in (lambda: lss.encode_configure_node_id(0), lambda: lss.encode_configure_node_id(128),
                lambda: lss.encode_fast_scan(0, 32, 0, 0), lambda: lss.encode_fast_scan(0, 0, 4, 0),
                lambda: lss.encode_fast_scan(1 << 32, 0, 0, 0), lambda: lss.encode_switch_state_global(2),
                lambda: lss.decode_fast_scan(b"\x51\x00")):
        with pytest.raises(ValueError):
            bad()


# ------------------------------------------------------------------------------ the slave and Fastscan

def test_fast_scan_finds_16_drives_at_one_id_in_address_order(lss_rig: LssRig) -> None:
    m = lss_rig.master
    want = lss_rig.addresses()
    assert [a.serial_number for a in want] == sorted(SERIALS.values())
    found = m.fast_scan_all()                       # bit by bit, every part
    assert found == want
    assert all(d.lss.state == lss.CONFIGURATION_STATE for d in lss_rig.rig.net.fleet)   # each one left selected
    m.switch_state_global(lss.WAITING_STATE)
    sent = m.frames_sent
    assert m.fast_scan_all((0x00000CDA, 0x00402016, None, None)) == want     # the YAML's identity tried first
    assert m.frames_sent - sent < (sent - 1) / 2
    m.switch_state_global(lss.WAITING_STATE)
    assert m.fast_scan_all((0x12345678, None, None, None)) == want           # a wrong guess: scanned after all
    m.switch_state_global(lss.WAITING_STATE)
    # nothing changed: all still unconfigured, silent but for LSS
    assert all(d.node == 0xFF and d.lss.pending_node_id == 0xFF for d in lss_rig.rig.net.fleet)
    assert lss_rig.other == [] and lss_rig.rig.net.drives == {}


def test_selected_drive_answers_inquiries_and_starts_at_its_new_id(lss_rig: LssRig) -> None:
    m = lss_rig.master
    a = lss_rig.addresses()[5]
    assert m.switch_state_selective(a)
    assert not m.switch_state_selective(a._replace(serial_number=a.serial_number + 1))   # nobody has it
    assert m.inquire_address() == a and m.inquire_node_id() == 0xFF
    with pytest.raises(lss.LssError, match="out of range"):
        m._configure(lss.encode_bytes(lss.CS_CONFIGURE_NODE_ID, 0), "configure node id 0")
    m.configure_node_id(9)
    assert lss_rig.other == []                      # the pending id waits for the switch back to waiting
    m.switch_state_global(lss.WAITING_STATE)
    lss_rig._wait(lambda: True, 0.0)
    assert lss_rig.other == [(0x709, b"\x00")]      # boot-up at 9
    assert lss_rig.rig.net.drives[9].params.serial == a.serial_number
    with pytest.raises(lss.LssError, match="no answer"):
        m.inquire_node_id()                         # nobody in configuration state


def test_store_keeps_the_node_id_across_a_reset(lss_rig: LssRig) -> None:
    m, rig = lss_rig.master, lss_rig.rig
    stored, volatile = lss_rig.addresses()[:2]
    for a, node, store in ((stored, 3, True), (volatile, 4, False)):
        assert m.switch_state_selective(a)
        m.configure_node_id(node)
        if store:
            m.store_configuration()
        m.switch_state_global(lss.WAITING_STATE)
    assert sorted(rig.net.drives) == [3, 4]
    rig.nmt(NmtCommand.RESET_COMMUNICATION)         # reset communication keeps both (the pending ids)
    assert sorted(rig.net.drives) == [3, 4]
    rig.nmt(NmtCommand.RESET_NODE)                  # reset node loads the stored id: 4 was not stored
    assert sorted(rig.net.drives) == [3]
    by_serial = {d.params.serial: d for d in rig.net.fleet}
    assert by_serial[stored.serial_number].node == 3 and by_serial[volatile.serial_number].node == 0xFF
    by_serial[stored.serial_number].boot()          # power cycle
    assert rig.net.drives[3] is by_serial[stored.serial_number]


def test_drives_sharing_a_valid_id_all_answer_there_and_not_to_fast_scan() -> None:
    r = LssRig(node_id=1)
    try:
        assert [c for c, _ in r.rig.frames()] == [0x701] * 16       # power-up: 16 boot-ups at node 1
        r.rig.nmt(NmtCommand.RESET_COMMUNICATION)
        assert [c for c, _ in r.rig.frames()] == [0x701] * 16       # and after a reset communication
        assert r.master.fast_scan_all() == []       # configured drives: Fastscan is for unconfigured ones
    finally:
        r.rig.close()


# ------------------------------------------------------------------------------------- the commands

def test_lss_scan_lists_every_drive_with_its_node_id(factory: FactoryBus, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    cfg = table_config(tmp_path, {n: s for n, s in SERIALS.items() if n != 7})
    code, out, err = run(capsys, *factory.args("lss", "scan", "--config", cfg, "--timeout-ms", "10"))
    assert code == 1, err
    rows = [ln.split() for ln in out.splitlines() if re.match(r"^0x00000CDA\s", ln)]
    assert [int(r[3]) for r in rows] == sorted(SERIALS.values())
    owner = {s: n for n, s in SERIALS.items()}
    for r in rows:
        if owner[int(r[3])] == 7:
            assert "not in the table" in " ".join(r) and "is not in drives.nodes" in " ".join(r)
        else:
            assert int(r[4]) == owner[int(r[3])] and r[-1] == "ok"
    assert "16 unconfigured drive(s)" in out and "1 not assignable" in out
    assert all(d.node == 0xFF for d in factory.net.fleet)


def test_assign_gives_each_drive_its_id_then_scan_finds_all_16(factory: FactoryBus, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    cfg = table_config(tmp_path)
    code, out, err = run(capsys, *factory.args("lss", "assign", "--config", cfg))
    assert code == 0, out + err
    assert "16 of 16 drive(s) answer at the node id" in out
    assert {d.node: d.params.serial for d in factory.net.fleet} == SERIALS
    assert all(d.lss.stored_node_id == d.node for d in factory.net.fleet)
    # the ids right, `commission scan` finds every drive where the table puts it
    code, out, _ = run(capsys, *factory.args("scan", "--config", cfg))
    assert code == 0 and "16 of 16 expected drives ok" in out
    rows = {int(ln.split()[0]): ln.split() for ln in out.splitlines() if re.match(r"^\d+\s+yes\s", ln)}
    assert {n: int(r[5]) for n, r in rows.items()} == SERIALS
    # and captures them into a copy of a config that has no table yet
    bare = table_config(tmp_path, {}, "bare.yaml")
    dst = tmp_path / "captured.yaml"
    code, out, _ = run(capsys, *factory.args("scan", "--config", bare, "--write-config", str(dst)))
    assert code == 0 and f"wrote {dst}" in out
    got = load_config(dst).drives["nodes"]
    assert {n: e["serial_number"] for n, e in got.items()} == SERIALS
    assert {e["revision_number"] for e in got.values()} == {REVISION}
    assert not Path(str(dst) + ".part").exists() and "nodes" not in yaml.safe_load(Path(bare).read_text())["drives"]


def test_assign_refuses_a_serial_not_in_the_table_before_any_write(factory: FactoryBus, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    missing = SERIALS[11]
    cfg = table_config(tmp_path, {n: s for n, s in SERIALS.items() if n != 11})
    code, out, err = run(capsys, *factory.args("lss", "assign", "--config", cfg, "--timeout-ms", "10"))
    assert code == 2 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "refused before any write" in lines[0]
    assert f"serial {missing} is not in drives.nodes of robot.yaml" in lines[0] and factory.channel in lines[0]
    sent = factory.lss_requests()
    assert lss.CS_FAST_SCAN in sent
    assert lss.CS_CONFIGURE_NODE_ID not in sent and lss.CS_STORE_CONFIGURATION not in sent
    assert all(d.node == d.lss.pending_node_id == d.lss.stored_node_id == 0xFF for d in factory.net.fleet)


def test_drives_sharing_node_id_1_are_unconfigured_then_assigned(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    f = FactoryBus(node_id=1)
    try:
        cfg = table_config(tmp_path)
        argv = ("lss", "unconfigure", "--node", "1", "--config", cfg, "--timeout-ms", "10")
        code, out, err = run(capsys, *f.args(*argv))
        assert code == 0, err
        assert "16 drive(s) that were at node id 1 are unconfigured now" in out
        assert all(d.node == 0xFF and d.lss.stored_node_id == 1 for d in f.net.fleet)   # volatile
        code, out, err = run(capsys, *f.args("lss", "assign", "--config", cfg, "--timeout-ms", "10"))
        assert code == 0, out + err
        assert {d.node: d.params.serial for d in f.net.fleet} == SERIALS
    finally:
        f.close()


def test_unconfigure_refuses_when_another_node_id_is_on_the_bus(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    f = FactoryBus(node_id=1, elsewhere=20)
    try:
        code, _, err = run(capsys, *f.args("lss", "unconfigure", "--node", "1", "--config", table_config(tmp_path)))
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and "node(s) 20 booted too" in lines[0]
        assert f.lss_requests() == []
        assert all(d.lss.pending_node_id == d.node != 0xFF for d in f.net.fleet)
    finally:
        f.close()


def test_bad_tables_and_arguments_are_one_line_before_any_frame(factory: FactoryBus, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    twice = table_config(tmp_path, {**SERIALS, 5: SERIALS[4]})
    cases = [(("lss", "assign", "--config", twice), "drives.nodes.4 and drives.nodes.5"),
             (("lss", "assign", "--config", table_config(tmp_path, {}, "bare.yaml")), "gives no serial_number"),
             (("lss", "scan", "--timeout-ms", "0"), "--timeout-ms 0"),
             (("lss", "unconfigure", "--node", "0"), "--node 0"),
             (("scan", "--config", twice, "--write-config", twice), "is the input config")]
    for argv, text in cases:
        code, _, err = run(capsys, *factory.args(*argv))
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and text in lines[0], err
    assert factory.lss_requests() == []
    assert yaml.safe_load(Path(twice).read_text())["drives"]["nodes"][5]["serial_number"] == SERIALS[4]


def test_cdpr_sim_factory_fleet_takes_the_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = load_config(table_config(tmp_path))
    fleet = factory_fleet(cfg, default_params(), 255)
    assert [node for node, _ in fleet] == [255] * 16
    assert {n: prm.serial for n, (_, prm) in zip(range(1, 17), fleet)} == SERIALS
    code = main(["sim", "--factory-node-id", "128", "--interface", "virtual", "--channel", "unused", "--duration", "0"])
    err = capsys.readouterr().err
    assert code == 2 and "--factory-node-id 128: must be 1..127, or 255" in err


# -- bit timing ---------------------------------------------------------------------------------------
def test_bit_timing_codecs() -> None:
    assert lss.encode_configure_bit_timing(500_000) == bytes([0x13, 0, 2, 0, 0, 0, 0, 0])
    assert lss.decode_configure_bit_timing(lss.encode_configure_bit_timing(125_000)) == 125_000
    assert lss.decode_configure_bit_timing(bytes([0x13, 1, 2])) is None          # another table
    assert lss.encode_activate_bit_timing(100) == bytes([0x15, 100, 0, 0, 0, 0, 0, 0])
    assert lss.decode_activate_bit_timing(lss.encode_activate_bit_timing(1000)) == 1000
    with pytest.raises(ValueError, match="not in the CiA 305 table"):
        lss.encode_configure_bit_timing(400_000)
    with pytest.raises(ValueError, match="switch delay 0 ms"):
        lss.encode_activate_bit_timing(0)


def _bitrates(sim: object) -> dict[int, tuple[int, int, int]]:
    """node → (active, pending, stored) bit timing of each simulated drive."""
    return {n: (d.lss.bitrate, d.lss.pending_bitrate, d.lss.stored_bitrate)
            for n, d in sim.net.drives.items()}


def test_lss_bitrate_changes_every_drive_together_and_stores_it(capsys: pytest.CaptureFixture[str]) -> None:
    from test_commission import SimBus

    sim = SimBus()
    listener = can.Bus(interface="virtual", channel=sim.channel)
    try:
        code, out, err = run(capsys, *sim.args("lss", "bitrate", "--to", "500000", "--delay-ms", "20"))
        assert code == 0, err
        assert "16 drive(s) at node(s) 1-16 and the link run at 500000 bit/s, stored in each drive" in out
        assert "a virtual bus has no bitrate to set" in out and "set bus.bitrate: 500000 in skatebot.yaml" in out
        assert set(_bitrates(sim).values()) == {(500_000, 500_000, 500_000)}
        frames = []          # the master's: LSS requests, NMT, SYNC, its heartbeat, SDO requests, RPDOs
        while (m := listener.recv(0.0)) is not None:
            cob = m.arbitration_id
            rpdo = cob & 0x7F and (cob >> 7) in (4, 6, 8, 10)      # 0x2xx … 0x5xx of a node
            if cob in (LSS_MASTER_COB_ID, 0x000, 0x080, 0x77F) or 0x600 < cob < 0x680 or rpdo:
                frames.append(m)
        act = next(i for i, m in enumerate(frames) if m.arbitration_id == LSS_MASTER_COB_ID
                   and m.data[0] == lss.CS_ACTIVATE_BIT_TIMING)
        after = frames[act + 1]     # the master silent through both delays: its next frame is the release
        assert after.arbitration_id == LSS_MASTER_COB_ID and bytes(after.data[:2]) == b"\x04\x00"
        assert after.timestamp - frames[act].timestamp >= 2 * 0.020
        # no heartbeat of the master since the drives' watch of it was cleared
        assert not [m for m in frames[act:] if m.arbitration_id == 0x700 + 127]
    finally:
        listener.shutdown()
        sim.close()


def test_lss_bitrate_one_drive_refuses_nothing_changes(capsys: pytest.CaptureFixture[str]) -> None:
    """Node 9 does not support 250 kbit/s: it refuses configure bit timing, the drives that had taken it
    get 1 Mbit/s pending again, nothing is activated or stored; exit 1 naming the node."""
    from test_commission import SimBus

    sim = SimBus()
    try:
        sim.net.drives[9].lss.bitrates = (1_000_000, 500_000)
        code, out, err = run(capsys, *sim.args("lss", "bitrate", "--to", "250000", "--delay-ms", "20"))
        assert code == 1
        assert "node 9: LSS configure bit timing 250000 bit/s: refused by the slave with error 1 (bit timing not " \
               "supported); nothing changed (the 8 drive(s) that had taken it have 1000000 bit/s pending again)" in err
        assert set(_bitrates(sim).values()) == {(1_000_000, 1_000_000, 1_000_000)}
    finally:
        sim.close()


def test_lss_bitrate_arguments_are_checked_before_the_bus_opens(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(capsys, "lss", "bitrate", "--to", "400000", "--interface", "virtual", "--channel", "x")
    assert code == 2 and "--to 400000: not a bitrate of the CiA 305 table" in err
    code, _, err = run(capsys, "lss", "bitrate", "--to", "500000", "--delay-ms", "0", "--interface", "virtual",
                       "--channel", "x")
    assert code == 2 and "--delay-ms 0: expected 1 to 10000 ms" in err


def test_lss_bitrate_a_drive_lost_at_the_new_rate_brings_all_back(capsys: pytest.CaptureFixture[str]) -> None:
    """Node 5 takes the bit timing but is not heard after the switch (here: it goes silent, as a drive
    whose transceiver cannot run the new rate would): all the others and the link go back to 1 Mbit/s,
    nothing is stored, exit 1 naming node 5 at both rates."""
    from test_commission import SimBus

    sim = SimBus()
    try:
        d5 = sim.net.drives[5]
        answer = d5.lss.on_request

        def lost_after_switch(data: bytes) -> bytes | None:
            out = answer(data)
            if data and data[0] == lss.CS_ACTIVATE_BIT_TIMING:
                d5.powered = False
            return out
        d5.lss.on_request = lost_after_switch
        code, out, err = run(capsys, *sim.args("lss", "bitrate", "--to", "500000", "--delay-ms", "20"))
        assert code == 1
        assert "node(s) 5 did not answer at 500000 bit/s; all switched back to 1000000 bit/s" in err
        assert "node(s) 5 silent at 1000000 too; nothing stored" in err
        rates = _bitrates(sim)
        assert all(rates[n] == (1_000_000, 1_000_000, 1_000_000) for n in rates if n != 5), rates
        assert rates[5][2] == 1_000_000                    # not stored on the lost one either
    finally:
        sim.close()


def test_lss_bitrate_a_drive_that_cannot_store_brings_all_back_and_restores(
        capsys: pytest.CaptureFixture[str]) -> None:
    """Node 12 refuses to store (error 2, storage media): every drive and the link go back to 1 Mbit/s,
    and the drives that had stored 500 kbit/s store 1 Mbit/s again: after a power cycle all agree."""
    from test_commission import SimBus

    sim = SimBus()
    try:
        d12 = sim.net.drives[12]
        answer = d12.lss.on_request

        def no_storage(data: bytes) -> bytes | None:
            if data and data[0] == lss.CS_STORE_CONFIGURATION and d12.lss.state == lss.CONFIGURATION_STATE:
                return lss.encode_bytes(lss.CS_STORE_CONFIGURATION, 2)
            return answer(data)
        d12.lss.on_request = no_storage
        code, out, err = run(capsys, *sim.args("lss", "bitrate", "--to", "500000", "--delay-ms", "20"))
        assert code == 1
        assert "node 12: LSS store configuration: refused by the slave with error 2 (storage media access error)" in err
        assert "all switched back to 1000000 bit/s, and 1000000 stored again in the 11 drive(s) that had stored " \
               "500000" in err
        assert set(_bitrates(sim).values()) == {(1_000_000, 1_000_000, 1_000_000)}
    finally:
        sim.close()
