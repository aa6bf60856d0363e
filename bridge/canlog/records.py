"""The CAN-log vocabulary every module of the package shares: a frame record (`CanRecord`), the
readers' counts (`LogStats`), the candump `-l` line format, and the SocketCAN id flags."""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, NamedTuple

CAN_ERR_FLAG = 0x20000000        # SocketCAN error-frame flag, as candump prints it in the id
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
FIRST_BAD_KEPT = 5               # line numbers kept per bad-line reason
#: frames queued and not yet written beyond which the writer cannot keep up (≈ 4 s of a 16-drive bus
#: at a 10 ms SYNC, ≈ 5 MB): a run must not go on without its record
MAX_BACKLOG_FRAMES = 20_000
_HEX = "0123456789ABCDEFabcdef"


class CanRecord(NamedTuple):
    """One CAN frame read from a log (data frames and RTRs; error frames are only counted)."""

    timestamp: float
    channel: str
    arbitration_id: int
    is_extended: bool
    is_rtr: bool
    data: bytes


@dataclass
class LogStats:
    """What reading a log found; filled while the iterator runs, final once it is exhausted."""

    path: str
    format: str
    lines: int = 0                  # text lines read (binary formats: 0)
    frames: int = 0                 # records yielded
    ignored: int = 0                # blank, header and event lines (not errors)
    error_frames: int = 0           # CAN error frames, counted and not yielded
    out_of_order: int = 0           # frames earlier than a frame before them (kept in file order)
    bad: Counter[str] = field(default_factory=Counter)            # reason → lines skipped
    first_bad: dict[str, list[int]] = field(default_factory=dict)  # reason → first line numbers
    corruption: str | None = None   # binary formats: where and why reading stopped early
    corruption_offset: int | None = None  # byte offset of that point, where known
    complete: bool = False          # the iterator reached the end of the file

    @property
    def bad_lines(self) -> int:
        """Total lines skipped as bad, all reasons."""
        return sum(self.bad.values())

    def _bad(self, reason: str, lineno: int) -> None:
        self.bad[reason] += 1
        first = self.first_bad.setdefault(reason, [])
        if len(first) < FIRST_BAD_KEPT:
            first.append(lineno)

    def summary(self) -> str:
        """One line: frames read and everything skipped, with the first bad line numbers."""
        parts = [f"{self.path}: {self.frames} frames"]
        if self.lines:
            parts.append(f"{self.lines} lines")
        if self.bad:
            detail = ", ".join(f"{r} {n} (line {', '.join(map(str, self.first_bad.get(r, [])))})"
                               for r, n in sorted(self.bad.items()))
            parts.append(f"{self.bad_lines} bad lines skipped: {detail}")
        if self.out_of_order:
            parts.append(f"{self.out_of_order} out of time order (kept)")
        if self.error_frames:
            parts.append(f"{self.error_frames} error frames")
        if self.corruption:
            parts.append(f"stopped early: {self.corruption}")
        return "; ".join(parts)


# =========================================================================== formatting

def format_frame(arbitration_id: int, data: bytes = b"", *, is_extended: bool = False, is_rtr: bool = False,
                 is_fd: bool = False, fd_flags: int = 0, is_error: bool = False, dlc: int | None = None) -> str:
    """The frame field of a candump line: `201#0F00`, `12345678#R`, `123#R3`, `7FF##1AABB`."""
    if is_error:
        cid = f"{(arbitration_id & CAN_EFF_MASK) | CAN_ERR_FLAG:08X}"
    elif is_extended:
        if not 0 <= arbitration_id <= CAN_EFF_MASK:
            raise ValueError(f"extended CAN id 0x{arbitration_id:X} out of range")
        cid = f"{arbitration_id:08X}"
    else:
        if not 0 <= arbitration_id <= CAN_SFF_MASK:
            raise ValueError(f"standard CAN id 0x{arbitration_id:X} out of range (use is_extended)")
        cid = f"{arbitration_id:03X}"
    if is_fd:
        if len(data) not in FD_LENGTHS:
            raise ValueError(f"CAN FD length {len(data)} is not a valid FD length")
        return f"{cid}##{fd_flags & 0xF:X}{data.hex().upper()}"
    if is_rtr:
        n = len(data) if dlc is None else dlc
        if not 0 <= n <= 8:
            raise ValueError(f"RTR DLC {n} out of range 0..8")
        return f"{cid}#R{n:X}" if n else f"{cid}#R"
    if len(data) > 8:
        raise ValueError(f"classic CAN frame with {len(data)} data bytes (max 8; use is_fd)")
    return f"{cid}#{data.hex().upper()}"


def format_timestamp(timestamp: float) -> str:
    """candump's `(%010llu.%06llu)`, rounded to the microsecond."""
    if not (math.isfinite(timestamp) and timestamp >= 0):
        raise ValueError(f"timestamp {timestamp} is not a finite time >= 0")
    sec, usec = divmod(round(timestamp * 1_000_000), 1_000_000)
    return f"({sec:010d}.{usec:06d})"


def format_line(timestamp: float, channel: str, arbitration_id: int, data: bytes = b"", **flags: Any) -> str:
    """One candump `-l` line, without its newline."""
    return f"{format_timestamp(timestamp)} {channel} {format_frame(arbitration_id, data, **flags)}"
