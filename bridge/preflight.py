"""Pre-flight check of a whole trajectory at the SYNC period, before any drive is enabled.

Every SYNC sample is checked, vectorised: pose finite and in the workspace box, IK finite, rope
lengths within the carriages' travel, rope speed, carriage speed and acceleration (finite
differences of the allocated targets, as the drives will see them), wrench feasibility of every
gated load set and rope–rope clearance. The trajectory is refused with its FIRST failing time.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from bridge.allocation import Allocator
from bridge.errors import UserError, num
from bridge.quickstop import QuickStop, quick_stop_decels, stop_inconsistency
from bridge.windows import HeldTargets, held_targets
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.jacobian import length_jacobian
from kinematics.tension import TensionCheck, TensionLimits, load_sets, wrench_feasibility, gated_load_set
from kinematics.workspace import PAIRS, rope_clearances

if TYPE_CHECKING:
    from bridge.config import Config

REL_TOL = 1e-6                 # a limit is exceeded only beyond limit·(1 + REL_TOL) (+ the count rounding)
EXACT_EVERY_S = 0.05           # exact linprog feasibility at least this often
EXACT_BELOW_N = 1.0            # ... and at every sample whose fast margin is below this
SENT_TAIL = 4                  # samples before a cut-off whose fed-forward targets aim past it (delay 2 + 2)
BLOCK_SAMPLES = 1024           # samples per block of the per-sample temporaries (`_in_blocks`)
# The pass holds the whole path at the SYNC period: ~1.2 kB a sample at its peak (measured: 33 MB for
# 20,401 samples, 12 MB for 2,401; 10 kB a sample before the blocks). A path of more samples than this
# is refused before anything is sampled (5.6 h at 10 ms, ~2.4 GB)
MAX_PATH_SAMPLES = 2_000_000
_POSE_NAMES = ("x", "y", "z", "alpha", "beta", "gamma")
# check names in the order that breaks ties at the same first failing sample
CHECKS = ("pose", "workspace", "ik", "travel", "rope_speed", "carriage_speed", "carriage_accel", "tension",
          "clearance")


class Trajectory(Protocol):
    """What the pre-flight needs of a trajectory (kinematics.trajectory.SkatingStride, PosePath)."""

    duration: float

    def sample(self, t: NDArray[np.float64]) -> NDArray[np.float64]: ...

    def sample_velocity(self, t: NDArray[np.float64]) -> NDArray[np.float64]: ...


class PreflightError(UserError):
    """A trajectory refused by the pre-flight: `time_s` and `reason` of its first failing sample."""

    def __init__(self, message: str, *, time_s: float | None = None, reason: str | None = None,
                 report: PreflightReport | None = None) -> None:
        super().__init__(message, 1)
        self.time_s = time_s
        self.reason = reason
        self.report = report


@dataclass
class PreflightReport:
    """Verdict and figures of one pre-flight pass; figures cover the samples before the first failure."""

    ok: bool
    failure: tuple[float, str] | None          # (time_s, "t=… s: reason") of the first failing sample
    first_failures: dict[str, tuple[float, str]]   # per check, its first failure within the checked span
    samples: int                                # SYNC samples of the trajectory
    samples_checked: int                        # samples every check covered (before the first failure)
    period_s: float
    t0: float
    duration_s: float
    seconds: float                              # wall time of the pass
    rope_speed_limit_mm_s: float
    peak_rope_speed_mm_s: float
    peak_rope_speed_rope: int
    peak_rope_speed_t: float
    peak_carriage_speed_mm_s: float
    peak_carriage_speed_node: int
    peak_carriage_speed_fraction: float         # max over nodes of peak / that node's limit
    carriage_speed_by_node: dict[int, float]    # node → peak |Δs|/T, mm/s
    carriage_speed_fraction_by_node: dict[int, float]
    peak_carriage_accel_mm_s2: float
    peak_carriage_accel_node: int
    peak_carriage_accel_fraction: float
    carriage_accel_by_node: dict[int, float]    # node → peak |Δ²s|/T², mm/s²
    carriage_speed_fd_vs_analytic_mm_s: float   # max |finite difference − mean analytic speed| (a cross-check)
    min_margin_n: dict[str, float]              # load set → min tension margin (N); < 0 infeasible
    gated_sets: tuple[str, ...]
    min_gate_margin_n: float                    # over gated sets, exact linprog where it was run
    exact_checks: int                           # linprog calls
    exact_vs_fast_n: float                      # max |linprog − fast margin| where both ran
    min_clearance_mm: float
    min_clearance_ropes: tuple[int, int]
    min_clearance_t: float
    clearance_limit_mm: float
    travel_used_mm: dict[int, tuple[float, float]] = field(default_factory=dict)  # node → (min, max) target
    held: HeldTargets | None = None             # with `sent`: the fed-forward targets' distance from one pose
    quick_stop: QuickStop | None = None         # the drives' own stop from the path (bridge/quickstop.py)

    def raise_if_failed(self) -> None:
        """Raise PreflightError (one line: first failing time and reason) unless the trajectory passed."""
        if not self.ok and self.failure is not None:
            t, reason = self.failure
            raise PreflightError(f"pre-flight refused the trajectory: {reason}", time_s=t, reason=reason, report=self)

    def summary(self) -> str:
        """Human-readable lines: verdict, then each figure against its limit."""
        verdict = "passed" if self.ok else f"FAILED: {self.failure[1] if self.failure else '?'}"
        lines = [f"pre-flight {verdict}",
                 f"  {self.samples_checked}/{self.samples} samples at {self.period_s * 1e3:g} ms from t={self.t0:.3f} s "
                 f"to {self.duration_s:.3f} s, {self.seconds:.2f} s"]
        if self.samples_checked == 0:
            return "\n".join(lines)
        lines += [
            f"  rope speed     peak {num(self.peak_rope_speed_mm_s, 1):>7} mm/s (rope {self.peak_rope_speed_rope}, "
            f"t={self.peak_rope_speed_t:.3f} s), limit {self.rope_speed_limit_mm_s:g} mm/s",
            f"  carriage speed peak {num(self.peak_carriage_speed_mm_s, 1):>7} mm/s (node {self.peak_carriage_speed_node}), "
            f"{100 * self.peak_carriage_speed_fraction:.0f} % of its limit",
            f"  carriage accel peak {num(self.peak_carriage_accel_mm_s2, 0):>7} mm/s² (node {self.peak_carriage_accel_node}), "
            f"{100 * self.peak_carriage_accel_fraction:.0f} % of its limit",
            "  tension margin " + ", ".join(
                f"{k} {v:.1f} N{'' if k in self.gated_sets else ' (info)'}" for k, v in self.min_margin_n.items())
            + f"; gate {self.min_gate_margin_n:.1f} N ({self.exact_checks} exact checks)",
            f"  rope clearance min {self.min_clearance_mm:.1f} mm (ropes {self.min_clearance_ropes[0]}-"
            f"{self.min_clearance_ropes[1]}, t={self.min_clearance_t:.3f} s), limit {self.clearance_limit_mm:g} mm",
        ]
        return "\n".join(lines)


# --------------------------------------------------------------------------- helpers

def max_path_s(period_s: float) -> float:
    """The longest path (s) the pre-flight holds at this SYNC period: MAX_PATH_SAMPLES samples."""
    return (MAX_PATH_SAMPLES - 1) * float(period_s)


def path_limit_text(period_s: float) -> str:
    """Where the limit is, for a refusal: `the pre-flight holds at most 2,000,000 samples: 20000 s at 10 ms`."""
    return (f"the pre-flight holds at most {MAX_PATH_SAMPLES:,} SYNC samples of a path in memory: "
            f"{max_path_s(period_s):.0f} s at {period_s * 1e3:g} ms")


def _times(trajectory: Trajectory, period_s: float, t0: float) -> NDArray[np.float64]:
    """SYNC sample times t0, t0+T, … up to the first one at or past the end (clamped to duration)."""
    duration = float(trajectory.duration)
    n = int(math.floor((duration - t0) / period_s + 1e-9)) + 1
    if t0 + (n - 1) * period_s < duration - 1e-9:
        n += 1
    return np.minimum(t0 + period_s * np.arange(n), duration)


def _in_blocks(fn: Callable[[slice], NDArray[np.float64]], n: int, width: int) -> NDArray[np.float64]:
    """fn over samples [0, n) in blocks of BLOCK_SAMPLES, stacked to (n, width): the temporaries of the
    clearances (~8 kB a sample) and the Jacobian (~2 kB) stay one block's size, not the path's."""
    out = np.empty((n, width))
    for a in range(0, n, BLOCK_SAMPLES):
        out[a:a + BLOCK_SAMPLES] = fn(slice(a, min(n, a + BLOCK_SAMPLES)))
    return out


def _first(mask: NDArray[np.bool_]) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _fmt_interval(lo: float, hi: float) -> str:
    return f"[{num(lo)}, {num(hi)}]"


class _Verdicts:
    """Collects each check's first failing sample; `limit` is how far later checks still need to look."""

    def __init__(self, times: NDArray[np.float64]) -> None:
        self.times = times
        self.first: dict[str, tuple[int, str]] = {}

    @property
    def limit(self) -> int:
        return min((k for k, _ in self.first.values()), default=len(self.times))

    def add(self, check: str, k: int | None, reason: Callable[[int], str]) -> None:
        if k is not None and check not in self.first:
            self.first[check] = (k, reason(k))

    def earliest(self) -> tuple[float, str] | None:
        if not self.first:
            return None
        check = min(self.first, key=lambda c: (self.first[c][0], CHECKS.index(c)))
        k, why = self.first[check]
        return float(self.times[k]), f"t={self.times[k]:.3f} s: {why}"


