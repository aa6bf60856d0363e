"""Windows of the two model checks, derived from the drives' identified fit and the speed, and the caps
a rope sets on them (docs/windows.md).

- Master's model check (|actual − lag model| per carriage): a drive identified to rms e and worst error
  at speed w, at carriage speed v, with a SYNC timing uncertainty δt, is off its model by at most
  w + v·δt. Window W_j(v) = w_j + |v_j|·(δt + |gap − T|) with w_j = max(worst_j, 3·e_j) + 1 count
  (the measured SYNC gap's deviation from T adds to δt in the cycle it happens).
- Lag-compensated FK residual (rms over the 8 ropes of what no pose explains): model errors within w_j
  change rope i by at most 2·(w_a + w_b), so R = max(fk.residual_alarm_mm, ‖2·(w_a + w_b)‖/√8). The
  timing term is left out: one SYNC early or late moves every carriage along the path (δl = l̇·δt = J·q̇·δt),
  which a pose explains.
- Caps: a length inconsistency δl of stiff ropes changes the tensions by δt_N with ‖δt_N‖ ≤ k_max·‖P_N·δl‖
  (k_max = EA / shortest rope, P_N the projection on what no pose explains). Tensions stay inside
  [min_n, max_n] while that is at most the max-margin solution's margin B: the ropes tolerate
  δl_cap = B / k_max. Caps: W ≤ δl_cap / 4 (both carriages of a rope at their window), R ≤ δl_cap / √8.
  EA is not in the YAML yet: ROPE_EA_N (a 5 mm 7×19 steel wire rope, the stiff end).

Without an `identification:` section the fit is a prior (PRIOR_*): the YAML model taken as good to 5 µm,
which keeps the checks at their most sensitive (a drive whose model is not that good trips them and is
told to identify). The section's expected shape: {sync_period_ms, serial_numbers: {node: int},
fit_rms_mm: {node: float}, worst_at_speed_mm: {node: float}}; it is read with get(), any part may miss.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from bridge.errors import UserError
from drivers.drive_model import DriveModel

if TYPE_CHECKING:
    from bridge.config import Config
    from kinematics.geometry import Geometry

ROPE_EA_N = 1.0e6            # N: axial stiffness EA of a rope (5 mm 7×19 steel: ≈ 9.4 mm² × ≤ 105 GPa)
PRIOR_FIT_RMS_MM = 0.0015    # mm: the fit assumed without an identification ...
PRIOR_WORST_MM = 0.005       # mm: ... and its worst error at speed
K_RMS = 3.0                  # the worst error is taken as at least 3 × the fit's rms
HOST_JITTER_S = 65e-6        # s: a PREEMPT_RT host's SYNC wake-up jitter
SYNC_WAIT_BITS = 135         # a SYNC waits at most one frame on the bus (8 data bytes, stuffed)
RESIDUAL_ROPES = 8
FIX_HINT = "run cdpr commission identify"
MIN_MOTION_MM2_S = 0.1       # mm²/s: the ramp-in motion (Σ v²·T) below which a carriage gets no timing verdict
MIN_EXPLAINED = 0.8          # a deviation is a timing offset only when the fit explains this share of it


@numba.njit(cache=True, nogil=True)
def _window_kernel(worst, speed, dt, cap):  # pragma: no cover - compiled
    """min(w_j + |v_j|·δt, cap) for every carriage (Windows.following_mm)."""
    out = np.empty(worst.shape[0])
    for j in range(worst.shape[0]):
        out[j] = min(worst[j] + abs(speed[j]) * dt, cap)
    return out


class WindowError(UserError):
    """A window over its cap, held targets the ropes cannot hold, or a model that does not fit this run:
    one line; `node`, `figure_mm` and `cap_mm` say which and by how much (None where not a figure)."""

    def __init__(self, message: str, *, node: int | None = None, figure_mm: float | None = None,
                 cap_mm: float | None = None) -> None:
        super().__init__(message, 1)
        self.node = node
        self.figure_mm = figure_mm
        self.cap_mm = cap_mm


# --------------------------------------------------------------------------- identification

def identification_of(cfg: Any) -> Mapping[str, Any] | None:
    """The config's `identification:` section, or None (missing, None or empty)."""
    ident = getattr(cfg, "identification", None)
    return ident if isinstance(ident, Mapping) and ident else None


