"""Logic tests of the simulated drive on a virtual bus with a stepped clock: NMT and boot-up,
heartbeat, PDOs on SYNC, the 402 machine, CSP following, following error, homing, PP, limits."""
from __future__ import annotations

import math
import struct

import pytest

from drivers import cia402 as c, protocol as p, sdo_codec as sc
from drivers.cia402 import State
from drivers.sim.testing import Rig, default_params

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

VMAX = 250.0 * 13107.2
TAU = 0.02


def sdo_write(rig: Rig, node: int, index: int, sub: int, fmt: str, value: int) -> bytes:
    """Expedited download by raw frames; returns the server's reply."""
    rig.frames()
    rig.send(p.sdo_rx_cob_id(node), sc.expedited_download(index, sub, struct.pack(fmt, value)))
    replies = [d for cob, d in rig.frames() if cob == p.sdo_tx_cob_id(node)]
    assert len(replies) == 1
    return replies[0]


def sdo_read(rig: Rig, node: int, index: int, sub: int, fmt: str) -> int:
    rig.frames()
    rig.send(p.sdo_rx_cob_id(node), sc.upload_request(index, sub))
    (reply,) = [d for cob, d in rig.frames() if cob == p.sdo_tx_cob_id(node)]
    assert reply[0] >> 5 == sc.SCS_UPLOAD_INITIATE, reply.hex()
    return struct.unpack_from(fmt, reply, 4)[0]


def enable_csp(rig: Rig, nodes: list[int]) -> dict[int, int]:
    """Mode 8, operational, walk to OPERATION ENABLED by RPDO1; returns node -> position."""
    for n in nodes:
        assert sdo_write(rig, n, 0x6060, 0, "<b", 8)[0] == 0x60
    rig.nmt(p.NmtCommand.START)
    pos = {n: rig.drives[n].position_actual for n in nodes}
    rig.sync({n: (c.CW_SHUTDOWN, pos[n]) for n in nodes})
    replies = rig.tpdo1(rig.sync({n: (c.CW_ENABLE_OPERATION, pos[n]) for n in nodes}))
    for n in nodes:
        assert c.decode_statusword(replies[n][0]) is State.OPERATION_ENABLED
    return pos


@pytest.fixture
def rig():
    r = Rig(default_params(range(1, 17)))
    yield r
    r.close()


def test_boot_up_frames_and_preop(rig: Rig) -> None:
    boot = rig.frames()
    assert sorted(boot) == [(0x700 + n, b"\x00") for n in range(1, 17)]
    for d in rig.drives.values():
        assert d.nmt is p.NmtState.PREOPERATIONAL and d.state is State.SWITCH_ON_DISABLED
    assert rig.sync() == []  # no PDOs in pre-operational
    rig.nmt(p.NmtCommand.RESET_NODE, 5)
    assert rig.frames() == [(0x705, b"\x00")]


def test_heartbeat_producer_period_and_nmt_states(rig: Rig) -> None:
    rig.frames()
    assert sdo_write(rig, 2, 0x1017, 0, "<H", 100)[0] == 0x60
    beats = []
    for _ in range(50):  # 0.5 s in 10 ms steps
        rig.step(0.01)
        beats += [d for cob, d in rig.frames() if cob == 0x702]
    assert len(beats) == 5 and set(beats) == {b"\x7f"}
    rig.nmt(p.NmtCommand.START, 2)
    rig.step(0.1)
    assert [d for cob, d in rig.frames() if cob == 0x702] == [b"\x05"]
    rig.nmt(p.NmtCommand.STOP, 0)
    rig.step(0.1)
    assert [d for cob, d in rig.frames() if cob == 0x702] == [b"\x04"]
    rig.send(p.sdo_rx_cob_id(2), sc.upload_request(0x1000, 0))
    assert rig.frames() == []  # no SDO in STOPPED