def _carriage_velocity_analytic(alloc: Allocator, s: NDArray[np.float64], l_dot: NDArray[np.float64]) -> NDArray[np.float64]:
    """ds/dt (N,16) from the rope speeds: each rope's d' = −l'/2 split equally, or all to the partner
    of a carriage sitting at its travel limit."""
    d_dot = -0.5 * l_dot
    s_a, s_b = s[:, alloc.col_a], s[:, alloc.col_b]
    tol = 1e-9
    a_sat = (s_a <= alloc.lo[alloc.col_a] + tol) | (s_a >= alloc.hi[alloc.col_a] - tol)
    b_sat = (s_b <= alloc.lo[alloc.col_b] + tol) | (s_b >= alloc.hi[alloc.col_b] - tol)
    va = np.where(a_sat, 0.0, np.where(b_sat, d_dot, 0.5 * d_dot))
    vb = np.where(b_sat, 0.0, np.where(a_sat, d_dot, 0.5 * d_dot))
    out = np.empty_like(s)
    out[:, alloc.col_a] = va
    out[:, alloc.col_b] = vb
    return out


# --------------------------------------------------------------------------- the pass

def preflight(cfg: Config, trajectory: Trajectory, period_s: float, *, geom: Geometry | None = None,
              t0: float = 0.0, from_rest: bool = True, exact_every_s: float = EXACT_EVERY_S,
              sent: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None = None,
              sent_lead_s: float = 0.0) -> PreflightReport:
    """Check `trajectory` at every SYNC sample t0 + k·period_s up to its end; the report says `.ok`,
    the first failing `(time_s, reason)` and the figures. `from_rest`: the platform is at rest before
    t0 and after the end (the start-up ramp ends at rest, the run ends with a stop), so the first and
    last steps count for the carriage acceleration. `sent`: the carriage targets the cycle sends for
    the allocated positions (the feed-forward, bridge/feedforward.py): their travel, speed and
    acceleration are the ones checked, and how far they are from one pose (`held`, against the path's
    pose `sent_lead_s` ahead: the leads' mean)."""
    started = time.perf_counter()
    period_s = float(period_s)
    if not (math.isfinite(period_s) and period_s > 0):
        raise UserError(f"pre-flight: SYNC period must be a positive number of seconds, got {period_s!r}", 2)
    duration = float(getattr(trajectory, "duration", float("nan")))
    if not (math.isfinite(duration) and duration >= 0):
        raise UserError(f"pre-flight: trajectory duration must be a finite number of seconds >= 0, got {duration!r}", 2)
    if duration > max_path_s(period_s):
        raise UserError(f"pre-flight: a trajectory of {num(duration)} s is too long: {path_limit_text(period_s)}", 2)
    t0 = float(t0)
    if not (math.isfinite(t0) and 0.0 <= t0 <= duration):
        raise UserError(f"pre-flight: t0 = {t0!r} s is outside the trajectory [0, {duration:g}] s", 2)
    geom = Geometry.from_dict(cfg.geometry) if geom is None else geom
    alloc = Allocator.from_config(cfg)
    nodes = alloc.nodes
    times = _times(trajectory, period_s, t0)
    n = len(times)
    v = _Verdicts(times)

    with np.errstate(over="ignore", invalid="ignore"):   # an absurd pose is the refusal below, not a warning
        q = np.asarray(trajectory.sample(times), dtype=float).reshape(n, 6)
        q_dot = np.asarray(trajectory.sample_velocity(times), dtype=float).reshape(n, 6)

    # 1. pose finite, 2. inside the workspace box
    bad = ~np.isfinite(q).all(axis=1) | ~np.isfinite(q_dot).all(axis=1)
    v.add("pose", _first(bad), lambda k: f"pose {q[k].tolist()} / rate {q_dot[k].tolist()} is not finite")
    m = v.limit
    ws = cfg.workspace
    lo = np.array([ws["x_mm"][0], ws["y_mm"][0], ws["z_mm"][0]] + [-ws["angle_rad"]] * 3)
    hi = np.array([ws["x_mm"][1], ws["y_mm"][1], ws["z_mm"][1]] + [ws["angle_rad"]] * 3)
    out = (q[:m] < lo - 1e-9) | (q[:m] > hi + 1e-9)

    def ws_reason(k: int) -> str:
        j = int(np.flatnonzero(out[k])[0])
        if j < 3:
            key = ("x_mm", "y_mm", "z_mm")[j]
            return f"pose {_POSE_NAMES[j]}={num(q[k, j], 1)} mm outside workspace {key} {_fmt_interval(*ws[key])}"
        return (f"pose {_POSE_NAMES[j]}={num(q[k, j], 3)} rad outside workspace angle_rad "
                f"[{-ws['angle_rad']:g}, {ws['angle_rad']:g}]")
    v.add("workspace", _first(out.any(axis=1)), ws_reason)

    # 3. IK finite, 4. lengths within the carriages' travel
    m = v.limit
    lengths = _in_blocks(lambda b: inverse_kinematics(geom, q[b]), m, 8)
    bad = ~np.isfinite(lengths) | (lengths <= 0)
    v.add("ik", _first(bad.any(axis=1)),
          lambda k: f"IK gave rope {int(np.flatnonzero(bad[k])[0]) + 1} length {lengths[k, np.flatnonzero(bad[k])[0]]}")
    m = v.limit
    feas = alloc.feasible_lengths_mm()
    tol_mm = 1e-9
    off = (lengths[:m] < feas[:, 0] - tol_mm) | (lengths[:m] > feas[:, 1] + tol_mm)

    def travel_reason(k: int) -> str:
        i = int(np.flatnonzero(off[k])[0])
        a, b = nodes[alloc.col_a[i]], nodes[alloc.col_b[i]]
        return (f"rope {i + 1} length {num(lengths[k, i], 1)} mm outside the range {_fmt_interval(*np.round(feas[i], 1))} mm "
                f"that the travel of carriages {a} and {b} allows")
    v.add("travel", _first(off.any(axis=1)), travel_reason)

    # 5. rope speed: analytic J·q̇ at each sample and the finite difference the cycle will command
    m = v.limit
    L, Qd = lengths[:m], q_dot[:m]
    l_dot = _in_blocks(lambda b: np.einsum("nij,nj->ni", length_jacobian(geom, q[b]), Qd[b]), m, 8)
    l_fd = np.zeros_like(L)
    if m > 1:
        l_fd[1:] = np.diff(L, axis=0) / period_s
    rope_speed = np.maximum(np.abs(l_dot), np.abs(l_fd))
    rope_limit = float(cfg.ropes["max_speed_mm_s"])
    fast = rope_speed > rope_limit * (1 + REL_TOL)

    def rope_reason(k: int) -> str:
        i = int(np.flatnonzero(fast[k])[0])
        return f"rope {i + 1} speed {num(rope_speed[k, i], 1)} mm/s > {rope_limit:g} mm/s"
    v.add("rope_speed", _first(fast.any(axis=1)), rope_reason)

    # 6./7. carriage speed and acceleration: finite differences of the allocated targets at the SYNC period
    m = v.limit
    s = s_nominal = alloc.allocate(L[:m]) if m else np.empty((0, len(nodes)))
    if sent is not None and m:
        s = sent(s_nominal)
        off_travel = (s < alloc.lo - tol_mm) | (s > alloc.hi + tol_mm)
        off_travel[max(0, m - SENT_TAIL) if m < n else m:] = False   # aimed past a cut-off (below)
        v.add("travel", _first(off_travel.any(axis=1)), lambda k: (
            f"carriage node {nodes[int(np.flatnonzero(off_travel[k])[0])]} target "
            f"{num(float(s[k, np.flatnonzero(off_travel[k])[0]]), 3)} mm (fed forward) outside its travel"))
    cl = cfg.carriage_list
    v_lim = np.array([c.max_speed_mm_s for c in cl])
    a_lim = np.array([c.max_accel_mm_s2 for c in cl])
    count_mm = 1.0 / np.array([c.counts_per_mm for c in cl])   # the drives get whole counts
    vel = np.zeros_like(s)                        # vel[k]: the step s[k-1] → s[k] per SYNC period
    if m > 1:
        vel[1:] = np.diff(s, axis=0) / period_s
    acc = np.zeros_like(s)                        # acc[k]: centred second difference at s[k]
    if m > 2:
        acc[1:-1] = np.diff(s, 2, axis=0) / period_s ** 2
    if from_rest and m > 1:                       # at rest before t0 (s[-1] = s[0]) and after the end
        acc[0] = vel[1] / period_s
        if m == n:
            acc[-1] = -vel[-1] / period_s
    v_tol = v_lim * REL_TOL + count_mm / period_s
    a_tol = a_lim * REL_TOL + 2 * count_mm / period_s ** 2
    too_fast = np.abs(vel) > v_lim + v_tol
    too_hard = np.abs(acc) > a_lim + a_tol
    if sent is not None and m < n:   # cut off at a failure: the last fed-forward targets aim past the cut
        too_fast[max(0, m - SENT_TAIL):] = False
        too_hard[max(0, m - SENT_TAIL):] = False

    def speed_reason(k: int) -> str:
        j = int(np.flatnonzero(too_fast[k])[0])
        return f"carriage node {nodes[j]} speed {num(abs(vel[k, j]), 1)} mm/s > {v_lim[j]:g} mm/s"

    def accel_reason(k: int) -> str:
        j = int(np.flatnonzero(too_hard[k])[0])
        return f"carriage node {nodes[j]} accel {num(abs(acc[k, j]), 0)} mm/s² > {a_lim[j]:g} mm/s²"
    v.add("carriage_speed", _first(too_fast.any(axis=1)), speed_reason)
    v.add("carriage_accel", _first(too_hard.any(axis=1)), accel_reason)
    # cross-check: the step k-1 → k against the mean analytic speed at its two ends
    s_dot = _carriage_velocity_analytic(alloc, s_nominal, l_dot[:m]) if m else s
    vel_nominal = vel if s is s_nominal else np.diff(s_nominal, axis=0, prepend=s_nominal[:1]) / period_s
    fd_gap = float(np.max(np.abs(vel_nominal[1:] - 0.5 * (s_dot[1:] + s_dot[:-1])), initial=0.0)) if m > 1 else 0.0

    # 8. wrench feasibility: fast exact margins every sample, linprog on a subsample and near zero
    m = v.limit
    limits = TensionLimits.from_dict(cfg.tension)
    sets = load_sets(geom, cfg.loads)
    margins = {name: TensionCheck(geom, ls, limits).margins(q[:m]) if m else np.empty(0) for name, ls in sets.items()}
    gated = tuple(name for name, ls in sets.items() if ls.gate)
    gate_fast = np.min([margins[g] for g in gated], axis=0) if m else np.empty(0)
    gate = gate_fast.copy()
    exact_idx = np.zeros(m, dtype=bool)
    every = max(1, int(round(exact_every_s / period_s)))
    exact_idx[::every] = True
    exact_idx[gate_fast < EXACT_BELOW_N] = True
    if m:
        exact_idx[int(np.argmin(np.where(np.isfinite(gate_fast), gate_fast, -np.inf)))] = True
        exact_idx[m - 1] = True
    # only the first failure matters: no exact checks past the first clearly infeasible sample
    k_sure = _first(~(gate_fast >= -EXACT_BELOW_N))
    if k_sure is not None:
        exact_idx[k_sure] = True
        exact_idx[k_sure + 1:] = False
    gate_set = gated_load_set(sets)
    gap, exact_calls = 0.0, 0
    for k in np.flatnonzero(exact_idx):
        exact_calls += 1
        exact = wrench_feasibility(geom, q[k], gate_set, limits).margin_n
        if math.isfinite(exact) and math.isfinite(gate_fast[k]):
            gap = max(gap, abs(exact - gate_fast[k]))
        gate[k] = exact
        if exact < 0:
            break
    infeasible = ~(gate >= 0.0)

    def tension_reason(k: int) -> str:
        worst = min(gated, key=lambda g: margins[g][k] if math.isfinite(margins[g][k]) else -math.inf)
        return (f"load set {worst} not wrench-feasible: tension margin {num(gate[k], 2)} N "
                f"(tensions {limits.min_n:g}-{limits.max_n:g} N)")
    v.add("tension", _first(infeasible), tension_reason)

    # 9. rope-rope clearance
    m = v.limit
    clr = _in_blocks(lambda b: rope_clearances(geom, q[b]), m, len(PAIRS))
    clear_lim = float(cfg.clearance_mm)
    close = clr < clear_lim

    def clear_reason(k: int) -> str:
        p = int(np.flatnonzero(close[k])[0])
        return (f"ropes {PAIRS[p, 0] + 1} and {PAIRS[p, 1] + 1} are {num(clr[k, p], 1)} mm apart "
                f"< clearance_mm {clear_lim:g} mm")
    v.add("clearance", _first(close.any(axis=1)), clear_reason)

    # ------------------------------------------------------------------ figures over the checked span
    m = v.limit
    failure = v.earliest()
    nan = float("nan")

    def peak(a: NDArray[np.float64]) -> tuple[float, int, int]:
        if a[:m].size == 0:
            return nan, 0, 0
        k, j = np.unravel_index(int(np.argmax(np.abs(a[:m]))), a[:m].shape)
        return float(abs(a[k, j])), int(k), int(j)

    rs, rk, rj = peak(rope_speed)
    cs, _, cj = peak(vel)
    ca, _, aj = peak(acc)
    v_node = np.abs(vel[:m]).max(axis=0) if m else np.full(len(nodes), nan)
    a_node = np.abs(acc[:m]).max(axis=0) if m else np.full(len(nodes), nan)
    if m:
        ck, cp = np.unravel_index(int(np.argmin(clr[:m])), clr[:m].shape)
        min_clr, pair, clr_t = float(clr[ck, cp]), (int(PAIRS[cp, 0]) + 1, int(PAIRS[cp, 1]) + 1), float(times[ck])
    else:
        min_clr, pair, clr_t = nan, (0, 0), nan
    return PreflightReport(
        ok=failure is None, failure=failure,
        first_failures={c: (float(times[k]), f"t={times[k]:.3f} s: {why}") for c, (k, why) in v.first.items()},
        samples=n, samples_checked=m, period_s=period_s, t0=t0, duration_s=duration,
        seconds=time.perf_counter() - started,
        rope_speed_limit_mm_s=rope_limit,
        peak_rope_speed_mm_s=rs, peak_rope_speed_rope=rj + 1, peak_rope_speed_t=float(times[rk]) if m else nan,
        peak_carriage_speed_mm_s=cs, peak_carriage_speed_node=nodes[cj],
        peak_carriage_speed_fraction=float(np.max(v_node / v_lim)) if m else nan,
        carriage_speed_by_node={nd: float(x) for nd, x in zip(nodes, v_node)},
        carriage_speed_fraction_by_node={nd: float(x / lim) for nd, x, lim in zip(nodes, v_node, v_lim)},
        peak_carriage_accel_mm_s2=ca, peak_carriage_accel_node=nodes[aj],
        peak_carriage_accel_fraction=float(np.max(a_node / a_lim)) if m else nan,
        carriage_accel_by_node={nd: float(x) for nd, x in zip(nodes, a_node)},
        carriage_speed_fd_vs_analytic_mm_s=fd_gap,
        min_margin_n={k: float(np.min(x[:m])) if m else nan for k, x in margins.items()},
        gated_sets=gated, min_gate_margin_n=float(np.min(gate[:m])) if m else nan,
        exact_checks=exact_calls, exact_vs_fast_n=gap,
        min_clearance_mm=min_clr, min_clearance_ropes=pair, min_clearance_t=clr_t, clearance_limit_mm=clear_lim,
        travel_used_mm={nd: (float(s[:m, j].min()), float(s[:m, j].max())) for j, nd in enumerate(nodes)} if m else {},
        held=held_targets(geom, alloc, trajectory, times[:m], s[:m], sent_lead_s) if sent is not None and m else None,
        quick_stop=_quick_stop(cfg, geom, alloc, q[:m], s_nominal[:m], vel_nominal[:m], times[:m]) if m > 1 else None,
    )


def _quick_stop(cfg: Config, geom: Geometry, alloc: Allocator, q: NDArray[np.float64], s: NDArray[np.float64],
                vel: NDArray[np.float64], times: NDArray[np.float64]) -> QuickStop:
    """The carriages' quick-stop decelerations from their peak speeds on the path, and the ropes'
    inconsistency of a stop from any sample of it."""
    peaks = dict(zip(alloc.nodes, np.abs(vel).max(axis=0).tolist()))
    decel, stop_s = quick_stop_decels(cfg, peaks)
    worst, t, rope = stop_inconsistency(geom, alloc, q, s, vel, times, decel, stop_s)
    return QuickStop(decel, stop_s, worst, t, rope)
