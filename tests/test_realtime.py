"""drivers.realtime: SCHED_FIFO requests for the cycle and simulator threads, refusals reported, not raised."""
from __future__ import annotations

import os
import threading

import pytest

from drivers import realtime
from drivers.realtime import check_priority, fifo, set_fifo


def fifo_permitted() -> bool:
    """Whether this process may use SCHED_FIFO, asked of the OS directly in a throwaway thread."""
    box = {"ok": False}

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            box["ok"] = True
        except (OSError, AttributeError):
            pass

    th = threading.Thread(target=probe)
    th.start()
    th.join(5)
    return box["ok"]


linux_only = pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no sched_getscheduler on this OS")


@pytest.mark.parametrize("bad", [-1, 99, 2.5, True, "10"])
def test_priority_out_of_range_is_refused_with_its_name(bad: object) -> None:
    with pytest.raises(ValueError, match=r"cycle rt priority: must be an integer 0 \(off\) to 98"):
        check_priority(bad, "cycle rt priority")


def test_priority_zero_asks_for_nothing() -> None:
    st = set_fifo(0)
    assert not st.granted and "off" in st.note


def test_a_refusal_is_a_status_not_an_exception(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(realtime.os, "sched_setscheduler", refuse)
    with fifo(20) as st:
        assert not st.granted
        assert "not permitted" in st.note and "CAP_SYS_NICE" in st.note


@linux_only
def test_fifo_block_restores_the_threads_policy() -> None:
    """Granted or not (root or not), the thread leaves the block with the policy it entered with, and
    inside it runs SCHED_FIFO exactly when the status says so."""
    box: dict[str, object] = {}

    def body() -> None:  # a fresh thread: the test runner's own thread keeps its policy whatever happens
        before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        with fifo(5) as st:
            box["inside"] = os.sched_getscheduler(0)
            box["granted"] = st.granted
        box["before"], box["after"] = before, (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)

    th = threading.Thread(target=body)
    th.start()
    th.join(5)
    assert box["after"] == box["before"]
    assert (box["inside"] == os.SCHED_FIFO) == box["granted"]
    print(f"SCHED_FIFO granted here: {box['granted']}")


@pytest.mark.parametrize("priority", [0, 5])
def test_the_cycle_reports_its_scheduling(priority: int) -> None:
    """A lockstep run at `priority`: the cycle thread's scheduling ends up in RunStats and the summary row
    (granted or refused, never an exception), and the calling thread leaves with its policy unchanged."""
    from bridge.config import load_config
    from bridge.demo import run_on_rig
    from bridge.summary import format_summary
    from bridge.trajectories import demo_stride

    cfg = load_config(None)
    before = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    result, _, _ = run_on_rig(cfg, demo_stride(cfg, 3.0, 0.01), handle_signals=False, rt_priority=priority)
    assert result.reason is None and result.stats is not None
    note = result.stats.rt_note
    if priority == 0:
        assert note == "normal scheduling: real-time priority off"
    elif fifo_permitted():
        assert note == "SCHED_FIFO 5"
    else:
        assert note.startswith("normal scheduling: SCHED_FIFO 5 not permitted"), note
    assert f"({note})" in format_summary(result.summary, None)
    if before is not None:
        assert os.sched_getscheduler(0) == before
