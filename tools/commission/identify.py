"""`identify`: measure each carriage's CSP response on the machine (target sent, position reported, at
every SYNC), fit the drive model to it and write the result into a copy of the robot YAML
(docs/commissioning.md, *identify*).

The two carriages of each rope move in antiphase (s₁ = s₁⁰ + u, s₂ = s₂⁰ − u), so s₁ + s₂ and with
it the rope length l = l0 + K·(s₁ + s₂) stay put and the platform stands still; only the drives' own
difference in lag shows in the rope. The signal u is the chirp of drivers/identify.py, scaled to
LIMIT_SHARE of the speed and acceleration limits, to the travel left around the current positions,
and so that two drives anywhere in the prior (τ 0–30 ms, delay 0–2 periods) change their rope by no more
than ROPE_BUDGET_MM (s₁ + s₂ within ROPE_BUDGET_MM / |K|): that last bound is the one that sets the speed.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from bridge.allocation import PULLEY_GAIN
from bridge.config import Config, default_config_path, parse_config, shipped_config_dir
from bridge.errors import UserError
from drivers.cia402 import State
from drivers.drive_model import DriveModel
from drivers.identify import (
    LEAD_PERIODS,
    PRIOR_LAG_S,
    SETTLE_S,
    Excitation,
    common_disturbances,
    design_excitation,
    fit_drives,
    residuals,
)
from drivers.protocol import node_span
from drivers.realtime import DEFAULT_RT_PRIORITY
from tools.commission.configfile import HEADER_MARK, identified_text, model_entry, write_text
from tools.commission.connect import Link, bring_up, leave
from tools.commission.table import current_report, format_table, hex32

LIMIT_SHARE = 0.7          # of each carriage's max_speed_mm_s and max_accel_mm_s2
ROPE_BUDGET_MM = 0.5       # rope-length inconsistency allowed within a pair during the excitation
TRAVEL_MARGIN_MM = 1.0     # kept from either end of a carriage's travel
MIN_AMPLITUDE_MM = 0.02    # less room than this around a carriage: refused (move it first)
FIT_RMS_CAP_MM = 0.05      # rms fit error, scaled to the carriage speed limit, above which no model fits
MIN_VALID_SHARE = 0.5      # of the SYNCs in motion that must count in the fit (TPDO1 in time, undisturbed)
MOVED_SHARE = 0.5          # a drive whose reported motion is below this share of its targets' did not move
CHIRP_S = 2.0              # the chirp's length (the excitation adds its lead-in and settling)
REFITS = 3                 # fits again at most this often without the moments found (common_disturbances)
GAP_FACTOR = 1.5           # a SYNC this late (× T): the drives may have run periods alone; the next
#                            SETTLE_S of samples do not count in the fit


# --------------------------------------------------------------------------- plan

def rope_pairs(cfg: Config, nodes: Sequence[int]) -> list[tuple[int, int]]:
    """The ropes whose two carriages are both selected, as node pairs; UserError (exit 2) if `nodes`
    splits a pair (identify moves the two carriages of a rope together)."""
    sel = set(nodes)
    pairs = []
    for n in sorted(sel):
        a, b = cfg.nodes_of_rope(cfg.carriage(n).rope)
        if not {a, b} <= sel:
            other = b if n == a else a
            raise UserError(f"--nodes {node_span(nodes)} splits rope {cfg.carriage(n).rope}: identify moves "
                            f"its two carriages (nodes {a} and {b}) in antiphase, so select node {other} too", 2)
        if (a, b) not in pairs:
            pairs.append((a, b))
    return pairs


def signs(cfg: Config, nodes: Sequence[int]) -> np.ndarray:
    """+1 for the first carriage of each rope, −1 for the second: s₁ + s₂ stays constant."""
    return np.array([1.0 if n == cfg.nodes_of_rope(cfg.carriage(n).rope)[0] else -1.0 for n in nodes])


def travel_room(cfg: Config, positions_counts: Mapping[int, int]) -> float:
    """The amplitude the travel allows around the current positions (mm, TRAVEL_MARGIN_MM kept);
    UserError (exit 1) naming the carriage where there is too little."""
    room = math.inf
    for n, counts in positions_counts.items():
        car = cfg.carriage(n)
        lo, hi = car.travel_mm
        s = counts / car.counts_per_mm
        if not lo <= s <= hi:
            raise UserError(f"identify node {n}: carriage at {s:.3f} mm is outside its travel [{lo:g}, {hi:g}] mm "
                            "(home it first)", 1)
        r = min(s - lo, hi - s) - TRAVEL_MARGIN_MM
        if r < MIN_AMPLITUDE_MM:
            raise UserError(f"identify node {n}: carriage at {s:.3f} mm leaves {max(r, 0.0):.3f} mm of its travel "
                            f"[{lo:g}, {hi:g}] mm beyond a {TRAVEL_MARGIN_MM:g} mm margin: jog it towards mid-travel "
                            "first", 1)
        room = min(room, r)
    return room


def plan(cfg: Config, nodes: Sequence[int], positions_counts: Mapping[int, int], period_s: float,
         chirp_s: float = CHIRP_S) -> Excitation:
    """The excitation for these carriages at their positions (module doc)."""
    cars = [cfg.carriage(n) for n in nodes]
    return design_excitation(
        period_s, max_speed_mm_s=LIMIT_SHARE * min(c.max_speed_mm_s for c in cars),
        max_accel_mm_s2=LIMIT_SHARE * min(c.max_accel_mm_s2 for c in cars),
        max_amplitude_mm=travel_room(cfg, positions_counts),
        max_spread_mm=ROPE_BUDGET_MM / abs(PULLEY_GAIN), chirp_s=chirp_s)


def rope_inconsistency_mm(ex: Excitation) -> float:
    """The largest rope-length change a pair's lag difference can cause during `ex`: |K|·(s₁ + s₂)."""
    return abs(PULLEY_GAIN) * ex.spread_mm


