"""A fresh install's first run: nothing compiles once the drives are cyclic.

A numba kernel compiles on its first call with a new type signature (seconds on a fresh install, whose
numba cache is empty), holding the interpreter lock: on the cycle thread, or on the start-up's helper
thread while the cycle thread holds the drives, that stalls SYNC past the drives' watchdogs. The
session's warm-ups call every kernel before boot; this checks, in a fresh interpreter, that no kernel
of the project gains a signature after it during a whole run. A signature counts whether it was
compiled or loaded from the on-disk cache, so the check does not depend on what the cache holds.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

ROOT = Path(__file__).resolve().parent.parent

_SCRIPT = r"""
import json, sys
from numba.core.registry import CPUDispatcher
from bridge.config import parse_config
from bridge.demo import run_on_rig
from bridge.cycle import CycleRunner
from bridge.trajectories import demo_stride

PACKAGES = ("kinematics", "bridge", "drivers")

def kernels():
    out = {}
    for name, mod in list(sys.modules.items()):
        if mod is None or not name.startswith(PACKAGES):
            continue
        for attr, obj in list(vars(mod).items()):
            if isinstance(obj, CPUDispatcher):
                out[f"{obj.py_func.__module__}.{obj.py_func.__qualname__}"] = len(obj.signatures)
    return out

seen = {}
warm_up = CycleRunner.warm_up

def snapshot_after_warm_up(self):
    warm_up(self)
    seen.update(kernels())

CycleRunner.warm_up = snapshot_after_warm_up   # the session's last warm-up, just before boot
def late_syncs(rig, runner, k):   # two late SYNCs, as a busy host makes them: the gap paths
    if k in (150, 250):
        rig.clock.advance(0.025)
    for d in rig.net.fleet:   # ... the second with every TPDO1 lost
        d.tpdo_silent = k == 250

def drive_fault(rig, runner, k):   # a drive faults mid-stride: the stop on the synchronised ramp
    if k == 300:
        rig.net.inject("node=7,kind=emcy,code=0x5530")

text = open(sys.argv[1]).read()   # the demo's drives, as identified: one period of delay
assert "delay_periods: 0 " in text
cfg = parse_config(text.replace("delay_periods: 0 ", "delay_periods: 1 ", 1), "skatebot, delay 1")
hook = {"late-syncs": late_syncs, "drive-fault": drive_fault}[sys.argv[2]]
result, _, lines = run_on_rig(cfg, demo_stride(cfg, 4.0, 0.01), mode="lockstep", rig_hooks=[hook],
                              handle_signals=False)
after = kernels()
print(json.dumps({"exit_code": result.exit_code, "reason": str(result.reason), "lines": lines, "warm": seen,
                  "after": after}))
"""


@pytest.mark.parametrize("scenario", ["late-syncs", "drive-fault"])
def test_no_kernel_gains_a_signature_after_the_warm_up_before_boot(scenario: str) -> None:
    """A lockstep run of a stride in a new process (start-up, homing, the cold FK, ramp, stride, stop; the
    drives with the demo's one period of delay), with two late SYNCs or with a drive fault and the stop
    it makes: every kernel it calls was called by the warm-ups with the same types (and array layouts:
    a strided view is a new signature too)."""
    p = subprocess.run([sys.executable, "-c", _SCRIPT, str(ROOT / "config" / "skatebot.yaml"), scenario],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    doc = json.loads(p.stdout.strip().splitlines()[-1])
    if scenario == "late-syncs":
        assert doc["exit_code"] == 0, doc["lines"]
    else:   # the fault stopped it
        assert doc["exit_code"] != 0 and doc["reason"].startswith("emcy on node 7"), (doc["reason"], doc["lines"][-5:])
    warm, after = doc["warm"], doc["after"]
    # the snapshot saw the kernels: those of the cycle and the homed pose's cold FK (a kernel called only
    # from another kernel, or only on logs, has no signature of its own)
    called = {k for k, n in warm.items() if n > 0}
    assert called >= {"kinematics._fk_kernel.fk_solve_one", "kinematics._fk_kernel.fk_batch_cold",
                      "kinematics._tension_kernel.margin_at_pose", "bridge.safety._target_kernel",
                      "bridge.residual._csp_kernel", "bridge.feedforward._step_kernel"}, warm
    late = {k: (warm.get(k, 0), n) for k, n in after.items() if n > warm.get(k, 0)}
    assert not late, f"kernels first called after the warm-up (signatures before, after): {late}"
