"""`--dynamics SPEC`: the CSP response structure of simulated drives (drivers/drive_model.py), per drive.

    SPEC  = GROUP *(";" GROUP)
    GROUP = [NODES ":"] ITEM *("," ITEM)      NODES = N | N-M; without NODES: every simulated drive
    ITEM  = tau_ms=X | tau_ms=X..Y            lag τ, 0..100 ms; X..Y spread evenly over the group's
                                              nodes in id order (different per axis)
          | delay=0|1|2                       processing delay, SYNC periods
          | interp=none|linear                interpolation of the target over its period
          | vff=on|off                        velocity feed-forward

Later groups win; a key no group gives keeps the robot YAML's value (carriages.defaults/overrides).
Example: `tau_ms=8..25,delay=1,interp=linear,vff=off;3:tau_ms=12;9-16:interp=none`.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from typing import Any

from drivers.drive_model import DELAY_PERIODS_RANGE, INTERPOLATIONS, LAG_S_RANGE, DriveModel
from drivers.protocol import node_range

_KEYS = ("tau_ms", "delay", "interp", "vff")
_SWITCH = {"on": True, "off": False}


@dataclass(frozen=True)
class DynamicsGroup:
    """One `[NODES:]ITEMS` group: the node range (None = all) and its settings."""

    nodes: tuple[int, int] | None
    tau_ms: tuple[float, float] | None = None     # (first, last) over the group's nodes
    delay: int | None = None
    interp: str | None = None
    vff: bool | None = None


def _number(text: str, what: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise ValueError(f"{what} {text!r} is not a number") from None
    if not math.isfinite(x):
        raise ValueError(f"{what} {text!r} is not a number")
    return x


def _nodes(text: str) -> tuple[int, int]:
    try:
        return node_range(text)
    except ValueError as exc:
        raise ValueError(f"nodes {text!r} {exc}") from None


def _group(text: str) -> DynamicsGroup:
    head, colon, body = text.partition(":")
    nodes = _nodes(head.strip()) if colon else None
    items = body if colon else text
    got: dict[str, Any] = {}
    for item in items.split(","):
        key, eq, value = (x.strip() for x in item.partition("="))
        if not eq or not key or not value:
            raise ValueError(f"{item.strip()!r} is not KEY=VALUE (keys: {', '.join(_KEYS)})")
        if key not in _KEYS:
            raise ValueError(f"unknown key {key!r} (keys: {', '.join(_KEYS)})")
        if key in got:
            raise ValueError(f"{key} given twice in one group")
        if key == "tau_ms":
            a, dots, b = value.partition("..")
            lo, hi = _number(a, "tau_ms"), _number(b if dots else a, "tau_ms")
            top = LAG_S_RANGE[1] * 1e3
            if not (0.0 <= lo <= top and 0.0 <= hi <= top):
                raise ValueError(f"tau_ms {value} must lie within 0..{top:g} ms")
            got[key] = (lo, hi)
        elif key == "delay":
            if value not in {str(d) for d in range(DELAY_PERIODS_RANGE[0], DELAY_PERIODS_RANGE[1] + 1)}:
                raise ValueError(f"delay {value!r} must be {DELAY_PERIODS_RANGE[0]}..{DELAY_PERIODS_RANGE[1]} periods")
            got[key] = int(value)
        elif key == "interp":
            if value not in INTERPOLATIONS:
                raise ValueError(f"interp {value!r} must be one of {', '.join(INTERPOLATIONS)}")
            got[key] = value
        else:
            if value not in _SWITCH:
                raise ValueError(f"vff {value!r} must be on or off")
            got[key] = _SWITCH[value]
    return DynamicsGroup(nodes=nodes, **got)


@dataclass(frozen=True)
class DynamicsSpec:
    """A parsed SPEC (module doc): `apply` it to the drives' YAML structures."""

    groups: tuple[DynamicsGroup, ...]

    @classmethod
    def parse(cls, text: str) -> DynamicsSpec:
        """Parse SPEC; ValueError with one line naming the bad part."""
        parts = [g.strip() for g in str(text).split(";")]
        if not any(parts):
            raise ValueError("empty SPEC (e.g. tau_ms=8..25,delay=1,interp=linear,vff=off)")
        return cls(tuple(_group(g) for g in parts if g))

    def check_nodes(self, nodes: Iterable[int]) -> None:
        """ValueError if a group names no simulated node."""
        have = set(nodes)
        for g in self.groups:
            if g.nodes is not None and not have & set(range(g.nodes[0], g.nodes[1] + 1)):
                lo, hi = g.nodes
                raise ValueError(f"nodes {lo}-{hi} are not simulated" if hi > lo else f"node {lo} is not simulated")

    def apply(self, models: Mapping[int, DriveModel]) -> dict[int, DriveModel]:
        """The structures of `models` (node → the YAML's) with every group applied in order."""
        out = dict(models)
        for g in self.groups:
            nodes = sorted(n for n in out if g.nodes is None or g.nodes[0] <= n <= g.nodes[1])
            for i, n in enumerate(nodes):
                ch: dict[str, Any] = {}
                if g.tau_ms is not None:
                    a, b = g.tau_ms
                    ch["lag_s"] = (a + (b - a) * i / (len(nodes) - 1) if len(nodes) > 1 else a) / 1e3
                if g.delay is not None:
                    ch["delay_periods"] = g.delay
                if g.interp is not None:
                    ch["interpolation"] = g.interp
                if g.vff is not None:
                    ch["velocity_feed_forward"] = g.vff
                out[n] = replace(out[n], **ch)
        return out


def apply_dynamics(spec: str | DynamicsSpec | Mapping[int, DriveModel] | None,
                   models: Mapping[int, DriveModel]) -> dict[int, DriveModel]:
    """`models` changed by a SPEC (text or parsed), or replaced per node by a node → DriveModel map."""
    if spec is None:
        return dict(models)
    if isinstance(spec, Mapping):
        return {n: spec.get(n, m) for n, m in models.items()}
    parsed = spec if isinstance(spec, DynamicsSpec) else DynamicsSpec.parse(spec)
    return parsed.apply(models)


__all__ = ["DynamicsGroup", "DynamicsSpec", "apply_dynamics"]