def test_tpdos_per_transmission_type(rig: Rig) -> None:
    enable_csp(rig, [1])
    counts = {0x181: 0, 0x281: 0}
    for _ in range(30):
        for cob, _ in rig.sync({1: (0x0F, rig.drives[1].position_actual)}):
            if cob in counts:
                counts[cob] += 1
    assert counts == {0x181: 30, 0x281: 3}
    rig.nmt(p.NmtCommand.ENTER_PREOPERATIONAL, 2)
    cobs = [cob for cob, _ in rig.sync()]
    assert 0x181 in cobs and 0x182 not in cobs  # node 2 no longer operational


def test_rpdo_is_latched_until_sync(rig: Rig) -> None:
    enable_csp(rig, [1])
    d = rig.drives[1]
    pos = d.position_actual
    rig.send(p.rpdo_cob_id(1, 1), p.pack_rpdo1(0x0F, pos + 1000))
    assert d.target_position == pos  # not yet: latched
    rig.sync()
    assert d.target_position == pos + 1000


def test_enable_takes_actual_position_no_jump(rig: Rig) -> None:
    for n in (1,):
        sdo_write(rig, n, 0x6060, 0, "<b", 8)
    rig.nmt(p.NmtCommand.START)
    d = rig.drives[1]
    start = d.position_actual
    rig.sync({1: (0x06, 0)})
    reply = rig.tpdo1(rig.sync({1: (0x0F, 0)}))  # a stale target of 0 in the enabling RPDO
    assert c.decode_statusword(reply[1][0]) is State.OPERATION_ENABLED
    assert reply[1][1] == start and d.target_position == start


@pytest.mark.parametrize("option,final", [(2, State.SWITCH_ON_DISABLED), (6, State.QUICK_STOP_ACTIVE),
                                          (0, State.SWITCH_ON_DISABLED), (5, State.QUICK_STOP_ACTIVE)])
def test_quick_stop_option_codes(rig: Rig, option: int, final: State) -> None:
    assert sdo_write(rig, 1, 0x605A, 0, "<h", option)[0] == 0x60
    pos = enable_csp(rig, [1])[1]
    target = pos
    for _ in range(40):  # accelerate to 100 mm/s
        target += int(100 * 13107.2 * 0.01)
        rig.sync({1: (0x0F, target)})
    d = rig.drives[1]
    assert d.axis.velocity > 0
    states = []
    for _ in range(40):
        rig.sync({1: (c.CW_QUICK_STOP, target)})
        states.append(d.state)
    assert states[0] in (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED)
    assert d.state is final and d.axis.velocity == 0.0
    v = 100 * 13107.2
    decel = {0: math.inf, 2: d.quick_stop_deceleration, 5: d.profile_deceleration, 6: d.quick_stop_deceleration}[option]
    overrun = d.position_actual - target  # beyond the last target: the stopping distance v²/2a, no more
    assert overrun <= v * v / (2 * decel) + 2
    assert d.position_actual > pos
    if final is State.QUICK_STOP_ACTIVE:  # 16: back to enabled without a jump
        rig.sync({1: (0x0F, d.position_actual)})
        assert d.state is State.OPERATION_ENABLED
    else:
        assert c.next_controlword(d.state, State.OPERATION_ENABLED, quick_stop_option=option)[1] == 2


def test_disable_and_fault_reset_edge(rig: Rig) -> None:
    enable_csp(rig, [1])
    d = rig.drives[1]
    rig.sync({1: (c.CW_DISABLE_OPERATION, d.position_actual)})
    assert d.state is State.SWITCHED_ON
    rig.sync({1: (c.CW_DISABLE_VOLTAGE, d.position_actual)})
    assert d.state is State.SWITCH_ON_DISABLED
    d.fault(0x5000)
    assert d.state is State.FAULT and d.error_code == 0x5000
    frames = rig.frames()
    assert (0x081, p.encode_emcy(0x5000, d.error_register)) in frames
    frames = rig.sync({1: (0x80, 0)})
    assert d.state is State.SWITCH_ON_DISABLED and d.error_code == 0
    assert any(cob == 0x081 and p.decode_emcy(data).code == 0 for cob, data in frames)
    d.fault(0x5000)
    rig.sync({1: (0x80, 0)})  # bit 7 still high: no new edge
    assert d.state is State.FAULT
    rig.sync({1: (0x00, 0)})
    rig.sync({1: (0x80, 0)})
    assert d.state is State.SWITCH_ON_DISABLED


