"""TPDO2 spread over its cycles by the SYNC counter (0x1019, 0x18xx:6), only on a bus whose drives all
take it; RPDO2 (the quick-stop deceleration) spread where a short period would crowd the busiest cycle,
and the drives' own stop measured with the older values that leaves."""
from __future__ import annotations

import dataclasses
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest

from bridge.assembly import master_settings
from bridge.config import load_config
from bridge.demo import SimRig, split_over_buses
from bridge.quickstop import follow_decels, stale_decels
from drivers.master import Master
from drivers.pdo import phases, sync_starts

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

TPDO2_IDS = range(0x281, 0x291)
RPDO2_IDS = range(0x301, 0x311)


def _sniffed(bus) -> list[tuple[str, int, bytes]]:
    out = []
    while (msg := bus.recv(0.0)) is not None:
        out.append((str(msg.channel), msg.arbitration_id, bytes(msg.data)))
    return out


def _per_sync(frames: list[tuple[str, int, bytes]], ids: range) -> dict[str, list[Counter]]:
    """Per bus: for each SYNC seen on it, the frames of `ids` between it and the next, by id."""
    out: dict[str, list[Counter]] = defaultdict(list)
    for ch, cob, _ in frames:
        if cob == 0x080:
            out[ch].append(Counter())
        elif cob in ids and out[ch]:
            out[ch][-1][cob] += 1
    return out


def _run(cfg, cycles: int, *, vendor: str = "cdpr", settings=None, answered=None, decels: bool = False):
    """Configure, start and hold `cycles` SYNC cycles on a lockstep rig (with `decels`, each cycle also
    hands every drive a quick-stop deceleration, as the bridge's cycle does); (master, frames sniffed)."""
    with SimRig(cfg, vendor=vendor) as rig:
        sniff = rig.other_bus()
        rig.start()
        m = Master(rig.bus, settings or master_settings(cfg, 0.01, rig.home_offsets), clock=rig.clock)
        if answered is not None:
            m._answered = answered(m._answered)   # type: ignore[method-assign]  # the probe wrapped: a drive that does not answer
        try:
            m.configure()
            m.start()
            _sniffed(sniff)
            for _ in range(cycles):
                if decels:
                    m.exchange(m.controlwords, m.hold, decels=[1000] * len(m.nodes))
                    rig.clock.sleep(0.01)
                else:
                    m.hold_cycle()
            return m, _sniffed(sniff)
        finally:
            m.close()
            sniff.shutdown()


def test_one_bus_runs_the_counter_and_spreads_tpdo2_over_its_10_syncs() -> None:
    m, frames = _run(load_config(), 40)
    assert m.sync_overflow == 10 and m.counted_buses == [True]
    syncs = [d for _, c, d in frames if c == 0x080]
    assert all(len(d) == 1 for d in syncs)
    counters = [d[0] for d in syncs]
    assert sorted(set(counters)) == list(range(1, 11))
    assert all(b == a % 10 + 1 for a, b in zip(counters, counters[1:]))
    cycles = _per_sync(frames, TPDO2_IDS)[next(iter(_per_sync(frames, TPDO2_IDS)))][12:]   # after every drive started
    assert max(sum(c.values()) for c in cycles) == 2          # 16 drives over 10 SYNCs (all on one before)
    sent = Counter(cob for c in cycles[:20] for cob in c.elements())
    assert sent == Counter({cob: 2 for cob in TPDO2_IDS})      # each still every 10th SYNC


def test_drives_without_the_counter_get_plain_syncs_and_tpdo2_all_together(tmp_path: Path) -> None:
    """The second vendor's drive has no 0x1019: the bus keeps SYNC without a data byte (a drive that
    expects none may take one with it as malformed), and no start value is written."""
    from other_vendor import other_vendor_config

    cfg = load_config(other_vendor_config(tmp_path))
    m, frames = _run(cfg, 25, vendor="other")
    assert m.sync_overflow == 0 and m.counted_buses == [False]
    assert all(len(d) == 0 for _, c, d in frames if c == 0x080)
    assert not any(w.index == 0x1019 or (w.index == 0x1801 and w.sub == 6) for p in m.plans.values() for w in p.writes)
    per = next(iter(_per_sync(frames, TPDO2_IDS).values()))
    assert max(sum(c.values()) for c in per) == 16


def test_a_bus_with_one_drive_that_lacks_it_runs_without_the_other_bus_with(tmp_path: Path) -> None:
    """Two buses; node 12 (bus 2) does not answer 0x1019: bus 1 runs the counter, bus 2 gets plain SYNCs.
    RPDO2 spread over 2 SYNCs (as a short period would ask): 4 of a bus's 8 on each, each every 2nd."""
    cfg = split_over_buses(load_config(), 2, "sc")

    def lacking(real):
        return lambda keys: {k for k in real(keys) if not (k[0] == 12 and k[1] == 0x1019)}

    with SimRig(cfg) as rig:   # the settings need the rig's home offsets
        settings = dataclasses.replace(master_settings(cfg, 0.01, rig.home_offsets), decel_every=2)
    m, frames = _run(cfg, 30, settings=settings, answered=lacking, decels=True)
    assert m.counted_buses == [True, False] and m.sync_overflow == 10
    assert set(m.sync_starts) == set(range(1, 9))
    chans = sorted({ch for ch, _, _ in frames})
    sync_len = {ch: {len(d) for c2, c, d in frames if c == 0x080 and c2 == ch} for ch in chans}
    assert sync_len == {chans[0]: {1}, chans[1]: {0}}
    for ch, cycles in _per_sync(frames, RPDO2_IDS).items():
        assert m.cycle.decel_every == 2
        body = cycles[2:-1]
        assert {sum(c.values()) for c in body} == {4}
        pair = Counter(cob for c in body[:2] for cob in c.elements())
        assert sorted(pair.values()) == [1] * 8, ch


def test_phases_and_start_values_spread_a_bus_in_id_order() -> None:
    assert sync_starts([9, 3, 5], 10) == {3: 1, 5: 2, 9: 3}
    assert phases([4, 1, 2, 3, 5], 2) == {1: 0, 2: 1, 3: 0, 4: 1, 5: 0}
    assert sync_starts(range(1, 17), 10)[11] == 1          # 16 drives over 10: two start together


def test_stale_decels_hold_the_value_of_their_last_send() -> None:
    rng = np.random.default_rng(3)
    v = rng.normal(0.0, 100.0, (40, 16))
    amax = np.full(16, 5000.0)
    fresh, t_fresh = follow_decels(v, amax)
    d1, t1 = stale_decels(v, amax, 0, 40, 1, np.zeros(16, dtype=np.int64))
    assert np.allclose(d1, fresh) and np.allclose(t1, t_fresh)
    phase = np.arange(16) % 3
    d3, t3 = stale_decels(v, amax, 10, 40, 3, phase)
    for k in range(10, 40):
        for j in range(16):
            last = k - (k - phase[j]) % 3
            assert d3[k - 10, j] == pytest.approx(fresh[last, j])
    assert np.allclose(t3[:, 0], np.max(np.abs(v[10:40]) / d3, axis=1))
