"""Pre-flight check of a whole trajectory at the SYNC period, before any drive is enabled.

Every SYNC sample is checked, vectorised: pose finite and in the workspace box, IK finite, rope
lengths within the carriages' travel, rope speed, carriage speed and acceleration (finite
differences of the allocated targets, as the drives will see them), wrench feasibility of every
gated load set and rope–rope clearance. The trajectory is refused with its FIRST failing time.

The pass runs in blocks of BLOCK_SAMPLES samples (`_Pass`): each block is sampled, checked and folded into
the figures, then dropped, so its memory is one block's (~10 kB a sample at its peak), whatever the
path's length; the results (verdict, first failures, every figure) are those of checking the whole path
at once. Each check looks only as far as the checks before it passed (its samples up to their first
failure), as a whole-path pass would: the early checks run LOOKAHEAD samples ahead of the block, so the
fed-forward targets' aims and the cut-off's tail are known in it. Two things only the whole path decides
are settled at its end: the exact feasibility check at the path's smallest fast margin, and a fed-forward
target outside its travel that a later rope length outside the travel would have pre-empted; where either
would change what the blocks did, the pass runs again knowing it (`_Hints`). A `sent` that is not a
FeedForward's `apply` gets the whole path at once (one block).
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from bridge.allocation import Allocator
from bridge.buslinks import links_of
from bridge.busload import decel_every, decel_phases
from bridge.errors import UserError, num
from bridge.quickstop import QuickStop, quick_stop_decels, stop_inconsistency
from bridge.windows import HeldTargets, held_targets
from kinematics.geometry import Geometry
from kinematics.inverse import inverse_kinematics
from kinematics.jacobian import length_jacobian
from kinematics.tension import TensionCheck, TensionLimits, gated_load_set, load_sets, wrench_feasibility
from kinematics.workspace import PAIRS, rope_clearances

if TYPE_CHECKING:
    from bridge.config import Config
    from bridge.feedforward import FeedForward

REL_TOL = 1e-6                 # a limit is exceeded only beyond limit·(1 + REL_TOL) (+ the count rounding)
EXACT_EVERY_S = 0.05           # exact linprog feasibility at least this often
EXACT_BELOW_N = 1.0            # ... and at every sample whose fast margin is below this
SENT_TAIL = 4                  # samples before a cut-off whose fed-forward targets aim past it (delay 2 + 2)
BLOCK_SAMPLES = 1024           # samples per block of the pass (its memory: ~10 kB a sample of the block)
FINAL_BLOCK = 4096             # samples per block of the held targets' and quick stop's figures (their own block)
# The pass holds one block at a time: its peak is the block's, not the path's (measured, a 600 s stride at
# 10 ms, 60,001 samples: +11 MB of resident memory over the call, +85 MB when it held the whole path). A path
# of more samples than this is refused before anything is sampled (5.6 h at 10 ms): for the pass's time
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
                 f"  {self.samples_checked}/{self.samples} samples at {self.period_s * 1e3:g} ms "
                 f"from t={self.t0:.3f} s "
                 f"to {self.duration_s:.3f} s, {self.seconds:.2f} s"]
        if self.samples_checked == 0:
            return "\n".join(lines)
        lines += [
            f"  rope speed     peak {num(self.peak_rope_speed_mm_s, 1):>7} mm/s (rope {self.peak_rope_speed_rope}, "
            f"t={self.peak_rope_speed_t:.3f} s), limit {self.rope_speed_limit_mm_s:g} mm/s",
            f"  carriage speed peak {num(self.peak_carriage_speed_mm_s, 1):>7} mm/s "
            f"(node {self.peak_carriage_speed_node}), "
            f"{100 * self.peak_carriage_speed_fraction:.0f} % of its limit",
            f"  carriage accel peak {num(self.peak_carriage_accel_mm_s2, 0):>7} mm/s² "
            f"(node {self.peak_carriage_accel_node}), "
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


def _sample_count(duration: float, period_s: float, t0: float) -> int:
    """SYNC samples t0, t0+T, … up to the first one at or past the end."""
    n = int(math.floor((duration - t0) / period_s + 1e-9)) + 1
    if t0 + (n - 1) * period_s < duration - 1e-9:
        n += 1
    return n


def _block_times(t0: float, period_s: float, duration: float, a: int, b: int) -> NDArray[np.float64]:
    """Sample times a … b−1 (clamped to the duration): the same numbers as those of the whole path."""
    return np.minimum(t0 + period_s * np.arange(a, b), duration)


def _first(mask: Any) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _fmt_interval(lo: float, hi: float) -> str:
    return f"[{num(lo)}, {num(hi)}]"


def _nan_min(m: float, x: float) -> float:
    """np.min's rule over a stream of values: NaN once any is NaN."""
    return x if x < m or (x != x and m == m) else m


def _nan_max(m: float, x: float) -> float:
    return x if x > m or (x != x and m == m) else m


def _carriage_velocity_analytic(alloc: Allocator, s: NDArray[np.float64],
                                l_dot: NDArray[np.float64]) -> NDArray[np.float64]:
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


def _feed_forward_of(sent: Callable[..., Any] | None) -> FeedForward | None:
    """The FeedForward whose `apply` `sent` is (the pass steps it block by block), else None."""
    from bridge.feedforward import FeedForward

    owner = getattr(sent, "__self__", None)
    if isinstance(owner, FeedForward) and getattr(sent, "__func__", None) is FeedForward.apply:
        return owner
    return None