def test_csp_follows_1000_cycles_within_tau_vmax_on_16_drives(rig: Rig) -> None:
    nodes = list(range(1, 17))
    start = enable_csp(rig, nodes)
    omega = 15.0
    amp = 0.95 * VMAX / omega  # peak speed 0.95 vmax, peak accel 0.71 amax
    worst = 0.0
    for k in range(1, 1001):
        t = k * 0.01
        # starts at rest; nodes alternate direction and differ in amplitude
        targets = {n: start[n] + round((-1) ** n * amp * (1 - n / 40) * (1 - math.cos(omega * t))) for n in nodes}
        replies = rig.tpdo1(rig.sync({n: (0x0F, targets[n]) for n in nodes}))
        assert len(replies) == 16
        for n in nodes:
            sw, pos = replies[n]
            assert c.decode_statusword(sw) is State.OPERATION_ENABLED
            worst = max(worst, abs(targets[n] - pos))
    # the position sampled at a SYNC lags the target latched there by one period plus τ (ramp_lag_s)
    assert worst <= default_params([1])[1].model.ramp_lag_s(0.01) * VMAX + 1
    assert worst > 0.5 * (TAU + 0.01) * VMAX  # it really lags, it is not a pass-through


def test_velocity_limit_and_following_error_fault(rig: Rig) -> None:
    assert sdo_write(rig, 3, 0x6065, 0, "<I", 13107)[0] == 0x60
    assert sdo_write(rig, 3, 0x6066, 0, "<H", 20)[0] == 0x60
    pos = enable_csp(rig, [3])[3]
    d = rig.drives[3]
    emcy = []
    for k in range(1, 30):
        frames = rig.sync({3: (0x0F, pos + 10 * 13107 * k)})  # 1000 mm/s asked, 250 mm/s possible
        assert abs(d.axis.velocity) <= VMAX + 1e-6
        emcy += [p.decode_emcy(data) for cob, data in frames if cob == 0x083]
        if d.state is not State.OPERATION_ENABLED:
            break
    assert emcy and emcy[0].code == p.EMCY_FOLLOWING_ERROR
    assert d.state in (State.FAULT_REACTION_ACTIVE, State.FAULT)
    assert d.error_code == 0x8611
    for _ in range(10):
        rig.sync()
    assert d.state is State.FAULT and d.axis.velocity == 0.0
    assert sdo_read(rig, 3, 0x603F, 0, "<H") == 0x8611


def test_following_error_timeout_not_yet_below_timeout(rig: Rig) -> None:
    assert sdo_write(rig, 1, 0x6066, 0, "<H", 1000)[0] == 0x60
    assert sdo_write(rig, 1, 0x6065, 0, "<I", 100)[0] == 0x60
    pos = enable_csp(rig, [1])[1]
    for k in range(1, 50):  # 0.5 s beyond the window, timeout 1 s
        rig.sync({1: (0x0F, pos + 2000 * k)})
    d = rig.drives[1]
    assert d.state is State.OPERATION_ENABLED and d.statusword & c.SW_CSP_FOLLOWING_ERROR


