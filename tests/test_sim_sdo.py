"""The simulated drive served to the canopen package's own SDO client and PDO API on a virtual bus:
expedited and segmented transfers, abort codes, the CiA 301 remap procedure, slow SDO."""
from __future__ import annotations

import itertools
import time
from pathlib import Path

import can
import canopen
import pytest

from drivers import protocol as p
from drivers.sim import SimNetwork, SteppedClock
from drivers.sim.testing import default_params

EDS = str(Path(__file__).resolve().parent.parent / "drivers" / "eds" / "cdpr_drive.eds")
_ids = itertools.count()


class Master:
    """canopen Network on its own virtual bus + the simulated drives running threaded."""

    def __init__(self, nodes=(1, 2, 3), clock=None) -> None:
        ch = f"sdo-{next(_ids)}"
        self.sim_bus = can.Bus(interface="virtual", channel=ch)
        self.bus = can.Bus(interface="virtual", channel=ch)
        self.spy = can.Bus(interface="virtual", channel=ch)
        self.net = SimNetwork(self.sim_bus, default_params(nodes), clock=clock or SteppedClock())
        self.net.start()
        self.network = canopen.Network(self.bus)
        self.network.notifier = can.Notifier(self.bus, self.network.listeners, 0.05)
        self.nodes = {n: self.network.add_node(n, EDS) for n in nodes}

    def spied(self) -> list[can.Message]:
        out = []
        while (m := self.spy.recv(0)) is not None:
            out.append(m)
        return out

    def close(self) -> None:
        self.network.notifier.stop()
        self.net.stop()
        for b in (self.sim_bus, self.bus, self.spy):
            b.shutdown()


@pytest.fixture
def m():
    master = Master()
    yield master
    master.close()


def test_expedited_read_write_identity(m: Master) -> None:
    node = m.nodes[3]
    assert node.sdo[0x1000].raw == 0x00020192
    assert node.sdo[0x1018][1].raw == 0x00000CDA
    assert node.sdo[0x1018][2].raw == 0x00402016
    assert node.sdo[0x1018][4].raw == 3  # serial = node id
    node.sdo[0x1017].raw = 100
    assert node.sdo[0x1017].raw == 100
    node.sdo["Following error window"].raw = 13107
    assert m.net.drives[3].following_error_window == 13107
    assert node.sdo[0x60C2][2].raw == -3


def test_segmented_upload_and_download(m: Master) -> None:
    node = m.nodes[2]
    assert node.sdo[0x1008].raw == "cdpr-sim servo"  # 14 bytes: segmented upload
    assert node.sdo[0x100A].raw.startswith("cdpr-bridge sim")
    m.nodes[2].sdo[0x2F00].raw = "kind=stuck,for=5"  # 16 bytes: segmented download
    time.sleep(0.05)
    assert m.net.drives[2].axis.stuck
    assert node.sdo[0x2F00].raw == "kind=stuck,for=5"
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo[0x2F00].raw = "kind=nonsense"
    assert err.value.code == p.SDO_ABORT_INVALID_VALUE


@pytest.mark.parametrize("action,code", [
    (lambda n: setattr(n.sdo[0x1000], "raw", 1), p.SDO_ABORT_READ_ONLY),
    (lambda n: n.sdo.upload(0x5555, 0), p.SDO_ABORT_NO_OBJECT),
    (lambda n: n.sdo.upload(0x1018, 9), p.SDO_ABORT_NO_SUBINDEX),
    (lambda n: setattr(n.sdo[0x605A], "raw", 9), p.SDO_ABORT_VALUE_HIGH),
    (lambda n: n.sdo.download(0x1017, 0, b"\x01\x02\x03\x04"), p.SDO_ABORT_LENGTH_HIGH),
    (lambda n: n.sdo.download(0x6065, 0, b"\x01"), p.SDO_ABORT_LENGTH_LOW),
    (lambda n: setattr(n.sdo[0x6060], "raw", 3), p.SDO_ABORT_INVALID_VALUE),
    (lambda n: setattr(n.sdo[0x1010][1], "raw", 0x1234), p.SDO_ABORT_DATA_TRANSFER),
])
def test_abort_codes(m: Master, action, code: int) -> None:
    with pytest.raises(canopen.SdoAbortedError) as err:
        action(m.nodes[1])
    assert err.value.code == code
    assert p.abort_text(code) != f"unknown abort code 0x{code:08X}"


