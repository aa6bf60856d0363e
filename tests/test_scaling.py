"""A drive's polarity (0x607E) and factor group (0x608F/0x6091/0x6092) read and checked against the
YAML before anything is written (drivers/scaling.py): pure rules, then the start-up and `commission check`
against simulated drives set otherwise."""
from __future__ import annotations

import pytest

from bridge.assembly import master_settings
from bridge.config import load_config
from bridge.demo import SimRig
from drivers.errors import EdsError
from drivers.master import Master
from drivers.scaling import Expected, describe, missing_scaling, scaling_problems

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

WANT = Expected(counts_per_rev=131072, polarity=0)
GOOD = {(0x607E, 0): 0, (0x608F, 1): 131072, (0x608F, 2): 1, (0x6091, 1): 1, (0x6091, 2): 1,
        (0x6092, 1): 131072, (0x6092, 2): 1}


def test_the_drive_as_the_yaml_expects_it_passes() -> None:
    assert scaling_problems(3, GOOD, WANT) == []
    # a gearbox with the feed constant to match: one count is still one increment
    geared = {**GOOD, (0x608F, 1): 32768, (0x6091, 1): 4, (0x6092, 1): 131072}
    assert scaling_problems(3, geared, WANT) == []
    assert scaling_problems(3, {}, WANT) == []          # an EDS without any: nothing to check here


@pytest.mark.parametrize("change, expect", [
    ({(0x607E, 0): 0x80}, "node 3: 0x607E polarity 0x80, the YAML expects 0x00"),
    ({(0x607E, 0): 0x40}, "0x607E polarity 0x40"),
    ({(0x6092, 1): 65536}, "node 3: position factor 2 (0x608F 131072, 0x6091 1, 0x6092 65536)"),
    ({(0x608F, 1): 65536, (0x6092, 1): 65536},
     "65536 increments per screw revolution, the YAML's counts_per_rev is 131072"),
    ({(0x6091, 2): 0}, "0x6091 gear ratio is 1/0: not a position factor"),
])
def test_a_drive_that_would_scale_or_invert_a_count_is_named(change: dict, expect: str) -> None:
    problems = scaling_problems(3, {**GOOD, **change}, WANT)
    assert any(expect in p for p in problems), problems


def test_vendor_bits_of_0x607E_are_not_polarity() -> None:
    assert scaling_problems(3, {**GOOD, (0x607E, 0): 0x01}, WANT) == []
    assert scaling_problems(3, {**GOOD, (0x607E, 0): 0x80}, Expected(131072, polarity=0x80)) == []


def test_describe_and_what_an_eds_without_the_objects_leaves_unchecked() -> None:
    assert describe(GOOD) == "0x607E 0x00, 0x608F 131072/1, 0x6091 1/1, 0x6092 131072/1"

    class NoOd:
        file = "bare.eds"

        def var(self, index: int, sub: int = 0) -> None:
            return None
    lines = missing_scaling(NoOd())
    assert len(lines) == 2 and "0x607E polarity not in the EDS bare.eds" in lines[0] and "(unchecked)" in lines[1]


def _start(change: dict[int, dict[tuple[int, int], int]]) -> None:
    """Reset and configure 16 simulated drives, some with other OD values (`change`: node → values)."""
    cfg = load_config(None)
    with SimRig(cfg) as rig:
        for node, values in change.items():
            rig.net.drives[node].params.extra_defaults.update(values)
        rig.start()
        m = Master(rig.bus, master_settings(cfg, 0.01, rig.home_offsets), clock=rig.clock)
        try:
            m.reset_communication()
            m.configure()
        finally:
            m.close()


def test_start_up_reads_the_simulated_drives_scaling_and_passes() -> None:
    _start({})


def test_start_up_refuses_a_drive_with_another_feed_constant_or_polarity_before_any_write() -> None:
    with pytest.raises(EdsError) as e:
        _start({5: {(0x6092, 1): 65536}, 9: {(0x607E, 0): 0x80}})
    text = str(e.value)
    assert "node 5: position factor 2 " in text and "node 9: 0x607E polarity 0x80" in text
