"""Fuzzing (tools/faults/fuzz.py, `cdpr faults fuzz`): a seeded run of about 20,000 random and mutated
frames and log lines through every frame decoder, a cycling master and every CAN-log reader lets no
exception escape; and hypothesis properties for the decoders a frame from the bus reaches first."""
from __future__ import annotations

import can
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tools.faults import fuzz

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

FRAMES = st.builds(fuzz.Frame, aid=st.integers(0, 0x7FF), data=st.binary(max_size=8))
ANY_FRAMES = st.builds(fuzz.Frame, aid=st.integers(0, 0x1FFFFFFF), data=st.binary(max_size=64), ext=st.booleans(),
                       rtr=st.booleans(), err=st.booleans())


def test_a_seeded_run_lets_nothing_escape() -> None:
    tallies = fuzz.run_all(1600, 2000, seed=20240, master_frames=2000, blf_frames=400)
    cases = sum(t.cases for t in tallies)
    assert cases >= 20_000
    assert {t.name for t in tallies} >= {"protocol classify", "NMT decode", "heartbeat decode", "EMCY decode",
                                         "error frame decode", "SDO client", "SDO server (sim)", "master dispatch",
                                         "TPDO decode (exchange)", "sim network (drives)", "running master",
                                         "CAN-log reader: candump", "CAN-log reader: asc", "CAN-log reader: blf"}
    escaped = {t.name: dict(t.escaped) for t in tallies if t.escaped}
    assert escaped == {}, escaped
    by = {t.name: t for t in tallies}
    # rejections are counted by kind, and every kind is exercised
    assert by["SDO client"].outcomes["ignored (no transfer, short or stale)"] > 0
    assert any(k.startswith("finished: aborted") for k in by["SDO client"].outcomes)
    assert by["TPDO decode (exchange)"].outcomes["malformed"] > 0
    assert by["CAN-log reader: candump"].outcomes["bad line: bad_hex"] > 0
    assert by["CAN-log reader: asc"].outcomes["frames"] > 0
    assert "0 exceptions escaped" in fuzz.report(tallies)


def test_the_generator_is_deterministic() -> None:
    a = [str(f) for f in fuzz.FrameGen(7).frames(500)]
    b = [str(f) for f in fuzz.FrameGen(7).frames(500)]
    assert a == b and len(set(a)) > 400


@settings(max_examples=300, deadline=None)
@given(st.lists(ANY_FRAMES, max_size=20))
def test_master_dispatch_takes_any_frame(frames) -> None:
    from drivers.events import SteppedClock

    clock = SteppedClock(0.0)
    m = fuzz._master(fuzz._NullBus(), clock)
    try:
        for f in frames:
            clock.advance(0.001)
            m._dispatch(f.message(), clock.now())
            m._service(clock.now())
    finally:
        m.close()


@settings(max_examples=300, deadline=None)
@given(st.lists(FRAMES, max_size=60), st.integers(0, 59))
def test_the_exchange_takes_any_tpdo(frames, cut) -> None:
    from drivers.cycle import CyclicExchange
    from drivers.events import EventStream

    bus = fuzz._ScriptBus()
    nodes = tuple(range(1, 17))
    cx = CyclicExchange(bus, nodes, {n: (-2**31, 2**31 - 1) for n in nodes}, lambda msg, now: None, EventStream())
    msgs: list[can.Message | None] = [fuzz.Frame(0x180 + (f.aid % 16) + 1 if f.aid % 3 else f.aid, f.data).message()
                                      for f in frames]
    msgs.insert(min(cut, len(msgs)), None)
    bus.queue = msgs
    res = cx.exchange(np.full(16, 0x0F, dtype=np.int64), np.zeros(16, dtype=np.int64), 0.01)
    assert res.positions.shape == (16,)
    cx.close()


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=10), max_size=12))
def test_the_sdo_client_takes_any_answer(answers) -> None:
    from drivers.events import SteppedClock
    from drivers.sdo import SdoEngine

    eng = SdoEngine(lambda cob, data: None, SteppedClock(0.0))
    eng.download(5, 0x1018, 1, bytes(range(12)))
    eng.upload(5, 0x6041, 0)
    for a in answers:
        eng.on_frame(5, a)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.text(alphabet=st.characters(min_codepoint=0, max_codepoint=255), max_size=80), max_size=30))
def test_the_text_readers_take_any_line(tmp_path_factory, lines) -> None:
    from bridge.canlog import read_log

    d = tmp_path_factory.mktemp("lines")
    for suffix, kind in ((".log", "candump"), (".asc", "asc")):
        path = d / f"x{suffix}"
        path.write_text("\n".join(s.replace("\n", " ") for s in lines), encoding="latin-1", errors="replace")
        records, stats = read_log(path, kind)
        n = sum(1 for _ in records)
        assert stats.complete and n == stats.frames
