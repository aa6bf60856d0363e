"""Bus budget of one SYNC cycle: frame sizes, bus time per cycle, the 80 % gate on real buses only."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from bridge.busload import MAX_LOAD_REAL_BUS, bus_load, check_bus_load
from bridge.config import default_config_path, load_config
from bridge.errors import UserError

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)


def _config_with(tmp_path: Path, **bus: object):
    """The default config with some `bus:` keys changed, written to a temp file and loaded."""
    doc = yaml.safe_load(default_config_path().read_text())
    doc["bus"].update(bus)
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return load_config(path)


def _fixed():
    """The shipped config with 0x6085 written once (no RPDO2): the default maps of RPDO1, TPDO1, TPDO2."""
    import dataclasses

    cfg = load_config()
    return dataclasses.replace(cfg, drives={**cfg.drives, "quick_stop_decel": "fixed"})


def test_pdo_frames_are_95_and_115_bits() -> None:
    load = bus_load(load_config())
    for pdo in ("RPDO1", "TPDO1", "TPDO2"):
        assert load.pdo_frame_bits[pdo] == (95, 115), pdo
    assert load.pdo_frame_bits["SYNC"][0] == 55          # the counter byte (TPDO2 spread): 47 + 8·1
    assert load.pdo_frame_bits["heartbeat"][0] == 55
    plain = bus_load(load_config(), layouts=_layouts(spread=False))   # drives without the SYNC counter
    assert plain.pdo_frame_bits["SYNC"][0] == 47         # 0 data bytes: 47 + 8·0


def test_cycle_time_at_1_mbit_is_3_2_to_3_9_ms() -> None:
    load = bus_load(_fixed())
    assert load.bitrate == 1_000_000 and load.nodes == 16
    assert 3.2e-3 <= load.cycle_time_s < load.cycle_time_worst_s <= 3.95e-3
    # SYNC (with its counter) + 16 RPDO1 + 16 TPDO1 + 1.6 TPDO2 per cycle, counted from the maps
    assert load.cycle_bits == pytest.approx(55 + 32 * 95 + 1.6 * 95)
    assert load.cycle_bits_worst == pytest.approx(65 + 32 * 115 + 1.6 * 115)
    # TPDO2 spread by the SYNC counter: 2 of the 16 on the busiest SYNC
    assert load.peak_cycle_bits == pytest.approx(55 + 34 * 95)
    # without the counter every TPDO2 is due on the same 10th SYNC
    assert bus_load(_fixed(), layouts=_layouts(spread=False)).peak_cycle_bits == pytest.approx(47 + 48 * 95)


def test_load_fraction_at_10_ms_includes_heartbeats() -> None:
    load = bus_load(_fixed())
    assert load.sync_period_s == pytest.approx(0.010)
    # the design's 32–39 % for the PDOs, plus 17 one-byte heartbeats per 100 ms
    hb_nominal = 17 * 55 * 0.010 / 0.100
    assert load.heartbeat_bits == pytest.approx(hb_nominal)
    assert load.fraction == pytest.approx((load.cycle_bits + hb_nominal) / 10_000)
    assert 0.32 < load.fraction < load.fraction_worst < 0.41
    text = load.describe()
    assert "\n" not in text and "%" in text and "10 ms" in text


def test_load_scales_with_period_and_bitrate(tmp_path: Path) -> None:
    cfg = _fixed()   # (RPDO2 on every SYNC would be spread at 5 ms: test_quick_stop_decel_spread…)
    fast = bus_load(cfg, sync_period_s=0.005)
    slow = bus_load(cfg, sync_period_s=0.020)
    assert fast.fraction == pytest.approx(4 * slow.fraction, rel=0.05)   # heartbeats do not scale
    half = bus_load(_config_with(tmp_path, bitrate=500_000), rpdo2_every=1)   # (it would spread RPDO2)
    assert half.cycle_time_s == pytest.approx(2 * bus_load(load_config()).cycle_time_s)
    assert half.fraction == pytest.approx(2 * bus_load(load_config()).fraction)


def test_1_ms_sync_refused_on_a_real_bus() -> None:
    cfg = load_config()
    with pytest.raises(UserError) as err:
        check_bus_load(cfg, real_bus=True, sync_period_s=0.001)
    msg = str(err.value)
    assert "\n" not in msg
    assert "80 %" in msg and "1 ms" in msg
    assert "SYNC period" in msg and "more buses" in msg
    assert err.value.exit_code != 0


def test_1_ms_sync_reported_on_virtual() -> None:
    load = check_bus_load(load_config(), real_bus=False, sync_period_s=0.001)
    assert load.virtual
    assert load.fraction_worst > 1.0               # the same traffic would not fit a real bus
    assert "virtual" in load.describe()


def test_suggested_period_passes_the_gate() -> None:
    cfg = load_config()
    with pytest.raises(UserError) as err:
        check_bus_load(cfg, real_bus=True, sync_period_s=0.004)
    suggested_ms = float(str(err.value).split("at least ")[1].split(" ms")[0])
    ok = check_bus_load(cfg, real_bus=True, sync_period_s=suggested_ms / 1e3)
    assert ok.fraction_worst <= MAX_LOAD_REAL_BUS
    assert not ok.virtual
    # and 0.2 ms shorter is refused: the suggestion is the boundary, not a guess
    with pytest.raises(UserError):
        check_bus_load(cfg, real_bus=True, sync_period_s=(suggested_ms - 0.2) / 1e3)


def test_default_10_ms_passes_on_a_real_bus() -> None:
    load = check_bus_load(load_config(), real_bus=True)
    assert load.fraction_worst < MAX_LOAD_REAL_BUS


@pytest.mark.parametrize("bad", [0.0, -0.01, float("nan")])
def test_bad_sync_period_is_a_user_error(bad: float) -> None:
    with pytest.raises(UserError, match="SYNC period"):
        bus_load(load_config(), sync_period_s=bad)


def test_busiest_cycle_must_fit_in_the_period() -> None:
    cfg, plain = _fixed(), _layouts(spread=False)   # drives without the SYNC counter: TPDO2 all on one SYNC
    load = bus_load(cfg, sync_period_s=0.005, layouts=plain)
    # 5 ms keeps the average under 80 %, but the cycle with every TPDO2 due does not fit in 5 ms
    assert load.fraction_worst < MAX_LOAD_REAL_BUS < load.peak_cycle_time_worst_s / 0.005
    with pytest.raises(UserError, match="busiest cycle"):
        check_bus_load(cfg, real_bus=True, sync_period_s=0.005, layouts=plain)
    assert check_bus_load(cfg, real_bus=False, sync_period_s=0.005, layouts=plain).virtual
    # spread by the counter, the same drives fit
    spread = check_bus_load(cfg, real_bus=True, sync_period_s=0.005)
    assert spread.peak_cycle_time_worst_s < 0.8 * 0.005


def _layouts(tpdo_extra_bits: int = 0, aux_type: int = 10, spread: bool = True, decel: bool = False) -> dict:
    """Every node on a layout like the default one, TPDO1 longer by `tpdo_extra_bits` of a vendor
    object, TPDO2 sent every `aux_type`-th SYNC from the start value the master gives it where the bus
    runs the SYNC counter (`spread`), RPDO2 with 0x6085 where `decel`."""
    from drivers.pdo import NodeLayout, PdoMap, default_layout, sync_starts

    starts = sync_starts(range(1, 17), aux_type) if spread else {}
    out = {}
    for n in range(1, 17):
        d = default_layout(n, decel)
        tpdo = d.tpdo.entries + (((0x2100, 0, tpdo_extra_bits),) if tpdo_extra_bits else ())
        assert d.aux is not None
        out[n] = NodeLayout(n, d.rpdo, PdoMap(False, d.tpdo.n, d.tpdo.cob_id, d.tpdo.trans_type, tpdo),
                            PdoMap(False, d.aux.n, d.aux.cob_id, aux_type, d.aux.entries, starts.get(n, 0)),
                            d.decel)
    return out


def test_the_load_from_each_nodes_layout_is_the_default_load_for_the_default_maps() -> None:
    cfg = _fixed()
    a, b = bus_load(cfg), bus_load(cfg, layouts=_layouts())
    assert (a.cycle_bits, a.cycle_bits_worst, a.peak_cycle_bits, a.frames_per_cycle) == pytest.approx(
        (b.cycle_bits, b.cycle_bits_worst, b.peak_cycle_bits, b.frames_per_cycle))


def test_longer_fixed_maps_and_another_transmission_type_count() -> None:
    cfg = _fixed()
    base = bus_load(cfg)
    longer = bus_load(cfg, layouts=_layouts(tpdo_extra_bits=16))       # TPDO1 of 8 bytes: 111 bits
    assert longer.pdo_frame_bits["TPDO1"] == (111, 135)
    assert longer.cycle_bits == pytest.approx(base.cycle_bits + 16 * 16)
    every = bus_load(cfg, layouts=_layouts(aux_type=1, spread=False))   # TPDO2 on every SYNC
    assert every.cycle_bits == pytest.approx(47 + 48 * 95)


def test_the_gate_refuses_what_only_the_drives_own_maps_push_over_the_limit(tmp_path: Path) -> None:
    """The default maps fit a 6 ms SYNC at 1 Mbit/s on a real bus; TPDO1s of 8 bytes and TPDO2 on every
    SYNC do not: refused, with the same message as the first check."""
    cfg = _fixed()
    check_bus_load(cfg, real_bus=True, sync_period_s=0.006)
    with pytest.raises(UserError, match="above the 80 % limit"):
        check_bus_load(cfg, real_bus=True, sync_period_s=0.006, layouts=_layouts(tpdo_extra_bits=16, aux_type=1))


def test_the_quick_stop_deceleration_every_sync_adds_one_4_byte_rpdo_per_drive() -> None:
    """`drives.quick_stop_decel: per_cycle` (shipped): RPDO2 with 0x6085 (4 bytes: 79 bits, 95 worst
    case) from every drive on every SYNC, counted before configure and from the layouts after it."""
    from drivers.pdo import default_layout

    per, fixed = bus_load(load_config()), bus_load(_fixed())
    assert per.pdo_frame_bits["RPDO2"] == (79, 95)
    assert per.cycle_bits == pytest.approx(fixed.cycle_bits + 16 * 79)
    assert per.cycle_bits_worst == pytest.approx(fixed.cycle_bits_worst + 16 * 95)
    assert per.frames_per_cycle == pytest.approx(fixed.frames_per_cycle + 16)
    assert 0.45 < per.fraction < per.fraction_worst < 0.56
    assert bus_load(_fixed(), layouts=_layouts(decel=True)).cycle_bits == pytest.approx(per.cycle_bits)
    assert default_layout(1, decel=True).decel is not None


def test_quick_stop_decel_spread_where_every_sync_would_crowd_the_busiest_cycle() -> None:
    """16 drives on 2 buses at 4 ms: RPDO2 on every SYNC puts the busiest cycle of a bus at 70 %; spread
    over 2 SYNCs it is 60 % (worst-case stuffing: SYNC 65 + 8 × (115 + 115) + 4 × 95 + one TPDO2 115 =
    2400 bits of 4000), TPDO2 spread by the counter. At 10 ms on one bus nothing needs spreading."""
    from bridge.buslinks import links_of
    from bridge.busload import BUSIEST_TARGET, bus_loads, decel_every, decel_phases
    from bridge.demo import split_over_buses

    two = split_over_buses(load_config(), 2, "t")
    assert decel_every(two, sync_period_s=0.004) == 2
    assert decel_every(load_config()) == 1 and decel_every(_fixed(), sync_period_s=0.004) == 1
    for load in bus_loads(two, sync_period_s=0.004):
        assert load.decel_every == 2 and load.peak_cycle_bits_worst == 2400
        assert load.busiest_fraction_worst <= BUSIEST_TARGET + 1e-9
        link = next(x for x in links_of(two) if x.name == load.link)
        crowded = bus_load(two, sync_period_s=0.004, link=link, rpdo2_every=1)
        assert crowded.busiest_fraction_worst > 0.65
    ph = decel_phases(two, 2)
    assert sorted(ph[n] for n in range(9, 17)) == [0, 0, 0, 0, 1, 1, 1, 1]   # 4 of a bus per SYNC