class _Extreme:
    """np.argmax (or argmin) of |values| over the blocks: the first extreme in row-major order, a NaN first of all."""

    def __init__(self, largest: bool) -> None:
        self.largest = largest
        self.value = math.nan      # (meaningful once `seen`)
        self.seen = False
        self.k = 0                 # sample index
        self.j = 0                 # column
        self.t = math.nan          # the sample's time

    def add(self, a: NDArray[np.float64], a0: int, times: NDArray[np.float64]) -> None:
        if a.size == 0:
            return
        flat = int(np.argmax(a) if self.largest else np.argmin(a))
        k, j = np.unravel_index(flat, a.shape)
        v = float(a[k, j])
        cur = self.value
        if not self.seen or (cur == cur and (v != v or (v > cur if self.largest else v < cur))):
            self.value, self.k, self.j, self.t, self.seen = v, a0 + int(k), int(j), float(times[k]), True


@dataclass(frozen=True)
class _Hints:
    """What a pass learnt of the whole path that changes the blocks (module doc): the smallest fast
    margin's sample (its exact check then runs in order), and fed-forward travel not to be counted."""

    argmin: int | None = None
    no_sent_travel: bool = False


#: each check's stage: a check looks at the samples before the first failure of the earlier stages
_STAGE = {"pose": 1, "workspace": 2, "ik": 3, "travel": 4, "rope_speed": 5, "travel_sent": 6, "carriage_speed": 6,
          "carriage_accel": 6, "tension": 7, "clearance": 8}
_ORDER = ("pose", "workspace", "ik", "travel", "rope_speed", "travel_sent", "carriage_speed", "carriage_accel",
          "tension", "clearance")


@dataclass
class _Rows:
    """One block of the pre-flight pass: samples a … E−1 (b: the block's end, E: with the lookahead),
    their poses and what each check computes from them for the later ones and the figures."""

    a: int
    b: int
    E: int
    times: NDArray[np.float64]
    q: NDArray[np.float64]
    q_dot: NDArray[np.float64]
    lengths: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 8)))
    L: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 8)))
    l_dot: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 8)))
    rope_speed: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 8)))
    m5: int = 0
    r_end: int = 0
    s_nom: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 0)))
    s: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 0)))
    vel: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 0)))
    acc: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 0)))
    vel_nom: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 0)))
    gate: Any = None
    margins: dict[str, Any] = field(default_factory=dict)
    exact_rows: Any = None
    clr: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 0)))


