"""The figures of one row (see docs/reliability.md for the definitions they implement).

- detectable: the first cycle in which the fault is visible in what the master has received — the
  cycle of the injection for a frame that arrives in it (EMCY, boot-up, a second master's SYNC, an
  error frame) or for a refusal (send, disk, signal); the first cycle at or after the heartbeat
  deadline (last heartbeat received + consumer time); the N-th TPDO1 missing in a row (N =
  `bus.missing_tpdo_limit`); for a stuck axis or an encoder jump the first sample of the faulty
  node(s) that differs from the same cycle of the fault-free run;
- periods: SYNC periods from the detectable cycle to the first cycle whose targets follow the ramp-down
  (path rate < 1); where the master cannot command the drives, to the cycle after which every drive
  is in its own stop (quick stop, fault reaction, fault, disabled); for the master killed, from the
  master's last heartbeat + the drives' consumer time to the last drive's fault reaction;
- ropes: from the drives' own positions after every cycle of the stop, the rope lengths l0 + K·s, and
  the pose fitted to the healthy ropes only (ropes none of whose carriages is faulty): the rms residual
  of that fit (the FK residual of the healthy ropes), held against the run's residual cap (what a rope
  tolerates, bridge/windows.py), and the max-margin tensions at that pose widened by what the residual
  costs, k_max·‖residual‖₂ (docs/windows.md);
- targets after standstill: RPDO1 target changes to a drive in operation enabled, read from the CAN
  log after the cycle the path came to rest (and the record's targets after it).
"""
from __future__ import annotations

import math
import struct
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from bridge.allocation import Allocator
from bridge.config import Config
from drivers.cia402 import State
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.jacobian import length_jacobian
from kinematics.tension import TensionCheck, TensionLimits, gated_load_set, load_sets
from tools.faults.campaign import Env, RowRun, T

RAMP_BOUND_PERIODS = 2          # README, Safety: the synchronised ramp within 2 SYNC periods
KILLED_BOUND_PERIODS = 2        # the drives' 0x1016 watch: within 2 periods of its deadline
EMCY_HEARTBEAT = 0x8130
_STOPPING = (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE, State.FAULT, State.SWITCH_ON_DISABLED)


@dataclass
class RowResult:
    """One line of the table (JSON: `asdict`)."""

    id: str
    trigger: str
    where: str
    nodes: list[int]
    moment: str
    k_inject: int | None = None
    k_detect: int | None = None
    k_trip: int | None = None
    cause: str | None = None
    cause_node: int | None = None
    exit_code: int | None = None
    detected: bool = False
    periods: float | None = None
    periods_bound: float | None = None
    residual_mm: float | None = None
    residual_bound_mm: float | None = None
    tension_min_n: float | None = None
    tension_max_n: float | None = None
    tension_ok: bool | None = None
    ropes_stated: bool = False            # the drives' own stop: ropes and tension stated, not gated
    targets_after: int | None = None
    end_wait_s: float | None = None      # a blocked stderr: how long the end of the run waited for it
    log: str = ""
    rrd: str = "—"
    recovered: str = "n/a"
    ok: bool = False
    failures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    def as_json(self) -> dict[str, Any]:
        """Plain values (NaN as None)."""
        d = asdict(self)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


class Ropes:
    """Rope lengths from carriage counts, the fit of a pose to a subset of ropes, tensions at a pose."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.geom = Geometry.from_dict(cfg.geometry)
        self.alloc = Allocator.from_config(cfg)
        self.rope_of_node = {c.node: c.rope for c in cfg.carriage_list}
        self.col_of_node = {n: j for j, n in enumerate(cfg.nodes)}
        self.tension = TensionCheck(self.geom, gated_load_set(load_sets(self.geom, cfg.loads)),
                                    TensionLimits.from_dict(cfg.tension))
        self.t_min = float(cfg.tension["min_n"])
        self.t_max = float(cfg.tension["max_n"])

    def lengths(self, counts: np.ndarray) -> np.ndarray:
        """l = l0 + K·s of the carriages' counts (8,)."""
        return self.alloc.lengths_from_carriages(np.asarray(counts, dtype=float) / self.alloc.counts_per_mm)

    def healthy(self, nodes: tuple[int, ...]) -> np.ndarray:
        """Ropes none of whose carriages is among `nodes` (8,) bool."""
        mask = np.ones(8, dtype=bool)
        for n in nodes:
            mask[self.rope_of_node[n] - 1] = False
        return mask

    def fit(self, l: np.ndarray, mask: np.ndarray, q0: np.ndarray) -> tuple[float, np.ndarray]:
        """Gauss–Newton of the pose to the masked ropes from q0: (rms residual mm, pose)."""
        q = np.array(q0, dtype=float)
        for _ in range(20):
            f = inverse_kinematics(self.geom, q)[mask] - l[mask]
            dq = np.linalg.lstsq(length_jacobian(self.geom, q)[mask], -f, rcond=None)[0]
            q += dq
            if float(np.linalg.norm(dq[:3])) + 1000.0 * float(np.linalg.norm(dq[3:])) < 1e-9:
                break
        f = inverse_kinematics(self.geom, q)[mask] - l[mask]
        return float(np.sqrt(np.mean(f * f))), q

    def tensions(self, q: np.ndarray) -> tuple[bool, float, float]:
        """(feasible, min, max) of the max-margin tensions at pose q over the gated load set."""
        feas = self.tension.check(q)
        t = np.asarray(feas.tensions_n, dtype=float)
        t = t[np.isfinite(t)]
        if not feas.feasible or t.size == 0:
            return False, math.nan, math.nan
        return True, float(t.min()), float(t.max())


