"""`enable`, `disable`, `fault-reset`, `home` and `jog`: CiA 402 state changes in parallel and single-carriage
moves in CSP at the SYNC rate, each ending with the drives disabled (see connect.leave)."""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass

from bridge.errors import UserError
from drivers.cia402 import State
from drivers.errors import StateError
from drivers.master import Master, StateReport
from drivers.protocol import node_span
from tools.commission.connect import Link, bring_up, fault_codes
from tools.commission.table import show_table

DEFAULT_JOG_SPEED_MM_S = 10.0   # slow enough to watch the platform and stop it
DEFAULT_JOG_HOLD_S = 0.5        # hold after the move before the drives are disabled again
IN_POSITION_MM = 0.01           # the jogged carriage must end this close to its target
QUINTIC_V = 1.875               # peak velocity of the quintic smoothstep: 1.875 D/T
QUINTIC_A = 5.7735              # peak acceleration: 5.7735 D/T²


def _report_failed(rep: StateReport, what: str) -> int:
    """One line per node that failed (stderr), a summary line (stdout); 1 if any failed."""
    for n, s in sorted(rep.failed.items()):
        print(f"node {n}: {what} failed ({s})", file=sys.stderr)
    ok = f"{what}: {len(rep.ok)} drive(s) ok" + (f" (nodes {node_span(rep.ok)})" if rep.ok else "")
    print(ok + (f", {len(rep.failed)} failed" if rep.failed else "") + f" in {rep.cycles} SYNC cycles")
    return 1 if rep.failed else 0


def _hold(m: Master, seconds: float) -> None:
    """Keep SYNC and heartbeats going for `seconds` (Ctrl-C ends it early)."""
    if seconds <= 0:
        return
    end = m.clock.now() + seconds
    try:
        while m.clock.now() < end:
            m.hold_cycle()
    except KeyboardInterrupt:
        print("interrupted: disabling", file=sys.stderr)


def run_enable(args: argparse.Namespace, lk: Link, nodes: list[int]) -> int:
    """Enable operation on the selected drives in parallel, hold `--hold` s, then disable on exit."""
    if not (math.isfinite(args.hold) and args.hold >= 0):
        raise UserError(f"--hold {args.hold:g}: expected seconds >= 0", 2)
    bring_up(lk)
    rep = lk.master.enable_all(nodes, check=False)
    code = _report_failed(rep, "enable")
    if rep.ok:
        _hold(lk.master, args.hold)
    print("drives disabled again on exit (they cannot stay enabled without this master's SYNC and heartbeat)")
    return code


def run_disable(args: argparse.Namespace, lk: Link, nodes: list[int]) -> int:
    """Disable the selected drives (switch on disabled) in parallel."""
    bring_up(lk, refuse_faults=False)
    return _report_failed(lk.master.disable_all(nodes, check=False), "disable")


def run_fault_reset(args: argparse.Namespace, lk: Link, nodes: list[int]) -> int:
    """Fault reset (rising edge of controlword bit 7) on the selected drives in FAULT, in parallel."""
    bring_up(lk, refuse_faults=False)
    m = lk.master
    faulted = [n for n, s in zip(m.nodes, m.cycle.states)
               if n in nodes and s in (State.FAULT, State.FAULT_REACTION_ACTIVE)]
    if not faulted:
        print(f"no drive in fault (nodes {node_span(nodes)})")
        return 0
    print(f"in fault: {fault_codes(m, faulted)}")
    return _report_failed(m.fault_reset(faulted, check=False), "fault reset")


def run_home(args: argparse.Namespace, lk: Link, nodes: list[int]) -> int:
    """Homing with the YAML's method on the selected drives in parallel; per-node result and position."""
    bring_up(lk)
    m = lk.master
    m.enable_all(nodes)
    failed: dict[int, str] = {}
    try:
        m.home_all(nodes)
    except StateError as exc:
        failed = exc.failed
    m.run_hold(2)
    rows = []
    for n in nodes:
        i = m.nodes.index(n)
        c = m.cycle.positions[i]
        cpm = lk.cfg.carriage(n).counts_per_mm
        rows.append([n, failed.get(n, "homed"), f"{c / cpm:.4f}", c])
    show_table("homing", ["node", "result", "position (mm)", "counts"], rows)
    print(f"homing method {m.settings.homing_method}: {len(nodes) - len(failed)} of {len(nodes)} drive(s) homed"
          + (f", failed: nodes {node_span(sorted(failed))}" if failed else ""))
    return 1 if failed else 0


@dataclass(frozen=True)
class JogPlan:
    """One carriage move: node, start/end in counts, the SYNC-rate quintic profile's length."""

    node: int
    start: int
    end: int
    steps: int
    peak_speed_mm_s: float

    def target(self, k: int) -> int:
        """Target counts at SYNC k (1..steps): quintic smoothstep, rest to rest."""
        u = min(k / self.steps, 1.0)
        s = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
        return self.start + int(round((self.end - self.start) * s))


def jog_limits(lk: Link, node: int, speed: float | None) -> float:
    """The jog speed (mm/s): --speed or the default, bounded by the carriage and rope speed limits."""
    car = lk.cfg.carriage(node)
    rope_v = float(lk.cfg.ropes["max_speed_mm_s"]) / 2.0  # one moving pulley carriage: rope at 2·v
    vmax = min(car.max_speed_mm_s, rope_v)
    if speed is None:
        return min(DEFAULT_JOG_SPEED_MM_S, vmax)
    if not (math.isfinite(speed) and speed > 0):
        raise UserError(f"--speed {speed:g}: expected mm/s > 0", 2)
    if speed > vmax:
        raise UserError(f"--speed {speed:g} mm/s: above node {node}'s limit {vmax:g} mm/s "
                        f"(carriage {car.max_speed_mm_s:g}, rope {rope_v * 2:g}/2)", 2)
    return speed


