"""The soak's memory verdict: a bounded saw-tooth (the telemetry child's held-back batch) is not growth,
a steady rise is."""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from tools.faults.soak import GROWTH_LIMIT_MB, HELD_SPAN_S, window_growth


def _series(minutes: float, mb: Callable[[float], float]) -> list[tuple[float, float]]:
    t = np.arange(0.0, minutes * 60.0, 1.0)
    return [(float(x), float(mb(x))) for x in t]


def test_a_batch_saw_tooth_is_not_growth() -> None:
    # 6 MB of cycles held back, written and freed every span: last−first would read up to 6 MB
    saw = _series(9, lambda t: 130.0 + 6.0 * ((t % HELD_SPAN_S) / HELD_SPAN_S))
    assert saw[-1][1] - saw[0][1] > 0.8 * GROWTH_LIMIT_MB
    assert abs(window_growth(saw, HELD_SPAN_S)) < 0.2


def test_a_steady_rise_under_the_saw_tooth_is_growth() -> None:
    leak = _series(9, lambda t: 130.0 + 6.0 * ((t % HELD_SPAN_S) / HELD_SPAN_S) + t / 60.0)   # +1 MB/min
    g = window_growth(leak, HELD_SPAN_S)
    assert 6.5 < g < 8.5, g          # ~7.5 min between the first and the last window's peaks
    assert g > GROWTH_LIMIT_MB


def test_shorter_than_two_spans_is_last_minus_first() -> None:
    short = _series(1.5, lambda t: 100.0 + t / 30.0)
    assert window_growth(short, HELD_SPAN_S) == short[-1][1] - short[0][1]
    assert window_growth([], HELD_SPAN_S) == 0.0
    assert window_growth([(0.0, 120.0), (30.0, 110.0)], HELD_SPAN_S) == 0.0    # shrinking is not negative growth


def test_a_batch_period_longer_than_the_span_is_still_no_growth() -> None:
    # a drain after the span: the period is 63 s, with a short write spike at each batch
    saw = _series(9, lambda t: 130.0 + 6.0 * ((t % 63.0) / 63.0) + (4.0 if t % 63.0 < 2.0 else 0.0))
    assert window_growth(saw, HELD_SPAN_S) < 1.0
