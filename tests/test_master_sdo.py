"""SDO engine tests: hand-made server frames (stepped clock) and the canopen package's SDO server (virtual bus)."""
from __future__ import annotations

import struct
import uuid
from pathlib import Path

import can
import canopen
import pytest

from drivers.errors import SdoAbortError, SdoTimeoutError
from drivers.events import MonotonicClock, SteppedClock
from drivers.sdo import SdoEngine

EDS = Path(__file__).resolve().parents[1] / "drivers" / "eds" / "cdpr_drive.eds"


class Recorder:
    """Collects frames the engine sends: (cob_id, data)."""

    def __init__(self) -> None:
        self.frames: list[tuple[int, bytes]] = []

    def __call__(self, cob_id: int, data: bytes) -> None:
        self.frames.append((cob_id, bytes(data)))


def test_expedited_upload_and_download_frames() -> None:
    rec, clk = Recorder(), SteppedClock()
    eng = SdoEngine(rec, clk, timeout_s=0.1)
    up = eng.upload(5, 0x1018, 1)
    assert rec.frames[-1] == (0x605, bytes((0x40, 0x18, 0x10, 1, 0, 0, 0, 0)))
    eng.on_frame(5, bytes((0x43, 0x18, 0x10, 1)) + struct.pack("<I", 0xCDA))
    assert up.done and struct.unpack("<I", up.result())[0] == 0xCDA
    dn = eng.download(5, 0x1017, 0, struct.pack("<H", 100))
    assert rec.frames[-1] == (0x605, bytes((0x2B, 0x17, 0x10, 0, 100, 0, 0, 0)))
    eng.on_frame(5, bytes((0x60, 0x17, 0x10, 0, 0, 0, 0, 0)))
    assert dn.done and dn.error is None


def test_per_node_serialised_parallel_across_nodes() -> None:
    rec, clk = Recorder(), SteppedClock()
    eng = SdoEngine(rec, clk)
    a = [eng.upload(n, 0x6064, 0) for n in (1, 2, 3)]
    b = eng.upload(1, 0x6041, 0)  # queued behind a[0]
    assert [f[0] for f in rec.frames] == [0x601, 0x602, 0x603]
    assert eng.pending(1) == 2
    eng.on_frame(1, bytes((0x43, 0x64, 0x60, 0)) + struct.pack("<i", -5))
    assert rec.frames[-1][0] == 0x601 and rec.frames[-1][1][1:3] == b"\x41\x60"
    eng.on_frame(1, bytes((0x4B, 0x41, 0x60, 0, 0x27, 0x02, 0, 0)))
    assert struct.unpack("<i", a[0].result())[0] == -5 and b.result() == b"\x27\x02"
    assert not a[1].done and not a[2].done


def test_abort_decoded_to_text_and_node() -> None:
    rec, clk = Recorder(), SteppedClock()
    eng = SdoEngine(rec, clk)
    tr = eng.upload(7, 0x2345, 0)
    eng.on_frame(7, struct.pack("<BHBI", 0x80, 0x2345, 0, 0x06020000))
    with pytest.raises(SdoAbortError, match=r"node 7: SDO 0x2345:0 aborted by drive: 0x06020000 object does not exist"):
        tr.result()


def test_timeout_retries_then_fails_with_attempt_count() -> None:
    rec, clk = Recorder(), SteppedClock()
    eng = SdoEngine(rec, clk, timeout_s=0.1, retries=2)
    tr = eng.upload(3, 0x1000, 0)
    for _ in range(3):
        clk.advance(0.05)
        eng.service(clk.now())
        assert not tr.done or tr.attempts == 3
        clk.advance(0.06)
        eng.service(clk.now())
    assert tr.done
    with pytest.raises(SdoTimeoutError, match=r"node 3: SDO 0x1000:0 timed out \(3 attempts of 100 ms\)"):
        tr.result()
    requests = [d for c, d in rec.frames if d[0] == 0x40]
    aborts = [d for c, d in rec.frames if d[0] == 0x80]
    assert len(requests) == 3 and len(aborts) == 3
    assert struct.unpack_from("<I", aborts[0], 4)[0] == 0x05040000


def test_retry_succeeds_after_one_lost_response() -> None:
    rec, clk = Recorder(), SteppedClock()
    eng = SdoEngine(rec, clk, timeout_s=0.1, retries=1)
    tr = eng.upload(3, 0x1000, 0)
    clk.advance(0.2)
    eng.service(clk.now())
    assert not tr.done and tr.attempts == 2
    eng.on_frame(3, bytes((0x43, 0, 0x10, 0)) + struct.pack("<I", 0x20192))
    assert struct.unpack("<I", tr.result())[0] == 0x20192


def test_toggle_error_aborts() -> None:
    rec, clk = Recorder(), SteppedClock()
    eng = SdoEngine(rec, clk)
    tr = eng.upload(2, 0x1008, 0)
    eng.on_frame(2, bytes((0x41, 0x08, 0x10, 0)) + struct.pack("<I", 10))
    eng.on_frame(2, bytes((0x10,)) + b"abcdefg")  # toggle 1, expected 0
    assert tr.done and isinstance(tr.error, SdoAbortError) and tr.error.code == 0x05030000
    assert rec.frames[-1][1][0] == 0x80


def test_stale_response_to_other_object_is_ignored() -> None:
    rec, clk = Recorder(), SteppedClock()
    eng = SdoEngine(rec, clk)
    tr = eng.upload(2, 0x6064, 0)
    eng.on_frame(2, bytes((0x43, 0x41, 0x60, 0, 1, 2, 3, 4)))
    assert not tr.done and eng.unexpected == 1


@pytest.fixture()
def canopen_server():
    """A canopen LocalNode (the package's SDO server) on a fresh virtual channel, and our bus on it."""
    ch = f"sdo-{uuid.uuid4().hex[:8]}"
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05  # fast teardown
    net.connect(interface="virtual", channel=ch)
    node = canopen.LocalNode(9, canopen.import_od(str(EDS), 9))
    net.add_node(node)
    bus = can.Bus(interface="virtual", channel=ch)
    yield node, bus
    bus.shutdown()
    net.disconnect()


def _run(bus: can.BusABC, eng: SdoEngine, trs, timeout: float = 2.0) -> None:
    end = MonotonicClock().now() + timeout
    while not all(t.done for t in trs) and MonotonicClock().now() < end:
        msg = bus.recv(0.01)
        if msg is not None and 0x580 < msg.arbitration_id < 0x600:
            eng.on_frame(msg.arbitration_id - 0x580, msg.data)
        eng.service(MonotonicClock().now())


def test_segmented_upload_and_download_against_canopen_server(canopen_server) -> None:
    node, bus = canopen_server
    send = lambda cob, data: bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))  # noqa: E731
    eng = SdoEngine(send, MonotonicClock(), timeout_s=0.5)
    name = eng.upload(9, 0x1008, 0)
    _run(bus, eng, [name])
    assert name.result() == str(node.sdo[0x1008].raw).encode()  # segmented: > 4 bytes
    spec = b"kind=stuck,node=9,at=1.5"
    dn = eng.download(9, 0x2F00, 0, spec)
    ident = eng.upload(9, 0x1018, 1)
    _run(bus, eng, [dn, ident])
    dn.result()
    assert node.sdo[0x2F00].raw == spec.decode()
    assert struct.unpack("<I", ident.result())[0] == node.sdo[0x1018][1].raw