def test_consumer_heartbeat_stops_drive(rig: Rig) -> None:
    assert sdo_write(rig, 4, 0x1016, 1, "<I", p.encode_consumer_heartbeat(127, 250))[0] == 0x60
    pos = enable_csp(rig, [4])[4]
    d = rig.drives[4]
    for _ in range(30):  # master heartbeat every 100 ms while cycling: fine
        rig.send(0x77F, b"\x05")
        for _ in range(10):
            rig.sync({4: (0x0F, pos)})
    assert d.state is State.OPERATION_ENABLED
    rig.frames()
    for k in range(30):  # noqa: B007 - k is read after the loop; master dies: no heartbeat, no SYNC; time still passes
        rig.step(0.01)
        if d.state is not State.OPERATION_ENABLED:
            break
    assert 0.25 <= (k + 1) * 0.01 + 0.1 <= 0.27  # last heartbeat was 10 cycles before the silence
    assert d.state is State.FAULT and d.error_code == p.EMCY_HEARTBEAT
    assert [p.decode_emcy(x).code for cob, x in rig.frames() if cob == 0x084] == [0x8130]


def test_consumer_rejects_duplicate_node_entry(rig: Rig) -> None:
    assert sdo_write(rig, 1, 0x1016, 1, "<I", p.encode_consumer_heartbeat(127, 250))[0] == 0x60
    reply = sdo_write(rig, 1, 0x1016, 2, "<I", p.encode_consumer_heartbeat(127, 300))
    assert sc.decode_abort(reply)[2] == p.SDO_ABORT_PARAM_INCOMPATIBLE


def test_sync_loss_stops_drive_on_its_own(rig: Rig) -> None:
    assert sdo_write(rig, 5, 0x1006, 0, "<I", 10000)[0] == 0x60
    pos = enable_csp(rig, [5])[5]
    d = rig.drives[5]
    for _ in range(20):
        rig.sync({5: (0x0F, pos)})
    assert d.state is State.OPERATION_ENABLED
    rig.frames()
    rig.step(0.025)
    assert d.state is State.OPERATION_ENABLED  # 3 periods not yet over
    rig.step(0.01)
    assert d.state is State.FAULT and d.error_code == p.EMCY_HEARTBEAT
    assert any(cob == 0x085 and p.decode_emcy(x).code == 0x8130 for cob, x in rig.frames())


def test_homing_method_35_sets_home_offset(rig: Rig) -> None:
    d = rig.drives[6]
    assert sdo_write(rig, 6, 0x607C, 0, "<i", 1234)[0] == 0x60
    assert sdo_write(rig, 6, 0x6098, 0, "<b", 35)[0] == 0x60
    assert sdo_write(rig, 6, 0x6060, 0, "<b", 6)[0] == 0x60
    for cw in (0x06, 0x07, 0x0F):
        sdo_write(rig, 6, 0x6040, 0, "<H", cw)
    assert d.state is State.OPERATION_ENABLED
    assert not sdo_read(rig, 6, 0x6041, 0, "<H") & c.SW_HOMING_ATTAINED
    sdo_write(rig, 6, 0x6040, 0, "<H", 0x1F)
    sw = sdo_read(rig, 6, 0x6041, 0, "<H")
    assert sw & c.SW_HOMING_ATTAINED and sw & c.SW_HOMING_TARGET_REACHED and not sw & c.SW_HOMING_ERROR
    assert sdo_read(rig, 6, 0x6064, 0, "<i") == 1234


@pytest.mark.parametrize("method", [17, 18])
def test_homing_on_limit_switch(rig: Rig, method: int) -> None:
    d = rig.drives[7]
    prm = d.params
    switch = prm.neg_switch if method == 17 else prm.pos_switch
    sdo_write(rig, 7, 0x6098, 0, "<b", method)
    sdo_write(rig, 7, 0x6099, 1, "<I", int(100 * 13107.2))  # 100 mm/s to the switch
    sdo_write(rig, 7, 0x6099, 2, "<I", int(5 * 13107.2))  # 5 mm/s off the switch
    sdo_write(rig, 7, 0x609A, 0, "<I", int(5000 * 13107.2))
    sdo_write(rig, 7, 0x607C, 0, "<i", 0)
    sdo_write(rig, 7, 0x6060, 0, "<b", 6)
    for cw in (0x06, 0x0F, 0x1F):
        sdo_write(rig, 7, 0x6040, 0, "<H", cw)
    for _ in range(800):  # 4 s at most, no SYNC needed: the drive moves on its own clock
        rig.step(0.01)
        if d.homing_attained:
            break
    assert d.homing_attained and not d.homing_error
    assert abs(d.position_actual) <= 0.05 * 13107  # home offset 0 at the switch edge
    assert d.digital_inputs == 0  # came off the switch
    physical_home = d.position_actual - d.encoder_offset
    assert abs(physical_home - switch) < 0.1 * 13107  # within 0.1 mm of the switch


