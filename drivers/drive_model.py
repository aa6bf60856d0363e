"""How a CSP drive turns the targets latched at SYNC into the positions its TPDO reports.

A drive in cyclic synchronous position mode latches a target at each SYNC. Its response, as the master
sees it in the TPDO1 position sampled at each SYNC, is set by four things per drive:

- `delay_periods` d (0..2): the target latched at SYNC k is interpolated over the period that starts
  at SYNC k+d, so it shows first in the position sampled at SYNC k+d+1 (never earlier than k+1: the
  position reported at a SYNC is sampled before the target latched at that SYNC acts);
- `interpolation` ("none" | "linear"): over its period the position demand jumps to the target at
  once, or moves to it linearly (first-order hold);
- `lag_s` τ: the position loop follows the demand as a first-order lag (τ = 0: a pure delay);
- `velocity_feed_forward`: the loop also gets the demand velocity (target step / period), so that
  τ·ẋ + x = demand + τ·velocity: a linear ramp is followed without lag.

The demand moves within the drive's speed and acceleration limits (bridge/residual.py, the simulator).
Structures with the same sampled response are equivalent (`DriveModel.canonical`): with τ = 0 the
interpolation and the feed-forward make no difference; linear interpolation with feed-forward follows
the demand exactly once the error has decayed (from rest it is the pure delay).

Per period T the actual position solves the lag over a reference e(t) that is linear from e0 to e1
(`period_end`): x1 = e1 − ṡτ + (x0 − e0 + ṡτ)·k with k = exp(−T/τ), ṡ = (e1 − e0)/T.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

INTERPOLATIONS = ("none", "linear")
LAG_S_RANGE = (0.0, 0.1)          # s: real position loops lag 1-30 ms
DELAY_PERIODS_RANGE = (0, 2)      # SYNC periods of processing delay


def lag_factor(lag_s: ArrayLike, period_s: float) -> NDArray[np.float64]:
    """k = exp(−T/τ) of the first-order lag over one period (0 for τ = 0), batched over τ."""
    tau = np.asarray(lag_s, dtype=float)
    with np.errstate(divide="ignore", over="ignore"):
        return np.where(tau > 0, np.exp(-period_s / np.maximum(tau, 1e-300)), 0.0)


def period_end(x0: ArrayLike, d0: ArrayLike, d1: ArrayLike, lag_s: ArrayLike, period_s: float,
               linear: ArrayLike = True, vff: ArrayLike = False) -> NDArray[np.float64]:
    """Actual position after one period in which the demand went from d0 to d1 (batched).

    linear: the demand ramps d0 → d1 over the period, else it is d1 from the start; vff: the loop
    also gets the demand velocity v = (d1 − d0)/T, i.e. follows the reference demand + v·τ."""
    x0, d0, d1 = (np.asarray(a, dtype=float) for a in (x0, d0, d1))
    tau = np.asarray(lag_s, dtype=float)
    lin = np.asarray(linear, dtype=bool)
    ff = np.asarray(vff, dtype=bool)
    v_tau = (d1 - d0) * (tau / period_s)
    e1 = d1 + np.where(ff, v_tau, 0.0)
    e0 = np.where(lin, d0 + np.where(ff, v_tau, 0.0), e1)
    s_tau = np.where(lin, v_tau, 0.0)
    return e1 - s_tau + (x0 - e0 + s_tau) * lag_factor(tau, period_s)


@dataclass(frozen=True)
class DriveModel:
    """The sampled response structure of one CSP drive (module doc); ValueError outside the ranges."""

    lag_s: float = 0.02
    delay_periods: int = 0
    interpolation: str = "linear"
    velocity_feed_forward: bool = False

    def __post_init__(self) -> None:
        lo, hi = LAG_S_RANGE
        if not (isinstance(self.lag_s, (int, float)) and lo <= float(self.lag_s) <= hi):
            raise ValueError(f"lag_s must be {lo:g}..{hi:g} s, got {self.lag_s!r}")
        dlo, dhi = DELAY_PERIODS_RANGE
        if isinstance(self.delay_periods, bool) or not isinstance(self.delay_periods, int) \
                or not dlo <= self.delay_periods <= dhi:
            raise ValueError(f"delay_periods must be an integer {dlo}..{dhi}, got {self.delay_periods!r}")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {', '.join(INTERPOLATIONS)}, got {self.interpolation!r}")
        if not isinstance(self.velocity_feed_forward, bool):
            raise ValueError(f"velocity_feed_forward must be true or false, got {self.velocity_feed_forward!r}")

    @property
    def linear(self) -> bool:
        """True for linear interpolation of the target over its period."""
        return self.interpolation == "linear"

    def canonical(self) -> DriveModel:
        """The one structure of its equivalence class: τ = 0 → linear, no feed-forward (a pure delay)."""
        if self.lag_s == 0:
            return replace(self, lag_s=0.0, interpolation="linear", velocity_feed_forward=False)
        return self

    def equivalent(self, other: DriveModel) -> bool:
        """Same sampled response for every target sequence from rest (module doc)."""
        a, b = self.canonical(), other.canonical()
        if a == b:
            return True
        # linear with feed-forward follows its demand exactly from rest: the pure delay of the same d
        pure = {m.delay_periods for m in (a, b) if m.lag_s == 0 or (m.linear and m.velocity_feed_forward)}
        return len(pure) == 1 and all(m.lag_s == 0 or (m.linear and m.velocity_feed_forward) for m in (a, b))

    def respond(self, targets_mm: ArrayLike, period_s: float) -> NDArray[np.float64]:
        """Positions reported at SYNCs 0..n−1 for targets latched at those SYNCs, from rest at
        targets[0] (no speed or acceleration limit): row k is sampled before target k acts."""
        tgt = np.asarray(targets_mm, dtype=float)
        pending = [float(tgt[0])] * (self.delay_periods + 1)   # latched, not yet interpolated; oldest first
        demand = actual = float(tgt[0])
        out = np.empty(len(tgt))
        for k in range(len(tgt)):
            seg = pending.pop(0)             # the period that ends at SYNC k went to this target
            actual = float(period_end(actual, demand, seg, self.lag_s, period_s, self.linear,
                                      self.velocity_feed_forward))
            demand = seg
            out[k] = actual                  # sampled at SYNC k ...
            pending.append(float(tgt[k]))    # ... before the target latched there acts
        return out

    def step_response(self, period_s: float, periods: int) -> NDArray[np.float64]:
        """Positions reported at SYNC k, k+1, …, k+periods for a unit target step latched at SYNC k
        (at rest at 0 before): zero up to SYNC k+d, then the lag's sampled rise."""
        tgt = np.ones(periods + 2)
        tgt[0] = 0.0
        return self.respond(tgt, period_s)[1:]

    def ramp_lag_s(self, period_s: float) -> float:
        """Steady-state lag (s) of the reported position behind the target at constant speed:
        (d + 1)·T plus the loop's share (τ; 0 with linear feed-forward; k·T/(1 − k) [− τ] without interpolation)."""
        tau, T = float(self.lag_s), float(period_s)
        k = math.exp(-T / tau) if tau > 0 else 0.0
        if self.linear:
            loop = 0.0 if self.velocity_feed_forward or tau == 0 else tau
        else:
            loop = k * T / (1.0 - k) - (tau if self.velocity_feed_forward else 0.0)
        return (self.delay_periods + 1) * T + loop

    def describe(self) -> str:
        """One line, e.g. 'τ 20 ms, delay 0, linear, vff off'."""
        return (f"τ {self.lag_s * 1e3:g} ms, delay {self.delay_periods}, {self.interpolation}, "
                f"vff {'on' if self.velocity_feed_forward else 'off'}")


__all__ = ["DELAY_PERIODS_RANGE", "INTERPOLATIONS", "LAG_S_RANGE", "DriveModel", "lag_factor", "period_end"]
