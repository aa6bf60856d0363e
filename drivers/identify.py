"""Identify a CSP drive's sampled response (drivers/drive_model.py) from a recorded excitation: the
target latched at each SYNC and the position the drive reported there.

- `respond_batch` is `DriveModel.respond` for many structures and lags at once (the per-period solution
  of `period_end` written as the recurrence x_k = K·x_{k−1} + c1·seg_k + c0·seg_{k−1}, with seg_k the
  target of the period that ends at SYNC k, i.e. the one latched d + 1 SYNCs before).
- `design_excitation` makes the smooth signal: a logarithmic chirp of constant speed amplitude from
  f_hi/8 to f_hi = min(1/(4T), 25 Hz), tapered in and out, with a lead-in and a settling tail at rest,
  scaled to the speed, acceleration and amplitude it may have and so that drives anywhere in the prior
  (`PRIOR_LAG_S`, delay 0–2, any interpolation and feed-forward) differ from each other by no more than
  a given spread (`prior_spread`).
- `fit_drives` tries every structure (interpolation none/linear × delay 0/1/2 × feed-forward off/on),
  fits τ to each by a grid over `LAG_S_RANGE` and a golden-section refinement around the best grid
  point (batched over structures and carriages), and keeps per carriage the simplest structure whose
  rms error is within noise of the best (`NOISE_FACTOR`, the encoder's rounding): a pure delay before a
  lag, a lag before a lag with feed-forward; among equally simple ones the best fit.
- `common_disturbances` finds the moments when most carriages at once left their models (drives that
  ran a period of their own, a stalled host), so that a second fit can leave them out.

Pure numpy; ValueError with one line for bad input.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.drive_model import DELAY_PERIODS_RANGE, INTERPOLATIONS, LAG_S_RANGE, DriveModel, lag_factor

#: every structure tried: (interpolation, delay_periods, velocity_feed_forward)
STRUCTURES: tuple[tuple[str, int, bool], ...] = tuple(
    (i, d, f) for d in range(DELAY_PERIODS_RANGE[0], DELAY_PERIODS_RANGE[1] + 1)
    for i in INTERPOLATIONS for f in (False, True))
PRIOR_LAG_S = (0.0, 0.03)         # what a drive nobody has measured may have: τ 0..30 ms (any structure)
TAU_GRID_S = np.r_[0.0, np.geomspace(1e-4, LAG_S_RANGE[1], 56)]   # the coarse search over τ
GOLDEN_STEPS = 32                 # refinement: the bracket shrinks to 0.618^32 ≈ 2e-7 of two grid steps
NOISE_FACTOR = 1.1                # "within noise": rms <= 1.1 × best + the rounding of the positions
F_HI_MAX_HZ = 25.0                # the chirp's top frequency: 1/(4T), at most this
F_RATIO = 8.0                     # the chirp sweeps f_hi/8 .. f_hi (three octaves)
TAPER = 0.15                      # fraction of the chirp faded in and out (raised cosine)
LEAD_PERIODS = 5                  # at rest before the chirp
SETTLE_S = 0.25                   # at rest after it (5 × the prior's largest τ, more than 2 periods)
_GOLD = (math.sqrt(5.0) - 1.0) / 2.0


def _as_targets(targets: ArrayLike, name: str = "targets") -> NDArray[np.float64]:
    """(n, c) finite float64, n >= 1; (n,) is one carriage."""
    try:
        arr = np.asarray(targets, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected numbers ({exc})") from None
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] < 1:
        raise ValueError(f"{name}: expected shape (n,) or (n, carriages), got {arr.shape}")
    if not np.isfinite(arr).all():
        row, col = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name}[{row}, {col}]: expected a finite number, got {arr[row, col]}")
    return arr


def _period(period_s: float) -> float:
    T = float(period_s)
    if not (math.isfinite(T) and T > 0):
        raise ValueError(f"period_s: expected a SYNC period > 0 s, got {period_s!r}")
    return T


def coefficients(lag_s: ArrayLike, period_s: float, linear: ArrayLike, vff: ArrayLike
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(K, c1, c0) of x_k = K·x_{k−1} + c1·seg_k + c0·seg_{k−1} (`period_end` over one period), batched;
    c1 + c0 = 1 − K, so a standing target is reached."""
    tau = np.asarray(lag_s, dtype=float)
    k = lag_factor(tau, period_s)
    r = tau / period_s
    lin, ff = np.asarray(linear, dtype=bool), np.asarray(vff, dtype=bool)
    c1 = np.where(lin, np.where(ff, 1.0, 1.0 - r + k * r), np.where(ff, (1.0 - k) * (1.0 + r), 1.0 - k))
    c0 = np.where(lin, np.where(ff, -k, r - k - k * r), np.where(ff, -(1.0 - k) * r, 0.0))
    return k, c1, c0