def describe_excitation(ex: Excitation, nodes: Sequence[int], pairs: Sequence[tuple[int, int]]) -> list[str]:
    """What will move, how, and the bound on the ropes (printed before asking)."""
    T = ex.period_s
    closed = abs(PULLEY_GAIN) * (PRIOR_LAG_S[1] + 2 * T) * ex.peak_speed_mm_s
    return [f"identify: nodes {node_span(nodes)} ({len(pairs)} rope(s), each rope's two carriages in antiphase: "
            f"s1 + s2 constant), SYNC {T * 1e3:g} ms",
            f"excitation: chirp {ex.f_lo_hz:.3g}-{ex.f_hi_hz:.3g} Hz over {ex.chirp_s:g} s ({ex.duration_s:.2f} s of "
            f"SYNC with lead-in and settling), amplitude {ex.amplitude_mm:.3f} mm, peak {ex.peak_speed_mm_s:.2f} mm/s, "
            f"{ex.peak_accel_mm_s2:.0f} mm/s^2 (size set by {ex.bound_by})",
            f"rope-length inconsistency within a pair <= {rope_inconsistency_mm(ex):.2f} mm for drives anywhere in "
            f"tau {PRIOR_LAG_S[0] * 1e3:g}-{PRIOR_LAG_S[1] * 1e3:g} ms, delay 0-2 periods (budget "
            f"{ROPE_BUDGET_MM:g} mm; (30 ms + 2T)·v·2 = {closed:.2f} mm)"]


# --------------------------------------------------------------------------- record

@dataclass
class Recording:
    """Targets sent and positions reported (counts) at every SYNC of the excitation, per carriage."""

    nodes: list[int]
    start: np.ndarray           # (c,) the hold position the excitation is relative to
    targets: np.ndarray         # (n, c)
    positions: np.ndarray       # (n, c)
    valid: np.ndarray           # (n, c) bool: TPDO1 in time, not just after a late SYNC
    late_syncs: int = 0


