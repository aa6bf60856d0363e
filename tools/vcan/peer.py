"""A python-can echo peer for SocketCAN tests: answers each frame on one id with the same data on another.

Run as a separate process (`python -m tools.vcan.peer --channel vcan0`) so that round trips cross
process boundaries through the kernel, as master and drives do.  Prints `ready` once its socket
is bound, and `echoed N` when done.
"""
from __future__ import annotations

import argparse
import socket
import struct
import sys
import time
from collections.abc import Sequence

import can


def echo(bus: can.BusABC, rx_id: int, tx_id: int, count: int, idle_s: float) -> int:
    """Echo frames on `rx_id` back on `tx_id` until `count` echoed or `idle_s` without a frame."""
    echoed = 0
    last = time.monotonic()
    while count <= 0 or echoed < count:
        msg = bus.recv(timeout=0.2)
        if msg is None:
            if time.monotonic() - last > idle_s:
                break
            continue
        last = time.monotonic()
        if msg.arbitration_id != rx_id or msg.is_extended_id or msg.is_remote_frame:
            continue
        bus.send(can.Message(arbitration_id=tx_id, data=msg.data, is_extended_id=False))
        echoed += 1
    return echoed


CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: can_id, len, pad, data


def echo_raw(channel: str, rx_id: int, tx_id: int, count: int, idle_s: float) -> int:
    """The same echo on a bare AF_CAN raw socket (no python-can): the baseline for benchmarks."""
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER,
                 struct.pack("=II", rx_id, 0x7FF | socket.CAN_EFF_FLAG | socket.CAN_RTR_FLAG))
    s.bind((channel,))
    s.settimeout(idle_s)
    print("ready", flush=True)
    echoed = 0
    try:
        while count <= 0 or echoed < count:
            _, dlc, data = CAN_FRAME.unpack(s.recv(CAN_FRAME.size))
            s.send(CAN_FRAME.pack(tx_id, dlc, data))
            echoed += 1
    except TimeoutError:
        pass
    finally:
        s.close()
    return echoed


def main(argv: Sequence[str] | None = None) -> int:
    """Parse arguments, open the bus, echo, report the count; exit 0 if `--count` was reached."""
    parser = argparse.ArgumentParser(prog="tools.vcan.peer", description=__doc__)
    parser.add_argument("--interface", default="socketcan")
    parser.add_argument("--channel", default="vcan0")
    parser.add_argument("--rx-id", type=lambda s: int(s, 0), default=0x123, help="id to answer (default 0x123)")
    parser.add_argument("--tx-id", type=lambda s: int(s, 0), default=0x124, help="id to answer on (default 0x124)")
    parser.add_argument("--count", type=int, default=0, help="stop after this many (0: until idle)")
    parser.add_argument("--idle", type=float, default=5.0, help="stop after this many seconds without a frame")
    parser.add_argument("--raw", action="store_true", help="bare AF_CAN socket instead of python-can")
    args = parser.parse_args(argv)
    if args.raw:
        n = echo_raw(args.channel, args.rx_id, args.tx_id, args.count, args.idle)
        print(f"echoed {n}", flush=True)
        return 0 if args.count <= 0 or n == args.count else 1
    filters = [{"can_id": args.rx_id, "can_mask": 0x7FF, "extended": False}]
    with can.Bus(interface=args.interface, channel=args.channel, can_filters=filters) as bus:
        print("ready", flush=True)
        n = echo(bus, args.rx_id, args.tx_id, args.count, args.idle)
    print(f"echoed {n}", flush=True)
    return 0 if args.count <= 0 or n == args.count else 1


if __name__ == "__main__":
    sys.exit(main())
