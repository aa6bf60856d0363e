"""A master built only from the canopen package against `cdpr sim` in another process, on vcan0.

Proves the simulated drives are a real CANopen slave any master can use: 16 nodes boot,
identity reads over SDO match the EDS, and with a SYNC producer running and the default PDOs a
BaseNode402 reaches OPERATION ENABLED.  Uses nothing of drivers/ but its EDS file.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest

ROOT = Path(__file__).resolve().parent.parent
EDS = ROOT / "drivers" / "eds" / "cdpr_drive.eds"
CONFIG = ROOT / "config" / "skatebot.yaml"
NODES = range(1, 17)
SYNC_PERIOD_S = 0.02
BOOT_TIMEOUT_S = 60.0  # 16 drives starting on the guest's one slow CPU
pytestmark = [pytest.mark.vcan, pytest.mark.timeout(180)]


class SimProcess:
    """`cdpr sim` running in its own process, with the boot-up frames seen when it started."""

    def __init__(self, proc: subprocess.Popen[str], booted: dict[int, float]) -> None:
        self.proc = proc
        self.booted = booted


def _cdpr() -> list[str]:
    """The cdpr entry point of this interpreter's environment."""
    exe = Path(sys.executable).with_name("cdpr")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "tools.cli"]


@pytest.fixture(scope="module")
def sim(vcan_channel: str) -> Iterator[SimProcess]:
    """Start `cdpr sim --nodes 1-16` and wait until every node has sent its boot-up (0x700+n, 0x00)."""
    listener = can.Bus(interface="socketcan", channel=vcan_channel,
                       can_filters=[{"can_id": 0x700, "can_mask": 0x780, "extended": False}])
    cmd = [*_cdpr(), "sim", "--config", str(CONFIG), "--interface", "socketcan", "--channel", vcan_channel,
           "--nodes", f"{NODES[0]}-{NODES[-1]}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    booted: dict[int, float] = {}
    t0 = time.monotonic()
    try:
        while len(booted) < len(NODES) and time.monotonic() - t0 < BOOT_TIMEOUT_S and proc.poll() is None:
            msg = listener.recv(timeout=0.5)
            if msg is not None and msg.arbitration_id - 0x700 in NODES and bytes(msg.data) == b"\x00":
                booted.setdefault(msg.arbitration_id - 0x700, time.monotonic() - t0)
    finally:
        listener.shutdown()
    if proc.poll() is not None:
        out = proc.stdout.read() if proc.stdout else ""
        pytest.fail(f"cdpr sim exited with {proc.returncode} before all nodes booted: {out.strip()[-500:]}")
    yield SimProcess(proc, booted)
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


def test_all_sixteen_nodes_send_boot_up(sim: SimProcess, record_property) -> None:
    """Every node 1..16 announces itself with a boot-up frame."""
    assert sorted(sim.booted) == list(NODES), f"boot-up seen from {sorted(sim.booted)}"
    record_property("sim_start_to_all_bootups_s", f"{max(sim.booted.values()):.2f}")
    print(f"all 16 boot-ups within {max(sim.booted.values()):.2f} s of starting cdpr sim")


@pytest.fixture
def network(vcan_channel: str, sim: SimProcess) -> Iterator[canopen.Network]:
    """A canopen.Network on vcan0 (its own Notifier thread reads the bus)."""
    net = canopen.Network()
    net.connect(interface="socketcan", channel=vcan_channel)
    yield net
    net.sync.stop()
    net.disconnect()


def test_canopen_master_reads_identity_of_every_node(network: canopen.Network) -> None:
    """Device type and identity (0x1000, 0x1018) read over SDO from all 16 nodes match the EDS."""
    od = canopen.import_od(str(EDS))
    want_vendor, want_product = od[0x1018][1].default, od[0x1018][2].default
    assert want_vendor and want_product, "EDS has no vendor/product default in 0x1018"
    for n in NODES:
        node = network.add_node(canopen.RemoteNode(n, str(EDS)))
        node.sdo.RESPONSE_TIMEOUT = 1.0  # the guest's CPU is shared with 16 drives
        assert node.sdo[0x1000].raw == 0x00020192, f"node {n}: device type"
        assert node.sdo[0x1018][1].raw == want_vendor, f"node {n}: vendor id"
        assert node.sdo[0x1018][2].raw == want_product, f"node {n}: product code"


def test_canopen_base_node_402_reaches_operation_enabled(network: canopen.Network) -> None:
    """With a SYNC producer at 20 ms and the default PDOs, BaseNode402 enables node 1 and can disable it again."""
    node = canopen.BaseNode402(1, str(EDS))
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    for attr in ("TIMEOUT_SWITCH_STATE_FINAL", "TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_CHECK_TPDO"):
        setattr(node, attr, 4 * getattr(canopen.BaseNode402, attr))  # slack for UML's slow system calls
    node.nmt.state = "PRE-OPERATIONAL"
    node.setup_402_state_machine()  # reads the PDO configuration over SDO
    assert 0x6041 in node.tpdo_values and 0x6040 in node.rpdo_pointers, \
        "default PDOs: statusword in a TPDO, controlword in an RPDO"
    network.sync.start(SYNC_PERIOD_S)
    node.nmt.state = "OPERATIONAL"
    assert node.tpdo[1].wait_for_reception(2.0) is not None, "no TPDO1 after start with SYNC running"
    actual = node.tpdo_values[0x6064]
    # canopen sends a synchronous RPDO only when told: cyclic RPDO1 (controlword + target = actual position)
    node.rpdo_pointers[0x607A].raw = actual
    node.rpdo[1].start(SYNC_PERIOD_S)
    try:
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
        assert node.check_statusword(1.0) & 0x6F == 0x27
        for _ in range(10):  # holding: the position stays where it was (no jump on enable)
            node.tpdo[1].wait_for_reception(1.0)
            assert abs(node.tpdo_values[0x6064] - actual) <= 1, f"moved from {actual} to {node.tpdo_values[0x6064]}"
        node.state = "SWITCH ON DISABLED"
        assert node.check_statusword(1.0) & 0x4F == 0x40
    finally:
        node.rpdo[1].stop()
    node.nmt.state = "PRE-OPERATIONAL"

def test_sim_exits_cleanly_on_sigint(sim: SimProcess) -> None:
    """`cdpr sim` stops on SIGINT with exit code 0 (runs last in this module)."""
    assert sim.proc.poll() is None, "cdpr sim died during the tests"
    sim.proc.send_signal(signal.SIGINT)
    try:
        rc = sim.proc.wait(15)
    except subprocess.TimeoutExpired:
        pytest.fail("cdpr sim still running 15 s after SIGINT")
    assert rc == 0, (sim.proc.stdout.read() if sim.proc.stdout else "")[-500:]