def record(lk: Link, nodes: Sequence[int], ex: Excitation) -> Recording:
    """Run the excitation on enabled drives in CSP, one target per SYNC (module doc); the other
    selected carriages hold. UserError (exit 1) if a drive leaves operation enabled."""
    m, cfg, T = lk.master, lk.cfg, lk.period_s
    slots = [m.nodes.index(n) for n in nodes]
    cpm = np.array([cfg.carriage(n).counts_per_mm for n in nodes])
    start = np.array([m.hold[i] for i in slots], dtype=np.int64)
    tg = start + np.rint(signs(cfg, nodes) * ex.signal_mm[:, None] * cpm).astype(np.int64)
    n = len(tg)
    pos = np.empty_like(tg)
    valid = np.ones(tg.shape, dtype=bool)
    late, quiet_until = 0, -1
    clock = m.clock
    t_next = clock.now()
    for k in range(n):
        targets = list(m.hold)
        for j, i in enumerate(slots):
            targets[i] = int(tg[k, j])
        res = m.exchange(m.controlwords, targets)
        bad = {nodes[j]: res.states[i].value for j, i in enumerate(slots)
               if res.states[i] is not State.OPERATION_ENABLED}
        if bad:
            raise UserError(f"identify stopped at {k * T:.2f} s: " +
                            ", ".join(f"node {nd}: {s}" for nd, s in sorted(bad.items())), 1)
        pos[k] = res.positions[slots]
        ok = ~res.missing_mask[slots]
        if res.ambiguous_mask is not None:
            ok &= ~res.ambiguous_mask[slots]
        if k and res.sync_gap_s > GAP_FACTOR * T:
            late += 1
            quiet_until = k + int(math.ceil(SETTLE_S / T))
        valid[k] = ok & (k > quiet_until)
        t_next += T
        now = clock.now()
        if now > t_next + T:     # far behind: start the beat afresh rather than send a burst of SYNCs
            t_next = now
        clock.sleep(t_next - now)
    return Recording(list(nodes), start, tg, pos, valid, late)


# --------------------------------------------------------------------------- fit

@dataclass(frozen=True)
class NodeResult:
    """One carriage: its identified model and how well it fits, scaled to the carriage speed limit."""

    node: int
    model: DriveModel
    rms_mm: float
    worst_mm: float
    limit_mm_s: float           # the carriage's max_speed_mm_s: "at speed"
    scale: float                # limit / the excitation's peak speed
    moved_mm: float             # peak to peak reported
    sent_mm: float              # peak to peak of the targets
    serial: int | None
    refused: str | None = None

    @property
    def rms_at_speed_mm(self) -> float:
        """The rms fit error scaled to the carriage speed limit (the model is linear in the motion)."""
        return self.rms_mm * self.scale

    @property
    def worst_at_speed_mm(self) -> float:
        """The worst fit error scaled to the carriage speed limit."""
        return self.worst_mm * self.scale


@dataclass
class Identification:
    """What `identify` found: per carriage, and how it was measured."""

    period_s: float
    excitation: Excitation
    results: list[NodeResult]
    late_syncs: int = 0
    rope_change_mm: float = 0.0    # the largest |K·(Δs₁ + Δs₂)| reported within a pair
    disturbed: int = 0             # moments many drives left their models together (left out of the fit)
    at: _dt.datetime = field(default_factory=lambda: _dt.datetime.now(_dt.UTC))

    @property
    def refusals(self) -> list[str]:
        """One line per carriage whose model is refused."""
        return [r.refused for r in self.results if r.refused]

    @property
    def models(self) -> dict[int, DriveModel]:
        """node → identified DriveModel (accepted ones)."""
        return {r.node: r.model for r in self.results if not r.refused}


def _sig(x: float, digits: int = 3) -> float:
    return float(f"{x:.{digits}g}")


