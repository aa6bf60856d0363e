"""Motion model of one simulated axis in encoder counts and seconds: CSP with velocity and
acceleration limits, a processing delay of 0-2 periods, linear or no interpolation, a first-order
position lag τ with or without velocity feed-forward (drivers/drive_model.py), profile moves, stop
ramps and homing."""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class AxisLimits:
    """Mechanical limits of an axis: max speed (counts/s), max acceleration (counts/s²), lag τ (s)."""

    vmax: float
    amax: float
    lag_s: float

    def __post_init__(self) -> None:
        if not (self.vmax > 0 and self.amax > 0 and self.lag_s >= 0):
            raise ValueError(f"axis limits need vmax > 0, amax > 0, lag >= 0; got {self}")


class Axis:
    """State of one axis: the demand (what the drive's profile generator wants) and the actual
    position, which follows the demand through a first-order lag solved exactly per step
    (first-order hold), so a ramp at speed v lags by exactly v·τ in steady state (0 with velocity
    feed-forward). In CSP the targets pass a queue of `delay_periods` + 1 before they are interpolated."""

    __slots__ = ("limits", "demand", "velocity", "actual", "accel", "stuck", "_k_cache",
                 "delay_periods", "linear", "vff", "pending")

    def __init__(self, limits: AxisLimits, position: float = 0.0, *, delay_periods: int = 0,
                 linear: bool = True, vff: bool = False) -> None:
        self.limits = limits
        self.demand = float(position)
        self.velocity = 0.0  # demand velocity, counts/s
        self.accel = 0.0
        self.actual = float(position)
        self.stuck = False  # fault injection: the mechanism does not move
        self._k_cache: tuple[float, float] = (-1.0, 0.0)
        self.delay_periods = int(delay_periods)
        self.linear = bool(linear)   # CSP: interpolate the target linearly over its period (else jump)
        self.vff = bool(vff)         # velocity feed-forward into the position loop
        self.pending: list[float] | None = None  # CSP targets latched, not yet interpolated (oldest first)

    def set_structure(self, lag_s: float, delay_periods: int, linear: bool, vff: bool) -> None:
        """Change lag τ, processing delay, interpolation and feed-forward now (the CSP queue starts afresh)."""
        self.limits = AxisLimits(self.limits.vmax, self.limits.amax, lag_s)
        self._k_cache = (-1.0, 0.0)
        self.delay_periods, self.linear, self.vff = int(delay_periods), bool(linear), bool(vff)
        self.pending = None

    # --- the lag -------------------------------------------------------------------------------
    def _follow(self, d0: float, dt: float, linear: bool = True) -> None:
        """Advance `actual` over dt while the demand went from d0 to self.demand: linearly, or (not
        `linear`) at once; with feed-forward the loop follows demand + v·τ (drivers/drive_model.py)."""
        if self.stuck:
            return
        tau = self.limits.lag_s
        if tau <= 0.0 or dt <= 0.0:
            self.actual = self.demand
            return
        cdt, k = self._k_cache
        if cdt != dt:
            k = math.exp(-dt / tau)
            self._k_cache = (dt, k)
        d1 = self.demand
        v_tau = (d1 - d0) / dt * tau
        if self.vff:
            d1 += v_tau
            d0 += v_tau
        if linear:
            self.actual = d1 - v_tau + (self.actual - d0 + v_tau) * k
        else:
            self.actual = d1 + (self.actual - d1) * k

    # --- modes ---------------------------------------------------------------------------------
    def csp_step(self, target: float, dt: float, target_velocity: float = 0.0) -> None:
        """One CSP interpolation period, ending now: towards the target latched `delay_periods` + 1
        latches ago, then `target` (latched now) joins the queue. The demand reaches its target if
        the limits allow, else moves at vmax/amax without overshooting a standing target."""
        pending = self.pending
        if pending is None:   # CSP starts: the drive held its demand until now
            pending = self.pending = [self.demand] * (self.delay_periods + 1)
        pending.append(target)
        target = pending.pop(0)
        d0 = self.demand
        err = target - d0
        lim = self.limits
        want = err / dt
        dv_max = lim.amax * dt
        v0 = self.velocity
        if -lim.vmax <= want <= lim.vmax and -dv_max <= want - v0 <= dv_max:
            self.demand = target  # reachable within the limits: follow exactly
            self.velocity = want
            self.accel = (want - v0) / dt
        else:
            brake = abs(target_velocity) + math.sqrt(2.0 * lim.amax * abs(err))
            cap = lim.vmax if lim.vmax < brake else brake
            want = cap if want > cap else (-cap if want < -cap else want)
            dv = want - v0
            dv = dv_max if dv > dv_max else (-dv_max if dv < -dv_max else dv)
            self.velocity = v0 + dv
            self.accel = dv / dt
            self.demand = d0 + self.velocity * dt
        self._follow(d0, dt, self.linear)

    def stop_step(self, decel: float, dt: float) -> bool:
        """Ramp the demand velocity to zero at `decel` (counts/s²; <= 0 stops at once). True when stopped."""
        self.pending = None
        d0 = self.demand
        v = self.velocity
        if decel <= 0.0 or abs(v) <= decel * dt:
            self.accel = -v / dt if dt > 0 else 0.0
            self.velocity = 0.0
            self.demand = d0 + 0.5 * v * dt if decel > 0.0 else d0
            self._follow(d0, dt)
            return True
        dv = -decel * dt if v > 0 else decel * dt
        self.velocity = v + dv
        self.accel = dv / dt
        self.demand = d0 + 0.5 * (v + self.velocity) * dt
        self._follow(d0, dt)
        return False

    def profile_step(self, target: float, vprof: float, acc: float, dec: float, dt: float) -> bool:
        """One step of a trapezoidal profile move to `target`; True once the demand is there and at rest."""
        self.pending = None
        vprof = min(vprof, self.limits.vmax)
        acc = min(acc, self.limits.amax)
        dec = min(dec, self.limits.amax)
        d0 = self.demand
        err = target - d0
        if abs(err) < 0.5 and abs(self.velocity) <= dec * dt:
            self.demand = target
            self.velocity = 0.0
            self.accel = 0.0
            self._follow(d0, dt)
            return True
        want = math.copysign(min(vprof, math.sqrt(2.0 * dec * abs(err)), abs(err) / dt), err)
        dv = want - self.velocity
        lim = (acc if abs(want) > abs(self.velocity) else dec) * dt
        dv = max(-lim, min(lim, dv))
        self.velocity += dv
        self.accel = dv / dt
        self.demand = d0 + self.velocity * dt
        self._follow(d0, dt)
        return False

    def velocity_step(self, velocity: float, acc: float, dt: float) -> None:
        """Move the demand at `velocity` (reached at `acc`): the search phases of homing."""
        self.pending = None
        d0 = self.demand
        dv = max(-acc * dt, min(acc * dt, velocity - self.velocity))
        self.velocity += dv
        self.accel = dv / dt
        self.demand = d0 + self.velocity * dt
        self._follow(d0, dt)

    def hold(self, dt: float) -> None:
        """Demand stands still; the actual settles onto it (drive enabled, no motion)."""
        self.pending = None
        d0 = self.demand
        self.velocity = 0.0
        self.accel = 0.0
        self._follow(d0, dt)

    def freeze(self) -> None:
        """Power stage off / brake: the demand follows the actual (no jump when enabled again)."""
        self.pending = None
        self.demand = self.actual
        self.velocity = 0.0
        self.accel = 0.0

    def shift(self, counts: float) -> None:
        """Move the encoder frame by `counts` (homing sets a new zero; an encoder glitch jumps)."""
        self.actual += counts
        self.demand += counts
        if self.pending is not None:
            self.pending = [x + counts for x in self.pending]
