"""Lag-compensated FK residual (docs/windows.md): predict each carriage from its targets with the drive's
response model, so a slip shows in the residual while the normal in-motion lag does not.

In motion the drives' lag makes the 8 measured rope lengths slightly inconsistent (0.1–0.6 mm raw
residual), while a 1 mm single-rope slip shows at only ≥ 0.15 of its size. The model here is each
drive's CSP response as its TPDO reports it at SYNC (drivers/drive_model.py: processing delay in
periods, linear or no interpolation, first-order lag τ, velocity feed-forward), behind the same
velocity- and acceleration-limited demand as the simulated drive (drivers/sim/motion.py):
`s_pred` is where each carriage should be; `corrected = s_meas + (s_cmd − s_pred)` are lengths that
are consistent (≈ IK of the commanded pose) unless an encoder or rope deviates from the model.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike

from drivers.drive_model import DELAY_PERIODS_RANGE, INTERPOLATIONS, DriveModel, lag_factor


@numba.njit(cache=True, nogil=True)
def _csp_kernel(d0, v0, a0, tgt, dt, vmax, dv_max, amax, tau_dt, k, linear, vff):  # pragma: no cover - compiled
    """The drive's CSP period for every carriage (see LagModel._csp): new (demand, velocity, actual)."""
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
        e1 = dd
        e0 = d0[j]
        if vff[j]:                      # the loop follows demand + v·τ
            e1 += v_tau
            e0 += v_tau
        if linear[j]:                   # demand ramps e0 → e1 over the period
            a1[j] = e1 - v_tau + (a0[j] - e0 + v_tau) * k[j]
        else:                           # demand is e1 from the start of the period
            a1[j] = e1 + (a0[j] - e1) * k[j]
        d1[j] = dd
        v1[j] = vv
    return d1, v1, a1


def _per_carriage(value: Any, n: int, dtype: Any) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, dtype=dtype), (n,)).copy()


_Csp = tuple[np.ndarray, np.ndarray, np.ndarray]   # demand, velocity, actual after one period