def fit(cfg: Config, rec: Recording, ex: Excitation, serials: Mapping[int, int] | None = None) -> Identification:
    """Fit every carriage of `rec` (drivers/identify.py fit_drives); refuse a drive that did not move
    or that no model fits within FIT_RMS_CAP_MM at its speed limit."""
    T = ex.period_s
    cpm = np.array([cfg.carriage(n).counts_per_mm for n in rec.nodes])
    offset = np.median(rec.positions[:LEAD_PERIODS] - rec.start, axis=0)     # standstill offset, counts
    u = (rec.targets - rec.start) / cpm
    y = (rec.positions - rec.start - offset) / cpm
    settle = int(math.ceil(SETTLE_S / T))
    valid, disturbed = rec.valid, 0
    try:
        fits = fit_drives(u, y, T, valid=valid, resolution_mm=1.0 / cpm)
        for _ in range(REFITS):        # fit again without the moments many drives left their models at once
            valid, more = common_disturbances(residuals(u, y, T, [f.model for f in fits]), valid, 1.0 / cpm, settle)
            if not more:
                break
            disturbed += more
            fits = fit_drives(u, y, T, valid=valid, resolution_mm=1.0 / cpm)
    except ValueError as exc:          # too little of the recording left to fit
        raise UserError(f"identify: {exc} ({rec.late_syncs} late SYNC(s), "
                        f"{int((~rec.valid).all(axis=1).sum())} SYNC(s) without a TPDO): run it again", 1) from None
    out = []
    for j, (n, f) in enumerate(zip(rec.nodes, fits)):
        car = cfg.carriage(n)
        ok = valid[:, j]
        moved = float(np.ptp(y[ok, j]))
        sent = float(np.ptp(u[:, j]))
        scale = car.max_speed_mm_s / ex.peak_speed_mm_s
        why = None
        moving = np.abs(np.diff(u[:, j], prepend=u[0, j])) > 0      # the SYNCs whose target moved
        kept = int(np.sum(ok & moving))
        if kept < MIN_VALID_SHARE * int(moving.sum()):
            why = (f"node {n}: only {kept} of the {int(moving.sum())} SYNCs in motion brought its TPDO1 in time and "
                   f"undisturbed ({rec.late_syncs} late SYNC(s), {disturbed} disturbed moment(s)): too little to fit, "
                   "run it again")
        elif moved < MOVED_SHARE * sent:
            why = (f"node {n} did not move: {moved:.4f} mm peak to peak reported for {sent:.4f} mm sent "
                   f"(is it enabled, is the mechanism free?)")
        elif f.rms_mm * scale > FIT_RMS_CAP_MM:
            why = (f"node {n}: no drive model fits: rms error {f.rms_mm * scale:.3f} mm at {car.max_speed_mm_s:g} mm/s "
                   f"({f.rms_mm * 1e3:.2f} µm at the excitation's {ex.peak_speed_mm_s:.2f} mm/s), above the "
                   f"{FIT_RMS_CAP_MM:g} mm cap (best: {f.model.describe()})")
        out.append(NodeResult(n, f.model, f.rms_mm, f.worst_mm, car.max_speed_mm_s, scale, moved, sent,
                              None if serials is None else serials.get(n), why))
    col = {n: j for j, n in enumerate(rec.nodes)}
    change = 0.0
    for a, b in rope_pairs(cfg, rec.nodes):
        ok = valid[:, col[a]] & valid[:, col[b]]
        if ok.any():
            change = max(change, float(np.max(np.abs(y[ok, col[a]] + y[ok, col[b]]))) * abs(PULLEY_GAIN))
    refuse_over_caps(cfg, out, T)
    return Identification(T, ex, out, rec.late_syncs, change, disturbed)


def refuse_over_caps(cfg: Config, results: list[NodeResult], period_s: float) -> None:
    """Refuse each fit whose model-check window at its carriage speed limit would exceed the cap of what a
    rope tolerates at the home pose (bridge/windows.py `derive_windows`), naming the node and the figure:
    `cdpr run` would refuse it anyway, and the field engineer should hear it here."""
    from bridge.windows import WindowError, derive_windows, reference_caps

    caps = reference_caps(cfg)
    pending = [r for r in results if r.refused is None]
    while pending:
        fit_map = {"sync_period_ms": period_s * 1e3, "fit_rms_mm": {r.node: r.rms_mm for r in pending},
                   "worst_at_speed_mm": {r.node: r.worst_at_speed_mm for r in pending}}
        try:
            derive_windows(cfg, None, fit_map, caps=caps)
            return
        except WindowError as exc:
            hit = next((r for r in pending if r.node == exc.node), None)
            if hit is None:            # the YAML's own residual floor: the run's refusal says so
                return
            results[results.index(hit)] = replace(hit, refused=f"{exc} (caps at the home pose)")
            pending.remove(hit)


