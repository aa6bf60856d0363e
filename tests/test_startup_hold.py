"""A drive that leaves operation enabled in the start-up's hold cycles (while the master computes the
ramp and the first targets, its SYNC or heartbeat watch may run out, or it reports an EMCY) is refused
before the run, naming it and what it reported: never a run of drives that cannot move, ending `ok`."""
from __future__ import annotations

import pytest

from bridge.config import load_config
from bridge.demo import SimRig, run_on_rig
from bridge.errors import UserError
from bridge.session import Session
from bridge.trajectories import demo_stride
from drivers.sim import FaultSpec

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

CFG = load_config(None)


def test_a_drive_that_faults_in_the_hold_before_the_run_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    rigs: list[SimRig] = []
    start = SimRig.start

    def keep(self: SimRig, *a, **kw):
        rigs.append(self)
        return start(self, *a, **kw)

    ramp_to_start = Session._ramp_to_start

    def ramp_then_fault(self: Session, trajectory, pre):
        out = ramp_to_start(self, trajectory, pre)
        rigs[-1].net.inject(FaultSpec.parse("node=4,kind=emcy,code=0x2310"))   # in the hold that follows
        return out

    monkeypatch.setattr(SimRig, "start", keep)
    monkeypatch.setattr(Session, "_ramp_to_start", ramp_then_fault)
    with pytest.raises(UserError) as err:
        run_on_rig(CFG, demo_stride(CFG, 3.0, 0.01))
    text = str(err.value)
    assert text.startswith("start-up refused: node 4 left operation enabled before the run: node 4 is fault"), text
    assert "0x2310" in text, text
    assert err.value.exit_code == 1
    # nothing moved: every drive ended where the start-up left it, none is enabled
    drives = rigs[-1].net.drives
    assert all(d.state.value != "operation enabled" for d in drives.values())


def test_without_a_fault_the_same_start_up_runs() -> None:
    res, _, _ = run_on_rig(CFG, demo_stride(CFG, 3.0, 0.01))
    assert res.exit_code == 0 and res.reason is None