def consistency(ropes: Ropes, counts: list[np.ndarray], poses: list[np.ndarray | None],
                mask: np.ndarray, stiffness_n_per_mm: float = 0.0) -> tuple[float, float, float, bool]:
    """Over the samples: max rms residual of the healthy ropes' fit; min and max tension, the max-margin
    ones widened by stiffness × ‖residual‖₂ (the tension change an inconsistency δl costs at most); all
    feasible."""
    worst, t_lo, t_hi, ok = 0.0, math.inf, -math.inf, True
    q = None
    n = int(np.count_nonzero(mask))
    for c, q0 in zip(counts, poses):
        start = q0 if q0 is not None else q
        if start is None:
            from kinematics.forward import forward_kinematics_cold
            start = forward_kinematics_cold(ropes.geom, ropes.lengths(c), workspace=ropes.cfg.workspace).pose
        res, q = ropes.fit(ropes.lengths(c), mask, start)
        worst = max(worst, res)
        feasible, lo, hi = ropes.tensions(q)
        ok = ok and feasible
        if feasible:
            dt = stiffness_n_per_mm * res * math.sqrt(n)
            t_lo, t_hi = min(t_lo, lo - dt), max(t_hi, hi + dt)
    return worst, t_lo, t_hi, ok


def detectable_cycle(run: RowRun, ref: RowRun | None) -> int | None:
    """See the module doc (None when the fault never became visible)."""
    trig, tr = run.row.trigger, run.trace
    k = tr.k_inject
    if k is None:
        return None
    if trig.detect == "now":
        return k
    m = tr.master
    if trig.detect == "tpdo_missing":
        return k + int(m.settings.missing_tpdo_limit) - 1
    rec = run.result.stats.record.arrays()
    if trig.detect == "heartbeat":
        hb = m.heartbeat
        deadline = min(hb.last_seen[n] for n in run.row.nodes if hb.last_seen[n] is not None) + hb.timeout_s
        t = rec["time_s"] + run.result.stats.origin_s
        after = np.flatnonzero(t >= deadline - 1e-9)
        return int(after[0]) if after.size else None
    # sample: the faulty node's position as received differs from the fault-free run's
    assert ref is not None
    cols = [run.rig.cfg.nodes.index(n) for n in run.row.nodes]
    mine = rec["positions_mm"][:, cols]
    theirs = ref.result.stats.record.arrays()["positions_mm"][:, cols]
    n = min(len(mine), len(theirs))
    cpm = np.array([run.rig.cfg.carriage_list[j].counts_per_mm for j in cols])
    diff = np.abs(mine[:n] - theirs[:n]) * cpm > 0.5
    hits = np.flatnonzero(diff.any(axis=1)[k:])
    return k + int(hits[0]) if hits.size else None


def _first(cond: np.ndarray, start: int) -> int | None:
    hits = np.flatnonzero(cond[start:])
    return start + int(hits[0]) if hits.size else None


def wire_target_changes(path: Any, since_wall: float, nodes: list[int]) -> int:
    """RPDO1 target changes, in the CAN log after `since_wall` (time.time()), to a drive whose last
    TPDO1 statusword says operation enabled."""
    from bridge.canlog import load_log

    records, _ = load_log(path, "candump")
    sw: dict[int, int] = {}
    target: dict[int, int] = {}
    changes = 0
    for r in records:
        aid = r.arbitration_id
        node = aid & 0x7F
        if node not in nodes or len(r.data) < 6:
            continue
        if aid - node == 0x180:
            sw[node] = r.data[0] | r.data[1] << 8
        elif aid - node == 0x200:
            tg = struct.unpack_from("<i", r.data, 2)[0]
            if (r.timestamp >= since_wall and node in target and tg != target[node]
                    and sw.get(node, 0) & 0x6F == 0x27):
                changes += 1
            target[node] = tg
    return changes


