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

ROOT = Path(__file__).resolve().parent.parent

_SCRIPT = r"""
import json, sys
from numba.core.registry import CPUDispatcher
from bridge.config import load_config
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
cfg = load_config(sys.argv[1])
result, _, lines = run_on_rig(cfg, demo_stride(cfg, 3.0, 0.01), mode="lockstep", handle_signals=False)
after = kernels()
print(json.dumps({"exit_code": result.exit_code, "lines": lines, "warm": seen, "after": after}))
"""


def test_no_kernel_gains_a_signature_after_the_warm_up_before_boot() -> None:
    """A lockstep run of a stride (start-up, homing, the cold FK, ramp, stride, stop) in a new process:
    every kernel it calls was called by the warm-ups with the same types."""
    p = subprocess.run([sys.executable, "-c", _SCRIPT, str(ROOT / "config" / "skatebot.yaml")], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    doc = json.loads(p.stdout.strip().splitlines()[-1])
    assert doc["exit_code"] == 0, doc["lines"]
    warm, after = doc["warm"], doc["after"]
    # the snapshot saw the kernels: those of the cycle and the homed pose's cold FK (a kernel called only
    # from another kernel, or only on logs, has no signature of its own)
    called = {k for k, n in warm.items() if n > 0}
    assert called >= {"kinematics._fk_kernel.fk_solve_one", "kinematics._fk_kernel.fk_batch_cold",
                      "kinematics._tension_kernel.margin_at_pose", "bridge.safety._target_kernel",
                      "bridge.residual._csp_kernel", "bridge.feedforward._step_kernel"}, warm
    late = {k: (warm.get(k, 0), n) for k, n in after.items() if n > warm.get(k, 0)}
    assert not late, f"kernels first called after the warm-up (signatures before, after): {late}"