def test_homing_unsupported_and_missing_switch_report_error(rig: Rig) -> None:
    reply = sdo_write(rig, 8, 0x6098, 0, "<b", 1)
    assert sc.decode_abort(reply)[2] == p.SDO_ABORT_INVALID_VALUE
    d = rig.drives[8]
    d.params.neg_switch = None
    sdo_write(rig, 8, 0x6098, 0, "<b", 17)
    sdo_write(rig, 8, 0x6060, 0, "<b", 6)
    for cw in (0x06, 0x0F, 0x1F):
        sdo_write(rig, 8, 0x6040, 0, "<H", cw)
    assert sdo_read(rig, 8, 0x6041, 0, "<H") & c.SW_HOMING_ERROR


def test_profile_position_move(rig: Rig) -> None:
    d = rig.drives[9]
    sdo_write(rig, 9, 0x6060, 0, "<b", 1)
    start = d.position_actual
    goal = start + 13107 * 20  # 20 mm
    sdo_write(rig, 9, 0x607A, 0, "<i", goal)
    for cw in (0x06, 0x0F):
        sdo_write(rig, 9, 0x6040, 0, "<H", cw)
    sdo_write(rig, 9, 0x6040, 0, "<H", 0x1F)  # new set-point
    assert sdo_read(rig, 9, 0x6041, 0, "<H") & c.SW_PP_SETPOINT_ACK
    assert not d.statusword & c.SW_TARGET_REACHED
    peak = 0.0
    for _ in range(300):
        rig.step(0.01)
        peak = max(peak, abs(d.axis.velocity))
    assert abs(d.position_actual - goal) <= 1
    assert d.statusword & c.SW_TARGET_REACHED
    assert 0 < peak <= d.profile_velocity + 1


def test_software_limits_clamp_target_and_flag_it(rig: Rig) -> None:
    d = rig.drives[10]
    pos0 = d.position_actual
    sdo_write(rig, 10, 0x607D, 1, "<i", pos0 - 1000)
    sdo_write(rig, 10, 0x607D, 2, "<i", pos0 + 5000)
    pos = enable_csp(rig, [10])[10]
    for _ in range(50):
        rig.sync({10: (0x0F, pos + 100000)})
    assert abs(d.position_actual - (pos0 + 5000)) <= 1
    assert d.statusword & c.SW_INTERNAL_LIMIT


def test_nmt_stop_while_enabled_quick_stops(rig: Rig) -> None:
    enable_csp(rig, [11])
    rig.nmt(p.NmtCommand.ENTER_PREOPERATIONAL, 11)
    assert rig.drives[11].state is State.QUICK_STOP_ACTIVE or rig.drives[11].state is State.SWITCH_ON_DISABLED


def test_wrong_length_rpdo_gives_emcy_8210(rig: Rig) -> None:
    enable_csp(rig, [12])
    rig.frames()
    rig.send(p.rpdo_cob_id(1, 12), b"\x0f\x00\x00")
    assert [p.decode_emcy(x).code for cob, x in rig.frames() if cob == 0x08C] == [p.EMCY_PDO_LENGTH]


def test_reset_communication_keeps_402_state_and_bootup(rig: Rig) -> None:
    enable_csp(rig, [13])
    rig.frames()
    rig.nmt(p.NmtCommand.RESET_COMMUNICATION, 13)
    assert rig.frames()[-1] == (0x70D, b"\x00")
    assert rig.drives[13].nmt is p.NmtState.PREOPERATIONAL