def _per_node(section: Any, nodes: Sequence[int]) -> dict[int, float]:
    """{node: value} of a per-node mapping whose keys may be ints or strings; others left out."""
    out: dict[int, float] = {}
    if not isinstance(section, Mapping):
        return out
    for key, value in section.items():
        try:
            node = int(key)
        except (TypeError, ValueError):
            continue
        if node in nodes and isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            out[node] = float(value)
    return out


def sync_jitter_s(cfg: Any, fit: Mapping[str, Any] | None = None) -> float:
    """δt: the fit's `sync_jitter_ms` if it has one, else the host's jitter plus one frame on the bus."""
    given = None if fit is None else fit.get("sync_jitter_ms")
    if isinstance(given, (int, float)) and not isinstance(given, bool) and math.isfinite(given) and given >= 0:
        return float(given) * 1e-3
    bitrate = float(cfg.bus.get("bitrate", 1_000_000))
    return HOST_JITTER_S + SYNC_WAIT_BITS / bitrate


def check_identified_period(cfg: Any, period_s: float) -> None:
    """Refuse (WindowError) a model identified at another SYNC period than this run's."""
    ident = identification_of(cfg)
    ms = None if ident is None else ident.get("sync_period_ms")
    if not isinstance(ms, (int, float)) or isinstance(ms, bool):
        return
    if abs(float(ms) - period_s * 1e3) > 1e-6:
        raise WindowError(f"the drive model was identified at a {float(ms):g} ms SYNC, this run's is "
                          f"{period_s * 1e3:g} ms: {FIX_HINT} at {period_s * 1e3:g} ms")


def check_identified_drives(cfg: Any, serials: Mapping[int, int]) -> None:
    """Refuse (WindowError) drives whose serial number (0x1018:4, read at boot) is not the one identified."""
    ident = identification_of(cfg)
    known = {} if ident is None else ident.get("serial_numbers")
    if not isinstance(known, Mapping):
        return
    for key, want in sorted(known.items(), key=lambda kv: str(kv[0])):
        try:
            node, want = int(key), int(want)
        except (TypeError, ValueError):
            continue
        got = serials.get(node)
        if got is not None and int(got) != want:
            raise WindowError(f"node {node}: serial number {int(got)} read at boot, the drive model was identified "
                              f"on serial number {want}: {FIX_HINT}", node=node)


# --------------------------------------------------------------------------- caps

@dataclass(frozen=True)
class Caps:
    """What a rope tolerates (module doc): tension margin B, shortest rope, its stiffness, the caps."""

    margin_n: float
    rope_min_mm: float
    ea_n: float = ROPE_EA_N

    @property
    def stiffness_n_per_mm(self) -> float:
        """k_max = EA / the shortest free rope length."""
        return self.ea_n / self.rope_min_mm

    @property
    def rope_mm(self) -> float:
        """δl_cap = B / k_max: rope length inconsistency that keeps tensions inside their margin."""
        return max(self.margin_n, 0.0) / self.stiffness_n_per_mm

    @property
    def following_mm(self) -> float:
        """Cap of the model check's window: both carriages of a rope at it make δl_cap."""
        return self.rope_mm / 4.0

    @property
    def residual_mm(self) -> float:
        """Cap of the residual alarm: an rms residual of δl_cap / √8 is a δl of δl_cap."""
        return self.rope_mm / math.sqrt(RESIDUAL_ROPES)

    def describe(self) -> str:
        """e.g. 'margin 584 N / (EA 1e+06 N / 1317 mm = 759 N/mm) = 0.770 mm of rope'."""
        return (f"margin {self.margin_n:.0f} N / (EA {self.ea_n:.3g} N / {self.rope_min_mm:.0f} mm = "
                f"{self.stiffness_n_per_mm:.0f} N/mm) = {self.rope_mm:.3f} mm of rope")


def reference_caps(cfg: Config, geom: Geometry | None = None) -> Caps:
    """The caps at the home pose (carriages.home_pose, where drives are identified): the gated load
    sets' tension margin there and its shortest rope."""
    from kinematics.geometry import Geometry
    from kinematics.inverse import inverse_kinematics
    from kinematics.tension import TensionCheck, TensionLimits, gated_load_set, load_sets

    geom = Geometry.from_dict(cfg.geometry) if geom is None else geom
    q = np.asarray(cfg.carriages["home_pose"], dtype=float)
    tc = TensionCheck(geom, gated_load_set(load_sets(geom, cfg.loads)), TensionLimits.from_dict(cfg.tension))
    return Caps(margin_n=float(tc.margin(q)), rope_min_mm=float(np.min(inverse_kinematics(geom, q))))