def respond_batch(targets: ArrayLike, period_s: float, lag_s: ArrayLike, delay_periods: ArrayLike = 0,
                  linear: ArrayLike = True, vff: ArrayLike = False) -> NDArray[np.float64]:
    """`DriveModel.respond` for a batch: targets (n, c) latched at SYNCs 0..n−1 (from rest at row 0);
    lag_s, delay_periods, linear, vff broadcast against each other and (c,); returns (n, *batch, c):
    row k the position reported at SYNC k, before target k acts."""
    u0 = _as_targets(targets)
    T = _period(period_s)
    n, c = u0.shape
    tau = np.asarray(lag_s, dtype=float)
    lo, hi = LAG_S_RANGE
    if not np.isfinite(tau).all() or (tau < lo).any() or (tau > hi).any():
        raise ValueError(f"lag_s: expected {lo:g}..{hi:g} s, got {tau.min()!r}..{tau.max()!r}")
    d = np.asarray(delay_periods)
    dlo, dhi = DELAY_PERIODS_RANGE
    if d.dtype.kind not in "iu" or (d < dlo).any() or (d > dhi).any():
        raise ValueError(f"delay_periods: expected integers {dlo}..{dhi}, got {d.tolist()!r}")
    shape = np.broadcast_shapes(tau.shape, d.shape, np.shape(linear), np.shape(vff), (c,))
    k, c1, c0 = (np.broadcast_to(a, shape) for a in coefficients(tau, T, linear, vff))
    u = u0 - u0[0]                                             # relative to the rest position
    lead = (1,) * (len(shape) - 1)
    idx = np.arange(n)

    def seg(shift: int) -> NDArray[np.float64]:
        """seg_k (or seg_{k-1} with shift 1) per delay, chosen where d says: (n, *shape)."""
        out = np.zeros((n, *shape))
        for dd in range(dlo, dhi + 1):
            rows = u[np.maximum(idx - 1 - dd - shift, 0)]
            rows = np.where((idx - 1 - dd - shift >= 0)[:, None], rows, 0.0).reshape(n, *lead, c)
            out = np.where(d == dd, rows, out)
        return out

    drive = c1 * seg(0) + c0 * seg(1)
    x = np.zeros(shape)
    out = np.empty((n, *shape))
    for i in range(n):
        x = k * x + drive[i]
        out[i] = x
    response: NDArray[np.float64] = out + u0[0]
    return response


# --------------------------------------------------------------------------- the excitation

def chirp_shape(period_s: float, duration_s: float, f_lo_hz: float, f_hi_hz: float) -> NDArray[np.float64]:
    """The excitation's shape sampled at each SYNC, peak speed (per-SYNC step / T) 1: LEAD_PERIODS at 0, a
    logarithmic chirp f_lo → f_hi of constant speed amplitude over duration_s, faded in and out by a
    raised cosine over TAPER of it (so it starts and ends at rest, smooth), then SETTLE_S at 0."""
    T = _period(period_s)
    if not (0 < f_lo_hz < f_hi_hz <= 0.5 / T and duration_s > 0):
        raise ValueError(f"chirp: expected 0 < f_lo < f_hi <= 1/(2T) and a duration > 0, got "
                         f"{f_lo_hz:g}, {f_hi_hz:g} Hz, {duration_s:g} s")
    t = np.arange(int(math.ceil(duration_s / T)) + 1) * T
    t = np.minimum(t, duration_s)
    ratio = f_hi_hz / f_lo_hz
    f = f_lo_hz * ratio ** (t / duration_s)
    phase = 2 * np.pi * f_lo_hz * duration_s / math.log(ratio) * (ratio ** (t / duration_s) - 1.0)
    edge = TAPER * duration_s
    w = np.ones_like(t)
    w = np.where(t < edge, 0.5 * (1 - np.cos(np.pi * t / edge)), w)
    w = np.where(t > duration_s - edge, 0.5 * (1 - np.cos(np.pi * (duration_s - t) / edge)), w)
    body = w * np.sin(phase) / (2 * np.pi * f)
    body[-1] = 0.0
    tail = int(math.ceil(SETTLE_S / T)) + DELAY_PERIODS_RANGE[1] + 1
    u = np.r_[np.zeros(LEAD_PERIODS), body, np.zeros(tail)]
    scaled: NDArray[np.float64] = u / (np.max(np.abs(np.diff(u))) / T)
    return scaled


