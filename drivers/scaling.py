"""What a drive makes of a position count: its polarity (0x607E) and the CiA 402 factor group (0x608F
position encoder resolution, 0x6091 gear ratio, 0x6092 feed constant), read from the drive where its EDS
has them and checked against the YAML, never assumed and never written.

The master sends targets in counts = mm · counts_per_rev / lead_mm (the YAML's carriage): one count must
be one encoder increment. A drive whose position factor,
    F = (0x608F:1 / 0x608F:2) · (0x6091:1 / 0x6091:2) / (0x6092:1 / 0x6092:2)   (increments per user unit),
is not 1 would move F times as far; one whose encoder resolution times its gear ratio is not the YAML's
counts_per_rev per screw revolution measures another screw; one whose 0x607E inverts the position (bit 7)
or the velocity (bit 6) other than the YAML's `polarity` moves the carriage the other way. Each is refused
before anything moves, naming node, object and both values. An EDS without the objects leaves the drive's
own (unknown) scaling: `check` and the start-up say so.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

POLARITY = (0x607E, 0)
#: the factor group's sub-indices: numerator, denominator
ENCODER_RESOLUTION = ((0x608F, 1), (0x608F, 2))   # encoder increments / motor revolutions
GEAR_RATIO = ((0x6091, 1), (0x6091, 2))           # motor revolutions / shaft revolutions
FEED_CONSTANT = ((0x6092, 1), (0x6092, 2))        # feed (user units) / shaft revolutions
FACTOR_GROUP = (ENCODER_RESOLUTION, GEAR_RATIO, FEED_CONSTANT)
_NAMES = {0x607E: "polarity", 0x608F: "position encoder resolution", 0x6091: "gear ratio", 0x6092: "feed constant"}
POLARITY_BITS = 0xC0   # bit 7 position, bit 6 velocity inverted (the others are vendor-specific)


@dataclass(frozen=True)
class Expected:
    """What the YAML says one drive must do with a count."""

    counts_per_rev: int       # encoder increments per screw revolution
    polarity: int = 0         # 0x607E bits 6-7


def scaling_objects(od: Any) -> list[tuple[int, int]]:
    """The (index, sub) of this section the EDS has (`od.var`), in a fixed order: what the master reads."""
    keys = [POLARITY] + [k for pair in FACTOR_GROUP for k in pair]
    return [k for k in keys if od.var(*k) is not None]


def missing_scaling(od: Any) -> list[str]:
    """What the drive with this EDS scales on its own (objects it lacks), for `check` and the start-up."""
    have = set(scaling_objects(od))
    out = []
    if POLARITY not in have:
        out.append(f"0x607E polarity not in the EDS {od.file}: the drive's direction is its own (unchecked)")
    if not any(k in have for pair in FACTOR_GROUP for k in pair):
        out.append(f"0x608F/0x6091/0x6092 factor group not in the EDS {od.file}: the drive's position unit "
                   f"is its own (unchecked)")
    return out


def _ratio(values: Mapping[tuple[int, int], int], pair: tuple[tuple[int, int], tuple[int, int]]) -> Fraction | str:
    """num/den of a factor-group object (1 where the drive lacks it), or why it is unusable."""
    num, den = (values.get(k) for k in pair)
    if num is None and den is None:
        return Fraction(1)
    num, den = (1 if num is None else num), (1 if den is None else den)
    if num == 0 or den == 0:
        return f"0x{pair[0][0]:04X} {_NAMES[pair[0][0]]} is {num}/{den}"
    return Fraction(num, den)


def scaling_problems(node: int, values: Mapping[tuple[int, int], int], want: Expected) -> list[str]:
    """What is wrong with one drive's polarity and factor group as read (`values`: (index, sub) → value,
    the objects it has), against the YAML's `want`; one line each, the node named."""
    out = []
    pol = values.get(POLARITY)
    if pol is not None and pol & POLARITY_BITS != want.polarity & POLARITY_BITS:
        out.append(f"node {node}: 0x607E polarity 0x{pol:02X}, the YAML expects 0x{want.polarity:02X} "
                   f"(bit 7 position, bit 6 velocity inverted): the carriage would move the other way")
    enc, gear, feed = (_ratio(values, pair) for pair in FACTOR_GROUP)
    bad = [r for r in (enc, gear, feed) if isinstance(r, str)]
    if bad:
        return out + [f"node {node}: {why}: not a position factor" for why in bad]
    assert isinstance(enc, Fraction) and isinstance(gear, Fraction) and isinstance(feed, Fraction)
    factor = enc * gear / feed
    if factor != 1:
        out.append(f"node {node}: position factor {float(factor):g} (0x608F {enc}, 0x6091 {gear}, 0x6092 {feed}): "
                   f"a target count would be {float(factor):g} encoder increments; the YAML's counts_per_mm "
                   f"assumes 1 (0x6092 feed = 0x608F increments × 0x6091 gear)")
    per_rev = enc * gear
    if any(k in values for k in ENCODER_RESOLUTION) and per_rev != want.counts_per_rev:
        out.append(f"node {node}: 0x608F × 0x6091: {float(per_rev):g} increments per screw revolution, "
                   f"the YAML's counts_per_rev is {want.counts_per_rev}")
    return out


def describe(values: Mapping[tuple[int, int], int]) -> str:
    """One drive's values as read, e.g. '0x607E 0x00, 0x608F 131072/1, 0x6091 1/1, 0x6092 131072/1'."""
    parts = [f"0x607E 0x{values[POLARITY]:02X}"] if POLARITY in values else []
    for pair in FACTOR_GROUP:
        if any(k in values for k in pair):
            parts.append(f"0x{pair[0][0]:04X} {values.get(pair[0], 1)}/{values.get(pair[1], 1)}")
    return ", ".join(parts) or "none of 0x607E, 0x608F, 0x6091, 0x6092 in its EDS"


__all__ = ["ENCODER_RESOLUTION", "Expected", "FACTOR_GROUP", "FEED_CONSTANT", "GEAR_RATIO", "POLARITY",
           "describe", "missing_scaling", "scaling_objects", "scaling_problems"]
