"""Benchmark of bridge.canlog (run by hand): lines/s written and read, against python-can's own
CanutilsLogWriter / CanutilsLogReader in the same run as the baseline.

    .venv/bin/python -m tools.bench.bench_canlog [--frames 100000]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import can

from bridge.canlog import CanLogWriter, load_log


def _frames(n: int) -> list[tuple[float, int, bytes]]:
    """A 10 ms-cycle-like mix: SYNC, 16 RPDO1, 16 TPDO1 per cycle."""
    out: list[tuple[float, int, bytes]] = []
    t = 1797187280.0
    k = 0
    while len(out) < n:
        out.append((t, 0x080, b""))
        for node in range(1, 17):
            out.append((t + 1e-5 * node, 0x200 + node, b"\x0f\x00" + (100000 + k).to_bytes(4, "little")))
            out.append((t + 2e-4 + 1e-5 * node, 0x180 + node, b"\x37\x06" + (99990 + k).to_bytes(4, "little")))
        t += 0.01
        k += 1
    return out[:n]


def _rate(n: int, seconds: float) -> str:
    return f"{n / seconds:>12,.0f} lines/s  ({seconds * 1e3:8.1f} ms)"


def main() -> None:
    """Print write and read rates for N frames, ours vs python-can's, with the ratios."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=100_000)
    n = ap.parse_args().frames
    frames = _frames(n)
    msgs = [can.Message(timestamp=t, arbitration_id=a, data=d, is_extended_id=False, channel="vcan0")
            for t, a, d in frames]
    with tempfile.TemporaryDirectory() as tmp:
        ours, theirs = Path(tmp) / "ours.log", Path(tmp) / "theirs.log"

        t0 = time.perf_counter()
        w = CanLogWriter(ours, channel="vcan0")
        for t, a, d in frames:
            w.log(t, a, d)
        t_enqueue = time.perf_counter() - t0
        w.close()
        t_write = time.perf_counter() - t0

        t0 = time.perf_counter()
        with can.CanutilsLogWriter(str(theirs), channel="vcan0") as pw:
            for m in msgs:
                pw.on_message_received(m)
        t_pc_write = time.perf_counter() - t0

        t0 = time.perf_counter()
        records, stats = load_log(ours)
        t_read = time.perf_counter() - t0
        assert stats.frames == n and stats.bad_lines == 0

        t0 = time.perf_counter()
        count = sum(1 for _ in can.CanutilsLogReader(str(ours)))
        t_pc_read = time.perf_counter() - t0
        assert count == n

    print(f"bench_canlog: {n:,} frames (SYNC + 16 RPDO1 + 16 TPDO1 per cycle)")
    print(f"  write, caller side (enqueue only)  {_rate(n, t_enqueue)}  {t_enqueue / n * 1e6:.2f} µs/frame")
    print(f"  write, to closed file (ours)       {_rate(n, t_write)}")
    print(f"  write, python-can CanutilsLogWriter{_rate(n, t_pc_write)}")
    print(f"  read (ours, tolerant)              {_rate(n, t_read)}")
    print(f"  read, python-can CanutilsLogReader {_rate(n, t_pc_read)}")
    print(f"  speed ratio ours / python-can, write: {t_pc_write / t_write:.2f} (to a closed file), "
          f"{t_pc_write / t_enqueue:.2f} (caller side, what the SYNC thread pays)")
    print(f"  speed ratio ours / python-can, read:  {t_pc_read / t_read:.2f}")

if __name__ == "__main__":
    main()