def test_remap_with_canopen_pdo_api_then_pdos_follow(m: Master) -> None:
    node = m.nodes[1]
    node.tpdo.read()
    assert [v.index for v in node.tpdo[1].map] == [0x6041, 0x6064]
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6041)
    node.tpdo[1].add_variable(0x606C)  # velocity actual instead of position
    node.tpdo[1].add_variable(0x6061)
    node.tpdo[1].trans_type = 1
    node.tpdo[1].enabled = True
    node.tpdo[1].save()
    raw = [node.sdo[0x1A00][s].raw for s in range(0, 4)]
    assert raw == [3, 0x60410010, 0x606C0020, 0x60610008]
    assert not node.sdo[0x1800][1].raw & p.COB_ID_INVALID
    m.network.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    m.spied()
    m.network.sync.transmit()
    time.sleep(0.1)
    frames = [x for x in m.spied() if x.arbitration_id == 0x181]
    assert len(frames) == 1 and len(frames[0].data) == 7
    sw, vel, mode = p.PdoCodec([(0x6041, 0, 16, False), (0x606C, 0, 32, True), (0x6061, 0, 8, True)]).unpack(
        bytes(frames[0].data))
    assert sw == m.net.drives[1].statusword and vel == 0 and mode == 0


def test_invalid_mappings_rejected_with_right_abort(m: Master) -> None:
    sdo = m.nodes[2].sdo

    def abort_of(fn) -> int:
        with pytest.raises(canopen.SdoAbortedError) as err:
            fn()
        return err.value.code

    assert abort_of(lambda: setattr(sdo[0x1A01][1], "raw", 0x60640020)) == p.SDO_ABORT_UNSUPPORTED_ACCESS  # PDO valid
    sdo[0x1801][1].raw = 0x282 | p.COB_ID_INVALID
    assert abort_of(lambda: setattr(sdo[0x1A01][1], "raw", 0x60640020)) == p.SDO_ABORT_UNSUPPORTED_ACCESS  # sub0 != 0
    sdo[0x1A01][0].raw = 0
    assert abort_of(lambda: setattr(sdo[0x1A01][1], "raw", 0x10000020)) == p.SDO_ABORT_NOT_MAPPABLE
    assert abort_of(lambda: setattr(sdo[0x1A01][1], "raw", 0x55550020)) == p.SDO_ABORT_NO_OBJECT
    assert abort_of(lambda: setattr(sdo[0x1A01][1], "raw", 0x60640010)) == p.SDO_ABORT_PARAM_INCOMPATIBLE
    assert abort_of(lambda: setattr(sdo[0x1600][1], "raw", 0x60400010)) == p.SDO_ABORT_UNSUPPORTED_ACCESS  # RPDO1 valid
    for s, v in ((1, 0x60640020), (2, 0x60F40020), (3, 0x606C0020)):
        sdo[0x1A01][s].raw = v
    assert abort_of(lambda: setattr(sdo[0x1A01][0], "raw", 3)) == p.SDO_ABORT_PDO_LENGTH
    assert abort_of(lambda: setattr(sdo[0x1A01][0], "raw", 9)) == p.SDO_ABORT_VALUE_HIGH
    sdo[0x1A01][0].raw = 2
    sdo[0x1801][1].raw = 0x282
    assert m.net.drives[2].tpdos[1].valid and m.net.drives[2].tpdos[1].codec.size == 8
    # the receive side: a read-only object cannot go into an RPDO
    sdo[0x1400][1].raw = 0x201 | p.COB_ID_INVALID
    sdo[0x1600][0].raw = 0
    assert abort_of(lambda: setattr(sdo[0x1600][1], "raw", 0x60410010)) == p.SDO_ABORT_NOT_MAPPABLE
    assert abort_of(lambda: setattr(sdo[0x1400][2], "raw", 252)) == p.SDO_ABORT_INVALID_VALUE


def test_store_survives_reset_node_and_restore_clears() -> None:
    m = Master(nodes=(4,))
    try:
        sdo = m.nodes[4].sdo
        sdo[0x6065].raw = 4242
        sdo[0x1010][1].raw = p.STORE_SIGNATURE
        sdo[0x6066].raw = 77  # not stored
        m.network.nmt.send_command(p.NmtCommand.RESET_NODE)
        time.sleep(0.05)
        assert sdo[0x6065].raw == 4242 and sdo[0x6066].raw == 10
        sdo[0x1011][1].raw = p.RESTORE_SIGNATURE
        m.network.nmt.send_command(p.NmtCommand.RESET_NODE)
        time.sleep(0.05)
        assert sdo[0x6065].raw == 131072
    finally:
        m.close()


def test_slow_sdo_fault_delays_answers() -> None:
    m = Master(nodes=(5,), clock=time.monotonic)
    try:
        sdo = m.nodes[5].sdo
        t0 = time.monotonic()
        _ = sdo[0x1000].raw   # an SDO upload
        fast = time.monotonic() - t0
        m.net.inject("node=5,kind=slow_sdo,ms=120")
        time.sleep(0.02)
        t0 = time.monotonic()
        assert sdo[0x1000].raw == 0x00020192
        slow = time.monotonic() - t0
        assert slow >= 0.12 > fast
    finally:
        m.close()
