"""Nothing the SYNC thread does waits for a stream: progress and the session's lines go through a
bounded queue to a display thread (bridge/display.py). A stderr nobody reads, a stopped terminal or a
write() that never returns cost the cycle nothing: the run completes (`result ok`, drives disabled,
the summary printed) and the end of the run waits for such a stream about a second at most."""
from __future__ import annotations

import fcntl
import io
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from bridge.config import load_config
from bridge.session import Progress, Session
from bridge.summary import format_summary
from bridge.trajectories import demo_stride
from tests.host_stall import host_stop, summary_row

ROOT = Path(__file__).resolve().parents[1]
T = 0.01


class BlockedStream:
    """A text stream whose write() waits until `release` is set (a stopped terminal, as a test double)."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.calls = 0
        self.text: list[str] = []

    def write(self, s: str) -> int:
        self.calls += 1
        self.release.wait()
        self.text.append(s)
        return len(s)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False


def _full_pipe() -> tuple[int, int]:
    """(read end, write end) of a pipe nobody reads, filled to the brim; the write end blocks again."""
    r, w = os.pipe()
    flags = fcntl.fcntl(w, fcntl.F_GETFL)
    fcntl.fcntl(w, fcntl.F_SETFL, flags | os.O_NONBLOCK)
    for size in (4096, 1):
        try:
            while True:
                os.write(w, b"x" * size)
        except BlockingIOError:
            pass
    fcntl.fcntl(w, fcntl.F_SETFL, flags)
    return r, w


def _within(fn, timeout_s: float):
    """fn() on a helper thread; (finished in time, its value)."""
    box: dict[str, object] = {}
    th = threading.Thread(target=lambda: box.setdefault("v", fn()), daemon=True)
    th.start()
    th.join(timeout_s)
    return not th.is_alive(), box.get("v")


# ------------------------------------------------------------------------------- the display queue

def test_put_never_waits_and_a_full_queue_drops_and_counts() -> None:
    from bridge.display import Display

    stream = BlockedStream()
    d = Display(stream, queue_size=4)
    assert d.put("first\n")
    deadline = time.monotonic() + 5
    while stream.calls == 0 and time.monotonic() < deadline:   # the display thread now waits in write()
        time.sleep(0.001)
    t0 = time.monotonic()
    ok = [d.put(f"line {i}\n") for i in range(10)]
    assert time.monotonic() - t0 < 0.05
    assert ok == [True] * 4 + [False] * 6 and d.dropped == 6
    t0 = time.monotonic()
    assert d.close(timeout_s=0.3) is False           # bounded: gives up on the blocked stream
    assert time.monotonic() - t0 < 0.8
    assert d.lost == 5                               # the text in write() and the 4 queued
    assert not d.put("after close\n") and d.dropped == 7
    stream.release.set()


def test_the_display_thread_writes_everything_in_order() -> None:
    from bridge.display import Display

    out = io.StringIO()
    d = Display(out)
    lines = [f"line {i}\n" for i in range(40)]
    for line in lines:
        assert d.put(line)
    assert d.close() is True
    assert out.getvalue() == "".join(lines) and d.written == 40 and d.dropped == d.lost == 0


def test_a_full_pipe_costs_the_display_thread_at_most_its_write_timeout() -> None:
    from bridge.display import Display, write_within

    r, w = _full_pipe()
    f = os.fdopen(w, "w")
    try:
        t0 = time.monotonic()
        assert write_within(f, "x\n", 0.2) is False
        assert 0.15 < time.monotonic() - t0 < 0.6
        d = Display(f, write_timeout_s=0.05)
        for i in range(5):
            assert d.put(f"line {i}\n")
        t0 = time.monotonic()
        d.close(timeout_s=1.0)
        assert time.monotonic() - t0 < 1.3 and d.lost == 5 and d.written == 0
        os.read(r, 65536)                            # someone reads again: writes go through
        assert write_within(f, "y\n", 0.2) is True
    finally:
        f.close()
        os.close(r)


def test_progress_on_a_blocked_stream_never_holds_the_caller() -> None:
    stream = BlockedStream()
    progress = Progress(stream, every_s=0.0, tty=False)

    def cycles() -> float:
        t0 = time.monotonic()
        for k in range(500):
            progress(k, k * T, 5.0, k * T)
        return time.monotonic() - t0
    try:
        done, spent = _within(cycles, 10.0)
        assert done, "Progress waited for the stream on the caller's (the cycle's) thread"
        assert spent < 0.5
        finished, _ = _within(progress.done, 3.0)
        assert finished
        assert progress.display.dropped > 400     # the queue took a few, the rest were counted
    finally:
        stream.release.set()


# -------------------------------------------------------------------------------- a whole session

@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


def test_a_session_with_a_blocked_stderr_completes(cfg) -> None:
    """Lockstep rig, progress every cycle into a write() that never returns: the same run as without."""
    from bridge.demo import SimRig

    traj = demo_stride(cfg, 3.0, T)
    stream = BlockedStream()
    progress = Progress(stream, every_s=0.0, tty=False)
    rig = SimRig(cfg)
    try:
        rig.start()
        sess = Session(cfg, rig.bus, period_s=T, clock=rig.clock, home_offsets=rig.home_offsets,
                       progress=progress, handle_signals=False)
        finished, result = _within(lambda: sess.run(traj), 120.0)
        if not finished:
            stream.release.set()
            pytest.fail("the session waited for a blocked progress stream")
        t0 = time.monotonic()
        progress.done()
        assert time.monotonic() - t0 < 1.5
    finally:
        stream.release.set()
        rig.close()
    assert result.exit_code == 0 and result.reason is None
    assert result.stats.missed_cycles == 0 and result.stats.cycles > 400
    assert re.search(r"result\s+ok", format_summary(result.summary, result.reason))
    for d in rig.net.drives.values():
        assert d.state.value == "switch on disabled"
    assert progress.display.dropped > 0


def _demo_with_a_full_stderr(out_dir: Path) -> tuple[int, str]:
    """`cdpr demo --duration 3` with stderr a full pipe nobody reads: (exit code, stdout)."""
    r, w = _full_pipe()
    try:
        return _demo_stdout(out_dir, stderr=w)
    finally:
        os.close(r)


DEMO_TIMEOUT_S = 150.0
#: runs after a first demo that stopped on a host stall: on a slowed CI host two in a row stopped on
#: `sync_stall` (5.7 periods, cycle work 14 ms mean at 10 ms); a stderr that blocked the cycle stops all three
HOST_STALL_RUNS = 2
#: `cdpr demo` as `tools.cli.main`, with Python's faulthandler writing every thread's stack to a file (not to
#: stderr, which may be the full pipe) DEMO_TIMEOUT_S - 5 s in, so that a demo that does not end says where
_DEMO_LAUNCHER = ("import faulthandler, sys\n"
                  "f = open(sys.argv[1], 'w')\n"
                  "faulthandler.dump_traceback_later(float(sys.argv[2]), file=f)\n"
                  "from tools.cli import main\n"
                  "sys.exit(main(sys.argv[3:]))\n")


class DemoHung(AssertionError):
    """`cdpr demo` did not end within DEMO_TIMEOUT_S; the message holds its threads' stacks."""