def check_log(run: RowRun) -> tuple[bool, str]:
    """The CAN log (or its FILE.part, for a log that failed) parses to its last line."""
    from bridge.canlog import load_log

    path = run.log_path if run.log_path.exists() else run.log_path.with_name(run.log_path.name + ".part")
    if not path.exists():
        return False, "no file"
    _, stats = load_log(path, "candump")
    lines = path.read_bytes().count(b"\n")
    whole = stats.complete and stats.bad_lines == 0 and stats.lines == lines and stats.frames > 0
    where = "" if path == run.log_path else " (.part: the failed sink's frames so far)"
    text = f"ok, {stats.frames} frames{where}" if whole else f"FAIL: {stats.summary()}"
    return whole, text


def check_rrd(run: RowRun) -> tuple[bool, str]:
    """The .rrd, where this row writes one: finished and with Rerun's footer."""
    if run.rrd is None and run.rrd_error is None:
        return True, "—"
    if run.rrd is None:
        return False, f"FAIL: {run.rrd_error}"
    from rerun_bindings import check_for_rrd_footer

    return (True, "ok") if check_for_rrd_footer(run.rrd) else (False, "FAIL: no RRD footer")


def recover(run: RowRun, ropes: Ropes) -> tuple[bool, str]:
    """`fault-reset` and a short re-enable on the rig: the fault removed (the repair), a new master
    resets communication, configures, starts, resets the faulted drives, enables all 16 and holds
    0.2 s; recovered when all 16 are in operation enabled, no fault event came, and none moved."""
    from bridge.assembly import master_settings
    from drivers.cia402 import Mode
    from drivers.master import Master
    from drivers.sim.faults import clear_fault

    rig, trig = run.rig, run.row.trigger
    rig.flaky.failing = False                   # the bus works again (also after the kill: its own chain)
    if trig.specs is not None:
        for node in run.row.nodes:
            for spec in trig.specs(node):
                clear_fault(rig.net.drives[node], spec)
    for _ in range(100_000):                    # a new master starts on a fresh socket: nothing stale
        if rig.bus.recv(0.0) is None:
            break
    m = Master(rig.bus, master_settings(ropes.cfg, T, rig.home_offsets), clock=rig.clock)
    faults: list[str] = []
    unsub = m.events.subscribe(lambda ev: faults.append(f"{ev.kind.value} {ev.node}") if ev.is_fault else None)
    try:
        m.reset_communication()
        m.configure()
        m.start()
        faulted = [n for n, s in zip(m.nodes, m.cycle.states) if s in (State.FAULT, State.FAULT_REACTION_ACTIVE)]
        m.fault_reset(faulted, check=False)
        m.set_mode_all(Mode.CYCLIC_SYNC_POSITION)
        rep = m.enable_all(check=False)
        before = np.array(m.last_result.positions, dtype=np.int64)  # type: ignore[union-attr]  # started: a result
        res = m.run_hold(20)
        moved = int(np.max(np.abs(np.array(res.positions, dtype=np.int64) - before)))  # type: ignore[union-attr]  # 20 cycles
        enabled = all(s is State.OPERATION_ENABLED for s in res.states)  # type: ignore[union-attr]  # 20 cycles
        m.disable_all(check=False)
        m.stop()
        m.release_heartbeat_watch()
    except Exception as exc:  # noqa: BLE001 - a recovery that fails is a result, not a crash
        return False, f"no: {type(exc).__name__}: {exc}"
    finally:
        unsub()
        m.close()
    if not enabled or rep.failed or faults or moved > 2:
        why = rep.failed or faults or f"moved {moved} counts"
        return False, f"no: {why}"
    return True, f"yes ({len(faulted)} reset)"


def measure(run: RowRun, env: Env, ropes: Ropes, ref: RowRun | None, *, recovery: bool = True) -> RowResult:
    """All figures of one row and whether it passes (see the module doc and docs/reliability.md)."""
    row, trig = run.row, run.row.trigger
    out = RowResult(row.id, trig.title, row.where, list(row.nodes), row.moment, k_inject=run.trace.k_inject,
                    wall_s=run.wall_s)
    fail = out.failures
    if out.k_inject is None:
        fail.append("the moment never came (no injection)")
    if trig.reaction == "killed":
        _killed(run, ropes, out, env)
    else:
        _session(run, env, ropes, ref, out)
    ok, out.log = check_log(run)
    if not ok:
        fail.append("CAN log")
    ok, out.rrd = check_rrd(run)
    if not ok:
        fail.append(".rrd")
    if recovery and trig.reaction != "none":
        rec_ok, out.recovered = recover(run, ropes)
        if not rec_ok:
            fail.append("recovery")
    out.ok = not fail
    return out