def plan_jog(lk: Link, node: int, start_counts: int, d_mm: float, speed: float) -> JogPlan:
    """Plan the move or refuse (one line) if it would leave the carriage's travel."""
    car = lk.cfg.carriage(node)
    lo, hi = car.travel_mm
    s0 = start_counts / car.counts_per_mm
    s1 = s0 + d_mm
    if not (lo <= s0 <= hi):
        raise UserError(f"jog node {node}: carriage at {s0:.3f} mm is outside its travel [{lo:g}, {hi:g}] mm "
                        "(home it first)", 1)
    if not (lo <= s1 <= hi):
        raise UserError(f"jog node {node} by {d_mm:+g} mm refused: {s0:.3f} -> {s1:.3f} mm leaves its travel "
                        f"[{lo:g}, {hi:g}] mm", 1)
    dist = abs(d_mm)
    t = max(QUINTIC_V * dist / speed, math.sqrt(QUINTIC_A * dist / car.max_accel_mm_s2))
    steps = max(1, math.ceil(t / lk.period_s))
    return JogPlan(node, start_counts, start_counts + int(round(d_mm * car.counts_per_mm)), steps,
                   QUINTIC_V * dist / (steps * lk.period_s))


def confirm(args: argparse.Namespace, text: str, what: str = "jog") -> None:
    """Warn; go on with --yes or a 'y' typed on a terminal, else refuse (one line naming `what`)."""
    print(f"warning: {text}", file=sys.stderr)
    if args.yes:
        return
    if not sys.stdin.isatty():
        raise UserError(f"{text}: add --yes to confirm (no terminal to ask on)", 2)
    try:
        answer = input("move? [y/N] ")
    except EOFError:
        answer = ""
    if answer.strip().lower() not in ("y", "yes"):
        raise UserError(f"{what} cancelled: nothing moved", 1)


def run_jog(args: argparse.Namespace, lk: Link, nodes: list[int]) -> int:
    """Move one carriage by --mm in CSP (quintic profile at the SYNC rate), hold, report; partner holds."""
    cfg, node = lk.cfg, args.node
    if node not in cfg.nodes:
        raise UserError(f"--node {node}: not a carriage of {cfg.path.name} (nodes {node_span(cfg.nodes)})", 2)
    if node not in nodes:
        raise UserError(f"--node {node} is not among --nodes {node_span(nodes)}", 2)
    if not (math.isfinite(args.mm) and args.mm != 0):
        raise UserError(f"--mm {args.mm:g}: expected a non-zero distance in mm", 2)
    speed = jog_limits(lk, node, args.speed)
    car = cfg.carriage(node)
    partner = next(n for n in cfg.nodes_of_rope(car.rope) if n != node)
    m = lk.master
    plan_jog(lk, node, int(m.read(node, 0x6064, 0, "i")), args.mm, speed)  # refuse before asking
    change = f"{2 * abs(args.mm):g} mm {'shorter' if args.mm > 0 else 'longer'}"
    confirm(args, f"jog moves node {node} by {args.mm:+g} mm: rope {car.rope} gets {change}, the platform will move")
    bring_up(lk)
    i = m.nodes.index(node)
    plan = plan_jog(lk, node, int(m.cycle.positions[i]), args.mm, speed)
    m.enable_all(nodes)
    p_start = list(m.cycle.positions)
    clock, period = m.clock, lk.period_s
    t_next = clock.now()
    for k in range(1, plan.steps + 1):
        targets = list(m.hold)
        targets[i] = plan.target(k)
        res = m.exchange(m.controlwords, targets)
        bad = {m.nodes[j]: s.value for j, s in enumerate(res.states)
               if m.nodes[j] in nodes and s is not State.OPERATION_ENABLED}
        if bad:
            raise UserError(f"jog stopped at {k * period:.2f} s: " +
                            ", ".join(f"node {n}: {s}" for n, s in sorted(bad.items())), 1)
        t_next += period
        clock.sleep(t_next - clock.now())
    m.hold[i] = plan.end
    _hold(m, DEFAULT_JOG_HOLD_S if args.hold is None else args.hold)
    pos = list(m.cycle.positions)
    cpm = car.counts_per_mm
    moved = (pos[i] - p_start[i]) / cpm
    err = (pos[i] - plan.end) / cpm
    j = m.nodes.index(partner) if partner in m.nodes else None
    partner_text = (f"partner node {partner} moved {(pos[j] - p_start[j]) / cpm:+.4f} mm"
                    if j is not None else f"partner node {partner} not driven (not in --nodes)")
    print(f"node {node}: {p_start[i] / cpm:.4f} -> {pos[i] / cpm:.4f} mm, moved {moved:+.4f} mm "
          f"(asked {args.mm:+g}, error {err:+.4f} mm) in {plan.steps * period:.2f} s at <= "
          f"{plan.peak_speed_mm_s:.1f} mm/s; {partner_text}")
    if abs(err) > IN_POSITION_MM:
        print(f"node {node}: not in position: {err:+.4f} mm from the target", file=sys.stderr)
        return 1
    return 0
