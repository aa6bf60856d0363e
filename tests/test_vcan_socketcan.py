"""Real SocketCAN on vcan0: python-can between two processes, and can-utils seeing our frames.

These stand on their own (no drivers layer): they prove the bus the CANopen tests run on works,
and measure python-can round trips per second across processes (recorded as junit properties,
printed by tools/vcan/run.py).
"""
from __future__ import annotations

import queue
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.vcan, pytest.mark.timeout(120)]

ROUND_TRIPS = 1000


@pytest.fixture
def bus(vcan_channel: str) -> Iterator[can.BusABC]:
    """A python-can SocketCAN bus on the vcan channel, shut down after the test."""
    b = can.Bus(interface="socketcan", channel=vcan_channel)
    yield b
    b.shutdown()


class LineReader:
    """Collects a subprocess's stdout lines on a thread so tests can wait for one with a timeout."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.lines: queue.Queue[str] = queue.Queue()
        self.all: list[str] = []
        assert proc.stdout is not None
        self._thread = threading.Thread(target=self._pump, args=(proc,), daemon=True)
        self._thread.start()

    def _pump(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.all.append(line.rstrip("\n"))
            self.lines.put(line.rstrip("\n"))

    def wait_for(self, predicate, timeout: float) -> str | None:
        """The first line satisfying `predicate` within `timeout` seconds, else None."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                return None
            if predicate(line):
                return line
        return None

    def join(self, timeout: float) -> None:
        """Wait for the pump to see end of output."""
        self._thread.join(timeout)