def identify(lk: Link, nodes: Sequence[int], ex: Excitation, serials: Mapping[int, int] | None = None, *,
             rt_priority: int = 0) -> Identification:
    """Record the excitation on the enabled drives (SCHED_FIFO at `rt_priority` if permitted, 0 = off),
    leave them safe (`connect.leave`: disabled, pre-operational, master watch off: nothing waits on this
    program while it computes), then fit: the one code path of the command and of `cdpr demo`."""
    from drivers.realtime import fifo

    with fifo(rt_priority):       # real-time for the cyclic recording (the caller's thread)
        rec = record(lk, nodes, ex)
    leave(lk)
    return fit(lk.cfg, rec, ex, serials)


# --------------------------------------------------------------------------- output

def structure_name(m: DriveModel) -> str:
    """'pure delay', 'linear', 'none', 'none + vff' (canonical structures)."""
    c = m.canonical()
    if c.lag_s == 0:
        return "pure delay"
    return c.interpolation + (" + vff" if c.velocity_feed_forward else "")


def format_identification(ident: Identification) -> str:
    """The table: node, model, τ, delay, rms fit, worst error at speed, serial, result."""
    speeds = {r.limit_mm_s for r in ident.results}
    at = f"{speeds.pop():g} mm/s" if len(speeds) == 1 else "speed limit"
    rows = [[r.node, structure_name(r.model), f"{r.model.lag_s * 1e3:.2f}", r.model.delay_periods,
             f"{r.rms_mm * 1e3:.3f}", f"{r.worst_at_speed_mm:.4f}", hex32(r.serial),
             "ok" if not r.refused else "REFUSED"] for r in ident.results]
    table = format_table(["node", "model", "tau (ms)", "delay", "rms fit (µm)", f"worst at {at} (mm)",
                          "serial", "result"], rows)
    worst = max(ident.results, key=lambda r: r.worst_at_speed_mm)
    tail = (f"{len(ident.results) - len(ident.refusals)} of {len(ident.results)} drive(s) identified at a "
            f"{ident.period_s * 1e3:g} ms SYNC; worst fit error at speed {worst.worst_at_speed_mm:.4f} mm (node "
            f"{worst.node}), rms fit cap {FIT_RMS_CAP_MM:g} mm at speed")
    tail += f"; ropes changed by up to {ident.rope_change_mm:.3f} mm within a pair"
    if ident.late_syncs or ident.disturbed:
        tail += (f"; {ident.late_syncs} late SYNC(s), {ident.disturbed} moment(s) drives left their models together: "
                 f"{SETTLE_S:g} s after each left out of the fit")
    return table + "\n" + tail


def as_json(ident: Identification, written: Path | None) -> dict[str, Any]:
    """The identification as a JSON-able dict (`--json`)."""
    ex = ident.excitation
    return {
        "sync_period_ms": ident.period_s * 1e3,
        "excitation": {"f_lo_hz": ex.f_lo_hz, "f_hi_hz": ex.f_hi_hz, "chirp_s": ex.chirp_s,
                       "duration_s": ex.duration_s, "amplitude_mm": ex.amplitude_mm,
                       "peak_speed_mm_s": ex.peak_speed_mm_s, "peak_accel_mm_s2": ex.peak_accel_mm_s2,
                       "rope_inconsistency_mm": rope_inconsistency_mm(ex), "bound_by": ex.bound_by},
        "drives": {str(r.node): {**model_entry(r.model), "model": structure_name(r.model),
                                 "rms_mm": r.rms_mm, "worst_mm": r.worst_mm, "rms_at_speed_mm": r.rms_at_speed_mm,
                                 "worst_at_speed_mm": r.worst_at_speed_mm, "serial_number": r.serial,
                                 "result": "ok" if not r.refused else "refused", "refused": r.refused}
                   for r in ident.results},
        "late_syncs": ident.late_syncs,
        "disturbed": ident.disturbed,
        "rope_change_mm": ident.rope_change_mm,
        "written": None if written is None else str(written),
        "result": "refused" if ident.refusals else "ok",
    }