def _best_counts(err: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per carriage, the count (row of `err`, |candidate − measured|) that fits best, ties to the fewest;
    carriages outside `mask` (no measurement) take the most common count of those in it (0 if none)."""
    choice = np.argmin(err + 1e-9 * np.arange(len(err))[:, None], axis=0)
    common_n = int(np.bincount(choice[mask]).argmax()) if mask.any() else 0
    return np.where(mask, choice, common_n)


class LagModel:
    """Per-carriage prediction of the position each drive reports (mm) from the targets sent, one
    step per SYNC, for any drive structure of drivers/drive_model.py (per carriage).

    Targets latched at a SYNC wait `delay_periods` periods, then the (limited) demand goes to them
    over one period; the prediction of a step is the position sampled at that SYNC, before the target
    just sent acts. After a late SYNC (`step_after_gap`) the drives may have run interpolation periods
    of their own, holding the last target; the model tries 0…n such periods and keeps, per carriage,
    the one the measurement agrees with, so it stays exact (not merely re-anchored) through a host stall.
    """

    def __init__(self, lag_s: ArrayLike, period_s: float, vmax_mm_s: ArrayLike, amax_mm_s2: ArrayLike, *,
                 delay_periods: ArrayLike = 0, interpolation: str | Sequence[str] = "linear",
                 velocity_feed_forward: ArrayLike = False) -> None:
        self.tau = np.asarray(lag_s, dtype=float)
        n = len(self.tau)
        self.dt = float(period_s)
        self.vmax = _per_carriage(vmax_mm_s, n, float)
        self.amax = _per_carriage(amax_mm_s2, n, float)
        self.dv_max = self.amax * self.dt
        self.k = lag_factor(self.tau, self.dt)
        self._tau_dt = self.tau / self.dt
        self.delay = _per_carriage(delay_periods, n, int)
        lo, hi = DELAY_PERIODS_RANGE
        if (self.delay < lo).any() or (self.delay > hi).any():
            raise ValueError(f"delay_periods must be {lo}..{hi}, got {self.delay.tolist()}")
        interp = _per_carriage(interpolation, n, object)
        if not all(i in INTERPOLATIONS for i in interp):
            raise ValueError(f"interpolation must be one of {', '.join(INTERPOLATIONS)}, got {interp.tolist()}")
        self.linear = interp == "linear"
        self.vff = _per_carriage(velocity_feed_forward, n, bool)
        self._cols = np.arange(n)
        self._one_delay = int(self.delay[0]) if n and (self.delay == self.delay[0]).all() else None
        self.demand: np.ndarray | None = None
        self.velocity = np.zeros_like(self.tau)
        self.actual: np.ndarray | None = None
        self.prev_actual: np.ndarray | None = None   # the prediction for the previous SYNC
        self.history: deque[np.ndarray] = deque(maxlen=4)  # predictions for the SYNCs before (newest last)
        # targets latched and not yet interpolated: row i was latched i SYNCs before the last one
        self.latched: np.ndarray | None = None
        self.extra_periods: np.ndarray = np.zeros(n, dtype=int)  # chosen at the last gap

    @classmethod
    def for_drives(cls, models: Sequence[DriveModel], period_s: float, vmax_mm_s: ArrayLike,
                   amax_mm_s2: ArrayLike) -> LagModel:
        """The model of drives with these structures (one per carriage, in carriage order)."""
        return cls(np.array([m.lag_s for m in models]), period_s, vmax_mm_s, amax_mm_s2,
                   delay_periods=[m.delay_periods for m in models], interpolation=[m.interpolation for m in models],
                   velocity_feed_forward=[m.velocity_feed_forward for m in models])

    @property
    def target(self) -> np.ndarray | None:
        """The target latched last: what the drives hold when no SYNC comes."""
        return None if self.latched is None else self.latched[0]

    @target.setter
    def target(self, value: np.ndarray) -> None:
        v = np.asarray(value, dtype=float)
        self.latched = np.tile(v, (int(self.delay.max()) + 1, 1))

    def warm_up(self) -> None:
        """Load the compiled CSP kernel now (its first call costs milliseconds), not in a cycle."""
        z = np.zeros_like(self.tau)
        self._csp(z, z, z, z)

    def reset(self, positions_mm: np.ndarray) -> None:
        """At rest at `positions_mm`: demand = actual = measured, velocity 0, every pending target there."""
        p = np.asarray(positions_mm, dtype=float).copy()
        self.demand = p.copy()
        self.actual = p.copy()
        self.prev_actual = p.copy()
        self.history = deque([p.copy()], maxlen=4)
        self.target = p
        self.velocity = np.zeros_like(p)

    def snapshot(self) -> tuple:
        """The model's state, for `restore` (a step tried and taken back)."""
        return (self.demand, self.velocity, self.actual, self.prev_actual, self.latched, tuple(self.history),
                self.extra_periods)

    def restore(self, snap: tuple) -> None:
        """Back to a `snapshot` (the arrays are never changed in place, so it holds them as they were)."""
        self.demand, self.velocity, self.actual, self.prev_actual, self.latched, hist, self.extra_periods = snap
        self.history.clear()
        self.history.extend(hist)

    def _targets(self, target_mm: np.ndarray) -> np.ndarray:
        tgt = np.asarray(target_mm, dtype=float)
        if tgt.shape != self.tau.shape:
            tgt = np.broadcast_to(tgt, self.tau.shape).copy()
        return tgt

    def _latch(self, latched: np.ndarray, tgt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the target of the period that ends at this SYNC, the pending targets after latching `tgt`).
        One delay for every carriage (the common case) takes a row, not a gather."""
        d = self._one_delay
        seg = latched[d] if d is not None else latched[self.delay, self._cols]
        if len(latched) == 1:
            return seg, tgt[None, :].copy()   # never the caller's buffer
        out = np.empty_like(latched)
        out[0] = tgt
        out[1:] = latched[:-1]
        return seg, out

    def _csp(self, d0: np.ndarray, v0: np.ndarray, a0: np.ndarray,
             tgt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One interpolation period of the drive's CSP loop towards `tgt` (velocity- and acceleration-
        limited demand, brake-aware, then the loop's lag): (demand, velocity, actual)."""
        return _csp_kernel(d0, v0, a0, tgt, self.dt, self.vmax, self.dv_max, self.amax, self._tau_dt, self.k,
                           self.linear, self.vff)

    def step(self, target_mm: np.ndarray) -> np.ndarray:
        """Advance one SYNC period with the target just sent; returns the predicted reported position (mm)."""
        if self.demand is None or self.actual is None or self.latched is None:
            raise RuntimeError("LagModel.step before reset()")
        seg, self.latched = self._latch(self.latched, self._targets(target_mm))
        self.prev_actual = self.actual
        self.history.append(self.actual)
        self.demand, self.velocity, self.actual = self._csp(self.demand, self.velocity, self.actual, seg)
        return self.actual

    def step_after_gap(self, target_mm: np.ndarray, max_extra: int, measured_mm: np.ndarray,
                       mask: np.ndarray, *, common: bool = False, within_mm: float = 0.0) -> np.ndarray:
        """Advance over a SYNC before which the drives may have run 0…max_extra interpolation periods
        on their own (holding the last target). Per carriage (default): carriages in `mask` keep the
        count their `measured_mm` fits best, the rest the most common one. `common`: one count for
        all, the one that brings the most masked carriages within `within_mm` (and more than none
        does; else 0). Sets `extra_periods`; returns the predicted actual."""
        cands, lats = self._gap_candidates(target_mm, max_extra)
        actuals = np.stack([c[2] for c in cands])                     # (n+1, carriages)
        err = np.abs(actuals - np.asarray(measured_mm, dtype=float))
        m = np.asarray(mask, dtype=bool)
        if common:
            score = (err[:, m] <= within_mm).sum(axis=1) if m.any() else np.zeros(len(cands), dtype=int)
            best = int(np.argmax(score))                                # ties: the fewest extra periods
            if score[best] <= score[0] or 2 * score[best] < int(m.sum()):
                best = 0
            choice = np.full(len(self.tau), best, dtype=int)
        else:
            choice = _best_counts(err, m)
        return self._take(cands, lats, choice)

    def step_with_extra(self, target_mm: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """Advance over a SYNC before which carriage j ran `extra[j]` periods of its own (holding the
        last target); returns the predicted actual."""
        choice = np.asarray(extra, dtype=int)
        cands, lats = self._gap_candidates(target_mm, int(choice.max(initial=0)))
        return self._take(cands, lats, choice)

    def replay_gap(self, snap: tuple, gap_target_mm: np.ndarray, max_extra: int, later_targets: Sequence[np.ndarray],
                   measured_mm: np.ndarray, mask: np.ndarray, anywhere: np.ndarray | None = None) -> np.ndarray:
        """Decide the periods each carriage ran alone before a late SYNC that brought no measurement, from
        the first one that came after it.

        From `snap` (the state before the late SYNC) every count 0…max_extra is stepped through that
        SYNC (`gap_target_mm`) and the SYNCs since (`later_targets`, this one last). Carriages in `mask`
        keep the count their `measured_mm` fits best at this SYNC; those in `anywhere` (a TPDO1 that may
        answer an earlier SYNC) the count it fits best at any of these SYNCs; the rest the most common
        count. Without this the count guessed at the late SYNC (none) stays, and a drive that did run a
        period alone is a period ahead of its model from then on: a following error that is none."""
        meas = np.asarray(measured_mm, dtype=float)
        paths = []
        for n in range(max(0, int(max_extra)) + 1):
            self.restore(snap)
            path = [self.step_with_extra(gap_target_mm, np.full(len(self.tau), n))]
            path.extend(self.step(tgt) for tgt in later_targets)
            paths.append(np.stack(path))
        err_path = np.abs(np.stack(paths) - meas)                      # (counts, SYNCs, carriages)
        err = err_path[:, -1]
        m = np.asarray(mask, dtype=bool)
        if anywhere is not None and anywhere.any():
            err = np.where(anywhere, err_path.min(axis=1), err)
            m = m | anywhere
        choice = _best_counts(err, m)
        self.restore(snap)
        self.step_with_extra(gap_target_mm, choice)
        for tgt in later_targets:
            self.step(tgt)
        self.extra_periods = choice
        return self.actual  # type: ignore[return-value]  # set: stepped above

    def _gap_candidates(self, target_mm: np.ndarray, max_extra: int) -> tuple[list[_Csp], list[np.ndarray]]:
        """(demand, velocity, actual) and the latched targets after the SYNC, for 0…max_extra periods run
        alone before it."""
        if self.demand is None or self.actual is None or self.latched is None:
            raise RuntimeError("LagModel.step_after_gap before reset()")
        tgt = self._targets(target_mm)
        hold = self.latched[0]
        d, v, a = self.demand, self.velocity, self.actual
        lat = self.latched
        cands, lats = [], []
        for n in range(max(0, int(max_extra)) + 1):
            if n:
                seg, lat = self._latch(lat, hold)
                d, v, a = self._csp(d, v, a, seg)
            seg, after = self._latch(lat, tgt)
            cands.append(self._csp(d, v, a, seg))
            lats.append(after)
        return cands, lats

    def _take(self, cands: list[_Csp], lats: list[np.ndarray], choice: np.ndarray) -> np.ndarray:
        """Carriage j takes candidate `choice[j]`; sets `extra_periods`, returns the predicted actual."""
        cols = self._cols
        self.prev_actual = self.actual
        self.history.append(self.actual)  # type: ignore[arg-type]  # set: _gap_candidates checked
        self.demand = np.stack([c[0] for c in cands])[choice, cols]
        self.velocity = np.stack([c[1] for c in cands])[choice, cols]
        self.actual = np.stack([c[2] for c in cands])[choice, cols]
        # C order: a row of the transposed gather is a strided view, a new kernel signature (compiled
        # in the cycle on a fresh install: hundreds of ms)
        self.latched = np.ascontiguousarray(np.stack(lats)[choice, :, cols].T)
        self.extra_periods = choice
        return self.actual

    def cycles_behind(self, j: int, measured_mm: float) -> int:
        """Which SYNC a lone TPDO1 of carriage j answers: 0 = the last one stepped, d = d before
        (the prediction it is closest to; ties go to the newest)."""
        best, dist = 0, abs(measured_mm - float(self.actual[j]))  # type: ignore[index]  # set once stepped
        for d, past in enumerate(reversed(self.history), start=1):
            e = abs(measured_mm - float(past[j]))
            if e < dist - 1e-6:
                best, dist = d, e
        return best

    def freeze(self, positions_mm: np.ndarray, mask: np.ndarray) -> None:
        """Carriages in `mask` stopped following targets (fault, power off): track their measurement
        (when they follow again, their queue of pending targets starts there)."""
        if self.demand is None or self.actual is None or self.latched is None:
            return
        m = np.asarray(mask, dtype=bool)
        self.demand = self.demand.copy()
        self.actual = self.actual.copy()
        self.latched = self.latched.copy()
        self.demand[m] = positions_mm[m]
        self.actual[m] = positions_mm[m]
        self.latched[:, m] = positions_mm[m]
        self.velocity = np.where(m, 0.0, self.velocity)


__all__ = ["LagModel"]
