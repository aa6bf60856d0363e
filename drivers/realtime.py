"""Real-time scheduling for the threads that keep the SYNC cycle: SCHED_FIFO on Linux, if permitted.

A cycle thread at normal priority shares its core with every other process; under load its wake-up
at the SYNC deadline can be late by milliseconds. SCHED_FIFO (as ros2_control's realtime tools ask
for) puts it ahead of all normal threads. It needs CAP_SYS_NICE or an rtprio limit
(`/etc/security/limits.conf`: `@cdpr - rtprio 50`); without one the request is refused and the thread
runs at normal priority, said in one line. The policy is per thread (Linux: pid 0 = calling thread)
and `fifo()` restores the previous one, so only the cyclic phase runs real-time.
"""
from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

MAX_PRIORITY = 98   # 99 is left to the kernel's own watchdog threads
DEFAULT_RT_PRIORITY = 20   # `cdpr run/demo/sim --rt-priority`: below the kernel's IRQ threads (50)


@dataclass(frozen=True)
class RtStatus:
    """The outcome of a request: the priority granted (0 = normal scheduling) and a one-line note."""

    priority: int
    note: str

    @property
    def granted(self) -> bool:
        """True when the thread runs SCHED_FIFO."""
        return self.priority > 0


def check_priority(priority: int, where: str = "rt priority") -> int:
    """`priority` if it is 0 (off) or 1..MAX_PRIORITY; ValueError naming `where` otherwise."""
    if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= MAX_PRIORITY:
        raise ValueError(f"{where}: must be an integer 0 (off) to {MAX_PRIORITY}, got {priority!r}")
    return priority


def set_fifo(priority: int) -> RtStatus:
    """SCHED_FIFO at `priority` for the calling thread (sched_setscheduler(2)); 0 asks for nothing.
    Never raises for a refusal: the status says what was granted and why not."""
    check_priority(priority)
    if priority == 0:
        return RtStatus(0, "normal scheduling: real-time priority off")
    if not hasattr(os, "sched_setscheduler"):
        return RtStatus(0, "normal scheduling: this OS has no SCHED_FIFO")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return RtStatus(0, f"normal scheduling: SCHED_FIFO {priority} not permitted (needs CAP_SYS_NICE or an "
                           "rtprio limit)")
    except OSError as exc:
        return RtStatus(0, f"normal scheduling: SCHED_FIFO {priority} refused ({exc.strerror})")
    return RtStatus(priority, f"SCHED_FIFO {priority}")


@contextmanager
def fifo(priority: int) -> Iterator[RtStatus]:
    """`set_fifo(priority)` for the duration of the block, then the thread's previous policy back."""
    saved = None
    if priority and hasattr(os, "sched_getscheduler"):
        saved = (os.sched_getscheduler(0), os.sched_getparam(0))
    status = set_fifo(priority)
    try:
        yield status
    finally:
        if status.granted and saved is not None:
            try:
                os.sched_setscheduler(0, saved[0], saved[1])
            except OSError:
                pass  # lowering one's own priority is always allowed; nothing sensible to do otherwise
