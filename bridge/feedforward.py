"""Feed-forward of the drives' known response: targets sent ahead so that the position each drive
reports at SYNC k is the path's position at the time SYNC k was sent.

Without it the platform follows the path late by each drive's steady ramp lag (`DriveModel.ramp_lag_s`:
(d + 1)·T + τ for the shipped drive, 39 mm at stride speed). Inside its speed and acceleration limits
a drive's sampled response (drivers/drive_model.py) is linear: over the period that ends at SYNC
k + d + 1 the demand goes from the target latched at SYNC k − 1 (u0) to the one latched at SYNC k (u1),
and the position reported there is

    x1 = α·u1 + β·u0 + k·x0      (x0: the position reported one SYNC earlier, k = exp(−T/τ))

with α, β from the structure (`response_coefficients`). `FeedForward` solves that for u1 every cycle,
with x1 the carriage's path position d + 1 SYNCs ahead: the exact inverse, not a time lead. Its pole
is −β/α, inside the unit circle for every structure (−0.85 for τ 20 ms at 10 ms SYNC: a ringing that
a C2 path barely excites). The inverse runs open loop: its state is its own exact targets, a function
of the path alone. What goes out is those targets kept within the carriage's travel, speed and
acceleration from the targets sent before (`limit`): a path the pre-flight passed never reaches them (it
checks the exact inverse, `apply`); a stop's onset may, for a few SYNCs, and the drive then comes back to
the path by its own response (a deadbeat inverse fed back with saturated targets would wind up and
ring, a limit cycle of the size of the limits).
"""
from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.drive_model import DriveModel, lag_factor

SETTLED_MM = 1e-4      # the inverse has settled once its target is this close to its aim (≈ 1.3 counts)


@numba.njit(cache=True, nogil=True)
def _step_kernel(aim, u_prev, aim_prev, inv_alpha, beta, k, sent1, sent2, T, vmax, dv, lo, hi, l0, ca, cb,
                 gain):  # pragma: no cover - compiled
    """FeedForward.step then .limit for every carriage, and the rope lengths of the limited targets."""
    n = aim.shape[0]
    u = np.empty(n)
    out = np.empty(n)
    for j in range(n):
        x = (aim[j] - beta[j] * u_prev[j] - k[j] * aim_prev[j]) * inv_alpha[j]
        u[j] = x
        v0 = (sent1[j] - sent2[j]) / T
        v = (x - sent1[j]) / T
        v = min(max(v, max(v0 - dv[j], -vmax[j])), min(v0 + dv[j], vmax[j]))
        out[j] = min(max(sent1[j] + v * T, lo[j]), hi[j])
    m = l0.shape[0]
    lengths = np.empty(m)
    for i in range(m):
        lengths[i] = l0[i] + gain * (out[ca[i]] + out[cb[i]])
    return u, out, lengths


def response_coefficients(models: Sequence[DriveModel], period_s: float) -> tuple[NDArray, NDArray, NDArray]:
    """(α, β, k) per drive of x1 = α·u1 + β·u0 + k·x0 (module doc; drive_model.period_end solved for
    targets u0 → u1 with c = τ/T): linear interpolation α = 1 + (f − 1)·c·(1 − k), β = −k − (f − 1)·c·(1 − k);
    none α = (1 − k)·(1 + f·c), β = −(1 − k)·f·c; f = 1 with velocity feed-forward, else 0."""
    tau = np.array([m.lag_s for m in models], dtype=float)
    k = lag_factor(tau, period_s)
    c = tau / float(period_s)
    f = np.array([1.0 if m.velocity_feed_forward else 0.0 for m in models])
    lin = np.array([m.linear for m in models])
    g = (f - 1.0) * c * (1.0 - k)
    alpha = np.where(lin, 1.0 + g, (1.0 - k) * (1.0 + f * c))
    beta = np.where(lin, -k - g, -(1.0 - k) * f * c)
    return alpha, beta, k