def _session(run: RowRun, env: Env, ropes: Ropes, ref: RowRun | None, out: RowResult) -> None:
    """Detection, reaction, ropes and targets of a row whose session ran to its end."""
    trig, res, fail = run.row.trigger, run.result, out.failures
    if res is None:
        if run.never_at_rest:
            fail.append(f"never at rest: cut off at {run.never_at_rest}")
        else:
            fail.append("the session did not end" if run.display and not run.display["finished"] else "no result")
        return
    st = res.stats
    out.exit_code = int(res.exit_code)
    if res.reason is not None:
        out.cause, out.cause_node = res.reason.cause, res.reason.node
    out.k_trip = st.trip_cycle if st is not None else None
    if trig.reaction == "none":
        _no_fault(run, ropes, out, env)
        return
    if st is None:
        fail.append(f"stopped before the run: {res.reason}")
        return
    k_det = out.k_detect = detectable_cycle(run, ref)
    right = res.reason is not None and res.reason.cause in trig.causes and out.exit_code == trig.exit_code
    if trig.per_node:
        right = right and res.reason.node in run.row.nodes
    out.detected = bool(right and k_det is not None and out.k_trip is not None and out.k_trip >= k_det)
    if not out.detected:
        fail.append("detection")
    if k_det is None or out.k_trip is None:
        return
    rec = st.record.arrays()
    if trig.reaction == "ramp":
        out.periods_bound = RAMP_BOUND_PERIODS
        k_ramp = _first((rec["rate"] < 1.0) & rec["sent"], k_det)
        falling = k_ramp is not None and bool(np.all(np.diff(rec["rate"][k_ramp:]) <= 1e-12)) and rec["rate"][-1] == 0.0
        out.periods = None if k_ramp is None else float(k_ramp - k_det)
        if not falling:
            out.notes.append("the path rate did not fall monotonically to 0")
    else:
        out.periods_bound = _drives_bound(run)
        healthy = [j for j, n in enumerate(ropes.cfg.nodes) if n not in run.row.nodes]
        stopped = np.array([all(s[j] in _STOPPING for j in healthy) for s in run.trace.states])
        h = _first(stopped, k_det + 1)
        out.periods = None if h is None else float(h - 1 - k_det)
    if out.periods is None or out.periods > out.periods_bound:
        fail.append("reaction")
    # ropes during the stop: the drives' own positions after each cycle from the trip to the end
    h0 = out.k_trip + 1
    poses = [rec["pose"][min(h - 1, len(rec["pose"]) - 1)] for h in range(h0, len(run.trace.pos))]
    _ropes(out, ropes, run.trace.pos[h0:], poses, ropes.healthy(run.row.nodes), env, run.caps,
           gated=trig.reaction == "ramp")
    _targets(run, rec, out)


def _drives_bound(run: RowRun) -> float:
    """The drives' own stop: their SYNC-loss watch (0x2000 periods, strictly more) + 1 period."""
    d = next(iter(run.rig.net.drives.values()))
    return float(d.sync_loss_periods + 1)


def _ropes(out: RowResult, ropes: Ropes, counts: list[np.ndarray], poses: list[Any], mask: np.ndarray,
           env: Env, caps: Any, *, gated: bool = True) -> None:
    """The healthy ropes' residual against the run's residual cap (the campaign's bound where the run
    has none) and the tensions it costs. Not `gated` (the drives' own stop, which the master cannot
    command: unreachable, or gone): both stated, and a note says where they are past the bounds."""
    if not counts:
        out.failures.append("no samples of the stop")
        return
    k = caps.stiffness_n_per_mm if caps is not None else 0.0
    worst, lo, hi, feasible = consistency(ropes, counts, poses, mask, k)
    out.residual_mm, out.tension_min_n, out.tension_max_n = worst, lo, hi
    out.residual_bound_mm = caps.residual_mm if caps is not None else env.residual_bound_mm
    out.tension_ok = feasible and lo >= ropes.t_min and hi <= ropes.t_max
    past = [w for w, bad in (("ropes", worst > out.residual_bound_mm), ("tension", not out.tension_ok)) if bad]
    if not gated:
        out.ropes_stated = True
        if past:
            out.notes.append(f"the drives' own stop (the master cannot command them): healthy ropes {worst:.3f} mm "
                             f"from one pose (cap {out.residual_bound_mm:.3f} mm), tensions {lo:.0f}–{hi:.0f} N: "
                             f"stated, not gated (docs/reliability.md, Findings)")
        return
    out.failures += past