def section(ident: Identification, old: Mapping[str, Any] | None) -> tuple[dict[str, Any], list[int]]:
    """The `identification` section: this run's entries merged into an earlier section measured at the
    same SYNC period (one at another period is replaced: its nodes are returned as dropped)."""
    ms = ident.period_s * 1e3
    ms_val: float | int = int(round(ms)) if abs(ms - round(ms)) < 1e-9 else round(ms, 3)
    keys = ("serial_numbers", "fit_rms_mm", "worst_at_speed_mm")
    new: dict[str, dict[int, Any]] = {
        "serial_numbers": {r.node: int(r.serial or 0) for r in ident.results},
        "fit_rms_mm": {r.node: _sig(r.rms_mm) for r in ident.results},
        "worst_at_speed_mm": {r.node: _sig(r.worst_at_speed_mm) for r in ident.results}}
    dropped: list[int] = []
    if old and abs(float(old.get("sync_period_ms", -1)) - ms) < 1e-9:
        for k in keys:
            new[k] = dict(sorted({**(old.get(k) or {}), **new[k]}.items()))
    elif old:
        dropped = sorted({n for k in keys for n in (old.get(k) or {})} - {r.node for r in ident.results})
    return {"sync_period_ms": ms_val, **new}, dropped


def header(ident: Identification, src: Path) -> str:
    """The copy's comment header: what was identified, when, at which SYNC, from which file."""
    nodes = node_span([r.node for r in ident.results])
    when = ident.at.strftime("%Y-%m-%d %H:%M UTC")
    return (f"{HEADER_MARK}, {when}: the drive model of carriages {nodes} (carriages.overrides:\n"
            f"# lag_s, delay_periods, interpolation, velocity_feed_forward) measured at a "
            f"{ident.period_s * 1e3:g} ms SYNC;\n# fit figures and serial numbers in `identification` at the end. "
            f"Copied from {src}.")


def config_text(cfg: Config, ident: Identification, dst: Path) -> tuple[str, bool, list[int]]:
    """The text of the identified copy of `cfg` to be written at `dst`: (text, comments kept, nodes whose
    earlier identification entries were dropped)."""
    src_text = cfg.path.read_text(encoding="utf-8")
    old = (yaml.safe_load(src_text) or {}).get("identification")
    sec, dropped = section(ident, old if isinstance(old, dict) else None)
    overrides = {n: model_entry(m) for n, m in ident.models.items()}
    text, kept = identified_text(src_text, cfg.path, dst, overrides, sec, header(ident, cfg.path),
                                 {"serial_numbers": lambda v: f"0x{int(v):08X}"})
    return text, kept, dropped


def identified_config(cfg: Config, ident: Identification) -> Config:
    """`cfg` with the identified models, validated (what `--write-config` would write, not written)."""
    text, _, _ = config_text(cfg, ident, cfg.path)
    return parse_config(text, file=f"{cfg.path} (identified)", path=cfg.path)


# --------------------------------------------------------------------------- the command

def _output(args: argparse.Namespace, cfg: Config) -> Path | None:
    """--write-config FILE / --in-place, checked before anything moves (exit 2)."""
    from bridge.outfiles import check_creatable, same_file

    if args.in_place and args.write_config:
        raise UserError("--write-config and --in-place: give one (--in-place rewrites the input config)", 2)
    if args.in_place:
        shipped = shipped_config_dir().resolve()
        if cfg.path.resolve().parent == shipped or same_file(cfg.path, default_config_path()):
            raise UserError(f"--in-place: {cfg.path} is a shipped config; write a copy with --write-config FILE", 2)
        return check_creatable("--in-place", cfg.path)
    if not args.write_config:
        return None
    dst = check_creatable("--write-config", args.write_config)
    if same_file(dst, cfg.path):
        raise UserError(f"--write-config {dst} is the input config: refusing to rewrite it without --in-place", 2)
    if dst.exists():
        raise UserError(f"--write-config {dst} exists: refusing to overwrite it (choose a new name)", 2)
    return dst