def path_caps(geom: Geometry, trajectory: Any, period_s: float, margin_n: float) -> Caps:
    """The caps over a path: its smallest tension margin (the pre-flight's) and its shortest rope at
    the SYNC samples."""
    from kinematics.inverse import inverse_kinematics

    t = np.minimum(np.arange(0.0, float(trajectory.duration) + period_s, period_s), trajectory.duration)
    return Caps(margin_n=float(margin_n), rope_min_mm=float(np.min(inverse_kinematics(geom, trajectory.sample(t)))))


def tighter(a: Caps, b: Caps) -> Caps:
    """The caps of two paths run one after the other: the smaller margin, the shorter rope."""
    return Caps(margin_n=min(a.margin_n, b.margin_n), rope_min_mm=min(a.rope_min_mm, b.rope_min_mm),
                ea_n=max(a.ea_n, b.ea_n))


# --------------------------------------------------------------------------- windows

@dataclass(frozen=True)
class Windows:
    """The model checks' windows of one run (module doc); arrays in carriage (node) order."""

    nodes: tuple[int, ...]
    ropes: tuple[int, ...]
    worst_mm: NDArray[np.float64]     # w_j: the model error at rest (fit worst, ≥ 3 rms, + 1 count)
    jitter_s: float                   # δt
    residual_fit_mm: float            # ‖2·(w_a + w_b)‖/√8
    residual_floor_mm: float          # fk.residual_alarm_mm
    caps: Caps
    source: str                       # where the fit came from

    @property
    def residual_mm(self) -> float:
        """The residual alarm R = max(floor, fit), never above its cap."""
        return min(max(self.residual_floor_mm, self.residual_fit_mm), self.caps.residual_mm)

    def following_mm(self, speed_mm_s: ArrayLike, late_s: float = 0.0) -> NDArray[np.float64]:
        """W_j at carriage speeds v (mm/s) with `late_s` more timing uncertainty, never above the cap."""
        return _window_kernel(self.worst_mm, np.asarray(speed_mm_s, dtype=float), self.jitter_s + late_s,
                              self.caps.following_mm)

    def with_skew_mm(self, window_mm: NDArray[np.float64], speed_mm_s: NDArray[np.float64], skew_s: float,
                     skewed: NDArray[np.bool_]) -> NDArray[np.float64]:
        """Drives on several buses: `window_mm` of the carriages on a later bus (`skewed`) widened by
        |v|·skew, the distance their SYNC came later than the first bus's; never above the cap."""
        return np.minimum(window_mm + np.where(skewed, np.abs(speed_mm_s) * skew_s, 0.0), self.caps.following_mm)

    def skew_residual_mm(self, speed_mm_s: NDArray[np.float64], skew_s: float, skewed: NDArray[np.bool_]) -> float:
        """What that skew adds to the lag-compensated FK residual, as the fit's part of the alarm is
        built: ‖2·(e_a + e_b)‖/√8 over the ropes with e_j = |v_j|·skew on a later bus, 0 elsewhere."""
        e = np.where(skewed, np.abs(speed_mm_s) * skew_s, 0.0)
        per_rope = np.bincount(np.asarray(self.ropes) - 1, weights=e, minlength=RESIDUAL_ROPES)
        return float(np.linalg.norm(2.0 * per_rope) / math.sqrt(RESIDUAL_ROPES))

    def uncapped_following_mm(self, speed_mm_s: ArrayLike) -> NDArray[np.float64]:
        """W_j at carriage speeds v before the cap (what `derive_windows` holds against it)."""
        return self.worst_mm + np.abs(speed_mm_s) * self.jitter_s

    def timing_allowance_s(self, speed_mm_s: ArrayLike) -> NDArray[np.float64]:
        """How much later (or earlier) than its model a drive may follow at speed v before its window
        is used up: δt + w_j / v."""
        v = np.maximum(np.abs(np.asarray(speed_mm_s, dtype=float)), 1e-9)
        return self.jitter_s + self.worst_mm / v

    def describe_following(self, speed_mm_s: ArrayLike) -> str:
        """The summary's row: the widest window at the given peak speeds, its parts and the cap."""
        v = np.abs(np.asarray(speed_mm_s, dtype=float))
        w = self.uncapped_following_mm(v)
        j = int(np.argmax(w))
        return (f"max {w[j]:.4f} mm (node {self.nodes[j]}: {self.worst_mm[j]:.4f} mm + {v[j]:.0f} mm/s × "
                f"{self.jitter_s * 1e3:.3g} ms); cap {self.caps.following_mm:.4f} mm; fit: {self.source}")

    def describe_residual(self) -> str:
        """The summary's row: R, its parts and the cap."""
        return (f"{self.residual_mm:.4f} mm (floor fk.residual_alarm_mm {self.residual_floor_mm:g} mm, fit "
                f"{self.residual_fit_mm:.4f} mm); cap {self.caps.residual_mm:.4f} mm")


