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

import numpy as np


class LagModel:
    """Per-carriage prediction of the actual position (mm) from the targets sent, one step per SYNC.

    `delay_cycles` = 0 models drives whose TPDO reports the position after integrating the target
    latched at the same SYNC (the simulator); 1 models drives that sample before applying it.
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
        self.delay_cycles = int(delay_cycles)
        self.demand: np.ndarray | None = None
        self.velocity = np.zeros_like(self.tau)
        self.actual: np.ndarray | None = None
        self._queue: list[np.ndarray] = []

    def reset(self, positions_mm: np.ndarray) -> None:
        """At rest at `positions_mm`: demand = actual = measured, velocity 0."""
        p = np.asarray(positions_mm, dtype=float).copy()
        self.demand = p.copy()
        self.actual = p.copy()
        self.velocity = np.zeros_like(p)
        self._queue = [p.copy() for _ in range(self.delay_cycles)]

    def step(self, target_mm: np.ndarray) -> np.ndarray:
        """Advance one SYNC period with the target just sent; returns the predicted actual (mm)."""
        if self.demand is None or self.actual is None:
            raise RuntimeError("LagModel.step before reset()")
        tgt = np.asarray(target_mm, dtype=float)
        if self.delay_cycles:
            self._queue.append(tgt.copy())
            tgt = self._queue.pop(0)
        d0 = self.demand
        dt = self.dt
        want = (tgt - d0) / dt
        v0 = self.velocity
        ok = (np.abs(want) <= self.vmax) & (np.abs(want - v0) <= self.dv_max)
        if ok.all():
            d1 = tgt.copy()
            v1 = want
        else:
            # the limited branch of the drive's CSP step: brake-aware speed cap, then acceleration cap
            brake = np.sqrt(2.0 * self.amax * np.abs(tgt - d0))
            cap = np.minimum(self.vmax, brake)
            w = np.clip(want, -cap, cap)
            v_lim = v0 + np.clip(w - v0, -self.dv_max, self.dv_max)
            v1 = np.where(ok, want, v_lim)
            d1 = np.where(ok, tgt, d0 + v_lim * dt)
        v_tau = (d1 - d0) / dt * self.tau
        self.actual = d1 - v_tau + (self.actual - d0 + v_tau) * self.k
        self.demand = d1
        self.velocity = v1
        return self.actual

    def resync(self, positions_mm: np.ndarray, demand_mm: np.ndarray, velocity_mm_s: np.ndarray,
               mask: np.ndarray) -> None:
        """Re-anchor carriages in `mask` on a measurement (after a late SYNC the drives extrapolated)."""
        if self.demand is None or self.actual is None:
            return
        m = np.asarray(mask, dtype=bool)
        self.actual[m] = positions_mm[m]
        self.demand[m] = demand_mm[m]
        self.velocity[m] = velocity_mm_s[m]

    def freeze(self, positions_mm: np.ndarray, mask: np.ndarray) -> None:
        """Carriages in `mask` stopped following targets (fault, power off): track their measurement."""
        if self.demand is None or self.actual is None:
            return
        m = np.asarray(mask, dtype=bool)
        self.demand[m] = positions_mm[m]
        self.actual[m] = positions_mm[m]
        self.velocity[m] = 0.0


def stride_lag_bound_mm(lag_s: float, period_s: float, pose_speed_mm_s: float) -> float:
    """Tracking-error bound of a first-order-lag drive at the SYNC period: (τ + T)·v (DESIGN §2).

    Steady-state lag at speed v is v·τ; the TPDO/target sampling adds up to one period T.
    """
    return (lag_s + period_s) * pose_speed_mm_s


__all__ = ["LagModel", "stride_lag_bound_mm"]
