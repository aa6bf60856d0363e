"""A vendor's EDS and PDO maps: `drives.eds` / `drives.nodes.N.eds` in the YAML, loaded with canopen's
parser; everything `configure` and `cdpr commission check/write` would write or map is checked
against it before any SDO write (missing object, wrong type or access, not mappable, maps without the
cycle's objects: refused with node and object named); drives with fixed maps (read-only in the EDS,
or the remap aborted) run on their own maps, read back; `write --dcf-out` writes a DCF per node."""
from __future__ import annotations

import importlib.util
import re
import struct
from pathlib import Path

import can
import canopen
import numpy as np
import pytest
import yaml
from other_vendor import EDS as OTHER_EDS, VendorSim, other_vendor_config

from bridge.assembly import master_settings
from bridge.canlog import CanRecord
from bridge.config import ConfigError, load_config
from bridge.demo import SimRig
from bridge.replay import LogReplayer
from drivers import od as odlib, sdo_codec as sc
from drivers.errors import EdsError
from drivers.events import EventKind
from drivers.master import Master
from drivers.pdo import default_layout, layout_from_maps
from drivers.sim.objects import OTHER
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_EDS = ROOT / "drivers" / "eds" / "cdpr_drive.eds"
CFG = load_config(None)


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """`cdpr commission ARGV` in-process: (exit code, stdout, stderr)."""
    code = main(["commission", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def edited_eds(src: Path, dest: Path, edit: dict[str, dict[str, str] | None]) -> Path:
    """A copy of an EDS with sections changed: {section: {key: value}} sets keys, {section: None} drops
    the section (and its sub-sections)."""
    out, section = [], ""
    for line in src.read_text().splitlines():
        if line.startswith("["):
            section = line.strip("[]")
        drop = any(section == s or section.startswith(f"{s}sub") for s, v in edit.items() if v is None)
        if drop:
            continue
        k = line.split("=", 1)[0]
        if edit.get(section) and k in edit[section]:
            line = f"{k}={edit[section][k]}"
        out.append(line)
    dest.write_text("\n".join(out) + "\n")
    return dest


def config_with(tmp_path: Path, base: Path | None = None, **drives: object) -> Path:
    """A copy of skatebot.yaml (or `base`) in tmp_path with `drives` keys added."""
    data = yaml.safe_load((base or ROOT / "config" / "skatebot.yaml").read_text())
    data["drives"].update(drives)
    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.fixture()
def sim():
    s = VendorSim(CFG, "cdpr")
    yield s
    s.close()


# ------------------------------------------------------------------------------------ the EDS files

def test_other_vendor_eds_is_the_generated_one() -> None:
    spec = importlib.util.spec_from_file_location("make_other_vendor_eds", ROOT / "tests" / "data" /
                                                  "make_other_vendor_eds.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert OTHER_EDS.read_text() == gen.text(), "run: .venv/bin/python tests/data/make_other_vendor_eds.py"


def test_other_vendor_eds_in_canopen_fixed_maps_and_identity() -> None:
    od = canopen.import_od(str(OTHER_EDS), 5)
    assert od.device_information.vendor_number == OTHER.vendor_id and od[0x1018][1].default == OTHER.vendor_id
    assert od[0x1A00][0].access_type == "ro" and od[0x1800][1].default == 0x185
    eds = odlib.load_od(OTHER_EDS)
    assert eds.maps_fixed and not odlib.load_od(None).maps_fixed
    assert eds.default_maps()[(False, 1)] == ((0x6064, 0, 32), (0x6041, 0, 16))
    assert eds.default_maps()[(True, 1)] == ((0x607A, 0, 32), (0x6040, 0, 16))
    assert eds.name(0x6041) == "Status word" and eds.identity == (OTHER.vendor_id, OTHER.product_code)


def test_standard_types_agree_with_the_default_eds() -> None:
    """The fallback types (CiA 301/402) are the shipped EDS's, so the default plan is unchanged by it."""
    eds = odlib.load_od(None)
    for (index, sub), (dtype, _) in odlib.STANDARD.items():
        if eds.var(index, sub) is not None:
            assert eds.data_type(index, sub) == dtype, f"0x{index:04X}:{sub}"
    s = master_settings(CFG, 0.01)
    plan, problems = odlib.plan_node(s, 3, eds)
    assert not problems and plan is not None and not plan.fixed and plan.layout.decel is not None
    from drivers.pdo import config_plan
    assert [(w.index, w.sub, w.fmt, w.value) for w in plan.writes] == \
           [(w.index, w.sub, w.fmt, w.value) for w in config_plan(s, 3, default_layout(3, decel=True))]


def test_types_come_from_the_eds(tmp_path: Path) -> None:
    """A vendor typing 0x1017 UNSIGNED32 gets 4 bytes; its values still fit."""
    eds = odlib.load_od(edited_eds(DEFAULT_EDS, tmp_path / "wide.eds", {"1017": {"DataType": "0x0007"}}))
    plan, problems = odlib.plan_node(master_settings(CFG, 0.01), 1, eds)
    assert not problems and plan is not None
    w = next(w for w in plan.writes if w.index == 0x1017)
    assert w.fmt == "I" and len(w.data()) == 4


# ------------------------------------------------------------------------------------ the YAML keys

def test_yaml_eds_keys_relative_to_the_yaml_and_per_node(tmp_path: Path) -> None:
    (tmp_path / "eds").mkdir()
    (tmp_path / "eds" / "a.eds").write_text(DEFAULT_EDS.read_text())
    (tmp_path / "eds" / "b.eds").write_text(OTHER_EDS.read_text())
    cfg = load_config(config_with(tmp_path, eds="eds/a.eds", nodes={3: {"eds": "eds/b.eds"}}))
    s = master_settings(cfg, 0.01)
    assert s.eds_file(3) == str((tmp_path / "eds" / "b.eds").resolve())
    assert s.eds_file(4) == s.eds_file(16) == str((tmp_path / "eds" / "a.eds").resolve())
    assert master_settings(CFG, 0.01).eds_file(4) == ""   # no drives.eds: the simulated drive's


@pytest.mark.parametrize("drives, needle", [
    ({"eds": "missing.eds"}, r"drives\.eds: EDS file not found: \S*missing\.eds"),
    ({"nodes": {4: {"eds": "nope.dcf"}}}, r"drives\.nodes\.4\.eds: EDS file not found: \S*nope\.dcf"),
    ({"nodes": {40: {"eds": "x.eds"}}}, r"drives\.nodes\.40: not a drive node"),
    ({"nodes": {4: {"edss": "x.eds"}}}, r"drives\.nodes\.4\.edss: unknown key 'edss'; did you mean 'eds'"),
])
def test_yaml_eds_key_errors_are_one_line(tmp_path: Path, drives: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as exc:
        load_config(config_with(tmp_path, **drives))
    msg = str(exc.value)
    assert "\n" not in msg and re.search(needle, msg), msg
    assert str(tmp_path) in msg


# ------------------------------------------------------------------------------------ refused before any write

@pytest.mark.parametrize("edit, needle", [
    ({"6065": None},
     r"nodes 1-16: 0x6065:0 Following error window: not in the EDS vendor\.eds; the YAML "
     r"\(drives\.following_error_window_counts\) needs \d+ as UNSIGNED32"),
    ({"6065": {"DataType": "0x0005"}},
     r"nodes 1-16: 0x6065:0 Following error window: the EDS vendor\.eds types it UNSIGNED8 \(0\.\.255\); "
     r"the YAML \(drives\.following_error_window_counts\) needs \d+ as UNSIGNED32"),
    ({"6064": {"DataType": "0x0003"}},
     r"nodes 1-16: TPDO1 \(0x1A00\) maps 0x6064:0 Position actual value with 32 bits: the EDS vendor\.eds "
     r"types it INTEGER16 \(16 bits\)"),
    ({"6098": {"AccessType": "ro"}},
     r"nodes 1-16: 0x6098:0 Homing method: the EDS vendor\.eds gives access ro; the YAML \(drives\.homing\.method\) "
     r"writes it"),
    ({"6041": {"PDOMapping": "0"}},
     r"nodes 1-16: TPDO1 \(0x1A00\) maps 0x6041:0 Statusword: the EDS vendor\.eds says it is not PDO-mappable"),
])
def test_eds_refuses_before_any_write(sim: VendorSim, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                      edit: dict, needle: str) -> None:
    edited_eds(DEFAULT_EDS, tmp_path / "vendor.eds", edit)
    cfg = str(config_with(tmp_path, eds="vendor.eds"))
    before = int(sim.net.drives[1].read_value((0x1017, 0)))
    sim.frames()
    for sub in ("check", "write"):
        code, out, err = run(capsys, *sim.args(sub, "--config", cfg))
        assert code == 1, out
        line = err.strip()
        assert "\n" not in line and "EDS check refused before any write" in line and re.search(needle, line), line
        assert sim.sdo_downloads() == [], f"{sub}: an SDO write reached the bus"
    assert int(sim.net.drives[1].read_value((0x1017, 0))) == before


def test_one_node_with_a_bad_eds_refuses_all_before_any_write(sim: VendorSim, tmp_path: Path) -> None:
    bad = edited_eds(DEFAULT_EDS, tmp_path / "bad.eds", {"60C2": None})
    cfg = load_config(config_with(tmp_path, nodes={7: {"eds": bad.name}}))
    bus = can.Bus(interface="virtual", channel=sim.channel)
    m = Master(bus, master_settings(cfg, 0.01))
    try:
        m.reset_communication()
        sim.frames()
        with pytest.raises(EdsError, match=r"^EDS check refused before any write: node 7: 0x60C2:1 "
                                           r"Interpolation time period value: not in the EDS bad\.eds"):
            m.configure()
        assert sim.sdo_downloads() == []
    finally:
        m.close()
        bus.shutdown()


def test_map_without_the_cycle_objects_is_refused_naming_node_and_object(tmp_path: Path) -> None:
    cfg = load_config(other_vendor_config(tmp_path))
    with SimRig(cfg, vendor="other") as rig:
        rig.net.drives[5].stored = {(0x1A00, 0): 1}   # node 5's fixed TPDO1 holds position actual only
        rig.start()
        m = Master(rig.bus, master_settings(cfg, 0.01, rig.home_offsets), clock=rig.clock)
        m.reset_communication()
        with pytest.raises(EdsError) as exc:
            m.configure()
        m.close()
    msg = str(exc.value)
    assert re.search(r"node 5: the PDO maps lack 0x6041:0 Status word: the cycle needs statusword 0x6041 and "
                     r"position actual 0x6064 in one TPDO synchronous to SYNC "
                     r"\(TPDO1 \(0x1A00\) maps 0x6064:0;", msg), msg
    assert "nodes 1-4" not in msg and "node 6" not in msg


def test_layout_refusals_name_what_is_missing() -> None:
    lay, problems = layout_from_maps(2, {(True, 1): ((0x607A, 0, 32), (0x6060, 0, 8), (0x6040, 0, 16)),
                                         (False, 1): ((0x6041, 0, 16), (0x6064, 0, 32))})
    assert lay is None and problems == ["RPDO1 (0x1600) also maps 0x6060:0: the master fills only controlword, "
                                        "target position and dummy entries"]
    lay, problems = layout_from_maps(2, {(False, 3): ((0x6064, 0, 32), (0x6041, 0, 16))})
    assert lay is None and "lack 0x6040:0, 0x607A:0" in problems[0] and "no RPDO mapped" in problems[0]
    lay, problems = layout_from_maps(2, {(True, 2): ((0x0006, 0, 16), (0x6040, 0, 16), (0x607A, 0, 32)),
                                         (False, 3): ((0x6061, 0, 8), (0x6064, 0, 32), (0x6041, 0, 16))})
    assert not problems and lay is not None and lay.rpdo.cob_id == 0x302 and lay.tpdo.cob_id == 0x382
    st, cw_first = lay.rpdo_codec
    buf = bytearray(st.size)
    st.pack_into(buf, 0, 0x000F, -5)
    assert cw_first and bytes(buf) == b"\0\0" + struct.pack("<Hi", 0x0F, -5)
    st, isw = lay.tpdo_codec
    v = st.unpack(struct.pack("<biH", 8, -77, 0x1237))
    assert (v[isw], v[1 - isw]) == (0x1237, -77)


# ------------------------------------------------------------------------------------ fixed maps

def test_remap_refused_by_the_drive_runs_on_its_own_maps(tmp_path: Path) -> None:
    """The vendor's EDS claims writable maps, the drive aborts the remap (0x06010002): read back, used."""
    path = other_vendor_config(tmp_path)
    lying = {f"{i:04X}sub{k}": {"AccessType": "rw"} for i in (0x1600, 0x1A00, 0x1A01) for k in range(3)}
    edited_eds(OTHER_EDS, tmp_path / OTHER_EDS.name, lying)
    cfg = load_config(path)
    assert not odlib.load_od(cfg.drives["eds"]).maps_fixed
    with SimRig(cfg, vendor="other") as rig:
        rig.start()
        m = Master(rig.bus, master_settings(cfg, 0.01, rig.home_offsets), clock=rig.clock)
        infos = []
        m.events.subscribe(lambda e: infos.append(e) if e.kind is EventKind.INFO else None)
        m.reset_communication()
        rep = m.configure()
        assert sorted(rep.fixed) == list(range(1, 17))
        assert "0x1600:0 aborted with 0x06010002 attempt to write a read only object" in rep.fixed[3]
        assert len(infos) == 16 and "running on the drive's own maps" in infos[0].detail
        lay = m.cycle.layouts[3]
        assert lay.fixed and lay.tpdo.entries == ((0x6064, 0, 32), (0x6041, 0, 16))
        m.start()
        res = m.run_hold(3)
        d = rig.net.drives[3]
        assert res.positions[2] == d.position_actual and res.statuswords[2] == d.statusword
        m.close()


def test_fixed_maps_from_the_eds_write_no_map_object(tmp_path: Path) -> None:
    cfg = load_config(other_vendor_config(tmp_path))
    with SimRig(cfg, vendor="other") as rig:
        sniff = rig.other_bus()
        rig.start()
        m = Master(rig.bus, master_settings(cfg, 0.01, rig.home_offsets), clock=rig.clock)
        m.reset_communication()
        rep = m.configure()
        frames = []
        while (msg := sniff.recv(0.0)) is not None:
            frames.append(msg)
        sniff.shutdown()
        m.start()
        m.run_hold(2)
        d = rig.net.drives[16]
        i = m.nodes.index(16)
        assert m.cycle.positions[i] == d.position_actual and m.cycle.statuswords[i] == d.statusword
        assert m.cycle.following_errors[i] == d.following_error and m.cycle.torques[i] == d.torque_actual
        m.close()
    downs = [(f.data[1] | f.data[2] << 8) for f in frames if 0x601 <= f.arbitration_id <= 0x610 and f.data[0] >> 5 == 1]
    assert downs and not [i for i in downs if 0x1600 <= i <= 0x1603 or 0x1A00 <= i <= 0x1A03]
    ups = {(f.data[1] | f.data[2] << 8, f.data[3]) for f in frames if 0x581 <= f.arbitration_id <= 0x590
           and f.data[0] >> 5 == 2}
    assert {(0x1A00, 0), (0x1A00, 1), (0x1A00, 2), (0x1600, 2)} <= ups   # the maps read back
    assert "read-only PDO maps in its EDS other_vendor.eds" in rep.fixed[1]


def test_default_layout_codecs_are_the_design_ones() -> None:
    from drivers.pdo import RPDO1, TPDO1, TPDO2

    lay = default_layout(9)
    assert lay.rpdo_codec[0].format == RPDO1.format and lay.rpdo_codec[1]
    assert lay.tpdo_codec[0].format == TPDO1.format and lay.tpdo_codec[1] == 0
    assert lay.aux_codec is not None and lay.aux_codec[0].format == TPDO2.format and lay.aux_codec[1:] == (0, 1)
    assert (lay.rpdo.cob_id, lay.tpdo.cob_id, lay.aux.cob_id) == (0x209, 0x189, 0x289)


# ------------------------------------------------------------------------------------ DCF out

@pytest.mark.parametrize("vendor", ["cdpr", "other"])
def test_write_dcf_out_loads_in_canopen_with_the_values(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                         vendor: str) -> None:
    cfg_path = other_vendor_config(tmp_path) if vendor == "other" else ROOT / "config" / "skatebot.yaml"
    cfg = load_config(cfg_path)
    s = VendorSim(cfg, vendor)
    try:
        out_dir = tmp_path / "dcf" / "new"
        code, out, err = run(capsys, *s.args("write", "--config", str(cfg_path), "--nodes", "1-2",
                                              "--dcf-out", str(out_dir)))
    finally:
        s.close()
    assert code == 0, err
    assert "wrote 2 DCF file(s)" in out and sorted(p.name for p in out_dir.iterdir()) == ["node_01.dcf", "node_02.dcf"]
    want = master_settings(cfg, float(cfg.bus["sync_period_ms"]) / 1000)
    dcf = canopen.import_od(str(out_dir / "node_02.dcf"))
    assert dcf.node_id == 2 and dcf.bitrate == cfg.bus["bitrate"]
    assert dcf[0x1017].value == cfg.drives["heartbeat_ms"]
    assert dcf[0x6065].value == want.following_error_window
    assert dcf[0x60C2][2].value == -3 and dcf[0x607D][2].value == want.soft_limits[2][1]
    tp1 = [dcf[0x1A00][k].value for k in range(1, dcf[0x1A00][0].value + 1)]
    rp1 = [dcf[0x1600][k].value for k in range(1, dcf[0x1600][0].value + 1)]
    if vendor == "other":
        assert tp1 == [0x60640020, 0x60410010] and rp1 == [0x607A0020, 0x60400010]
        assert "run on their own PDO maps" in out
    else:
        assert tp1 == [0x60410010, 0x60640020] and rp1 == [0x60400010, 0x607A0020]
    assert dcf[0x1800][1].value == 0x182 and dcf[0x1801][2].value == 10 and dcf[0x1802][1].value & 0x80000000
    assert dcf[0x1016][1].value == (cfg.bus["master_node_id"] << 16) | want.master_consumer_ms


# ------------------------------------------------------------------------------------ replay

def _log(node_order_pos_first: bool, sdo: list[CanRecord]) -> list[CanRecord]:
    recs = list(sdo)
    t = 200.0
    for k in range(3):
        t += 0.01
        recs.append(CanRecord(t, "can0", 0x080, False, False, b""))
        for n in CFG.nodes:
            p = 131072 * (k + 1) + n
            data = struct.pack("<iH", p, 0x0627) if node_order_pos_first and n == 1 else struct.pack("<Hi", 0x0627, p)
            recs.append(CanRecord(t + 1e-4 * n, "can0", 0x180 + n, False, False, data))
    return recs


def test_replay_takes_the_maps_from_sdo_read_backs_in_the_log() -> None:
    ups = [(0x1A00, 0, b"\x02"), (0x1A00, 1, struct.pack("<I", 0x60640020)), (0x1A00, 2, struct.pack("<I", 0x60410010))]
    sdo = [CanRecord(100.0 + 0.001 * k, "can0", 0x581, False, False, sc.expedited_upload_response(i, s, d))
           for k, (i, s, d) in enumerate(ups)]
    cols, _, res = LogReplayer(CFG).run(iter(_log(True, sdo)))
    cpm = CFG.carriage(1).counts_per_mm
    np.testing.assert_allclose(cols.positions_mm[:, 0], [(131072 * (k + 1) + 1) / cpm for k in range(3)])
    assert res.undecodable == {} and cols.drive_states[0, 0] == "operation enabled"


def test_replay_undoes_a_remap_the_drive_refused() -> None:
    sdo = [CanRecord(100.0, "can0", 0x601, False, False, sc.expedited_download(0x1A00, 0, b"\0")),
           CanRecord(100.001, "can0", 0x581, False, False, sc.abort(0x1A00, 0, 0x06010002))]
    cols, events, res = LogReplayer(CFG).run(iter(_log(False, sdo)))
    assert res.undecodable == {} and np.isfinite(cols.positions_mm).all()
    assert any("SDO abort by drive on 0x1A00:0: 0x06010002" in e.line() for e in events)


def test_replay_of_a_fixed_map_drive_from_the_yaml_and_its_eds(tmp_path: Path) -> None:
    cfg = load_config(other_vendor_config(tmp_path))
    recs = []
    t = 300.0
    for k in range(3):
        t += 0.01
        recs.append(CanRecord(t, "can0", 0x080, False, False, b""))
        for n in cfg.nodes:
            recs.append(CanRecord(t + 1e-4 * n, "can0", 0x180 + n, False, False,
                                  struct.pack("<iH", -1000 * (k + 1) - n, 0x0627)))
            recs.append(CanRecord(t + 2e-4 * n, "can0", 0x200 + n, False, False, struct.pack("<iH", 5000 + n, 0x0F)))
    cols, _, res = LogReplayer(cfg).run(iter(recs))
    cpm = cfg.carriage(3).counts_per_mm
    assert res.undecodable == {} and res.drives[3].tpdo1 == 3 and res.drives[3].rpdo == 3
    np.testing.assert_allclose(cols.positions_mm[:, 2], [(-1000 * (k + 1) - 3) / cpm for k in range(3)])
    np.testing.assert_allclose(cols.targets_mm[1:, 2], (5000 + 3) / cpm)   # the first SYNC came before any RPDO


class _Drives:
    """A bus stand-in: on SYNC every node answers its TPDO1 in its own field order (position = its last
    RPDO target, decoded by its own order too)."""

    def __init__(self, swapped: set[int]) -> None:
        self.swapped = swapped
        self.target: dict[int, int] = {}
        self.queue: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        aid, data = msg.arbitration_id, bytes(msg.data)
        if 0x201 <= aid <= 0x27F:
            n = aid - 0x200
            self.target[n] = struct.unpack("<iH" if n in self.swapped else "<Hi", data)[0 if n in self.swapped else 1]
        elif aid == 0x080:
            import time

            for n, p in self.target.items():
                d = struct.pack("<iH", p, 0x0237) if n in self.swapped else struct.pack("<Hi", 0x0237, p)
                self.queue.append(can.Message(arbitration_id=0x180 + n, data=d, is_extended_id=False,
                                              timestamp=time.time()))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.queue.pop(0) if self.queue else None


def test_exchange_with_mixed_layouts_encodes_and_decodes_each_node_by_its_own() -> None:
    from drivers.cycle import CyclicExchange
    from drivers.events import EventStream

    nodes = list(range(1, 9))
    swapped = {2, 5, 6}
    other = {(True, 1): ((0x607A, 0, 32), (0x6040, 0, 16)), (False, 1): ((0x6064, 0, 32), (0x6041, 0, 16))}
    bus = _Drives(swapped)
    ex = CyclicExchange(bus, nodes, {n: (-10**6, 10**6) for n in nodes}, lambda m, t: None, EventStream(),
                        deadline_s=0.2)
    ex.use_layouts({n: layout_from_maps(n, other, fixed=True)[0] if n in swapped else default_layout(n)
                    for n in nodes})
    assert ex._rpdo_uniform is None and ex._tp1_uniform is None
    ex.exchange([0x0F] * 8, [-100 * n for n in nodes], 0.0)
    res = ex.exchange([0x0F] * 8, [-100 * n for n in nodes], 0.01)
    assert res.positions.tolist() == [-100 * n for n in nodes] and (res.statuswords == 0x0237).all()
    ex.use_layouts({n: layout_from_maps(n, other, fixed=True)[0] for n in nodes})   # one vendor: shared codec
    assert ex._rpdo_uniform is not None and ex._tp1_uniform is not None and ex._tp1_uniform[1]
    bus.swapped = set(nodes)
    ex.exchange([0x0F] * 8, [7 * n for n in nodes], 0.02)
    res = ex.exchange([0x0F] * 8, [7 * n for n in nodes], 0.03)
    assert res.positions.tolist() == [7 * n for n in nodes] and res.all_in
