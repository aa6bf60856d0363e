"""Configuration of 16 drives in parallel against 16 canopen LocalNodes (the package's own SDO server):
identity check, PDO remap and parameters written, read back and diffed; mismatches name node and object."""
from __future__ import annotations

import struct
from pathlib import Path

import can
import canopen
import pytest

from drivers.errors import ConfigMismatchError, IdentityError, SdoAbortError
from drivers.master import Master
from drivers.pdo import config_plan
from tests.master_rig import LIMITS, NODES, channel, settings

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

EDS = Path(__file__).resolve().parents[1] / "drivers" / "eds" / "cdpr_drive.eds"


@pytest.fixture()
def slaves():
    ch = channel()
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05  # fast teardown
    net.connect(interface="virtual", channel=ch)
    nodes = {}
    for n in NODES:
        node = canopen.LocalNode(n, canopen.import_od(str(EDS), n))
        net.add_node(node)
        nodes[n] = node
    bus = can.Bus(interface="virtual", channel=ch)
    m = Master(bus, settings())
    yield m, nodes
    m.close()
    bus.shutdown()
    net.disconnect()


def _u32(node: canopen.LocalNode, index: int, sub: int) -> int:
    return struct.unpack("<I", node.get_data(index, sub))[0]


def test_configure_all_16_remaps_and_verifies(slaves) -> None:
    m, nodes = slaves
    rep = m.configure()
    assert set(rep.identities) == set(NODES)
    assert all(v[:2] == (0xCDA, 0x00402016) for v in rep.identities.values())
    for n, node in nodes.items():
        assert _u32(node, 0x1600, 1) == 0x60400010 and _u32(node, 0x1600, 2) == 0x607A0020
        assert _u32(node, 0x1A00, 1) == 0x60410010 and _u32(node, 0x1A00, 2) == 0x60640020
        assert _u32(node, 0x1A01, 1) == 0x60F40020 and _u32(node, 0x1A01, 2) == 0x60770010
        assert node.get_data(0x1801, 2) == b"\x0a" and node.get_data(0x1800, 2) == b"\x01"
        assert _u32(node, 0x1800, 1) == 0x180 + n and _u32(node, 0x1400, 1) == 0x200 + n
        assert _u32(node, 0x1802, 1) & 0x80000000 and _u32(node, 0x1402, 1) & 0x80000000
        # RPDO2: the quick-stop deceleration, every SYNC (drives.quick_stop_decel: per_cycle)
        assert _u32(node, 0x1401, 1) == 0x300 + n and _u32(node, 0x1601, 1) == 0x60850020
        assert _u32(node, 0x1016, 1) == (127 << 16) | 250
        assert struct.unpack("<i", node.get_data(0x607D, 2))[0] == LIMITS[n][1]
        assert _u32(node, 0x1006, 0) == 10_000
        # TPDO2 spread over its 10 SYNCs: the SYNC counter 1..10, the k-th drive starts on counter 1 + k mod 10
        assert node.get_data(0x1019, 0) == b"\x0a" and node.get_data(0x1801, 6)[0] == 1 + (n - 1) % 10
    assert m.cycle.sync_overflow == 10 and m.counted_buses == [True]
    assert rep.writes == 16 * len(config_plan(m.settings, 1, m.plans[1].layout, sync_overflow=10))
    assert rep.duration_s < 5.0
    print(f"configure 16 drives: {rep.writes} writes + {rep.reads} reads in {rep.duration_s * 1000:.0f} ms")
    assert not any(0x1010 in node.data_store for node in nodes.values())  # no store unless asked


def test_store_only_when_asked(slaves) -> None:
    m, nodes = slaves
    m.configure(store=True)
    assert all(_u32(node, 0x1010, 1) == 0x65766173 for node in nodes.values())


def test_identity_mismatch_names_node_and_values(slaves) -> None:
    m, nodes = slaves
    nodes[3].set_data(0x1018, 2, struct.pack("<I", 0x1234), check_writable=False)
    with pytest.raises(IdentityError, match=r"node 3: 0x1018:2 product 0x00001234, expected 0x00402016"):
        m.configure()


def test_readback_mismatch_names_node_object_and_both_values(slaves) -> None:
    m, nodes = slaves

    def liar(index: int, subindex: int, od) -> int | None:
        return 999 if (index, subindex) == (0x6065, 0) else None

    nodes[7].add_read_callback(liar)
    w = m.settings.following_error_window
    with pytest.raises(ConfigMismatchError,
                       match=rf"node 7: 0x6065:0 wrote {w} \(0x{w:08X}\), read back 999 \(0x000003E7\)"):
        m.configure()


def test_sdo_abort_during_configure_names_node_and_object(slaves) -> None:
    m, nodes = slaves

    def refuse(index: int, subindex: int, od, data: bytes) -> None:
        if index == 0x6098:
            raise canopen.SdoAbortedError(0x06090030)

    nodes[11].add_write_callback(refuse)
    with pytest.raises(SdoAbortError, match=r"node 11: SDO 0x6098:0 aborted by drive: 0x06090030 invalid value"):
        m.configure()