def derive_windows(cfg: Config, drive_models: Sequence[DriveModel] | None = None,
                   fit: Mapping[str, Any] | None = None, *, caps: Caps | None = None,
                   speed_mm_s: ArrayLike | None = None) -> Windows:
    """The windows of a fit (an `identification:`-shaped mapping; None: the prior), held against the
    caps (`caps`; default: at the home pose) at carriage speeds `speed_mm_s` (default: each carriage's
    limit). WindowError names the node and the figure of a window over its cap. `drive_models` (one per
    carriage, in node order) only have to match the carriages; the held targets are `check_held_targets`."""
    pc = cfg.per_carriage
    nodes = pc.nodes
    if drive_models is not None and len(drive_models) != len(nodes):
        raise ValueError(f"derive_windows: {len(drive_models)} drive models for {len(nodes)} carriages")
    caps = reference_caps(cfg) if caps is None else caps
    rms = _per_node(None if fit is None else fit.get("fit_rms_mm"), nodes)
    worst = _per_node(None if fit is None else fit.get("worst_at_speed_mm"), nodes)
    count = 1.0 / pc.counts_per_mm
    w = np.array([max(worst.get(n, PRIOR_WORST_MM if n not in rms else 0.0),
                      K_RMS * rms.get(n, PRIOR_FIT_RMS_MM)) for n in nodes]) + count
    ropes = tuple(int(r) for r in pc.ropes)
    per_rope = np.zeros(RESIDUAL_ROPES)
    for j, r in enumerate(ropes):
        per_rope[r - 1] += 2.0 * w[j]
    identified = sum(1 for n in nodes if n in rms or n in worst)
    period_ms = None if fit is None else fit.get("sync_period_ms")
    source = (f"prior (no identification): rms {PRIOR_FIT_RMS_MM:g} mm, worst {PRIOR_WORST_MM:g} mm"
              if identified == 0 else f"identification of {identified} of {len(nodes)} drives"
              + (f" at {period_ms:g} ms" if isinstance(period_ms, (int, float)) else ""))
    win = Windows(nodes=nodes, ropes=ropes, worst_mm=w, jitter_s=sync_jitter_s(cfg, fit),
                  residual_fit_mm=float(np.linalg.norm(per_rope) / math.sqrt(RESIDUAL_ROPES)),
                  residual_floor_mm=float(cfg.fk["residual_alarm_mm"]), caps=caps, source=source)
    v = pc.max_speed_mm_s if speed_mm_s is None else np.abs(np.asarray(speed_mm_s, dtype=float))
    over = win.uncapped_following_mm(v)
    j = int(np.argmax(over / caps.following_mm)) if caps.following_mm > 0 else int(np.argmax(over))
    if not over[j] <= caps.following_mm:
        raise WindowError(f"node {nodes[j]} (rope {ropes[j]}): model check window {over[j]:.4f} mm at {v[j]:.0f} mm/s "
                          f"({w[j]:.4f} mm + {v[j]:.0f} mm/s × {win.jitter_s * 1e3:.3g} ms) exceeds its cap "
                          f"{caps.following_mm:.4f} mm ({caps.describe()}, / 4): {FIX_HINT}",
                          node=nodes[j], figure_mm=float(over[j]), cap_mm=caps.following_mm)
    resid = max(win.residual_floor_mm, win.residual_fit_mm)
    if not resid <= caps.residual_mm:
        what = "fk.residual_alarm_mm" if win.residual_floor_mm >= win.residual_fit_mm else "the fit's residual alarm"
        worst_rope = int(np.argmax(per_rope)) + 1
        node = None if what == "fk.residual_alarm_mm" else nodes[int(np.argmax(w))]
        raise WindowError(f"{what} {resid:.4f} mm (largest on rope {worst_rope}) exceeds its cap "
                          f"{caps.residual_mm:.4f} mm ({caps.describe()}, / √8)", node=node, figure_mm=resid,
                          cap_mm=caps.residual_mm)
    return win


