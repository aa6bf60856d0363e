"""Drives the project did not write, end to end on the lockstep rig: for every drive dynamics of the
matrix (interpolation {none, linear} × delay {0, 1, 2} periods × τ {0, 5, 20, 30 ms}, a set that
differs per axis, one with velocity feed-forward), at 10 ms and at 40 ms SYNC, starting from a config
whose model is wrong:

1. `identify` recovers every drive's response (test_identify.check_models: the same sampled response
   within 0.02 mm rms at speed, the delay exact, τ within 10 % or 1 ms where it is observable);
2. the identified config runs a stride with 0 alarms. Where the drives' feed-forward targets would be
   further from one pose on a master loss than a rope tolerates (bridge/windows.check_held_targets), the
   run is refused before motion with the speed that passes, and the stride runs at that speed;
3. a 1 mm encoder jump at the fastest point of the stride stops the run within JUMP_SYNCS, the stop
   line naming the node and its rope, cause fk_residual (the residual wins: docs/windows.md). Drives
   whose loop has no lag (τ = 0) bring the encoder back to its target within the period, so the jump
   never shows at a SYNC: the run goes on, as the encoders cannot tell (tension sensing can);
4. the identified config with a faster model than the drives' (a period less delay, or τ 5 ms shorter)
   is refused in the ramp-in, before any trajectory cycle, with `node N follows … ms later than its
   model: run cdpr commission identify` (drives of τ < 6 ms without delay have no faster model), and
   one with a slower model (a period more delay, or τ 5 ms longer) in the ramp-in too: with `… ms
   earlier …` where the drives are seen running a period ahead of it, else by the model checks
   themselves (`following_error`, `fk_residual`) before the timing fit has its verdict;
5. the identified config run at the other period is refused before motion.
"""
from __future__ import annotations

import itertools
import math
import re
from pathlib import Path
from typing import Any

import pytest
import yaml
from test_identify import check_models, ci, lockstep_identify, wrong_config
from test_windows import JUMP_COUNTS, JUMP_SYNCS, _fastest

from bridge.config import Config, load_config
from bridge.demo import run_on_rig
from bridge.errors import UserError
from bridge.session import EXIT_FAULT
from bridge.trajectories import demo_stride
from bridge.windows import WindowError
from drivers.sim import FaultSpec

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

VISIBLE = 0.1               # share of a jump left at the next SYNC above which it must be caught
FRACTION = 0.88             # the demo stride's peak carriage speed against the limit
FIX = "run cdpr commission identify"
UNIFORM = [f"tau_ms={tau},delay={d},interp={i}"
           for i, d, tau in itertools.product(("none", "linear"), (0, 1, 2), (0, 5, 20, 30))]
# per axis: τ 8–25 ms with linear interpolation and velocity feed-forward (their leads alike: (d + 1)·T),
# a pure delay without interpolation on nodes 9–12, with linear interpolation on 13–16
MIXED = "tau_ms=8..25,delay=1,interp=linear,vff=on;9-12:tau_ms=0,interp=none,vff=off;13-16:tau_ms=0,vff=off"
VFF = "tau_ms=12,delay=1,interp=none,vff=on"
CASES = UNIFORM + [MIXED, VFF]


def _identified(tmp_path: Path, spec: str, T: float) -> tuple[Config, Path]:
    """Identify the drives from the wrong config and write the identified copy."""
    cfg = load_config(wrong_config(tmp_path))
    ident, truth = lockstep_identify(cfg, spec, T)
    assert not ident.refusals, ident.refusals
    check_models(truth, ident.models, T)
    dst = tmp_path / "identified.yaml"
    text, kept, _ = ci.config_text(cfg, ident, dst)
    ci.write_text(dst, text)
    assert kept
    return load_config(dst), dst


def _run(cfg: Config, spec: str, T: float, fraction: float, **kw: Any) -> tuple[Any, list[str]]:
    res, _, lines = run_on_rig(cfg, demo_stride(cfg, 3.0, T, target_fraction=fraction), period_s=T,
                               dynamics=spec, **kw)
    return res, lines


def _speed_that_passes(cfg: Config, spec: str, T: float) -> float:
    """FRACTION, or the fraction the held-target refusal names."""
    try:
        res, lines = _run(cfg, spec, T, FRACTION)
    except WindowError as exc:
        m = re.search(r"on a master loss the drives' last targets are .* slow the path to at most (\d+) % of its speed",
                      str(exc))
        assert m, str(exc)
        return FRACTION * int(m.group(1)) / 100.0
    assert res.exit_code == 0 and res.reason is None, (str(res.reason), lines[-3:])
    s = res.summary
    assert s["following_max_mm"] < 0.02 and s["residual_comp_max_mm"] < 0.02, s
    return FRACTION


def _clean(cfg: Config, spec: str, T: float, fraction: float) -> None:
    res, lines = _run(cfg, spec, T, fraction)
    assert res.exit_code == 0 and res.reason is None, (str(res.reason), lines[-3:])


def _visible(cfg: Config, node: int, T: float) -> float:
    """The share of a jump still in the encoder at the next SYNC when it came just after one: the drive's
    loop pulls the encoder back to its target with τ, e^(−T/τ)."""
    tau = cfg.carriage(node).drive.lag_s
    return math.exp(-T / tau) if tau > 0 else 0.0