def _demo_stdout(out_dir: Path, *, stderr: Any) -> tuple[int, str]:
    """`cdpr demo --duration 3` with `stderr` (a descriptor, closed here, or DEVNULL): (exit code, stdout).
    DemoHung if it did not end within DEMO_TIMEOUT_S (killed), with where its threads were."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stacks = out_dir.parent / f"{out_dir.name}-stacks.txt"   # beside the output folder: not in what is checked
    proc = subprocess.Popen([sys.executable, "-c", _DEMO_LAUNCHER, str(stacks), str(DEMO_TIMEOUT_S - 5.0),
                             "demo", "--duration", "3", "--out", str(out_dir)],
                            stdout=subprocess.PIPE, stderr=stderr, cwd=ROOT)
    if isinstance(stderr, int) and stderr >= 0:
        os.close(stderr)
    try:
        out, _ = proc.communicate(timeout=DEMO_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        where = stacks.read_text() if stacks.is_file() else "(no stacks written)"
        raise DemoHung(f"cdpr demo did not end in {DEMO_TIMEOUT_S:g} s (stderr "
                       f"{'a full pipe nobody reads' if stderr is not subprocess.DEVNULL else 'discarded'}); "
                       f"output folder holds {sorted(f.name for f in out_dir.iterdir())}; its threads "
                       f"{DEMO_TIMEOUT_S - 5:g} s in:\n{where[:8000]}") from None
    return proc.returncode, out.decode()


def _missed(summary: str) -> int:
    """The `missed cycles` count of a demo's summary."""
    return _row(summary, "missed cycles")


def _cycles(summary: str) -> int:
    """The `cycles` count of a demo's summary."""
    return _row(summary, "cycles")


def _row(summary: str, row: str) -> int:
    n = summary_row(summary, row)
    assert n is not None, f"no `{row}` row in:\n{summary[-2000:]}"
    return n


