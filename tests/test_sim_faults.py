"""Each injectable fault does what it says (stepped clock, virtual bus), and FaultSpec's text form."""
from __future__ import annotations

import pytest

from drivers import cia402 as c, protocol as p, sdo_codec as sc
from drivers.cia402 import State
from drivers.sim import FaultSpec
from drivers.sim.testing import Rig, default_params

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)


@pytest.fixture
def rig():
    r = Rig(default_params(range(1, 5)))
    r.frames()
    for n in r.drives:
        r.drives[n].heartbeat_ms = 100
        r.drives[n].mode = r.drives[n].mode_display = 8
    r.nmt(p.NmtCommand.START)
    pos = {n: d.position_actual for n, d in r.drives.items()}
    r.sync({n: (0x06, pos[n]) for n in pos})
    r.sync({n: (0x0F, pos[n]) for n in pos})
    assert all(d.state is State.OPERATION_ENABLED for d in r.drives.values())
    r.pos = pos
    yield r
    r.close()


def cycle(r: Rig, n: int = 1) -> list[tuple[int, bytes]]:
    out = []
    for _ in range(n):
        out += r.sync({k: (0x0F, v) for k, v in r.pos.items()})
    return out


def test_parse_and_format() -> None:
    f = FaultSpec.parse("node=3,kind=emcy,code=0x8611,at=2.5")
    assert (f.node, f.kind, f.code, f.at) == (3, "emcy", 0x8611, 2.5)
    assert FaultSpec.parse(str(f)) == f
    assert FaultSpec.parse("kind=hb_stop").kind == "heartbeat_stop" and FaultSpec.parse("kind=hb_stop").node is None
    assert FaultSpec.parse("node=1,kind=jump,counts=-500").counts == -500
    assert FaultSpec.parse("node=1,kind=silence,for=0.5").duration == 0.5


@pytest.mark.parametrize("text,needle", [
    ("", "empty"), ("node=3", "kind= is missing"), ("kind=melt", "kind='melt' unknown"),
    ("kind=stuck,node=200", "node=200"), ("kind=stuck,colour=red", "unknown key 'colour'"),
    ("kind=emcy,code=zz", "code='zz' is not an integer"), ("kind=jump", "counts=N"),
    ("kind=slow_sdo", "ms=N"), ("kind=stuck,at=-1", "at='-1'"), ("kind=stuck,kind=emcy", "twice"),
    ("kind", "not key=value"), ("kind=emcy,code=0x10000", "16 bits"),
])
def test_parse_errors_name_the_problem(text: str, needle: str) -> None:
    with pytest.raises(ValueError, match="fault spec") as err:
        FaultSpec.parse(text)
    assert needle in str(err.value)


def test_heartbeat_stop(rig: Rig) -> None:
    rig.frames()
    rig.step(0.25)
    assert any(cob == 0x702 for cob, _ in rig.frames())
    rig.net.inject("node=2,kind=heartbeat_stop")
    rig.step(0.5)
    cobs = [cob for cob, _ in rig.frames()]
    assert 0x702 not in cobs and 0x701 in cobs


def test_emcy_any_code_faults_drive(rig: Rig) -> None:
    rig.frames()
    rig.net.inject("node=3,kind=emcy,code=0x4310")
    emcy = [p.decode_emcy(d) for cob, d in rig.frames() if cob == 0x083]
    assert [e.code for e in emcy] == [0x4310]
    assert rig.drives[3].state in (State.FAULT, State.FAULT_REACTION_ACTIVE)
    replies = rig.tpdo1(cycle(rig))
    assert c.decode_statusword(replies[3][0]) is State.FAULT
    assert c.decode_statusword(replies[1][0]) is State.OPERATION_ENABLED


def test_stuck_axis_stays_and_following_error_follows(rig: Rig) -> None:
    d = rig.drives[1]
    d.following_error_window = 13107
    rig.net.inject("node=1,kind=stuck")
    before = d.position_actual
    codes = []
    for _ in range(20):
        rig.pos[1] += 20000
        codes += [p.decode_emcy(x).code for cob, x in cycle(rig) if cob == 0x081]
    assert d.position_actual == before
    assert codes[:1] == [p.EMCY_FOLLOWING_ERROR]


