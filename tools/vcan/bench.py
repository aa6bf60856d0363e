"""Benchmark the vcan harness: UML boot-to-first-command, and round trips/s between two processes
on vcan0 with python-can against a bare AF_CAN socket baseline (same guest, same run).

`python tools/vcan/bench.py [--boots 3] [--frames 3000]` (boots UML boots+1 times); prints numbers,
asserts nothing.  With `--inside` it runs only the round-trip part (used inside the guest, or natively).
"""
from __future__ import annotations

import argparse
import socket
import statistics
import struct
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools.vcan import harness  # noqa: E402
from tools.vcan.peer import CAN_FRAME  # noqa: E402


def _start_peer(channel: str, frames: int, raw: bool) -> subprocess.Popen[str]:
    """The echo peer in its own process; returns once it printed `ready`."""
    cmd = [sys.executable, "-m", "tools.vcan.peer", "--channel", channel, "--count", str(frames), "--idle", "10"]
    proc = subprocess.Popen(cmd + (["--raw"] if raw else []), cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    if line != "ready":
        proc.kill()
        raise RuntimeError(f"echo peer did not start (got {line!r})")
    return proc


def round_trips_python_can(channel: str, frames: int) -> float:
    """Round trips per second, python-can on both ends."""
    import can

    peer = _start_peer(channel, frames, raw=False)
    with can.Bus(interface="socketcan", channel=channel,
                 can_filters=[{"can_id": 0x124, "can_mask": 0x7FF, "extended": False}]) as bus:
        t0 = time.perf_counter()
        for i in range(frames):
            bus.send(can.Message(arbitration_id=0x123, data=i.to_bytes(4, "little"), is_extended_id=False))
            if bus.recv(timeout=2.0) is None:
                raise RuntimeError(f"python-can: no echo for frame {i}")
        rate = frames / (time.perf_counter() - t0)
    peer.wait(10)
    return rate


def round_trips_raw(channel: str, frames: int) -> float:
    """Round trips per second, bare AF_CAN raw sockets on both ends (the baseline)."""
    peer = _start_peer(channel, frames, raw=True)
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER,
                 struct.pack("=II", 0x124, 0x7FF | socket.CAN_EFF_FLAG | socket.CAN_RTR_FLAG))
    s.bind((channel,))
    s.settimeout(2.0)
    try:
        t0 = time.perf_counter()
        for i in range(frames):
            s.send(CAN_FRAME.pack(0x123, 4, i.to_bytes(4, "little").ljust(8, b"\0")))
            s.recv(CAN_FRAME.size)
        rate = frames / (time.perf_counter() - t0)
    finally:
        s.close()
    peer.wait(10)
    return rate


def inside(channel: str, frames: int) -> int:
    """Print python-can and raw-socket round-trip rates and their ratio."""
    pc = round_trips_python_can(channel, frames)
    raw = round_trips_raw(channel, frames)
    print(f"bench vcan: python-can round trips/s = {pc:.0f}")
    print(f"bench vcan: raw AF_CAN round trips/s = {raw:.0f}")
    print(f"bench vcan: python-can / raw time ratio = {raw / pc:.2f}x")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Boot UML `--boots` times for boot timing, then once more for the round-trip measurement."""
    parser = argparse.ArgumentParser(prog="tools/vcan/bench.py", description=__doc__.splitlines()[0])
    parser.add_argument("--boots", type=int, default=3)
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--mem", type=int, default=1024)
    parser.add_argument("--channel", default="vcan0")
    parser.add_argument("--inside", action="store_true", help="only the round trips, on this kernel's vcan")
    args = parser.parse_args(argv)
    if args.inside:
        return inside(args.channel, args.frames)
    boots = []
    for _ in range(args.boots):
        r = harness.run_in_uml(["true"], mem_mb=args.mem, timeout_s=60, echo=False)
        if r.boot_s is not None:
            boots.append(r.boot_s)
    if boots:
        print(f"bench vcan: UML boot-to-first-command (mem={args.mem}M) median {statistics.median(boots):.2f} s "
              f"(min {min(boots):.2f}, max {max(boots):.2f}, {len(boots)} boots)")
    r = harness.run_in_uml([sys.executable, str(Path(__file__).resolve()), "--inside", "--frames", str(args.frames)],
                           mem_mb=args.mem, timeout_s=120)
    return r.exit_code


if __name__ == "__main__":
    sys.exit(main())
