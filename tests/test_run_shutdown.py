"""At the end of a session the master clears its entry in every drive's heartbeat consumer (0x1016) and
then stops its heartbeat, so the silence after `cdpr run` exits is not read as a dead master: no drive
reports the heartbeat-consumer EMCY (0x8130) in the 3 consumer times that follow. Without the clear
(the control) every drive does. Normal end, a drive fault (exit 3) and SIGINT; not when the bus died."""
from __future__ import annotations

import signal
import struct

import numpy as np
import pytest

from bridge.config import load_config
from bridge.demo import SimRig
from bridge.homing import home_pose
from bridge.session import EXIT_FAULT, Session
from bridge.trajectories import TimedPath
from drivers.master import Master
from drivers.protocol import EMCY_HEARTBEAT
from drivers.sim import FaultSpec

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

T = 0.01


@pytest.fixture(scope="module")
def cfg():
    return load_config(None)


@pytest.fixture(scope="module")
def traj(cfg):
    """Home pose → 80 mm over and back in 2.4 s: short, but moving when a fault is injected."""
    q0 = home_pose(cfg)          # where the rig parks the platform
    q1 = q0 + np.array([80.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    return TimedPath(np.array([0.0, 1.2, 2.4]), np.stack([q0, q1, q0]))


def _emcy_codes(msg) -> tuple[int, int] | None:
    if 0x081 <= msg.arbitration_id <= 0x0FF and len(msg.data) >= 2:
        return msg.arbitration_id - 0x080, struct.unpack_from("<H", msg.data)[0]
    return None


def _session_then_silence(cfg, traj, inject=None, hook=None):
    """One session on a lockstep rig, then 3 of the drives' consumer times of simulated time with the
    master gone; returns (result, session, rig, {node: EMCY codes seen after the session})."""
    rig = SimRig(cfg)
    try:
        rig.start()
        fired: dict[str, int | None] = {"k": None}

        def at_mid(runner, k):
            if fired["k"] is None and k > 0 and runner.tau_s >= 1.0 + runner.null_offset_until_s:
                fired["k"] = k
                if inject is not None:
                    inject(rig)
                if hook is not None:
                    hook(sess)
        sess = Session(cfg, rig.bus, period_s=T, clock=rig.clock, home_offsets=rig.home_offsets,
                       hooks=[at_mid], handle_signals=False)
        result = sess.run(traj)
        assert fired["k"] is not None
        consumer_s = sess.master.settings.master_consumer_ms / 1000.0
        seen: dict[int, list[int]] = {}
        end = rig.clock.now() + 3 * consumer_s
        while rig.clock.now() < end:
            rig.clock.advance(T)
            while (msg := rig.bus.recv(0.0)) is not None:   # the lockstep bus lets the drives tick
                e = _emcy_codes(msg)
                if e is not None:
                    seen.setdefault(e[0], []).append(e[1])
        return result, sess, rig, seen
    finally:
        rig.close()


def _watching_master(rig, master_id: int) -> list[int]:
    return [n for n, d in rig.net.drives.items() if master_id in d.consumer_nodes()]


def test_normal_end_leaves_no_heartbeat_consumer_emcy(cfg, traj) -> None:
    result, sess, rig, seen = _session_then_silence(cfg, traj)
    assert result.exit_code == 0 and result.reason is None
    assert not any(EMCY_HEARTBEAT in codes for codes in seen.values()), seen
    assert _watching_master(rig, sess.master.settings.master_node_id) == []
    assert sess.released == {}
    assert not sess.master.producer.enabled          # our heartbeat stopped after the clear
    for d in rig.net.drives.values():
        assert d.state.value == "switch on disabled" and d.nmt.name == "PREOPERATIONAL"


def test_control_without_the_clear_every_drive_reports_the_master_lost(cfg, traj, monkeypatch) -> None:
    def stop_heartbeat_only(self, nodes=None):
        self.producer.enabled = False
        return {}
    monkeypatch.setattr(Master, "release_heartbeat_watch", stop_heartbeat_only)
    result, sess, rig, seen = _session_then_silence(cfg, traj)
    assert result.exit_code == 0
    hit = sorted(n for n, codes in seen.items() if EMCY_HEARTBEAT in codes)
    assert hit == sorted(cfg.nodes), seen


def test_drive_fault_exit_clears_the_watch_too(cfg, traj) -> None:
    result, sess, rig, seen = _session_then_silence(
        cfg, traj, inject=lambda rig: rig.net.inject(FaultSpec.parse("node=7,kind=emcy,code=0x5530")))
    assert result.exit_code == EXIT_FAULT and result.reason.cause == "emcy" and result.reason.node == 7
    assert rig.net.drives[7].nmt.name == "STOPPED"        # cleared first, then NMT-stopped
    assert not any(EMCY_HEARTBEAT in codes for codes in seen.values()), seen
    assert _watching_master(rig, sess.master.settings.master_node_id) == []


def test_sigint_stop_clears_the_watch(cfg, traj) -> None:
    result, sess, rig, seen = _session_then_silence(cfg, traj, hook=lambda s: s._on_signal(signal.SIGINT, None))
    assert result.exit_code == 130 and result.reason.cause == "interrupted"
    assert not any(EMCY_HEARTBEAT in codes for codes in seen.values()), seen
    assert _watching_master(rig, sess.master.settings.master_node_id) == []


def test_dead_bus_leaves_the_drives_watching(cfg, traj) -> None:
    """CAN send failure: the master cannot be trusted to talk, so the drives' own watch stays armed."""
    def fail(rig):
        rig.flaky.failing = True
    result, sess, rig, seen = _session_then_silence(cfg, traj, inject=fail)
    assert result.exit_code == EXIT_FAULT and result.reason.cause == "can_send_failed"
    assert sess.released is None
    assert len(_watching_master(rig, sess.master.settings.master_node_id)) == len(cfg.nodes)


def test_sigint_during_start_up_clears_the_watch(cfg, traj, monkeypatch) -> None:
    """SIGINT right after `configure` wrote 0x1016, before the drives went cyclic."""
    box = {}
    original = Master.configure

    def configure_then_sigint(self, *a, **kw):
        rep = original(self, *a, **kw)
        box["sess"]._on_signal(signal.SIGINT, None)
        return rep
    monkeypatch.setattr(Master, "configure", configure_then_sigint)
    rig = SimRig(cfg)
    try:
        rig.start()
        sess = box["sess"] = Session(cfg, rig.bus, period_s=T, clock=rig.clock, home_offsets=rig.home_offsets,
                                     handle_signals=False)
        result = sess.run(traj)
        assert result.exit_code == 130 and "configure" in result.reason.detail
        master_id = sess.master.settings.master_node_id
        assert _watching_master(rig, master_id) == [] and sess.released == {}
        rig.clock.advance(3 * sess.master.settings.master_consumer_ms / 1000.0)
        codes = [e for msg in iter(lambda: rig.bus.recv(0.0), None) if (e := _emcy_codes(msg)) is not None]
        assert not any(code == EMCY_HEARTBEAT for _, code in codes), codes
    finally:
        rig.close()


def test_a_refused_identity_gets_no_heartbeat_watch_write(cfg, traj):
    """Start-up refused by the identity check (before any configuration write): the shut-down writes no
    0x1016 entry to the devices it refused, since this master never set one."""
    import copy

    from bridge.errors import UserError

    bad = copy.deepcopy(cfg)
    bad.drives["expect_identity"] = dict(bad.drives["expect_identity"], product_code=0x0BADC0DE)
    rig = SimRig(cfg)
    sent: list = []
    inner_send = rig.bus.send

    def spy(msg, timeout=None):
        sent.append(msg)
        return inner_send(msg, timeout)

    rig.bus.send = spy
    try:
        rig.start()
        sess = Session(bad, rig.bus, period_s=T, clock=rig.clock, home_offsets=rig.home_offsets,
                       handle_signals=False)
        with pytest.raises(UserError, match="start-up failed"):
            sess.run(traj)
    finally:
        rig.close()
    writes_1016 = [m for m in sent if 0x601 <= m.arbitration_id <= 0x67F and bytes(m.data[1:3]) == b"\x16\x10"]
    assert sess.master.watching == set()
    assert writes_1016 == [], [(hex(m.arbitration_id), bytes(m.data).hex()) for m in writes_1016]
