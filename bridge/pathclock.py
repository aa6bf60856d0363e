"""Path time for the SYNC cycle: the path advances at rate r ≤ 1; a stop lowers r smoothly to 0.

All 16 targets come from IK of one pose on the path, so decelerating the path rate (not each axis)
is a synchronised ramp-down: every rope stays consistent, none goes slack or overloads.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


def stop_time_s(peak_carriage_speed_mm_s: float, max_accel_mm_s2: float, *, floor_s: float = 0.1) -> float:
    """Duration of a cosine rate ramp 1 → 0 that keeps the added carriage acceleration ≤ half the limit.

    With r(t) = (1 + cos(πt/T))/2, |ṙ| ≤ π/(2T), so the extra acceleration is ≤ v_peak·π/(2T).
    """
    if max_accel_mm_s2 <= 0:
        raise ValueError("max_accel_mm_s2 must be > 0")
    t = math.pi * peak_carriage_speed_mm_s / max_accel_mm_s2
    return max(floor_s, t)


@dataclass
class PathClock:
    """Path time τ advanced once per SYNC period; `stop()` starts the ramp-down of its rate."""

    period_s: float
    tau_s: float = 0.0
    rate: float = 1.0
    stop_duration_s: float = 0.3
    _stop_elapsed_s: float | None = None

    def stop(self, duration_s: float | None = None) -> None:
        """Begin decelerating the path to rest (idempotent: a second stop keeps the first ramp)."""
        if self._stop_elapsed_s is not None:
            return
        if duration_s is not None:
            self.stop_duration_s = max(duration_s, self.period_s)
        self._stop_elapsed_s = 0.0

    @property
    def stopping(self) -> bool:
        """True once a stop has been asked for."""
        return self._stop_elapsed_s is not None

    @property
    def at_rest(self) -> bool:
        """True when the rate has reached 0 (the path no longer advances)."""
        return self.rate == 0.0

    def _next(self, tau: float, rate: float, elapsed: float | None) -> tuple[float, float, float | None]:
        """(τ, rate, stop time elapsed) one SYNC period after the given state."""
        if elapsed is None:
            return tau + self.period_s, rate, None
        # trapezoid integration of the cosine rate over the period keeps τ smooth
        elapsed += self.period_s
        x = min(elapsed / self.stop_duration_s, 1.0)
        r1 = 0.0 if x >= 1.0 else 0.5 * (1.0 + math.cos(math.pi * x))
        return tau + 0.5 * (rate + r1) * self.period_s, r1, elapsed

    def advance(self) -> float:
        """Advance by one SYNC period and return the new path time."""
        self.tau_s, self.rate, self._stop_elapsed_s = self._next(self.tau_s, self.rate, self._stop_elapsed_s)
        return self.tau_s

    def peek(self, periods: int) -> list[float]:
        """The path times of the next `periods` advances as they stand now (the same sums as `advance`,
        nothing changed): what the feed-forward aims at while the path slows down."""
        out = []
        state = (self.tau_s, self.rate, self._stop_elapsed_s)
        for _ in range(periods):
            state = self._next(*state)
            out.append(state[0])
        return out