def _jump(cfg: Config, spec: str, T: float, fraction: float) -> bool:
    """A 1 mm jump on node 13 or 3, whichever keeps more of it until the next SYNC: caught where that is
    at least VISIBLE (0.1 mm of carriage); where less, the encoders may not see it at all, and the run
    either goes on or stops on that node. True when it was caught."""
    traj = demo_stride(cfg, 3.0, T, target_fraction=fraction)
    node = max((13, 3), key=lambda n: _visible(cfg, n, T))
    observable = _visible(cfg, node, T) >= VISIBLE
    at = _fastest(cfg, traj, node, T)
    fired: dict[str, int] = {}

    def jump(rig, runner, k):
        if "k" not in fired and k > 0 and runner.tau_s - runner.null_offset_until_s >= at:
            fired["k"] = k
            rig.net.inject(FaultSpec.parse(f"node={node},kind=jump,counts={JUMP_COUNTS}"))
    res, _, lines = run_on_rig(cfg, traj, period_s=T, dynamics=spec, rig_hooks=[jump])
    assert "k" in fired
    if not observable and res.exit_code == 0:   # the encoders did not see it: it takes tension sensing
        assert res.reason is None
        return False
    rope = cfg.carriage(node).rope
    assert res.exit_code == EXIT_FAULT and res.reason is not None, lines[-3:]
    assert res.reason.cause == "fk_residual" and res.reason.node == node, str(res.reason)
    assert 0 <= res.stats.trip_cycle - fired["k"] <= JUMP_SYNCS, (res.stats.trip_cycle, fired)
    stop = next(x for x in lines if x.startswith("stopped: "))
    assert f"on node {node}" in stop and f"node {node}, rope {rope}" in stop, stop
    return True


def _off_model(path: Path, tmp_path: Path, faster: bool) -> Config | None:
    """The identified config with every drive's model off by one period of delay (faster: one less;
    slower: one more), or without that room by τ 5 ms; None where no such model exists."""
    doc = yaml.safe_load(path.read_text())
    car = doc["carriages"]
    sections = [s for s in [car.get("defaults", {})] + list((car.get("overrides") or {}).values()) if "lag_s" in s]
    for sec in sections:
        d, tau = int(sec["delay_periods"]), float(sec["lag_s"])
        if faster and d >= 1 or not faster and d <= 1:
            sec["delay_periods"] = d - 1 if faster else d + 1
        elif faster and tau >= 0.006 or not faster and tau <= 0.09:
            sec["lag_s"] = tau - 0.005 if faster else tau + 0.005
        else:
            return None
    out = tmp_path / ("faster.yaml" if faster else "slower.yaml")
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return load_config(out)


def _ramp_in_refusal(cfg: Config, spec: str, T: float, fraction: float, when: str) -> str:
    """Refused in the ramp-in, before any trajectory cycle: with the model-mismatch line (always for a
    faster model; for a slower one the model checks may trip first, as `following_error` or
    `fk_residual`, still in the ramp-in). Returns the cause."""
    try:
        res, lines = _run(cfg, spec, T, fraction)
    except WindowError as exc:      # a slower model's longer lead: its held targets refused before motion
        assert when == "earlier" and "on a master loss the drives' last targets" in str(exc), str(exc)
        return "held targets, before motion"
    assert res.exit_code == EXIT_FAULT and res.reason is not None, lines[-3:]
    assert max(res.stats.record.tau_s) < res.ramp_s
    if when == "earlier" and res.reason.cause in ("following_error", "fk_residual"):
        return res.reason.cause
    assert res.reason.cause == "model_mismatch", str(res.reason)
    assert re.fullmatch(rf"node {res.reason.node} follows [0-9.]+ ms {when} than its model: {FIX}",
                        res.reason.detail), res.reason.detail
    return res.reason.cause


def _other_period(cfg: Config, spec: str, T: float) -> None:
    other = 0.04 if T == 0.01 else 0.01
    with pytest.raises(UserError, match=rf"identified at a {T * 1e3:g} ms SYNC, this run's is {other * 1e3:g} ms"):
        run_on_rig(cfg, demo_stride(cfg, 3.0, other), period_s=other, dynamics=spec)


@pytest.mark.parametrize("T", [0.01, 0.04], ids=["10ms", "40ms"])
@pytest.mark.parametrize("spec", CASES, ids=[c.replace("=", "").replace(",", "-").replace(";", "+") for c in CASES])
def test_foreign_drives_end_to_end(spec: str, T: float, tmp_path: Path) -> None:
    cfg, path = _identified(tmp_path, spec, T)
    fraction = _speed_that_passes(cfg, spec, T)
    if fraction < FRACTION:
        _clean(cfg, spec, T, fraction)
    caught = _jump(cfg, spec, T, fraction)
    faster = _off_model(path, tmp_path, True)
    if faster is not None:
        _ramp_in_refusal(faster, spec, T, fraction, "later")
    slower = _off_model(path, tmp_path, False)
    slow_cause = _ramp_in_refusal(slower, spec, T, fraction, "earlier") if slower is not None else "not run"
    _other_period(cfg, spec, T)
    print(f"{spec} at {T * 1e3:g} ms: identified, stride clean at {100 * fraction:.0f} % of the speed limit, "
          f"jump {'caught' if caught else 'not seen (less than 0.1 mm of it left at the next SYNC)'}, "
          f"{'a faster model refused in the ramp-in' if faster is not None else 'no faster model exists (not run)'}, "
          f"a slower one refused in the ramp-in ({slow_cause}), "
          f"other period refused")
