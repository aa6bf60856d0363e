"""The simulated drive's EDS: loadable by canopen.import_od, generated from the object table,
identity as in config/skatebot.yaml, every object of the default layout and its PDO defaults."""
from __future__ import annotations

from pathlib import Path

import canopen
import pytest
import yaml

from drivers import protocol as p
from drivers.sim import objects as ob

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

ROOT = Path(__file__).resolve().parent.parent
EDS = ROOT / "drivers" / "eds" / "cdpr_drive.eds"


def test_eds_loads_in_canopen_with_device_type_and_identity() -> None:
    od = canopen.import_od(str(EDS), 7)
    ident = yaml.safe_load((ROOT / "config" / "skatebot.yaml").read_text())["drives"]["expect_identity"]
    assert od[0x1000].default == 0x00020192
    assert od[0x1018][1].default == ident["vendor_id"]
    assert od[0x1018][2].default == ident["product_code"]
    assert od[0x1014].default == 0x87  # $NODEID resolved
    assert od[0x1800][1].default == 0x187 and od[0x1400][1].default == 0x207


def test_checked_in_eds_is_the_generated_one() -> None:
    assert EDS.read_text() == ob.eds_text(), "run: python -m drivers.sim.objects"


def test_all_design_objects_present() -> None:
    od = canopen.import_od(str(EDS), 1)
    wanted = [0x1000, 0x1005, 0x1006, 0x1010, 0x1016, 0x1017, 0x1018, 0x6040, 0x6041, 0x605A, 0x6060, 0x6061,
              0x6064, 0x6065, 0x6066, 0x6077, 0x607A, 0x607C, 0x607D, 0x6098, 0x6099, 0x60C2, 0x60F4, 0x603F, 0x6502]
    wanted += list(range(0x1400, 0x1404)) + list(range(0x1600, 0x1604)) + list(range(0x1800, 0x1804))
    wanted += list(range(0x1A00, 0x1A04))
    missing = [hex(i) for i in wanted if i not in od]
    assert not missing
    for name in ("Controlword", "Statusword", "Position actual value", "Target position"):
        assert od[name].pdo_mappable


def test_pdo_defaults_of_design() -> None:
    od = canopen.import_od(str(EDS), 1)

    def mapping(index: int) -> list[int]:
        return [od[index][s].default for s in range(1, od[index][0].default + 1)]

    assert mapping(0x1600) == [0x60400010, 0x607A0020]
    assert mapping(0x1A00) == [0x60410010, 0x60640020]
    assert mapping(0x1A01) == [0x60F40020, 0x60770010]
    assert od[0x1800][2].default == 1 and od[0x1801][2].default == 10 and od[0x1400][2].default == 1
    assert od[0x1802][1].default & p.COB_ID_INVALID and od[0x1401][1].default & p.COB_ID_INVALID
    assert od[0x6502].default == 0xA1


def test_every_mappable_entry_has_a_live_attribute() -> None:
    for key, e in ob.ENTRIES.items():
        if e.mappable:
            assert e.attr, key
            assert e.bits in (8, 16, 32), key