def prior_spread(shape: ArrayLike, period_s: float) -> float:
    """Largest difference, at any SYNC, between the reported positions of two drives anywhere in the
    prior (τ in PRIOR_LAG_S on a 1 ms grid, delay 0–2, interpolation none/linear, feed-forward off/on)
    that got the same targets `shape`: what a pair moved in antiphase may lose of its sum s₁ + s₂."""
    taus = np.arange(PRIOR_LAG_S[0], PRIOR_LAG_S[1] + 5e-4, 1e-3)
    st = np.array([(i == "linear", d, f) for i, d, f in STRUCTURES], dtype=object)
    lin = st[:, 0].astype(bool)[None, :, None]
    delay = st[:, 1].astype(int)[None, :, None]
    ff = st[:, 2].astype(bool)[None, :, None]
    resp = respond_batch(np.asarray(shape, dtype=float)[:, None], period_s, taus[:, None, None], delay, lin, ff)
    flat = resp.reshape(resp.shape[0], -1)
    return float(np.max(flat.max(axis=1) - flat.min(axis=1)))


@dataclass(frozen=True)
class Excitation:
    """The designed excitation: `signal_mm` (relative, one row per SYNC) and its figures."""

    period_s: float
    signal_mm: NDArray[np.float64]
    f_lo_hz: float
    f_hi_hz: float
    chirp_s: float
    peak_speed_mm_s: float
    peak_accel_mm_s2: float
    amplitude_mm: float
    spread_mm: float            # prior_spread at this scale: |s₁ + s₂| of a pair stays below it
    bound_by: str               # which limit set the scale

    @property
    def duration_s(self) -> float:
        """Bus time of the whole excitation (lead-in, chirp, settling)."""
        return len(self.signal_mm) * self.period_s


def design_excitation(period_s: float, *, max_speed_mm_s: float, max_accel_mm_s2: float,
                      max_amplitude_mm: float, max_spread_mm: float, chirp_s: float = 2.0) -> Excitation:
    """The chirp (`chirp_shape`) scaled to the largest size that keeps every limit: per-SYNC speed and
    acceleration, amplitude (travel left), and `prior_spread` (the pair's sum s₁ + s₂)."""
    T = _period(period_s)
    for name, x in (("max_speed_mm_s", max_speed_mm_s), ("max_accel_mm_s2", max_accel_mm_s2),
                    ("max_amplitude_mm", max_amplitude_mm), ("max_spread_mm", max_spread_mm)):
        if not (math.isfinite(x) and x > 0):
            raise ValueError(f"{name}: expected a number > 0, got {x!r}")
    f_hi = min(0.25 / T, F_HI_MAX_HZ)
    f_lo = f_hi / F_RATIO
    shape = chirp_shape(T, chirp_s, f_lo, f_hi)
    per_unit = {"speed": 1.0, "acceleration": float(np.max(np.abs(np.diff(shape, 2)))) / T ** 2,
                "amplitude": float(np.max(np.abs(shape))), "pair consistency": prior_spread(shape, T)}
    allowed = {"speed": max_speed_mm_s, "acceleration": max_accel_mm_s2, "amplitude": max_amplitude_mm,
               "pair consistency": max_spread_mm}
    scales = {k: allowed[k] / per_unit[k] for k in allowed}
    bound_by = min(scales, key=scales.__getitem__)
    v = scales[bound_by]
    return Excitation(T, shape * v, f_lo, f_hi, chirp_s, v, v * per_unit["acceleration"],
                      v * per_unit["amplitude"], v * per_unit["pair consistency"], bound_by)


# --------------------------------------------------------------------------- the fit