def run_identify(args: argparse.Namespace, lk: Link, nodes: list[int]) -> int:
    """`cdpr commission identify`: plan, confirm, excite, fit, print; write the copy if asked."""
    from bridge.busload import check_bus_load
    from tools.commission.motion import confirm

    cfg, m = lk.cfg, lk.master
    pairs = rope_pairs(cfg, nodes)
    dst = _output(args, cfg)
    check_bus_load(cfg, real_bus=lk.interface != "virtual", sync_period_s=lk.period_s)
    positions = m.read_all(0x6064, 0, "i", nodes)
    ex = plan(cfg, nodes, positions, lk.period_s)
    for line in describe_excitation(ex, nodes, pairs):
        print(line)
    confirm(args, f"identify moves carriages {node_span(nodes)} by up to {ex.amplitude_mm:.2f} mm at up to "
                  f"{ex.peak_speed_mm_s:.1f} mm/s, each rope's two in antiphase (ropes within "
                  f"{rope_inconsistency_mm(ex):.2f} mm of their length)", "identify")
    rep = bring_up(lk)
    m.enable_all(nodes)
    m.run_hold(2)
    room = travel_room(cfg, {n: m.hold[m.nodes.index(n)] for n in nodes})
    if room < ex.amplitude_mm:
        raise UserError(f"identify: the carriages moved since the plan: {room:.3f} mm of travel left, the "
                        f"excitation needs {ex.amplitude_mm:.3f} mm; nothing moved", 1)
    ident = identify(lk, nodes, ex, {n: ident_[3] for n, ident_ in rep.identities.items()},
                     rt_priority=DEFAULT_RT_PRIORITY)
    text = kept = None
    dropped: list[int] = []
    if not ident.refusals and dst is not None:
        text, kept, dropped = config_text(cfg, ident, dst)
        parse_config(text, file=str(dst), path=dst)      # what is written loads
    written = write_text(dst, text) if text is not None and dst is not None else None
    report = current_report()
    if report is not None:   # --json: the identification is the document's result
        report.values.update(as_json(ident, written))
    print(format_identification(ident))
    for line in ident.refusals:
        print(f"cdpr commission identify: {line}", file=sys.stderr)
    if ident.refusals:
        return 1
    if written is not None:
        print(f"wrote {written} (carriages.overrides of nodes {node_span(nodes)} and the identification section"
            f"{'; comments kept' if kept else '; re-dumped, comments not kept'})")
    if dropped:
        print(f"note: nodes {node_span(dropped)} were identified at another SYNC period: their entries in "
            "identification were dropped (identify them again)")
    yaml_ms = float(((yaml.safe_load(cfg.path.read_text(encoding="utf-8")) or {}).get("bus") or {})
                    .get("sync_period_ms", lk.period_s * 1e3))
    if abs(yaml_ms - lk.period_s * 1e3) > 1e-9:
        print(f"note: identified at {lk.period_s * 1e3:g} ms; the YAML runs at bus.sync_period_ms {yaml_ms:g}")
    print("note: identified under the load on the platform now; run with that load, or widen the windows "
        "(docs/commissioning.md)")
    return 0


def identify_in_process(cfg: Config, bus: Any, clock: Any, period_s: float, nodes: Sequence[int] | None = None,
                        *, rt_priority: int = 0) -> tuple[Config, Identification]:
    """The bring-up `cdpr demo` runs on its in-process rig: boot, configure, enable, home (the YAML's
    method), then `identify` at `period_s` (the command's code path). Returns the config with the
    identified models (validated, not written) and what was found; UserError (exit 1) if one is refused."""
    import dataclasses

    from drivers.realtime import fifo
    from tools.commission.connect import link_on

    ns = list(cfg.nodes if nodes is None else nodes)
    run_cfg = dataclasses.replace(cfg, bus={**cfg.bus, "sync_period_ms": period_s * 1e3})
    with link_on(run_cfg, bus, ns, clock=clock) as lk:
        with fifo(rt_priority):   # the whole cyclic part: no helper thread here to invert priorities with
            rep = bring_up(lk)
            m = lk.master
            m.enable_all(ns)
            m.home_all(ns)
            m.run_hold(3)
            ex = plan(run_cfg, ns, {n: m.hold[m.nodes.index(n)] for n in ns}, period_s)
            ident = identify(lk, ns, ex, {n: v[3] for n, v in rep.identities.items()})
    if ident.refusals:
        raise UserError("identify: " + "; ".join(ident.refusals), 1)
    return identified_config(cfg, ident), ident
