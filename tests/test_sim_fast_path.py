"""The simulator's SYNC fast path (its RPDO latch in CSP, operation enabled; the motion step is one code
path, `SimDrive._csp_step`) is bit-identical to its general path.

A random 16-drive scenario (controlword changes, mode switches, target jumps into the speed and
acceleration limits, following-error faults, software limits, stuck / jump / silence / EMCY faults)
is run twice on a stepped clock, with `SimDrive.fast_sync` on and off; every frame sent and every
drive's state after every SYNC must be the same.
"""
from __future__ import annotations

import hashlib
import random

import can
import pytest

import drivers.sim.objects as ob
from drivers import protocol as p
from drivers.events import SteppedClock
from drivers.sim.faults import FaultSpec, apply_fault, clear_fault
from drivers.sim.network import SimNetwork
from drivers.sim.slave import SimDrive
from drivers.sim.testing import default_params

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

ATTRS = ("statusword", "controlword", "prev_controlword", "position_actual", "position_demand", "velocity_actual",
         "torque_actual", "following_error", "target_position", "digital_inputs", "limit_active", "fe_since",
         "motion_time", "error_code", "error_register", "mode_display", "pp_active", "homing_phase")
FAULTS = ("kind=stuck", "kind=jump,counts=3000", "kind=silence", "kind=emcy,code=0x8611")


class _Capture:
    """BusIO stand-in that records every frame the drives send."""

    send_errors = 0

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []

    def send(self, cob_id: int, data: bytes) -> None:
        self.sent.append((cob_id, bytes(data)))

    def send_many(self, frames) -> None:
        for cob_id, data in frames:
            self.send(cob_id, data)

    def recv(self, timeout: float) -> None:
        return None


def _trace(seed: int, cycles: int, fast: bool, monkeypatch: pytest.MonkeyPatch,
           dynamics: str | None = None) -> tuple[str, int]:
    """(digest of frames and states, CSP operation-enabled drive-SYNCs) of one random scenario on
    drives with the CSP response `dynamics` (a `cdpr sim --dynamics` SPEC; None: the default)."""
    monkeypatch.setattr(SimDrive, "fast_sync", fast)
    rnd = random.Random(seed)
    bus = can.Bus(interface="virtual", channel=f"fast-path-{seed}-{fast}")
    cap = _Capture()
    clock = SteppedClock()
    net = SimNetwork(bus, default_params(range(1, 17), dynamics=dynamics), clock=clock)
    net._send = cap.send
    for d in net.drives.values():
        d.send = cap.send
    net.io = cap
    h = hashlib.sha256()
    for d in net.drives.values():
        d.on_nmt(p.NmtCommand.START)
        d.mode = d.mode_display = 8
        d.write_controlword(0x06)
        d.write_controlword(0x0F)
        if rnd.random() < 0.3:
            d.following_error_window = rnd.choice([200, 2000, 0xFFFFFFFF])
        if rnd.random() < 0.3:
            d.limit_min, d.limit_max = d.position_actual - 5000, d.position_actual + 5000
    targets = {n: float(d.position_actual) for n, d in net.drives.items()}
    cws = {n: 0x0F for n in net.drives}
    csp_oe = 0
    for _ in range(cycles):
        for n, d in net.drives.items():
            r = rnd.random()
            if r < 0.01:
                cws[n] = rnd.choice([0x0B, 0x07, 0x06, 0x0F, 0x1F, 0x8F, 0x80, 0x00, 0x10F, 0x2F])
            elif r < 0.015:
                d.write_value(ob.ENTRIES[(0x6060, 0)], rnd.choice([1, 6, 8, 8]))
            elif r < 0.02:
                cws[n] = 0x0F if d.state.name != "FAULT" else 0x8F
            elif r < 0.022:
                apply_fault(d, FaultSpec.parse(rnd.choice(FAULTS)))
            elif r < 0.024:
                for kind in ("stuck", "silence"):
                    clear_fault(d, FaultSpec.parse(f"kind={kind}"))
            step = rnd.choice([0, 30, 300, 3000, 30000]) if rnd.random() < 0.1 else 30
            targets[n] += step * rnd.choice([-1, 1])
            if rnd.random() < 0.95:
                d.on_rpdo(1, p.pack_rpdo1(cws[n] & 0xFFFF, int(targets[n])))
        clock.advance(0.01)
        if rnd.random() < 0.05:
            net.tick()
        csp_oe += sum(d.state.name == "OPERATION_ENABLED" and d.mode_display == 8 for d in net.drives.values())
        net.dispatch(p.SYNC_COB_ID, b"")
        h.update(repr(cap.sent).encode())
        cap.sent.clear()
        h.update(repr([(d.state.name, *(getattr(d, a) for a in ATTRS), d.axis.demand, d.axis.actual,
                        d.axis.velocity, d.axis.accel, d.axis.pending) for d in net.drives.values()]).encode())
    bus.shutdown()
    return h.hexdigest(), csp_oe


@pytest.mark.parametrize("seed,dynamics", [(1, None), (2, None), (3, None),
                                           (4, "1-8:tau_ms=0..25,delay=2,interp=none,vff=on;9-16:delay=1,vff=on")])
def test_fast_sync_path_is_bit_identical(seed: int, dynamics: str | None, monkeypatch: pytest.MonkeyPatch) -> None:
    fast, n_fast = _trace(seed, 600, True, monkeypatch, dynamics)
    slow, n_slow = _trace(seed, 600, False, monkeypatch, dynamics)
    assert n_fast == n_slow and n_fast > 1000      # the scenario spends most drive-SYNCs in CSP, enabled
    assert fast == slow