def _noise_bound(base: int, cycles: int) -> int:
    """The missed cycles a demo with stderr full may have beside `base` with stderr read, in the same run:
    this host's noise (8-40 missed with stderr read) scaled, or a tenth of the cycles."""
    return max(3 * base + 20, cycles // 10)


def _refused_unseen(code: int, text: str) -> str | None:
    """Exit 1 and no summary on stdout: the demo's drive identification refused before the stride (on a
    slowed host: too few SYNCs in time), and its one line went to the full stderr, so it cannot be read."""
    return "identify refused (its line went to the full stderr)" if code == 1 and "summary" not in text else None


def test_a_user_error_with_a_full_stderr_ends_with_its_exit_code() -> None:
    """A user's mistake with stderr a full pipe nobody reads: the one line waits at most ERR_WAIT_S
    (bridge/display.py `err_line`) and is dropped, and `cdpr` ends with exit 2 (it used to wait on that
    pipe for ever)."""
    r, w = _full_pipe()
    try:
        p = subprocess.Popen([sys.executable, "-m", "tools.cli", "demo", "--sync-ms", "0"], stdout=subprocess.PIPE,
                             stderr=w, cwd=ROOT)
        os.close(w)
        try:
            p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()
            pytest.fail("cdpr demo --sync-ms 0 did not end with a stderr nobody reads")
        assert p.returncode == 2
    finally:
        os.close(r)


def test_demo_with_a_full_stderr_pipe_nobody_reads(tmp_path) -> None:
    """`cdpr demo` with stderr a full pipe that is never read: it ends, `result ok`, drives disabled. A host
    stall that stops it (tests/host_stall.py: the stop working, the threaded demo runs in real time) is said
    and the demo runs once more, twice at most (HOST_STALL_RUNS): the last must pass. Its missed cycles are
    judged against the same demo with stderr read; where they are over the bound, one more pair runs and is
    judged (the host's noise can change between the two runs of a pair: 74 against 14 once, cycle work
    6.8 ms mean, in CI). A first demo that does not end at all (seen once in CI, its output folder still
    empty: before it opened its logs, so before any SYNC) is said with where its threads were, and the demo
    runs once more."""
    from bridge.canlog import load_log

    try:
        code, text = _demo_with_a_full_stderr(tmp_path)
    except DemoHung as exc:   # seen once in CI, before the demo opened its logs: said with its stacks, once more
        print(f"test_display: {exc}\ntest_display: once more")
        tmp_path = tmp_path / "after-hang"
        code, text = _demo_with_a_full_stderr(tmp_path)
    for again in range(HOST_STALL_RUNS):   # a full stderr that stalled the cycle would stop every one of them
        stall = host_stop(code, text) or _refused_unseen(code, text)
        if not stall:
            break
        print(f"test_display: the demo stopped on a host stall ({stall}): once more")
        tmp_path = tmp_path / f"again{again}"
        code, text = _demo_with_a_full_stderr(tmp_path)
    assert code == 0, text
    assert re.search(r"result\s+ok", text), text
    missed = _missed(text)
    cycles = _cycles(text)
    assert cycles > 400, text
    if missed > 10:   # a slow or busy host misses cycles of its own: the same demo with stderr read, as the baseline
        base = _missed(_demo_stdout(tmp_path / "baseline", stderr=subprocess.DEVNULL)[1])
        print(f"test_display: {missed} missed cycles with stderr full, {base} with stderr read (the baseline)")
        if missed > _noise_bound(base, cycles):   # the host's noise may change between the two: one pair more
            code, text = _demo_with_a_full_stderr(tmp_path / "pair2")
            assert code == 0 and re.search(r"result\s+ok", text), text
            missed, cycles = _missed(text), _cycles(text)
            base = _missed(_demo_stdout(tmp_path / "baseline2", stderr=subprocess.DEVNULL)[1])
            print(f"test_display: once more: {missed} missed cycles with stderr full, {base} with stderr read")
            tmp_path = tmp_path / "pair2"
        assert missed <= _noise_bound(base, cycles), text
    records, _ = load_log(tmp_path / "demo.log")
    last_sw = {rec.arbitration_id - 0x180: int.from_bytes(rec.data[:2], "little") for rec in records
               if 0x181 <= rec.arbitration_id <= 0x190 and len(rec.data) >= 2}
    assert sorted(last_sw) == list(range(1, 17))
    assert all(sw & 0x4F == 0x40 for sw in last_sw.values()), {n: hex(v) for n, v in last_sw.items()}
    preop = max(i for i, rec in enumerate(records) if rec.arbitration_id == 0 and rec.data == b"\x80\x00")
    acks = {rec.arbitration_id - 0x580 for rec in records[preop:]
            if 0x581 <= rec.arbitration_id <= 0x590 and rec.data[:4] == b"\x60\x16\x10\x01"}
    assert acks == set(range(1, 17))                     # then 0x1016:1 cleared on every drive