@dataclass(frozen=True)
class DriveFit:
    """One carriage's identified structure and how well it fits what the drive reported."""

    model: DriveModel           # canonical (DriveModel.canonical)
    rms_mm: float               # rms of reported − model over the valid samples
    worst_mm: float             # the largest |reported − model|
    best_rms_mm: float          # the best rms of any structure (the chosen one may be simpler)
    within_noise: int           # how many structures fitted within noise of the best


def _rms(pred: NDArray[np.float64], meas: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
    """rms over axis 0 of pred − meas, weights w (n, c) (0 = not valid), batched over the middle axes."""
    e = pred - meas.reshape(meas.shape[0], *(1,) * (pred.ndim - 2), meas.shape[1])
    ww = w.reshape(e.shape[0], *(1,) * (pred.ndim - 2), w.shape[1])
    rms: NDArray[np.float64] = np.sqrt(np.sum(ww * e * e, axis=0) / np.maximum(np.sum(ww, axis=0), 1.0))
    return rms


def _structure_arrays() -> tuple[NDArray[np.bool_], NDArray[np.int64], NDArray[np.bool_]]:
    lin = np.array([i == "linear" for i, _, _ in STRUCTURES])
    delay = np.array([d for _, d, _ in STRUCTURES])
    ff = np.array([f for _, _, f in STRUCTURES])
    return lin, delay, ff


def fit_lags(targets: NDArray[np.float64], measured: NDArray[np.float64], period_s: float,
             weights: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per structure (STRUCTURES order) and carriage: the τ of least rms and that rms, (S, c) each.
    A grid over TAU_GRID_S, then golden-section search between the best grid point's neighbours."""
    lin, delay, ff = (a[:, None] for a in _structure_arrays())
    grid = TAU_GRID_S
    g = respond_batch(targets, period_s, grid[:, None, None], delay[None], lin[None], ff[None])
    cost = _rms(g, measured, weights)                                      # (G, S, c)
    best = np.argmin(cost, axis=0)                                         # (S, c)
    a = grid[np.maximum(best - 1, 0)]
    b = grid[np.minimum(best + 1, len(grid) - 1)]

    def f(tau: NDArray[np.float64]) -> NDArray[np.float64]:
        return _rms(respond_batch(targets, period_s, tau, delay, lin, ff), measured, weights)

    x1, x2 = b - _GOLD * (b - a), a + _GOLD * (b - a)
    f1, f2 = f(x1), f(x2)
    for _ in range(GOLDEN_STEPS):
        left = f1 < f2                     # the minimum lies in [a, x2]: drop (x2, b]
        a, b = np.where(left, a, x1), np.where(left, x2, b)
        x1n = np.where(left, b - _GOLD * (b - a), x2)
        x2n = np.where(left, x1, a + _GOLD * (b - a))
        fn = f(np.where(left, x1n, x2n))
        f1, f2 = np.where(left, fn, f2), np.where(left, f1, fn)
        x1, x2 = x1n, x2n
    tau = np.where(f1 < f2, x1, x2)
    rms = np.minimum(f1, f2)
    grid_best = np.take_along_axis(cost, best[None], axis=0)[0]
    use_grid = grid_best < rms                                             # never worse than the grid
    return np.where(use_grid, grid[best], tau), np.where(use_grid, grid_best, rms)


def _complexity(m: DriveModel) -> int:
    """What a structure adds to a pure delay: a lag, and feed-forward on it (linear and none are alike)."""
    c = m.canonical()
    return int(c.lag_s > 0) + int(c.velocity_feed_forward)


def fit_drives(targets: ArrayLike, measured: ArrayLike, period_s: float, *, valid: ArrayLike | None = None,
               resolution_mm: ArrayLike = 0.0) -> list[DriveFit]:
    """Identify each carriage (column) from the targets latched at each SYNC and the positions reported
    there (mm, from rest at row 0; rows where `valid` is False do not count). Every structure gets its
    best τ (`fit_lags`); of those within noise of the best (rms <= NOISE_FACTOR × best + the rms of
    rounding to `resolution_mm`, per carriage) the simplest (`_complexity`), then best fitting, is kept;
    τ is set to 0 where that also fits within noise."""
    u = _as_targets(targets)
    y = _as_targets(measured, "measured")
    if y.shape != u.shape:
        raise ValueError(f"measured: expected the targets' shape {u.shape}, got {y.shape}")
    T = _period(period_s)
    w = np.ones(u.shape) if valid is None else np.broadcast_to(np.asarray(valid, dtype=bool), u.shape).astype(float)
    if (w.sum(axis=0) < 2 * (DELAY_PERIODS_RANGE[1] + 2)).any():
        raise ValueError("valid: too few valid samples to fit a carriage")
    q = np.broadcast_to(np.asarray(resolution_mm, dtype=float), (u.shape[1],)) / math.sqrt(12.0)
    tau, rms = fit_lags(u, y, T, w)
    lin, delay, ff = _structure_arrays()
    zero = _rms(respond_batch(u, T, 0.0, delay[:, None], lin[:, None], ff[:, None])[:, None], y, w)[0]   # τ = 0
    out = []
    for j in range(u.shape[1]):
        best = float(rms[:, j].min())
        tol = NOISE_FACTOR * best + q[j]
        cands = []
        for s, (interp, d, f) in enumerate(STRUCTURES):
            if rms[s, j] > tol:
                continue
            t = 0.0 if zero[s, j] <= tol else round(float(tau[s, j]), 7)
            m = DriveModel(lag_s=t, delay_periods=d, interpolation=interp, velocity_feed_forward=f).canonical()
            if m.linear and m.velocity_feed_forward:       # from rest the pure delay (DriveModel.equivalent)
                m = DriveModel(lag_s=0.0, delay_periods=d)
            cands.append((_complexity(m), float(zero[s, j] if t == 0.0 else rms[s, j]), m))
        _, _, model = min(cands, key=lambda c: (c[0], c[1]))
        pred = respond_batch(u[:, j:j + 1], T, model.lag_s, model.delay_periods, model.linear,
                             model.velocity_feed_forward)[:, 0]
        err = (pred - y[:, j]) * (w[:, j] > 0)
        out.append(DriveFit(model, float(np.sqrt(np.sum(err ** 2) / w[:, j].sum())), float(np.max(np.abs(err))),
                            best, len(cands)))
    return out


def residuals(targets: ArrayLike, measured: ArrayLike, period_s: float,
              models: list[DriveModel]) -> NDArray[np.float64]:
    """measured − each carriage's model response to its targets, (n, c)."""
    u, y = _as_targets(targets), _as_targets(measured, "measured")
    pred = np.stack([respond_batch(u[:, j:j + 1], period_s, m.lag_s, m.delay_periods, m.linear,
                                   m.velocity_feed_forward)[:, 0] for j, m in enumerate(models)], axis=1)
    return y - pred


def common_disturbances(resid: ArrayLike, valid: ArrayLike, resolution_mm: ArrayLike, settle_periods: int, *,
                        share: float = 0.25, sigmas: float = 8.0) -> tuple[NDArray[np.bool_], int]:
    """Samples to leave out after moments when many carriages at once deviate from their models (the
    drives ran a period of their own, a host stalled): where at least `share` of the carriages, and at
    least two, are more than `sigmas` robust standard deviations (1.4826·MAD, at least the rounding) off,
    the sample before and `settle_periods` after are dropped from `valid`. Returns (new valid, how many
    such moments). A deviation on one carriage alone is kept: that is the drive, not the moment."""
    r = _as_targets(resid, "resid")
    ok = np.broadcast_to(np.asarray(valid, dtype=bool), r.shape)
    q = np.broadcast_to(np.asarray(resolution_mm, dtype=float), (r.shape[1],)) / math.sqrt(12.0)
    mad = np.array([np.median(np.abs(r[ok[:, j], j])) if ok[:, j].any() else 0.0 for j in range(r.shape[1])])
    sigma = np.maximum(1.4826 * mad, q)
    off = (np.abs(r) > sigmas * sigma) & ok
    hit = np.flatnonzero(off.sum(axis=1) >= max(2.0, share * r.shape[1]))
    out = ok.copy()
    events, last = 0, -10**9
    for k in hit:
        if k > last:
            events += 1
        out[max(k - 1, 0):k + settle_periods + 1] = False
        last = int(k) + settle_periods
    return out, events


__all__ = ["PRIOR_LAG_S", "STRUCTURES", "DriveFit", "Excitation", "chirp_shape", "coefficients",
           "common_disturbances", "design_excitation", "fit_drives", "fit_lags", "prior_spread", "residuals",
           "respond_batch"]