# --------------------------------------------------------------------------- held targets

@dataclass(frozen=True)
class HeldTargets:
    """How far the fed-forward targets are from one pose, over a path: on a master loss every drive goes
    to its last target, so this is the rope-length inconsistency that stop leaves (module doc)."""

    inconsistency_mm: float    # max over the samples of ‖P_N·δl‖₂ (mm of rope)
    time_s: float              # path time of that sample
    rope: int                  # the rope with the largest share of it there


def null_space_part(jac: NDArray[np.float64], dl: NDArray[np.float64]) -> NDArray[np.float64]:
    """P_N·δl per sample: the part of rope-length changes δl (N, 8) no platform motion explains,
    δl − J·(JᵀJ)⁻¹·Jᵀ·δl with the length Jacobian J (N, 8, 6)."""
    jt = np.swapaxes(jac, 1, 2)
    dq = np.linalg.solve(jt @ jac, (jt @ dl[..., None]))
    return dl - (jac @ dq)[..., 0]


def held_targets(geom: Geometry, alloc: Any, trajectory: Any, times_s: NDArray[np.float64],
                 s_sent_mm: NDArray[np.float64], lead_s: float, block: int = 4096) -> HeldTargets:
    """The held targets' inconsistency along a path: at each SYNC sample t, the rope lengths of the
    fed-forward targets s_sent (N, 16), l0 + K·s_sent, against the path's pose at t + `lead_s` (the
    leads' mean: what they have in common moves the held targets along the path, which a pose explains),
    with what a pose near there explains taken out (P_N at that pose)."""
    from kinematics.inverse import inverse_kinematics
    from kinematics.jacobian import length_jacobian

    worst, k_worst, rope = 0.0, 0, 1
    end = float(trajectory.duration)
    for a in range(0, len(times_s), block):
        b = slice(a, a + block)
        q = np.asarray(trajectory.sample(np.minimum(times_s[b] + lead_s, end)), dtype=float).reshape(-1, 6)
        dl = alloc.lengths_from_carriages(s_sent_mm[b]).reshape(-1, 8) - inverse_kinematics(geom, q).reshape(-1, 8)
        part = null_space_part(length_jacobian(geom, q).reshape(-1, 8, 6), dl)
        norm = np.linalg.norm(part, axis=1)
        k = int(np.argmax(norm)) if len(norm) else 0
        if len(norm) and norm[k] > worst:
            worst, k_worst, rope = float(norm[k]), a + k, int(np.argmax(np.abs(part[k]))) + 1
    return HeldTargets(worst, float(times_s[k_worst]) if len(times_s) else 0.0, rope)


def check_held_targets(held: HeldTargets, caps: Caps, leads_s: ArrayLike) -> None:
    """WindowError when the held targets' inconsistency exceeds what a rope tolerates (δl_cap). It grows
    at least linearly with the path's speed (lead differences × speed; the lag's extrapolation with its
    square), so cap / figure is a speed that passes."""
    lead = np.asarray(leads_s, dtype=float)
    if not held.inconsistency_mm <= caps.rope_mm:
        slower = 100.0 * caps.rope_mm / held.inconsistency_mm if held.inconsistency_mm > 0 else 0.0
        raise WindowError(f"feed-forward leads {np.min(lead) * 1e3:.1f}–{np.max(lead) * 1e3:.1f} ms: on a master loss "
                          f"the drives' last targets are {held.inconsistency_mm:.3f} mm of rope from one pose (rope "
                          f"{held.rope}, t = {held.time_s:.2f} s), more than the {caps.rope_mm:.3f} mm a rope "
                          f"tolerates ({caps.describe()}): slow the path to at most {math.floor(slower)} % of its "
                          f"speed, or "
                          f"tune the drives to more alike and shorter responses", figure_mm=held.inconsistency_mm,
                          cap_mm=caps.rope_mm)