def _targets(run: RowRun, rec: dict[str, np.ndarray], out: RowResult) -> None:
    """Target changes after standstill: the record's after the rest cycle, and the wire's (CAN log)."""
    st = run.result.stats
    rest = st.rest_cycle
    if rest is None:
        out.failures.append("never at rest")
        return
    tg = rec["targets_mm"]
    changes = int(np.count_nonzero(np.any(np.diff(tg[max(rest - 1, 0):], axis=0) != 0.0, axis=1)))
    changes += int(np.count_nonzero(rec["sent"][rest + 1:]))
    if run.log_error is None:
        since = run.trace.wall[min(rest, len(run.trace.wall) - 1)]
        changes += wire_target_changes(run.log_path, since, list(run.rig.cfg.nodes))
    else:
        out.notes.append("targets after standstill from the record only (the CAN log failed)")
    out.targets_after = changes
    if changes:
        out.failures.append("targets after standstill")


def _no_fault(run: RowRun, ropes: Ropes, out: RowResult, env: Env) -> None:
    """A blocked stderr: the run ends as without it, and its end waits for the stream about a second."""
    res, d, fail = run.result, run.display or {}, out.failures
    st = res.stats
    out.detected = res.reason is None and res.exit_code == 0 and bool(d.get("finished"))
    if not out.detected:
        fail.append(f"the run did not end ok: {res.reason}")
    out.end_wait_s = d.get("close_wait_s")
    if not d.get("blocked") or d.get("dropped", 0) + d.get("lost", 0) == 0:
        fail.append("the stream was never blocked")
    if d.get("close_wait_s", 99.0) > 1.5:
        fail.append(f"the end waited {d['close_wait_s']:.2f} s for the stream")
    out.notes.append(f"display: {d.get('dropped', 0)} texts dropped, {d.get('lost', 0)} lost; "
                     f"end of run waited {d.get('close_wait_s', math.nan):.2f} s")
    if st is None:
        return
    rec = st.record.arrays()
    h0 = (out.k_inject or 0) + 1
    poses = [rec["pose"][min(h - 1, len(rec["pose"]) - 1)] for h in range(h0, len(run.trace.pos))]
    _ropes(out, ropes, run.trace.pos[h0:], poses, np.ones(8, dtype=bool), env, run.caps)
    _targets(run, rec, out)


def _killed(run: RowRun, ropes: Ropes, out: RowResult, env: Env) -> None:
    """The master killed: every drive stops on its own 0x1016 watch of the master's heartbeat."""
    k, fail = run.trace.kill, out.failures
    if not run.killed or k is None:
        fail.append("the master was not killed")
        return
    nodes = list(ropes.cfg.nodes)
    codes = k["codes"]
    out.cause = "EMCY 0x8130 on " + ("all 16" if len(codes) == len(nodes) else f"{len(codes)} of {len(nodes)}")
    out.detected = sorted(codes) == nodes and all(c == EMCY_HEARTBEAT for c in codes.values())
    if not out.detected:
        fail.append("detection")
    deadline = k["last_heartbeat"] + k["consumer_s"]
    out.periods_bound = KILLED_BOUND_PERIODS
    if codes:
        out.periods = (max(k["faulted"].values()) - deadline) / T
    if out.periods is None or not 0.0 <= out.periods <= KILLED_BOUND_PERIODS:
        fail.append("reaction")
    out.notes.append(f"in-process kill: {1000 * (max(k['faulted'].values(), default=math.nan) - k['t_kill']):.0f} ms "
                     f"from the kill and "
                     f"{1000 * (max(k['faulted'].values(), default=math.nan) - k['last_heartbeat']):.0f} ms "
                     f"from the master's last heartbeat to the last drive's 0x8130 (consumer "
                     f"{1000 * k['consumer_s']:.0f} ms); vcan (tests/test_vcan_master.py, separate processes, "
                     f"kill -9): 250–261 ms after the last heartbeat, 180–225 ms after the kill")
    if not k["standstill"]:
        fail.append("drives still moving at the end")
    _ropes(out, ropes, k["pos"], [None] * len(k["pos"]), np.ones(8, dtype=bool), env, run.caps, gated=False)
    out.targets_after = 0           # nothing is sent after the kill: the bus object is gone
