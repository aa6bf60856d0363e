"""Lag-compensated FK residual (DESIGN §5, §8): predict each carriage from its targets with the drive's
first-order lag model, so a slip shows in the residual while the normal in-motion lag does not.

In motion the drives' lag τ makes the 8 measured rope lengths slightly inconsistent (0.1–0.6 mm raw
residual), while a 1 mm single-rope slip shows at only ≥ 0.15 of its size. The model here is the
simulated drive's CSP loop (drivers/sim/motion.py, the same maths as a real drive's velocity- and
acceleration-limited demand followed by a first-order lag, first-order hold over each SYNC period):
`s_pred` is where each carriage should be; `corrected = s_meas + (s_cmd − s_pred)` are lengths that
are consistent (≈ IK of the commanded pose) unless an encoder or rope deviates from the model.
"""
from __future__ import annotations

import math
from collections import deque

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _csp_kernel(d0, v0, a0, tgt, dt, vmax, dv_max, amax, tau_dt, k):  # pragma: no cover - compiled
    """The drive's CSP step for every carriage (see LagModel._csp): new (demand, velocity, actual)."""
    n = d0.shape[0]
    d1 = np.empty(n)
    v1 = np.empty(n)
    a1 = np.empty(n)
    for j in range(n):
        want = (tgt[j] - d0[j]) / dt
        if abs(want) <= vmax[j] and abs(want - v0[j]) <= dv_max[j]:
            dd = tgt[j]
            vv = want
        else:
            cap = min(vmax[j], math.sqrt(2.0 * amax[j] * abs(tgt[j] - d0[j])))
            w = min(max(want, -cap), cap)
            vv = v0[j] + min(max(w - v0[j], -dv_max[j]), dv_max[j])
            dd = d0[j] + vv * dt
        v_tau = (dd - d0[j]) * tau_dt[j]
        a1[j] = dd - v_tau + (a0[j] - d0[j] + v_tau) * k[j]
        d1[j] = dd
        v1[j] = vv
    return d1, v1, a1