def _kill(proc: subprocess.Popen[str]) -> None:
    """Terminate a helper process, escalating to kill."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def test_python_can_round_trips_between_two_processes(bus: can.BusABC, vcan_channel: str, record_property) -> None:
    """Every frame sent to an echo peer in another process comes back once, in order, same data."""
    peer = subprocess.Popen(
        [sys.executable, "-m", "tools.vcan.peer", "--channel", vcan_channel, "--count", str(ROUND_TRIPS),
         "--idle", "10"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )
    try:
        out = LineReader(peer)
        assert out.wait_for(lambda s: s == "ready", 30) == "ready", f"peer not ready: {out.all}"
        rtts: list[float] = []
        t0 = time.perf_counter()
        for i in range(ROUND_TRIPS):
            payload = i.to_bytes(4, "little") + bytes([i & 0xFF, 0xA5, 0x5A, 0xFF - (i & 0xFF)])
            t = time.perf_counter()
            bus.send(can.Message(arbitration_id=0x123, data=payload, is_extended_id=False))
            reply = None
            while reply is None:
                msg = bus.recv(timeout=2.0)
                assert msg is not None, f"no echo for frame {i}"
                if msg.arbitration_id == 0x124:
                    reply = msg
            rtts.append(time.perf_counter() - t)
            assert bytes(reply.data) == payload, f"frame {i}: sent {payload.hex()}, echoed {bytes(reply.data).hex()}"
        elapsed = time.perf_counter() - t0
        assert peer.wait(10) == 0
        out.join(5)
        assert f"echoed {ROUND_TRIPS}" in out.all
    finally:
        _kill(peer)
    rate = ROUND_TRIPS / elapsed
    rtts.sort()
    record_property("roundtrips_per_s", f"{rate:.0f}")
    record_property("roundtrip_median_us", f"{rtts[len(rtts) // 2] * 1e6:.0f}")
    record_property("roundtrip_p99_us", f"{rtts[int(len(rtts) * 0.99)] * 1e6:.0f}")
    print(f"{ROUND_TRIPS} round trips in {elapsed:.3f} s: {rate:.0f}/s, median {rtts[len(rtts) // 2] * 1e6:.0f} us")


def _start_candump(channel: str) -> tuple[subprocess.Popen[str], LineReader]:
    """candump -L (log format on stdout) on `channel`, with a line reader."""
    exe = shutil.which("candump")
    if exe is None:
        pytest.fail("candump not found: install can-utils", pytrace=False)
    proc = subprocess.Popen([exe, "-L", channel], stdout=subprocess.PIPE, text=True, bufsize=1)
    return proc, LineReader(proc)


def _wait_listening(bus: can.BusABC, out: LineReader) -> None:
    """Send marker frames until candump prints one, so later frames are known to be seen."""
    for _ in range(100):
        bus.send(can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False))
        if out.wait_for(lambda s: "7FF#01" in s, 0.1):
            return
    pytest.fail(f"candump never printed a marker frame: {out.all}")


def test_candump_sees_our_frames(bus: can.BusABC, vcan_channel: str) -> None:
    """Frames sent with python-can (standard, extended, remote, empty) appear in candump -L, in order."""
    frames = [
        (can.Message(arbitration_id=0x201, data=bytes.fromhex("0F00A0860100"), is_extended_id=False),
         "201#0F00A0860100"),
        (can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), "080#"),
        (can.Message(arbitration_id=0x1ABCDE01, data=bytes.fromhex("DEADBEEF"), is_extended_id=True),
         "1ABCDE01#DEADBEEF"),
        (can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=0, is_extended_id=False), "701#R"),
        (can.Message(arbitration_id=0x000, data=bytes([0x01, 0x00]), is_extended_id=False), "000#0100"),
    ]
    proc, out = _start_candump(vcan_channel)
    try:
        _wait_listening(bus, out)
        for msg, _ in frames:
            bus.send(msg)
        last = frames[-1][1]
        assert out.wait_for(lambda s: s.endswith(f" {vcan_channel} {last}"), 5), f"candump output: {out.all}"
    finally:
        _kill(proc)
    seen = [line.split()[-1] for line in out.all if line.split()[-1] != "7FF#01"]
    assert seen == [text for _, text in frames]
    stamp = out.all[-1].split()[0]
    assert stamp.startswith("(") and stamp.endswith(")") and abs(float(stamp[1:-1]) - time.time()) < 60


def test_cansend_frames_reach_python_can(bus: can.BusABC, vcan_channel: str) -> None:
    """Frames from can-utils' cansend (another process) are received by python-can with id and data intact."""
    exe = shutil.which("cansend")
    if exe is None:
        pytest.fail("cansend not found: install can-utils", pytrace=False)
    sent = {"185#1122334455667788": (0x185, bytes.fromhex("1122334455667788"), False),
            "18FF50E5#01": (0x18FF50E5, b"\x01", True)}
    for text in sent:
        subprocess.run([exe, vcan_channel, text], check=True, timeout=10)
    got = []
    while len(got) < len(sent) and (msg := bus.recv(timeout=2.0)) is not None:
        got.append((msg.arbitration_id, bytes(msg.data), msg.is_extended_id))
    assert got == list(sent.values())
    assert bus.recv(timeout=0.2) is None  # nothing else arrived


def test_kernel_filters_and_own_frames(vcan_channel: str) -> None:
    """Kernel-side can_filters pass only matching ids; a socket never receives its own frames, a second socket does."""
    a = can.Bus(interface="socketcan", channel=vcan_channel)
    b = can.Bus(interface="socketcan", channel=vcan_channel,
                can_filters=[{"can_id": 0x180, "can_mask": 0x780, "extended": False}])  # TPDO1 of any node
    try:
        for cob_id in (0x181, 0x201, 0x190, 0x701, 0x18F):
            a.send(can.Message(arbitration_id=cob_id, data=b"\x00", is_extended_id=False))
        got_b = []
        while (msg := b.recv(timeout=0.5)) is not None:
            got_b.append(msg.arbitration_id)
        assert got_b == [0x181, 0x190, 0x18F]
        assert a.recv(timeout=0.2) is None
    finally:
        a.shutdown()
        b.shutdown()