class FeedForward:
    """Per-carriage inverse of the drives' sampled response (module doc), one step per SYNC.

    `ahead[j]` = d_j + 1: carriage j's target latched at SYNC k shows first at SYNC k + ahead[j], so its
    aim is the path position there. `step(aim)` gives the exact targets and moves the inverse on;
    `limit(u, sent…)` what may go out."""

    def __init__(self, models: Sequence[DriveModel], period_s: float, travel_lo_mm: ArrayLike,
                 travel_hi_mm: ArrayLike, vmax_mm_s: ArrayLike | None = None,
                 amax_mm_s2: ArrayLike | None = None) -> None:
        self.models = tuple(models)
        self.T = float(period_s)
        self.alpha, self.beta, self.k = response_coefficients(self.models, self.T)
        self.ahead = np.array([m.delay_periods + 1 for m in self.models], dtype=int)
        self.lo = np.asarray(travel_lo_mm, dtype=float)
        self.hi = np.asarray(travel_hi_mm, dtype=float)
        n = len(self.models)
        self.vmax = np.broadcast_to(np.asarray(np.inf if vmax_mm_s is None else vmax_mm_s, dtype=float), (n,)).copy()
        self.dv = np.broadcast_to(np.asarray(np.inf if amax_mm_s2 is None else amax_mm_s2, dtype=float) * self.T,
                                  (n,)).copy()
        self._inv_alpha = 1.0 / self.alpha
        self.u_prev: np.ndarray | None = None    # the exact target of the last step
        self.aim_prev: np.ndarray | None = None  # ... and its aim (where that target puts the drive)

    @property
    def leads_s(self) -> NDArray[np.float64]:
        """Each carriage's steady lead (s): how far ahead on the path its target runs at constant speed,
        the drive's ramp lag (`DriveModel.ramp_lag_s`)."""
        return np.array([m.ramp_lag_s(self.T) for m in self.models])

    def reset(self, positions_mm: ArrayLike) -> None:
        """At rest at `positions_mm`: every pending target there."""
        p = np.asarray(positions_mm, dtype=float).copy()
        self.u_prev, self.aim_prev = p, p.copy()

    def step(self, aim_mm: np.ndarray) -> np.ndarray:
        """The exact targets for this SYNC: carriage j reports aim_mm[j] at SYNC k + ahead[j] (no limits)."""
        u = (aim_mm - self.beta * self.u_prev - self.k * self.aim_prev) * self._inv_alpha
        self.u_prev, self.aim_prev = u, aim_mm
        return u

    def step_limited(self, aim_mm: np.ndarray, sent_prev: np.ndarray, sent_prev2: np.ndarray, l0_mm: np.ndarray,
                     col_a: np.ndarray, col_b: np.ndarray, gain: float) -> tuple[np.ndarray, np.ndarray]:
        """`step` then `limit` in one compiled pass (the cycle's path): (targets to send, their rope lengths
        l0 + K·u)."""
        u, out, lengths = _step_kernel(aim_mm, self.u_prev, self.aim_prev, self._inv_alpha, self.beta, self.k,
                                       sent_prev, sent_prev2, self.T, self.vmax, self.dv, self.lo, self.hi,
                                       l0_mm, col_a, col_b, gain)
        self.u_prev, self.aim_prev = u, aim_mm
        return out, lengths

    def warm_up(self) -> None:
        """Load the compiled kernel now (its first call costs milliseconds), not in a cycle."""
        z = np.zeros_like(self.k)
        save = (self.u_prev, self.aim_prev)
        self.reset(z)
        self.step_limited(z, z, z, np.zeros(1), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64), -2.0)
        self.u_prev, self.aim_prev = save

    def limit(self, u: np.ndarray, sent_prev: np.ndarray | None, sent_prev2: np.ndarray | None) -> np.ndarray:
        """`u` within travel and, from the last two targets sent, the speed and acceleration limits."""
        if sent_prev is not None and sent_prev2 is not None:
            T = self.T
            v0 = (sent_prev - sent_prev2) / T
            v = np.minimum(np.maximum((u - sent_prev) / T, np.maximum(v0 - self.dv, -self.vmax)),
                           np.minimum(v0 + self.dv, self.vmax))
            u = sent_prev + v * T
        return np.minimum(np.maximum(u, self.lo), self.hi)

    @property
    def settled(self) -> bool:
        """The exact targets have reached their (standing) aim: nothing of the inverse is still ringing."""
        if self.u_prev is None or self.aim_prev is None:
            return True
        return float(np.max(np.abs(self.u_prev - self.aim_prev))) < SETTLED_MM

    def apply(self, s_mm: ArrayLike) -> NDArray[np.float64]:
        """The exact targets for carriage positions s (N, n) sampled at the SYNC period from rest at s[0]
        (aims past the end hold the last row): what the pre-flight checks."""
        s = np.asarray(s_mm, dtype=float)
        n = len(s)
        if n == 0:
            return s.copy()
        out = np.empty_like(s)
        cols = np.arange(s.shape[1])
        save = (self.u_prev, self.aim_prev)
        self.reset(s[0])
        try:
            for i in range(n):
                out[i] = self.step(s[np.minimum(i + self.ahead, n - 1), cols])
        finally:
            self.u_prev, self.aim_prev = save
        return out


__all__ = ["FeedForward", "SETTLED_MM", "response_coefficients"]