class LagModel:
    """Per-carriage prediction of the actual position (mm) from the targets sent, one step per SYNC.

    `delay_cycles` = 0 models drives whose TPDO reports the position after integrating the target
    latched at the same SYNC (the simulator); 1 models drives that sample before applying it.
    After a late SYNC (`step_after_gap`) the drives may have run interpolation periods of their own,
    holding the last target; the model tries 0…n such periods and keeps, per carriage, the one the
    measurement agrees with, so it stays exact (not merely re-anchored) through a host stall.
    """

    def __init__(self, lag_s: np.ndarray, period_s: float, vmax_mm_s: np.ndarray, amax_mm_s2: np.ndarray,
                 *, delay_cycles: int = 0) -> None:
        self.tau = np.asarray(lag_s, dtype=float)
        self.dt = float(period_s)
        self.vmax = np.asarray(vmax_mm_s, dtype=float)
        self.dv_max = np.asarray(amax_mm_s2, dtype=float) * self.dt
        self.amax = np.asarray(amax_mm_s2, dtype=float)
        with np.errstate(divide="ignore"):
            self.k = np.where(self.tau > 0, np.exp(-self.dt / np.maximum(self.tau, 1e-12)), 0.0)
        self._tau_dt = self.tau / self.dt
        self.delay_cycles = int(delay_cycles)
        self.demand: np.ndarray | None = None
        self.velocity = np.zeros_like(self.tau)
        self.actual: np.ndarray | None = None
        self.prev_actual: np.ndarray | None = None   # the prediction for the previous SYNC
        self.history: deque[np.ndarray] = deque(maxlen=4)  # predictions for the SYNCs before (newest last)
        self.target: np.ndarray | None = None        # the target the drives hold between SYNCs
        self.extra_periods: np.ndarray = np.zeros(len(self.tau), dtype=int)  # chosen at the last gap
        self._queue: list[np.ndarray] = []

    def warm_up(self) -> None:
        """Load the compiled CSP kernel now (its first call costs milliseconds), not in a cycle."""
        z = np.zeros_like(self.tau)
        self._csp(z, z, z, z)

    def reset(self, positions_mm: np.ndarray) -> None:
        """At rest at `positions_mm`: demand = actual = measured, velocity 0."""
        p = np.asarray(positions_mm, dtype=float).copy()
        self.demand = p.copy()
        self.actual = p.copy()
        self.prev_actual = p.copy()
        self.history = deque([p.copy()], maxlen=4)
        self.target = p.copy()
        self.velocity = np.zeros_like(p)
        self._queue = [p.copy() for _ in range(self.delay_cycles)]

    def _latched(self, target_mm: np.ndarray) -> np.ndarray:
        tgt = np.asarray(target_mm, dtype=float)
        if tgt.shape != self.tau.shape:
            tgt = np.broadcast_to(tgt, self.tau.shape).copy()
        if self.delay_cycles:
            self._queue.append(tgt.copy())
            tgt = self._queue.pop(0)
        return tgt

    def _csp(self, d0: np.ndarray, v0: np.ndarray, a0: np.ndarray,
             tgt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One interpolation period of the drive's CSP loop (velocity- and acceleration-limited
        demand, brake-aware, then the first-order lag with first-order hold): (demand, velocity, actual)."""
        return _csp_kernel(d0, v0, a0, tgt, self.dt, self.vmax, self.dv_max, self.amax, self._tau_dt, self.k)

    def step(self, target_mm: np.ndarray) -> np.ndarray:
        """Advance one SYNC period with the target just sent; returns the predicted actual (mm)."""
        if self.demand is None or self.actual is None:
            raise RuntimeError("LagModel.step before reset()")
        tgt = self._latched(target_mm)
        self.prev_actual = self.actual
        self.history.append(self.actual)
        self.demand, self.velocity, self.actual = self._csp(self.demand, self.velocity, self.actual, tgt)
        self.target = tgt
        return self.actual

    def step_after_gap(self, target_mm: np.ndarray, max_extra: int, measured_mm: np.ndarray,
                       mask: np.ndarray, *, common: bool = False, within_mm: float = 0.0) -> np.ndarray:
        """Advance over a SYNC before which the drives may have run 0…max_extra interpolation periods
        on their own (holding the last target). Per carriage (default): carriages in `mask` keep the
        count their `measured_mm` fits best, the rest the most common one. `common`: one count for
        all, the one that brings the most masked carriages within `within_mm` (and more than none
        does; else 0). Sets `extra_periods`; returns the predicted actual."""
        if self.demand is None or self.actual is None or self.target is None:
            raise RuntimeError("LagModel.step_after_gap before reset()")
        tgt = self._latched(target_mm)
        hold = self.target
        d, v, a = self.demand, self.velocity, self.actual
        cands = []
        for n in range(max(0, int(max_extra)) + 1):
            if n:
                d, v, a = self._csp(d, v, a, hold)
            cands.append(self._csp(d, v, a, tgt))
        actuals = np.stack([c[2] for c in cands])                     # (n+1, carriages)
        err = np.abs(actuals - np.asarray(measured_mm, dtype=float))
        m = np.asarray(mask, dtype=bool)
        ncar = len(self.tau)
        if common:
            score = (err[:, m] <= within_mm).sum(axis=1) if m.any() else np.zeros(len(cands), dtype=int)
            best = int(np.argmax(score))                                # ties: the fewest extra periods
            if score[best] <= score[0] or 2 * score[best] < int(m.sum()):
                best = 0
            choice = np.full(ncar, best, dtype=int)
        else:
            err += 1e-9 * np.arange(len(cands))[:, None]                # ties: the fewest extra periods
            choice = np.argmin(err, axis=0)
            common_n = int(np.bincount(choice[m]).argmax()) if m.any() else 0
            choice = np.where(m, choice, common_n)
        cols = np.arange(ncar)
        self.prev_actual = self.actual
        self.history.append(self.actual)
        self.demand = np.stack([c[0] for c in cands])[choice, cols]
        self.velocity = np.stack([c[1] for c in cands])[choice, cols]
        self.actual = actuals[choice, cols]
        self.target = tgt
        self.extra_periods = choice
        return self.actual

    def cycles_behind(self, j: int, measured_mm: float) -> int:
        """Which SYNC a lone TPDO1 of carriage j answers: 0 = the last one stepped, d = d before
        (the prediction it is closest to; ties go to the newest)."""
        best, dist = 0, abs(measured_mm - float(self.actual[j]))  # type: ignore[index]
        for d, past in enumerate(reversed(self.history), start=1):
            e = abs(measured_mm - float(past[j]))
            if e < dist - 1e-6:
                best, dist = d, e
        return best

    def resync(self, positions_mm: np.ndarray, demand_mm: np.ndarray, velocity_mm_s: np.ndarray,
               mask: np.ndarray) -> None:
        """Re-anchor carriages in `mask` on a measurement (state otherwise unknown)."""
        if self.demand is None or self.actual is None:
            return
        m = np.asarray(mask, dtype=bool)
        self.actual = np.where(m, positions_mm, self.actual)
        self.demand = np.where(m, demand_mm, self.demand)
        self.velocity = np.where(m, velocity_mm_s, self.velocity)

    def freeze(self, positions_mm: np.ndarray, mask: np.ndarray) -> None:
        """Carriages in `mask` stopped following targets (fault, power off): track their measurement."""
        if self.demand is None or self.actual is None:
            return
        m = np.asarray(mask, dtype=bool)
        self.demand = self.demand.copy()
        self.actual = self.actual.copy()
        self.demand[m] = positions_mm[m]
        self.actual[m] = positions_mm[m]
        self.velocity = np.where(m, 0.0, self.velocity)


def stride_lag_bound_mm(lag_s: float, period_s: float, pose_speed_mm_s: float) -> float:
    """Tracking-error bound of a first-order-lag drive at the SYNC period: (τ + T)·v (DESIGN §2).

    Steady-state lag at speed v is v·τ; the TPDO/target sampling adds up to one period T.
    """
    return (lag_s + period_s) * pose_speed_mm_s


__all__ = ["LagModel", "stride_lag_bound_mm"]