class _Pass:
    """One pass over the path in blocks (module doc). `run()` returns None, or the hints to run again with."""

    def __init__(self, cfg: Config, trajectory: Trajectory, period_s: float, t0: float, n: int, geom: Geometry,
                 alloc: Allocator, from_rest: bool, exact_every_s: float, sent: Callable[..., Any] | None,
                 ff: FeedForward | None, block: int, hints: _Hints, sent_lead_s: float = 0.0) -> None:
        self.cfg, self.traj, self.T, self.t0, self.n = cfg, trajectory, period_s, t0, n
        self.sent_lead_s = float(sent_lead_s)
        self.duration = float(trajectory.duration)
        self.geom, self.alloc, self.nodes = geom, alloc, alloc.nodes
        self.from_rest, self.sent, self.ff, self.block, self.hints = from_rest, sent, ff, block, hints
        self.lookahead = max(SENT_TAIL + 2, (int(ff.ahead.max()) if ff is not None else 0) + 3)
        ws = cfg.workspace
        self.ws = ws
        self.ws_lo = np.array([ws["x_mm"][0], ws["y_mm"][0], ws["z_mm"][0]] + [-ws["angle_rad"]] * 3)
        self.ws_hi = np.array([ws["x_mm"][1], ws["y_mm"][1], ws["z_mm"][1]] + [ws["angle_rad"]] * 3)
        self.feas = alloc.feasible_lengths_mm()
        self.rope_limit = float(cfg.ropes["max_speed_mm_s"])
        pc = cfg.per_carriage
        self.v_lim = pc.max_speed_mm_s
        self.a_lim = pc.max_accel_mm_s2
        count_mm = 1.0 / pc.counts_per_mm   # the drives get whole counts
        self.v_tol = self.v_lim * REL_TOL + count_mm / period_s
        self.a_tol = self.a_lim * REL_TOL + 2 * count_mm / period_s ** 2
        self.limits = TensionLimits.from_dict(cfg.tension)
        self.sets = load_sets(geom, cfg.loads)
        self.checks = {name: TensionCheck(geom, ls, self.limits) for name, ls in self.sets.items()}
        self.gated = tuple(name for name, ls in self.sets.items() if ls.gate)
        self.gate_set = gated_load_set(self.sets)
        self.every = max(1, int(round(exact_every_s / period_s)))
        self.clear_lim = float(cfg.clearance_mm)
        nn = len(self.nodes)
        # the checks' first failures: check → (sample, its time, reason)
        self.first: dict[str, tuple[int, Any, str]] = {}
        # carried from block to block: the rows before the block's first
        self.l_prev: Any = None           # rope lengths
        self.s_prev: Any = None           # targets as sent
        self.nom_prev: Any = None         # allocated (nominal) targets
        self.sdot_prev: Any = None        # their analytic speed
        self.ff_state: tuple[Any, Any] | None = None
        # the tension check's whole-path quantities
        # the smallest fast margin so far: (its argmin key, sample, margin, pose)
        self.cand: tuple[float, int, float, NDArray[np.float64]] | None = None
        self.k_sure: int | None = None        # first clearly infeasible fast margin
        self.broken_at: int | None = None     # the exact check that found a negative margin (no more after it)
        self.exact_calls = 0
        self.gap: float = 0.0
        # the figures over the checked span [0, m)
        self.m_seen = 0
        self.rope_peak = _Extreme(True)
        self.vel_peak = _Extreme(True)
        self.acc_peak = _Extreme(True)
        self.clr_min = _Extreme(False)
        self.v_node = np.full(nn, -np.inf)
        self.a_node = np.full(nn, -np.inf)
        self.vnom_peak = np.full(nn, -np.inf)
        self.s_lo = np.full(nn, np.inf)
        self.s_hi = np.full(nn, -np.inf)
        self.fd_gap: float = 0.0
        self.margin_min = {name: math.inf for name in self.sets}
        self.gate_min = math.inf              # min of the gate margins (exact where checked)
        self.gate_min_exact = math.inf        # ... of those checked exactly
        self.gate_two: list[tuple[float, int]] = []   # the two smallest of those not checked exactly
        self.single: dict[str, NDArray[np.float64]] | None = None   # one block: its arrays for the final figures

    # -- limits ---------------------------------------------------------------------------------
    def lim(self, stage: int) -> int:
        """How far the checks of `stage` look: the first failure of an earlier stage (else the path's end)."""
        return min((k for c, (k, _, _) in self.first.items() if _STAGE[c] < stage), default=self.n)

    def _fail(self, check: str, k: int | None, a: int, times: NDArray[np.float64],
              reason: Callable[[int], str]) -> None:
        """Record check's first failure at block row k (if any and none yet)."""
        if k is not None and check not in self.first:
            self.first[check] = (a + k, times[k], reason(k))

    # -- the pass -------------------------------------------------------------------------------
    def run(self) -> _Hints | None:
        ff = self.ff
        saved = (ff.u_prev, ff.aim_prev) if ff is not None else None
        try:
            a = 0
            while a < self.n and a < self.lim(2):   # after the pose check's first failure nothing looks further
                b = min(self.n, a + self.block)
                self._block(a, b)
                a = b
        finally:
            if ff is not None and saved is not None:
                ff.u_prev, ff.aim_prev = saved
        if "travel_sent" in self.first and "travel" in self.first:
            return replace(self.hints, no_sent_travel=True)   # the whole path's travel check pre-empts it
        return self._deferred_exact()

    def _block(self, a: int, b: int) -> None:
        """Samples a … b−1 through every check in order (each check up to the first failure of an earlier
        one: `lim`), with `lookahead` rows more where a check needs them; then the block's figures."""
        n, T = self.n, self.T
        E = min(n, b + self.lookahead)
        times = _block_times(self.t0, T, self.duration, a, E)
        with np.errstate(over="ignore", invalid="ignore"):   # an absurd pose is the refusal below, not a warning
            q = np.asarray(self.traj.sample(times), dtype=float).reshape(E - a, 6)
            q_dot = np.asarray(self.traj.sample_velocity(times), dtype=float).reshape(E - a, 6)
        blk = _Rows(a, b, E, times, q, q_dot)
        self._check_poses(blk)
        self._check_lengths(blk)
        self._check_rope_speed(blk)
        self._check_carriages(blk)
        self._cross_check_nominal(blk)
        # 8. wrench feasibility: fast exact margins every sample, linprog on a subsample and near zero
        blk.gate, blk.margins, blk.exact_rows = self._tension(a, max(a, min(b, self.lim(7))), q, times)
        self._check_clearance(blk)
        self._figures(blk)
        # carry the block's last rows
        if b - 1 - a < len(blk.L):
            self.l_prev = blk.L[b - 1 - a]
        if b - 1 - a < blk.r_end - a:
            self.s_prev = blk.s[b - 1 - a]

    def _check_poses(self, blk: _Rows) -> None:
        """1. Every pose and rate finite; 2. every pose inside the workspace box."""
        a, E, q, q_dot, times = blk.a, blk.E, blk.q, blk.q_dot, blk.times
        if "pose" not in self.first:
            bad = ~np.isfinite(q).all(axis=1) | ~np.isfinite(q_dot).all(axis=1)
            self._fail("pose", _first(bad), a, times,
                       lambda k: f"pose {q[k].tolist()} / rate {q_dot[k].tolist()} is not finite")
        hi = min(E, self.lim(2))
        if "workspace" not in self.first and hi > a:
            out = (q[:hi - a] < self.ws_lo - 1e-9) | (q[:hi - a] > self.ws_hi + 1e-9)
            ws = self.ws

            def ws_reason(k: int) -> str:
                j = int(np.flatnonzero(out[k])[0])
                if j < 3:
                    key = ("x_mm", "y_mm", "z_mm")[j]
                    return (f"pose {_POSE_NAMES[j]}={num(q[k, j], 1)} mm outside workspace {key} "
                            f"{_fmt_interval(*ws[key])}")
                return (f"pose {_POSE_NAMES[j]}={num(q[k, j], 3)} rad outside workspace angle_rad "
                        f"[{-ws['angle_rad']:g}, {ws['angle_rad']:g}]")
            self._fail("workspace", _first(out.any(axis=1)), a, times, ws_reason)

    def _check_lengths(self, blk: _Rows) -> None:
        """3. IK finite and positive; 4. every rope length within what its carriages' travel allows."""
        a, E, times, alloc = blk.a, blk.E, blk.times, self.alloc
        hi3 = max(a, min(E, self.lim(3)))
        blk.lengths = lengths = inverse_kinematics(self.geom, blk.q[:hi3 - a]) if hi3 > a else np.empty((0, 8))
        if "ik" not in self.first and hi3 > a:
            bad = ~np.isfinite(lengths) | (lengths <= 0)
            self._fail("ik", _first(bad.any(axis=1)), a, times, lambda k: (
                f"IK gave rope {int(np.flatnonzero(bad[k])[0]) + 1} length {lengths[k, np.flatnonzero(bad[k])[0]]}"))
        hi = min(E, self.lim(4))
        if "travel" not in self.first and hi > a:
            feas, tol_mm = self.feas, 1e-9
            off = (lengths[:hi - a] < feas[:, 0] - tol_mm) | (lengths[:hi - a] > feas[:, 1] + tol_mm)
            nodes = self.nodes

            def travel_reason(k: int) -> str:
                i = int(np.flatnonzero(off[k])[0])
                ca, cb = nodes[alloc.col_a[i]], nodes[alloc.col_b[i]]
                return (f"rope {i + 1} length {num(lengths[k, i], 1)} mm outside the range "
                        f"{_fmt_interval(*np.round(feas[i], 1))} mm that the travel of carriages {ca} and {cb} allows")
            self._fail("travel", _first(off.any(axis=1)), a, times, travel_reason)

    def _check_rope_speed(self, blk: _Rows) -> None:
        """5. Rope speed: the analytic J·q̇ at each sample and the finite difference the cycle will command."""
        a, T = blk.a, self.T
        r5 = max(a, min(blk.E, self.lim(5))) - a
        blk.L = L = blk.lengths[:r5]
        blk.l_dot = (np.einsum("nij,nj->ni", length_jacobian(self.geom, blk.q[:r5]), blk.q_dot[:r5]) if r5
                     else np.empty((0, 8)))
        l_fd = np.zeros_like(L)
        if r5:
            if a == 0:
                if r5 > 1:
                    l_fd[1:] = np.diff(L, axis=0) / T
            else:
                l_fd[:] = np.diff(np.vstack([self.l_prev, L]), axis=0) / T
        blk.rope_speed = rope_speed = np.maximum(np.abs(blk.l_dot), np.abs(l_fd))
        if "rope_speed" not in self.first and r5:
            fast = rope_speed > self.rope_limit * (1 + REL_TOL)
            lim_r = self.rope_limit

            def rope_reason(k: int) -> str:
                i = int(np.flatnonzero(fast[k])[0])
                return f"rope {i + 1} speed {num(rope_speed[k, i], 1)} mm/s > {lim_r:g} mm/s"
            self._fail("rope_speed", _first(fast.any(axis=1)), a, blk.times, rope_reason)

    def _check_carriages(self, blk: _Rows) -> None:
        """6./7. Carriage travel (targets fed forward), speed and acceleration: finite differences of the
        allocated targets as sent, at the SYNC period."""
        a, b, E, n, alloc = blk.a, blk.b, blk.E, self.n, self.alloc
        blk.m5 = m5 = self.lim(6)          # exact where it matters in this block (the lookahead)
        hi6 = max(a, min(E, m5))
        c6 = max(a, min(b + 1, m5))        # rows checked here (one ahead: the tension check's range is known)
        blk.s_nom = alloc.allocate(blk.lengths[:hi6 - a]) if hi6 > a else np.empty((0, len(self.nodes)))
        blk.r_end = r_end = max(a, min(c6 + 1, hi6))   # rows of targets needed (the acceleration's centred difference)
        blk.s = s = self._sent(a, b, blk.s_nom, m5, r_end)
        cut = n if m5 >= n else max(0, m5 - SENT_TAIL)   # fed forward: the last targets aim past a cut-off
        rc = c6 - a
        if (self.sent is not None and rc and not self.hints.no_sent_travel and "travel" not in self.first
                and "travel_sent" not in self.first):
            self._check_sent_travel(blk, s[:rc], cut)
        blk.vel, blk.acc = vel, acc = self._differences(a, s[:r_end - a], m5, rc)
        if not rc:
            return
        too_fast = np.abs(vel) > self.v_lim + self.v_tol
        too_hard = np.abs(acc) > self.a_lim + self.a_tol
        if self.sent is not None and m5 < n:
            too_fast[max(0, cut - a):] = False
            too_hard[max(0, cut - a):] = False
        nodes, v_lim, a_lim = self.nodes, self.v_lim, self.a_lim

        def speed_reason(k: int) -> str:
            j = int(np.flatnonzero(too_fast[k])[0])
            return f"carriage node {nodes[j]} speed {num(abs(vel[k, j]), 1)} mm/s > {v_lim[j]:g} mm/s"

        def accel_reason(k: int) -> str:
            j = int(np.flatnonzero(too_hard[k])[0])
            return f"carriage node {nodes[j]} accel {num(abs(acc[k, j]), 0)} mm/s² > {a_lim[j]:g} mm/s²"
        self._fail("carriage_speed", _first(too_fast.any(axis=1)), a, blk.times, speed_reason)
        self._fail("carriage_accel", _first(too_hard.any(axis=1)), a, blk.times, accel_reason)

    def _check_sent_travel(self, blk: _Rows, st_: NDArray[np.float64], cut: int) -> None:
        """Fed forward, the targets as sent within each carriage's travel (not past the cut-off)."""
        a, alloc, tol_mm = blk.a, self.alloc, 1e-9
        off_travel = (st_ < alloc.lo - tol_mm) | (st_ > alloc.hi + tol_mm)
        if blk.m5 < self.n:
            off_travel[max(0, cut - a):] = False
        nodes = self.nodes
        self._fail("travel_sent", _first(off_travel.any(axis=1)), a, blk.times, lambda k: (
            f"carriage node {nodes[int(np.flatnonzero(off_travel[k])[0])]} target "
            f"{num(float(st_[k, np.flatnonzero(off_travel[k])[0]]), 3)} mm (fed forward) outside its travel"))

    def _cross_check_nominal(self, blk: _Rows) -> None:
        """The nominal targets' step against the mean analytic speed at its two ends (a cross-check of the
        finite differences: `fd_gap`), rows < b."""
        a, b, T, s_nom = blk.a, blk.b, self.T, blk.s_nom
        rb = max(0, min(b, blk.m5) - a)
        blk.vel_nom = vel_nom = np.zeros((rb, len(self.nodes)))
        if not rb:
            return
        s_dot = _carriage_velocity_analytic(self.alloc, s_nom[:rb], blk.l_dot[:rb])
        if a == 0:
            if rb > 1:
                vel_nom[1:] = np.diff(s_nom[:rb], axis=0) / T
                gap = np.abs(vel_nom[1:] - 0.5 * (s_dot[1:] + s_dot[:-1]))
                self.fd_gap = _nan_max(self.fd_gap, float(np.max(gap)))
        else:
            vel_nom[:] = np.diff(np.vstack([self.nom_prev, s_nom[:rb]]), axis=0) / T
            gap = np.abs(vel_nom - 0.5 * (s_dot + np.vstack([self.sdot_prev, s_dot[:-1]])))
            self.fd_gap = _nan_max(self.fd_gap, float(np.max(gap)))
        if b - 1 - a < rb:
            self.nom_prev, self.sdot_prev = s_nom[b - 1 - a], s_dot[b - 1 - a]

    def _check_clearance(self, blk: _Rows) -> None:
        """9. Rope-rope clearance."""
        a = blk.a
        c8 = max(a, min(blk.b, self.lim(8)))
        blk.clr = np.empty((0, len(PAIRS)))
        if not (c8 > a and self.lim(9) > a):
            return
        blk.clr = clr = rope_clearances(self.geom, blk.q[:c8 - a])
        if "clearance" not in self.first:
            close = clr < self.clear_lim
            lim_c = self.clear_lim

            def clear_reason(k: int) -> str:
                p = int(np.flatnonzero(close[k])[0])
                return (f"ropes {PAIRS[p, 0] + 1} and {PAIRS[p, 1] + 1} are {num(clr[k, p], 1)} mm apart "
                        f"< clearance_mm {lim_c:g} mm")
            self._fail("clearance", _first(close.any(axis=1)), a, blk.times, clear_reason)

    def _figures(self, blk: _Rows) -> None:
        """The report's figures over the checked span: the samples before the first failure of any check."""
        a, b, times = blk.a, blk.b, blk.times
        r = max(0, min(b, self.lim(9)) - a)
        if not r:
            return
        if self.m_seen != a:
            raise AssertionError(f"pre-flight pass: figures of samples {self.m_seen}…{a} missing")
        self.m_seen = a + r
        vel, acc, s = blk.vel, blk.acc, blk.s
        self.rope_peak.add(np.abs(blk.rope_speed[:r]), a, times)
        self.vel_peak.add(np.abs(vel[:r]), a, times)
        self.acc_peak.add(np.abs(acc[:r]), a, times)
        self.v_node = np.maximum(self.v_node, np.abs(vel[:r]).max(axis=0))
        self.a_node = np.maximum(self.a_node, np.abs(acc[:r]).max(axis=0))
        self.vnom_peak = np.maximum(self.vnom_peak, np.abs(blk.vel_nom[:r]).max(axis=0))
        self.s_lo = np.minimum(self.s_lo, s[:r].min(axis=0))
        self.s_hi = np.maximum(self.s_hi, s[:r].max(axis=0))
        for name, x in blk.margins.items():
            self.margin_min[name] = _nan_min(self.margin_min[name], float(np.min(x[:r])))
        self._gate_figures(blk.gate[:r], blk.exact_rows[:r], a)
        self.clr_min.add(blk.clr[:r], a, times)
        if a == 0 and b >= self.n:         # the only block: the final figures take its arrays
            self.single = {"q": blk.q[:r], "s_nom": blk.s_nom[:r], "s": s[:r], "vel_nom": blk.vel_nom[:r],
                           "times": times[:r]}

    def _gate_figures(self, g: NDArray[np.float64], ov: NDArray[np.bool_], a: int) -> None:
        """The gated tension margin's minimum (and over the exact rows), and the two lowest samples of the
        rest (where the exact check is run again)."""
        self.gate_min = _nan_min(self.gate_min, float(np.min(g)))
        if ov.any():
            self.gate_min_exact = _nan_min(self.gate_min_exact, float(np.min(g[ov])))
        rest = np.flatnonzero(~ov)
        if rest.size:
            vals = g[rest]
            i1 = int(np.argmin(vals))
            pair = [(float(vals[i1]), a + int(rest[i1]))]
            if rest.size > 1:
                others = np.delete(np.arange(rest.size), i1)
                i2 = int(others[np.argmin(vals[others])])
                pair.append((float(vals[i2]), a + int(rest[i2])))
            self.gate_two = sorted(self.gate_two + pair)[:2]

    def _sent(self, a: int, b: int, s_nom: NDArray[np.float64], m5: int, r_end: int) -> NDArray[np.float64]:
        """The targets as sent for rows a … r_end−1: the nominal ones, or fed forward (the inverse stepped on
        from the block before; rows past b on a copy of its state), or a callable's of the whole path."""
        rows = r_end - a
        if self.sent is None:
            return s_nom
        ff = self.ff
        if ff is None:                    # a callable of its own: one block, the whole path at once
            return np.asarray(self.sent(s_nom), dtype=float) if len(s_nom) else s_nom
        if rows == 0:
            return s_nom[:0]
        out = np.empty((rows, s_nom.shape[1]))
        cols = np.arange(s_nom.shape[1])
        if a == 0:
            ff.reset(s_nom[0])
        else:
            ff.u_prev, ff.aim_prev = self.ff_state   # type: ignore[misc]  # set with the first block, before this branch
        last = m5 - 1
        for i in range(rows):
            out[i] = ff.step(s_nom[np.minimum(a + i + ff.ahead, last) - a, cols])
            if a + i == b - 1:
                self.ff_state = (ff.u_prev, ff.aim_prev)
        return out

    def _differences(self, a: int, s: NDArray[np.float64], m5: int,
                     rows: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """vel, acc at rows a … a+rows−1 of the targets sent (m5 of them): vel[k] the step s[k−1] → s[k] per
        SYNC period, acc[k] the centred second difference at s[k]; from rest before the first and after the
        last (if it is the path's last) when `from_rest`."""
        T, n = self.T, self.n
        nn = len(self.nodes)
        vel = np.zeros((rows, nn))
        acc = np.zeros((rows, nn))
        if rows == 0 or m5 <= 1:
            return vel, acc
        x = s if a == 0 else np.vstack([self.s_prev, s])
        g0 = 0 if a == 0 else a - 1                  # global index of x[0]
        d1 = np.diff(x, axis=0)                      # d1[i] = s[g0+i+1] − s[g0+i]
        v_all = d1 / T                               # the step into g0+i+1
        for_k = np.arange(a, a + rows)
        has_v = for_k >= 1
        vel[has_v] = v_all[for_k[has_v] - 1 - g0]
        if m5 > 2:
            d2 = np.diff(d1, axis=0)                 # d2[i]: centred at g0+i+1
            mid = (for_k >= 1) & (for_k <= m5 - 2)
            acc[mid] = d2[for_k[mid] - 1 - g0] / T ** 2
        if self.from_rest:
            if a == 0:
                acc[0] = v_all[0] / T                  # vel[1] / T
            if m5 == n and a <= m5 - 1 < a + rows:
                acc[m5 - 1 - a] = -vel[m5 - 1 - a] / T
        return vel, acc

    def _tension(self, a: int, c7: int, q: NDArray[np.float64], times: NDArray[np.float64]) -> tuple[
            NDArray[np.float64], dict[str, NDArray[np.float64]], NDArray[np.bool_]]:
        """The wrench feasibility of rows a … c7−1: (gate margins, every load set's fast margins, rows checked
        exactly). Exact checks in sample order: every `every`-th, every fast margin below EXACT_BELOW_N, the
        check's last sample, none past the first clearly infeasible one, none after a negative one."""
        rows = c7 - a
        if rows <= 0:
            return np.empty(0), {name: np.empty(0) for name in self.sets}, np.zeros(0, dtype=bool)
        qq = q[:rows]
        margins = {name: tc.margins(qq) for name, tc in self.checks.items()}
        gate_fast = np.min([margins[g] for g in self.gated], axis=0)
        w = np.where(np.isfinite(gate_fast), gate_fast, -np.inf)
        j = int(np.argmin(w))
        if self.cand is None or w[j] < self.cand[0]:
            self.cand = (float(w[j]), a + j, float(gate_fast[j]), qq[j].copy())
        if self.k_sure is None:
            ks = _first(~(gate_fast >= -EXACT_BELOW_N))
            self.k_sure = None if ks is None else a + ks
        idx = np.arange(a, c7)
        exact = (idx % self.every == 0) | (gate_fast < EXACT_BELOW_N)
        m6 = self.lim(7)
        if a < m6 <= c7:
            exact[m6 - 1 - a] = True
        if self.hints.argmin is not None and a <= self.hints.argmin < c7:
            exact[self.hints.argmin - a] = True
        if self.k_sure is not None:
            if self.k_sure >= a:
                if self.k_sure < c7:
                    exact[self.k_sure - a] = True
                exact[max(0, self.k_sure + 1 - a):] = False
            else:
                exact[:] = False
        gate = gate_fast.copy()
        checked = np.zeros(rows, dtype=bool)
        if self.broken_at is None:
            for k in np.flatnonzero(exact):
                self.exact_calls += 1
                ex = wrench_feasibility(self.geom, qq[k], self.gate_set, self.limits).margin_n
                if math.isfinite(ex) and math.isfinite(gate_fast[k]):
                    self.gap = max(self.gap, abs(ex - gate_fast[k]))
                gate[k] = ex
                checked[k] = True
                if ex < 0:
                    self.broken_at = a + int(k)
                    break
        if "tension" not in self.first:
            infeasible = ~(gate >= 0.0)
            gated, limits = self.gated, self.limits

            def tension_reason(k: int) -> str:
                worst = min(gated, key=lambda g: margins[g][k] if math.isfinite(margins[g][k]) else -math.inf)
                return (f"load set {worst} not wrench-feasible: tension margin {num(gate[k], 2)} N "
                        f"(tensions {limits.min_n:g}-{limits.max_n:g} N)")
            self._fail("tension", _first(infeasible), a, times, tension_reason)
        return gate, margins, checked

    def _deferred_exact(self) -> _Hints | None:
        """The exact check at the smallest fast margin, which a whole-path pass makes in sample order: here
        at the end. If it finds the sample infeasible, the blocks after it were checked too far: run again."""
        c = self.cand
        if c is None or self.hints.argmin is not None or self.k_sure is not None:
            return None
        _, k, fast, qk = c
        m6 = self.lim(7)
        if k % self.every == 0 or fast < EXACT_BELOW_N or k == m6 - 1:
            return None                   # checked in its block (or not, after a negative one: as in order)
        if self.broken_at is not None and self.broken_at < k:
            return None
        ex = wrench_feasibility(self.geom, qk, self.gate_set, self.limits).margin_n
        if not ex >= 0:
            return replace(self.hints, argmin=k)
        self.exact_calls += 1
        if math.isfinite(ex) and math.isfinite(fast):
            self.gap = max(self.gap, abs(ex - fast))
        if k < self.lim(9):               # its margin in the figures is the exact one
            others = next((v for v, i in self.gate_two if i != k), math.inf)
            self.gate_min = min(self.gate_min_exact, others, ex)
        return None

    # -- the report -----------------------------------------------------------------------------
    def report(self, started: float) -> PreflightReport:
        n, m, nodes, nan = self.n, self.lim(9), self.nodes, math.nan
        if self.m_seen != m:
            raise AssertionError(f"pre-flight pass: figures over {self.m_seen} samples, checked {m}")
        first = {}
        for c in _ORDER:
            if c in self.first:
                k, t, why = self.first[c]
                first["travel" if c == "travel_sent" else c] = (k, t, why)
        failure = None
        if first:
            c = min(first, key=lambda c: (first[c][0], CHECKS.index(c)))
            _, t, why = first[c]
            failure = (float(t), f"t={t:.3f} s: {why}")
        v_node = self.v_node if m else np.full(len(nodes), nan)
        a_node = self.a_node if m else np.full(len(nodes), nan)
        rs = self.rope_peak
        vp, ap, cm = self.vel_peak, self.acc_peak, self.clr_min
        held, qs = self._final(m)
        return PreflightReport(
            ok=failure is None, failure=failure,
            first_failures={c: (float(t), f"t={t:.3f} s: {why}") for c, (_, t, why) in first.items()},
            samples=n, samples_checked=m, period_s=self.T, t0=self.t0, duration_s=self.duration,
            seconds=time.perf_counter() - started,
            rope_speed_limit_mm_s=self.rope_limit,
            peak_rope_speed_mm_s=rs.value if m else nan, peak_rope_speed_rope=(rs.j if m else 0) + 1,
            peak_rope_speed_t=rs.t if m else nan,
            peak_carriage_speed_mm_s=vp.value if m else nan, peak_carriage_speed_node=nodes[vp.j if m else 0],
            peak_carriage_speed_fraction=float(np.max(v_node / self.v_lim)) if m else nan,
            carriage_speed_by_node={nd: float(x) for nd, x in zip(nodes, v_node)},
            carriage_speed_fraction_by_node={nd: float(x / lim) for nd, x, lim in zip(nodes, v_node, self.v_lim)},
            peak_carriage_accel_mm_s2=ap.value if m else nan, peak_carriage_accel_node=nodes[ap.j if m else 0],
            peak_carriage_accel_fraction=float(np.max(a_node / self.a_lim)) if m else nan,
            carriage_accel_by_node={nd: float(x) for nd, x in zip(nodes, a_node)},
            carriage_speed_fd_vs_analytic_mm_s=self.fd_gap if self.lim(6) > 1 else 0.0,
            min_margin_n={k: float(x) if m else nan for k, x in self.margin_min.items()},
            gated_sets=self.gated, min_gate_margin_n=float(self.gate_min) if m else nan,
            exact_checks=self.exact_calls, exact_vs_fast_n=self.gap,
            min_clearance_mm=cm.value if m else nan,
            min_clearance_ropes=(int(PAIRS[cm.j, 0]) + 1, int(PAIRS[cm.j, 1]) + 1) if m else (0, 0),
            min_clearance_t=cm.t if m else nan, clearance_limit_mm=self.clear_lim,
            travel_used_mm={nd: (float(self.s_lo[j]), float(self.s_hi[j])) for j, nd in enumerate(nodes)} if m else {},
            held=held, quick_stop=qs,
        )

    # -- the figures that need the whole checked span: in blocks of their own -------------------
    def _final_blocks(self, m: int) -> Any:
        """(times, q, nominal targets, their steps per period, targets as sent) of samples 0 … m−1 in blocks
        of FINAL_BLOCK (the block held_targets and stop_inconsistency use themselves), recomputed."""
        if self.single is not None:
            sg = self.single
            yield sg["times"], sg["q"], sg["s_nom"], sg["vel_nom"], sg["s"]
            return
        T, alloc, ff = self.T, self.alloc, self.ff
        m5 = self.lim(6)
        ahead = int(ff.ahead.max()) if ff is not None else 0
        nom_prev: Any = None
        saved = (ff.u_prev, ff.aim_prev) if ff is not None else None
        try:
            for a in range(0, m, FINAL_BLOCK):
                b = min(m, a + FINAL_BLOCK)
                e = min(m5, b + ahead)
                times = _block_times(self.t0, T, self.duration, a, e)
                q = np.asarray(self.traj.sample(times), dtype=float).reshape(e - a, 6)
                s_nom = alloc.allocate(inverse_kinematics(self.geom, q))
                vel = np.zeros((b - a, s_nom.shape[1]))
                if a == 0:
                    vel[1:] = np.diff(s_nom[:b - a], axis=0) / T
                else:
                    vel[:] = np.diff(np.vstack([nom_prev, s_nom[:b - a]]), axis=0) / T
                nom_prev = s_nom[b - 1 - a]
                s = s_nom[:b - a]
                if ff is not None:
                    s = np.empty((b - a, s_nom.shape[1]))
                    cols = np.arange(s_nom.shape[1])
                    if a == 0:
                        ff.reset(s_nom[0])
                    for i in range(b - a):
                        s[i] = ff.step(s_nom[np.minimum(a + i + ff.ahead, m5 - 1) - a, cols])
                yield times[:b - a], q[:b - a], s_nom[:b - a], vel, s
        finally:
            if ff is not None and saved is not None:
                ff.u_prev, ff.aim_prev = saved

    def _final(self, m: int) -> tuple[HeldTargets | None, QuickStop | None]:
        """The held targets (with `sent`) and the quick stop (the carriages' decelerations from their peak
        nominal speeds on the path, and the ropes' inconsistency of a stop from any sample of it) over
        samples 0 … m−1, block by block as those functions go themselves; the worst of each is the first."""
        want_held, want_qs = self.sent is not None and m > 0, m > 1
        held: HeldTargets | None = None
        qs: QuickStop | None = None
        if not (want_held or want_qs):
            return held, qs
        decel, stop_s = quick_stop_decels(self.cfg, dict(zip(self.alloc.nodes, self.vnom_peak.tolist())))
        amax = np.array([self.cfg.carriage(n).max_accel_mm_s2 for n in self.alloc.nodes], dtype=float)
        follow = self.cfg.quick_stop_per_cycle
        every = decel_every(self.cfg, sync_period_s=self.T) if follow else 1
        ph = decel_phases(self.cfg, every)
        spread: dict[str, Any] = dict(follow_every=every,
                                      follow_phase=np.array([ph[n] for n in self.alloc.nodes], dtype=np.int64))
        worst, t_worst, rope = 0.0, 0.0, 0
        fw: tuple[float, float, int] = (0.0, 0.0, 0)
        links = links_of(self.cfg)
        lost: tuple[float, float, int, str] | None = (0.0, 0.0, 0, "") if len(links) > 1 else None
        for times, q, s_nom, vel, s in self._final_blocks(m):
            if want_held:
                h = held_targets(self.geom, self.alloc, self.traj, times, s, self.sent_lead_s)
                if held is None or h.inconsistency_mm > held.inconsistency_mm:
                    held = h
            if want_qs:
                w, t, r = stop_inconsistency(self.geom, self.alloc, q, s_nom, vel, times, decel, stop_s)
                if w > worst:
                    worst, t_worst, rope = w, t, r
                if follow:
                    f = stop_inconsistency(self.geom, self.alloc, q, s_nom, vel, times, decel, stop_s, follow_amax=amax,
                                           **spread)
                    fw = max(fw, f)
                if lost is not None:
                    lost = max(lost, *(self._lost_bus(x, q, s_nom, vel, times, decel, stop_s, amax if follow else None,
                                                      spread) for x in links))
        if want_qs:
            qs = QuickStop(decel, stop_s, worst, t_worst, rope, fw if follow else None, lost, every, self.T)
        return held, qs


    def _lost_bus(self, link: Any, q: Any, s_nom: Any, vel: Any, times: Any, decel: Any, stop_s: float,
                  amax: Any, spread: dict[str, Any]) -> tuple[float, float, int, str]:
        """The quick stop of one block with `link`'s carriages held (that bus lost): (mm, time, rope, bus)."""
        held = np.array([n in link.nodes for n in self.alloc.nodes])
        w, t, r = stop_inconsistency(self.geom, self.alloc, q, s_nom, vel, times, decel, stop_s, follow_amax=amax,
                                     held=held, **spread)
        return w, t, r, link.name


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
    pose `sent_lead_s` ahead: the leads' mean). In blocks of BLOCK_SAMPLES (module doc)."""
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
    n = _sample_count(duration, period_s, t0)
    ff = _feed_forward_of(sent)
    block = max(1, BLOCK_SAMPLES) if sent is None or ff is not None else max(n, 1)
    hints = _Hints()
    for _ in range(3):   # at most: the travel of fed-forward targets settled, then the smallest margin's check
        p = _Pass(cfg, trajectory, period_s, t0, n, geom, alloc, from_rest, exact_every_s, sent, ff, block, hints,
                  sent_lead_s)
        again = p.run()
        if again is None:
            break
        hints = again
    else:
        raise AssertionError("pre-flight: the pass did not settle")
    return p.report(started)
