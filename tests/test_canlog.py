"""Tests of bridge.canlog: candump `-l` lines exactly as can-utils writes them (checked with
`log2asc`), the non-blocking writer, and tolerant readers counting every kind of bad line."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import can
import pytest
from needs import need_tool

from bridge.canlog import (
    CanLogWriter,
    CanRecord,
    detect_format,
    format_frame,
    format_line,
    format_timestamp,
    load_log,
    read_log,
)
from bridge.errors import UserError

REPO = Path(__file__).resolve().parent.parent


def sample_records(n: int = 50) -> list[CanRecord]:
    """A varied run: SYNC, RPDOs, TPDOs, an extended id, RTRs, empty frames."""
    out: list[CanRecord] = []
    t = 1797187280.0
    for k in range(n):
        t += 0.000137
        kind = k % 6
        if kind == 0:
            out.append(CanRecord(round(t, 6), "vcan0", 0x080, False, False, b""))
        elif kind == 1:
            out.append(CanRecord(round(t, 6), "vcan0", 0x201 + k % 16, False, False,
                                 bytes([0x0F, 0x00]) + (100000 + k).to_bytes(4, "little")))
        elif kind == 2:
            out.append(CanRecord(round(t, 6), "vcan0", 0x181 + k % 16, False, False,
                                 bytes([0x37, 0x06, k % 256, 0, 0, 0])))
        elif kind == 3:
            out.append(CanRecord(round(t, 6), "vcan0", 0x1ABCDE00 + k, True, False, bytes(range(8))))
        elif kind == 4:
            out.append(CanRecord(round(t, 6), "vcan0", 0x701, False, True, b""))
        else:
            out.append(CanRecord(round(t, 6), "vcan0", 0x000, False, False, bytes([0x01, 0x00])))
    return out


def write_with_writer(path: Path, records: list[CanRecord]) -> CanLogWriter:
    w = CanLogWriter(path, channel="vcan0")
    for r in records:
        w.log(r.timestamp, r.arbitration_id, r.data, is_extended=r.is_extended, is_rtr=r.is_rtr)
    w.close()
    return w


# --------------------------------------------------------------------------- format

def test_format_matches_candump() -> None:
    assert format_line(1797187280.799295, "vcan0", 0x201, bytes.fromhex("0F00A0860100")) == \
        "(1797187280.799295) vcan0 201#0F00A0860100"
    assert format_frame(0x12345678, b"\xab", is_extended=True) == "12345678#AB"
    assert format_frame(0x5, b"") == "005#"
    assert format_frame(0x701, is_rtr=True) == "701#R"
    assert format_frame(0x701, is_rtr=True, dlc=1) == "701#R1"
    assert format_frame(0x7FF, bytes(range(12)), is_fd=True, fd_flags=1) == "7FF##1000102030405060708090A0B"
    assert format_frame(0x1, b"\x04\x00\x00\x00\x00\x00\x00\x00", is_error=True) == "20000001#0400000000000000"
    assert format_timestamp(1.5) == "(0000000001.500000)"
    assert format_timestamp(0.0000004) == "(0000000000.000000)"
    assert format_timestamp(2.9999996) == "(0000000003.000000)"
    for bad in (dict(arbitration_id=0x800), dict(arbitration_id=0x20000000, is_extended=True),
                dict(arbitration_id=1, data=bytes(9)), dict(arbitration_id=1, data=bytes(9), is_fd=True)):
        with pytest.raises(ValueError):
            format_frame(**bad)
    with pytest.raises(ValueError, match="not a finite time"):
        format_timestamp(float("nan"))


# --------------------------------------------------------------------------- writer

def test_writer_atomic_finish_and_exact_lines(tmp_path: Path) -> None:
    path = tmp_path / "run.log"
    recs = sample_records(300)
    w = CanLogWriter(path, channel="vcan0")
    for r in recs[:100]:
        w.log(r.timestamp, r.arbitration_id, r.data, is_extended=r.is_extended, is_rtr=r.is_rtr)
    assert w.flush()
    assert not path.exists() and w.part_path.exists()
    assert len(w.part_path.read_text().splitlines()) == 100       # flushed lines are on disk
    for r in recs[100:]:
        w.log(r.timestamp, r.arbitration_id, r.data, is_extended=r.is_extended, is_rtr=r.is_rtr)
    assert w.close() == path
    assert not w.part_path.exists()
    expected = [format_line(r.timestamp, "vcan0", r.arbitration_id, r.data, is_extended=r.is_extended,
                            is_rtr=r.is_rtr) for r in recs]
    assert path.read_text().splitlines() == expected
    assert w.frames_written == 300 and w.frames_rejected == 0
    with pytest.raises(RuntimeError, match="closed"):
        w.log(1.0, 0x80)
    assert w.close() == path                                        # idempotent


def test_writer_many_threads_and_rejects(tmp_path: Path) -> None:
    path = tmp_path / "mt.log"
    w = CanLogWriter(path, channel="can0", batch=64)

    def produce(base_id: int) -> None:
        for k in range(500):
            w.log(1000.0 + k * 1e-3, base_id, k.to_bytes(2, "little"))

    threads = [threading.Thread(target=produce, args=(0x181 + i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    w.log(1.0, 0x800, b"")                                          # not a standard id
    w.close()
    records, stats = load_log(path)
    assert stats.frames == 2000 and stats.bad_lines == 0
    assert w.frames_rejected == 1 and "0x800" in (w.first_reject or "")
    for i in range(4):                                              # each producer's order kept
        mine = [int.from_bytes(r.data, "little") for r in records if r.arbitration_id == 0x181 + i]
        assert mine == list(range(500))


def test_writer_as_python_can_listener(tmp_path: Path) -> None:
    path = tmp_path / "bus.log"
    tx = can.Bus(interface="virtual", channel="canlog-test")
    rx = can.Bus(interface="virtual", channel="canlog-test")
    w = CanLogWriter(path, channel="vcan0")
    notifier = can.Notifier(rx, [w], timeout=0.05)
    try:
        for k in range(20):
            tx.send(can.Message(arbitration_id=0x200 + k, data=[k] * (k % 9), is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x18FF0001, data=b"\x01", is_extended_id=True))
        tx.send(can.Message(arbitration_id=0x705, is_remote_frame=True, dlc=1, is_extended_id=False))
        deadline = time.monotonic() + 5.0
        while w.frames_written < 22 and time.monotonic() < deadline:
            w.flush()
            time.sleep(0.005)
    finally:
        notifier.stop()                                             # stops (closes) the writer too
        tx.shutdown()
        rx.shutdown()
    records, stats = load_log(path)
    assert stats.frames == 22
    assert [r.arbitration_id for r in records[:20]] == [0x200 + k for k in range(20)]
    assert records[20].is_extended and records[20].arbitration_id == 0x18FF0001
    assert records[21].is_rtr and path.read_text().splitlines()[21].endswith(" 705#R1")
    assert all(r.channel == "canlog-test" for r in records)


def test_log2asc_reads_written_log(tmp_path: Path) -> None:
    log2asc = need_tool("log2asc", "can-utils")
    path = tmp_path / "run.log"
    recs = sample_records(60)
    write_with_writer(path, recs)
    out = tmp_path / "run.asc"
    subprocess.run([log2asc, "-I", str(path), "-O", str(out), "vcan0"], check=True, timeout=30)
    lines = out.read_text().splitlines()
    frame_lines = [ln for ln in lines if ln.strip() and ln.split()[0][0].isdigit()]
    assert len(frame_lines) == len(recs)
    rpdo = recs[1]                      # 201+ RPDO: controlword 0x000F + target position
    fields = frame_lines[1].split()
    assert fields[1:5] == ["1", f"{rpdo.arbitration_id:X}", "Rx", "d"]
    assert fields[5] == str(len(rpdo.data)) and fields[6:] == [f"{b:02X}" for b in rpdo.data]
    ext = frame_lines[3].split()
    assert ext[2] == f"{recs[3].arbitration_id:X}x"
    assert frame_lines[4].split()[4] == "r"
    # and our ASC reader reads log2asc's output back to the same frames (timestamps relative)
    back, stats = load_log(out)
    assert stats.frames == len(recs) and stats.bad_lines == 0
    assert [(r.arbitration_id, r.is_extended, r.is_rtr, r.data) for r in back] == \
        [(r.arbitration_id, r.is_extended, r.is_rtr, r.data) for r in recs]
    assert back[-1].timestamp == pytest.approx(recs[-1].timestamp - recs[0].timestamp, abs=2e-6)


def test_python_can_interop(tmp_path: Path) -> None:
    ours = tmp_path / "ours.log"
    recs = sample_records(30)
    write_with_writer(ours, recs)
    theirs = list(can.CanutilsLogReader(str(ours)))                 # python-can reads our file
    assert [(m.arbitration_id, bytes(m.data), m.is_remote_frame) for m in theirs] == \
        [(r.arbitration_id, r.data, r.is_rtr) for r in recs]
    pc = tmp_path / "pc.log"                                        # we read python-can's (with R/T)
    with can.CanutilsLogWriter(str(pc), channel="vcan0") as wr:
        for m in theirs:
            wr.on_message_received(m)
    back, stats = load_log(pc)
    assert stats.bad_lines == 0
    assert [(r.arbitration_id, r.data) for r in back] == [(r.arbitration_id, r.data) for r in recs]


def test_killed_writer_leaves_part_file(tmp_path: Path) -> None:
    path = tmp_path / "killed.log"
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(REPO)!r})
        from bridge.canlog import CanLogWriter
        w = CanLogWriter({str(path)!r}, channel="vcan0")
        for k in range(1000):
            w.log(10.0 + k * 1e-3, 0x181, k.to_bytes(4, "little"))
        w.flush()
        for k in range(1000, 1100):
            w.log(10.0 + k * 1e-3, 0x181, k.to_bytes(4, "little"))
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], timeout=60)
    assert proc.returncode == -signal.SIGKILL
    part = Path(str(path) + ".part")
    assert not path.exists() and part.exists()
    assert detect_format(part) == "candump"
    records, stats = load_log(part)
    assert stats.frames >= 1000                                     # every flushed frame survives
    assert [int.from_bytes(r.data, "little") for r in records] == list(range(stats.frames))


# --------------------------------------------------------------------------- tolerant candump reading

def test_candump_corruptions_counted(tmp_path: Path) -> None:
    good = [format_line(100.0 + k * 0.01, "vcan0", 0x181, bytes([k, 0, 0, 0, 0, 0])) for k in range(10)]
    lines: list[bytes] = [
        good[0].encode(),                                  # 1
        b"(100.010000) vcan0",                             # 2 truncated (no frame)
        good[1].encode(),                                  # 3
        b"(100.020000) vcan0 181#0G00",                    # 4 bad hex
        b"(100.020000) vcan0 181#0F0",                     # 5 bad hex (odd length)
        b"(100.030000) vcan0 1811#00",                     # 6 bad id (4 digits)
        b"(100.030000) vcan0 900#00",                      # 7 bad id (> 0x7FF)
        b"(100.040000) vcan0 181#000102030405060708",      # 8 bad length (9 bytes classic)
        b"(1O0.04) vcan0 181#00",                          # 9 bad timestamp
        b"\x00\xff\xfe garbage \x01\x02" + b"\x89PNG",     # 10 binary garbage
        b"",                                               # 11 blank (ignored)
        good[2].encode(),                                  # 12
        good[3].encode(),                                  # 13
        format_line(99.0, "vcan0", 0x182, b"\x01").encode(),  # 14 out of time order (kept)
        b"(100.050000) vcan0 20000004#0004000000000000",   # 15 error frame (counted)
        good[4].encode(),                                  # 16
        b"(100.06) vcan0 181#00 extra fields",             # 17 unparsable
        good[5].encode(),                                  # 18
        b"(100.070000) vcan0 181#01020",                   # 19 truncated: last line, no newline
    ]
    path = tmp_path / "bad.log"
    path.write_bytes(b"\n".join(lines))
    records, stats = load_log(path)
    assert stats.complete and stats.lines == 19
    assert dict(stats.bad) == {"truncated": 2, "bad_hex": 2, "bad_id": 2, "bad_length": 1,
                               "bad_timestamp": 1, "garbage": 1, "unparsable": 1}
    assert stats.first_bad == {"truncated": [2, 19], "bad_hex": [4, 5], "bad_id": [6, 7], "bad_length": [8],
                               "bad_timestamp": [9], "garbage": [10], "unparsable": [17]}
    assert stats.ignored == 1 and stats.error_frames == 1 and stats.out_of_order == 1
    assert stats.frames == len(records) == 7
    assert [r.arbitration_id for r in records] == [0x181] * 4 + [0x182] + [0x181] * 2  # file order
    assert records[4].timestamp == 99.0
    assert "bad_hex 2 (line 4, 5)" in stats.summary()


def test_candump_fd_rtr_and_final_line(tmp_path: Path) -> None:
    path = tmp_path / "fd.log"
    path.write_text("(1.000000) can0 7FF##1" + "AB" * 12 + "\n"
                    "(1.000001) can0 123#R3\n"
                    "(1.000002) can0 123#R9\n"                    # RTR DLC out of range
                    "(1.000003) can0 7FF##1" + "AB" * 9 + "\n"    # 9 bytes: not an FD length
                    "(1.000004) can0 12345678#1122334455667788_9\n"
                    "(1.000005) can0 080#\n")
    records, stats = load_log(path)
    assert [len(r.data) for r in records] == [12, 0, 8, 0]
    assert records[1].is_rtr and records[2].is_extended
    assert dict(stats.bad) == {"bad_length": 2} and stats.first_bad["bad_length"] == [3, 4]


# --------------------------------------------------------------------------- tolerant ASC reading

ASC_HEAD = "date Sun Dec 13 18:41:20 2026\nbase hex  timestamps absolute\nno internal events logged\n"


def test_asc_corruptions_counted(tmp_path: Path) -> None:
    body = [
        "Begin Triggerblock Sun Dec 13 18:41:20 2026",                     # 4
        "   0.000000 Start of measurement",                                # 5 event
        "   0.001000 1  181             Rx   d 6 37 06 00 00 00 00",       # 6 ok
        "   0.002000 1  181             Rx   d 8 37 06 00 00 00 00",       # 7 bad dlc (6 of 8)
        "   0.003000 1  181             Rx   d 2 37 06 00 00",             # 8 bad dlc (extra bytes)
        "   0.004000 1  18G             Rx   d 1 00",                      # 9 bad id
        "   0.005000 1  181             Rx   d 2 3Z 00",                   # 10 bad hex
        "   0.006000 1  181",                                              # 11 truncated
        "   0.007000 1  ErrorFrame",                                       # 12 error frame
        "\x00\x01\xff\xfe binary",                                         # 13 garbage
        "   0.008000 1  12345678x       Tx   d 1 AA  Length = 0 BitCount = 64",  # 14 ok, trailing
        "   0.000500 1  701             Rx   r 1",                         # 15 ok, out of order
        "   0.009000 CANFD   1 Rx        7FF       1 0 9 12 " + "01 " * 12 + "  130000  130  3000 0 0 0 0 0",  # 16
        "   0.010000 1  Statistic: D 0 R 0 XD 0 XR 0 E 0 O 0 B 0.00%",    # 17 event
        "End TriggerBlock",                                                 # 18
    ]
    path = tmp_path / "bad.asc"
    path.write_bytes((ASC_HEAD + "\n".join(body) + "\n").encode("latin-1"))
    records, stats = load_log(path)
    assert dict(stats.bad) == {"bad_dlc": 2, "bad_id": 1, "bad_hex": 1, "truncated": 1, "garbage": 1}
    assert stats.first_bad == {"bad_dlc": [7, 8], "bad_id": [9], "bad_hex": [10], "truncated": [11], "garbage": [13]}
    assert stats.error_frames == 1 and stats.out_of_order == 1 and stats.lines == 18
    assert [(r.arbitration_id, r.is_extended, r.is_rtr, len(r.data)) for r in records] == \
        [(0x181, False, False, 6), (0x12345678, True, False, 1), (0x701, False, True, 0), (0x7FF, False, False, 12)]
    assert records[0].data == bytes([0x37, 0x06, 0, 0, 0, 0]) and records[0].channel == "1"


def test_asc_decimal_base_and_relative_timestamps(tmp_path: Path) -> None:
    path = tmp_path / "dec.asc"
    path.write_text("date Sun Dec 13 18:41:20 2026\nbase dec  timestamps relative\n"
                    "   0.500000 1  385             Rx   d 2 255 16\n"
                    "   0.250000 2  1537            Rx   d 1 7\n")
    records, stats = load_log(path)
    assert stats.bad_lines == 0
    assert [(r.timestamp, r.channel, r.arbitration_id, r.data) for r in records] == \
        [(0.5, "1", 385, bytes([255, 16])), (0.75, "2", 1537, bytes([7]))]


# --------------------------------------------------------------------------- binary formats

def write_blf(path: Path, n: int) -> None:
    with can.BLFWriter(str(path)) as w:
        for k in range(n):
            w.on_message_received(can.Message(timestamp=1000.0 + k * 0.01, arbitration_id=0x181 + k % 16,
                                              data=k.to_bytes(4, "little") + b"\x00\x00", is_extended_id=False))


def test_blf_read_and_corruption(tmp_path: Path) -> None:
    n = 20000
    path = tmp_path / "run.blf"
    write_blf(path, n)
    records, stats = load_log(path)
    assert stats.complete and stats.corruption is None and stats.frames == n
    assert [int.from_bytes(r.data[:4], "little") for r in records[:5]] == [0, 1, 2, 3, 4]
    size = path.stat().st_size
    raw = bytearray(path.read_bytes())
    bad = tmp_path / "garbled.blf"                         # a mid-file blob over the containers
    raw[size // 2: size // 2 + 64] = b"\xde\xad\xbe\xef" * 16
    bad.write_bytes(bytes(raw))
    records, stats = load_log(bad)
    assert not stats.complete and stats.corruption and stats.frames < n
    assert stats.corruption_offset is not None and 0 < stats.corruption_offset <= size
    assert f"after frame {stats.frames}" in stats.corruption
    assert [int.from_bytes(r.data[:4], "little") for r in records] == list(range(stats.frames))
    cut = tmp_path / "cut.blf"                             # a copy cut short (run killed / disk full)
    cut.write_bytes(path.read_bytes()[: size * 2 // 3])
    records, stats = load_log(cut)
    assert not stats.complete and stats.frames < n and "truncated" in (stats.corruption or "")


def test_mf4_needs_its_extra(tmp_path: Path) -> None:
    path = tmp_path / "run.mf4"
    path.write_bytes(b"MDF     4.10    ")
    try:
        import asammdf  # noqa: F401
    except ImportError:
        with pytest.raises(UserError, match=r"run\.mf4: reading \.mf4 needs the asammdf package"):
            read_log(path)
    else:
        records, stats = load_log(path)
        assert stats.frames == 0 and stats.corruption


def test_open_errors(tmp_path: Path) -> None:
    with pytest.raises(UserError, match=r"nope\.log: no such CAN log file"):
        read_log(tmp_path / "nope.log")
    odd = tmp_path / "odd.bin"
    odd.write_bytes(b"\x01\x02 hello")
    with pytest.raises(UserError, match=r"odd\.bin: unknown CAN log format"):
        read_log(odd)
    assert os.path.exists(odd)


def test_writer_failure_is_reported(tmp_path: Path) -> None:
    w = CanLogWriter(tmp_path / "fail.log", channel="vcan0", flush_interval_s=0.01)
    w._file.close()                                     # the disk goes away under the writer thread
    w.log(1.0, 0x80)
    w._thread.join(timeout=5)
    assert w.error is not None
    with pytest.raises(RuntimeError, match="CAN log writer failed"):
        w.log(1.0, 0x80)
    with pytest.raises(UserError, match=r"fail\.log\.part: writing the CAN log failed"):
        w.close()
    assert not (tmp_path / "fail.log").exists()