def test_position_jump_shows_in_next_tpdo(rig: Rig) -> None:
    before = rig.tpdo1(cycle(rig))[4][1]
    rig.net.inject("node=4,kind=jump,counts=50000")
    after = rig.tpdo1(cycle(rig))[4][1]
    assert after - before > 0.5 * 50000  # the lag pulls it back over τ, but the glitch is seen
    assert rig.drives[4].encoder_offset == 50000


def test_reboot_sends_bootup_and_loses_state(rig: Rig) -> None:
    rig.frames()
    rig.net.inject("node=2,kind=reboot")
    assert (0x702, b"\x00") in rig.frames()
    d = rig.drives[2]
    assert d.nmt is p.NmtState.PREOPERATIONAL and d.state is State.SWITCH_ON_DISABLED and d.mode == 0
    assert 2 not in rig.tpdo1(cycle(rig))


def test_silence_no_tpdos_then_back_after_for(rig: Rig) -> None:
    rig.net.inject("node=3,kind=silence,for=0.05")
    replies = rig.tpdo1(cycle(rig))
    assert 3 not in replies and set(replies) == {1, 2, 4}
    cycle(rig, 6)
    assert 3 in rig.tpdo1(cycle(rig))


def test_slow_sdo_answers_after_delay(rig: Rig) -> None:
    rig.net.inject("node=1,kind=slow_sdo,ms=50")
    rig.frames()
    rig.send(p.sdo_rx_cob_id(1), sc.upload_request(0x1000, 0))
    rig.step(0.04)
    assert not [x for x in rig.frames() if x[0] == 0x581]
    rig.step(0.02)
    assert [x[0] for x in rig.frames() if x[0] == 0x581] == [0x581]


def test_scheduled_fault_fires_at_its_time(rig: Rig) -> None:
    rig.net.t0 = rig.clock()
    rig.net.schedule(FaultSpec.parse("node=4,kind=emcy,code=0x8611,at=0.1"))
    cycle(rig, 5)
    assert rig.drives[4].state is State.OPERATION_ENABLED
    cycle(rig, 6)
    assert rig.drives[4].error_code == 0x8611
    with pytest.raises(ValueError, match="node 9"):
        rig.net.schedule(FaultSpec.parse("node=9,kind=stuck"))


def test_power_off_then_on_reboots(rig: Rig) -> None:
    rig.net.inject("node=1,kind=power_off,for=0.2")
    rig.frames()
    rig.step(0.15)
    cobs = [cob for cob, _ in rig.frames()]
    assert 0x702 in cobs and 0x701 not in cobs  # powered off: silent, others beat on
    rig.step(0.06)
    assert (0x701, b"\x00") in rig.frames()


def test_random_frames_crash_nothing() -> None:
    import random

    rng = random.Random(7)
    with Rig(default_params([1, 2])) as r:
        for _ in range(3000):
            cob = rng.randrange(0x800)
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
            r.master.send(__import__("can").Message(arbitration_id=cob, data=data, is_extended_id=False))
            if rng.random() < 0.05:
                r.step(0.01)
        r.step(0.01)
        assert r.net.stats["rx"] >= 3000


def test_a_fault_from_motion_counts_from_the_first_move_in_operation_enabled(rig: Rig) -> None:
    f = FaultSpec.parse("node=4,kind=emcy,code=0x8611,at=0.05,from=motion")
    assert f.since == "motion" and FaultSpec.parse(str(f)) == f
    with pytest.raises(ValueError, match="from='enable' unknown"):
        FaultSpec.parse("kind=stuck,from=enable")
    rig.net.schedule(f)
    cycle(rig, 30)                       # enabled, holding: long past 0.05 s after the start, no motion yet
    assert rig.drives[4].state is State.OPERATION_ENABLED and rig.drives[4].error_code == 0
    rig.pos[4] += 200                    # node 4 moves
    cycle(rig, 2)
    assert rig.drives[4].error_code == 0, "fired before `at` had passed since the motion"
    cycle(rig, 6)
    assert rig.drives[4].error_code == 0x8611