# --------------------------------------------------------------------------- the ramp-in

class TimingCheck:
    """Per carriage, least squares over the ramp-in of the deviation from the model (actual − predicted)
    against the predicted velocity and acceleration: e ≈ −δ·v + c·a. δ > 0: the drive follows δ later
    than its model (the acceleration term takes what a different lag structure adds at low speed).
    `explained` says how much of Σe² the fit accounts for: near 1 for a timing offset, small for a jump."""

    def __init__(self, n: int, period_s: float) -> None:
        self.T = float(period_s)
        self._m = np.zeros((n, 3))       # Σ v², Σ v·a, Σ a²
        self._r = np.zeros((n, 2))       # Σ e·v, Σ e·a
        self._ee = np.zeros(n)           # Σ e²
        self._v_prev: np.ndarray | None = None
        self.samples = np.zeros(n, dtype=int)

    def add(self, deviation_mm: np.ndarray, velocity_mm_s: np.ndarray, mask: np.ndarray) -> None:
        """One SYNC: deviations of the carriages in `mask` (fresh, following) at predicted velocities."""
        v = velocity_mm_s
        a = np.zeros_like(v) if self._v_prev is None else (v - self._v_prev) / self.T
        self._v_prev = v
        m = mask.astype(float)
        e = np.where(mask, deviation_mm, 0.0)
        self._m += m[:, None] * np.stack((v * v, v * a, a * a), axis=1)
        self._r += np.stack((e * v, e * a), axis=1)
        self._ee += e * e
        self.samples += mask

    def offsets_s(self, min_motion_mm2_s: float = MIN_MOTION_MM2_S) -> NDArray[np.float64]:
        """δ per carriage (s, + later than the model); NaN for a carriage that hardly moved (Σ v²·T below
        `min_motion_mm2_s`: 1 mm/s for 0.1 s; the encoder's count alone then pins δ to ≈ 0.1 ms)."""
        vv, va, aa = self._m.T
        ev, ea = self._r.T
        det = vv * aa - va * va
        ok = (self.samples > 0) & (vv * self.T > min_motion_mm2_s)
        with np.errstate(divide="ignore", invalid="ignore"):
            two = -(ev * aa - ea * va) / det            # both regressors
            one = -ev / vv                             # velocity only (a collinear with v)
        good = ok & (np.abs(det) > 1e-9 * np.maximum(vv * aa, 1e-300))
        return np.where(good, two, np.where(ok, one, np.nan))

    def explained(self) -> NDArray[np.float64]:
        """Share of Σe² the fit of `offsets_s` explains, per carriage (0 where nothing deviated)."""
        vv, va, aa = self._m.T
        ev, ea = self._r.T
        det = vv * aa - va * va
        with np.errstate(divide="ignore", invalid="ignore"):
            two = (ev * (ev * aa - ea * va) + ea * (ea * vv - ev * va)) / det
            one = ev * ev / vv
            fit = np.where(np.abs(det) > 1e-9 * np.maximum(vv * aa, 1e-300), two, one)
            share = fit / self._ee
        return np.where(np.isfinite(share), np.clip(share, 0.0, 1.0), 0.0)


def mismatch_line(node: int, offset_s: float) -> str:
    """`node 7 follows 6 ms later than its model: run cdpr commission identify`."""
    ms = offset_s * 1e3
    figure = f"{abs(ms):.0f}" if abs(ms) >= 1.0 else f"{abs(ms):.2f}"
    return f"node {node} follows {figure} ms {'later' if ms >= 0 else 'earlier'} than its model: {FIX_HINT}"


__all__ = ["Caps", "FIX_HINT", "PRIOR_FIT_RMS_MM", "PRIOR_WORST_MM", "ROPE_EA_N", "TimingCheck", "WindowError",
           "Windows", "check_identified_drives", "check_identified_period", "HeldTargets", "check_held_targets",
           "derive_windows", "identification_of", "held_targets", "null_space_part", "mismatch_line", "path_caps",
           "reference_caps", "sync_jitter_s", "tighter"]
