"""The robot's CAN buses: which drives sit on which link.

One bus carries 16 drives at a 10 ms SYNC with room to spare; a shorter period or more drives need the
drives split over several buses, each a link of its own (an adapter channel, its own bitrate). The
YAML says so in `buses:`, a list of links:

    buses:
      - {interface: socketcan, channel: can0, nodes: "1-8"}
      - {interface: socketcan, channel: can1, bitrate: 1000000, nodes: [9, 10, 11, 12, 13, 14, 15, 16]}

- `nodes`: a list of node ids, or a text of ids and ranges (`"1-8"`, `"1-4, 9-12"`). Every drive of
  `carriages.rope_of_node` is on exactly one link, and a link names no other node.
- `bitrate`: optional, else `bus.bitrate`. `interface` and `channel` are required.
- The cycle's keys stay in `bus:` (`sync_period_ms`, `master_node_id`, `master_heartbeat_ms`,
  `missing_tpdo_limit`): one master, one SYNC period, on every link.
- A `bus:` with its own `interface`/`channel` means one bus, and then `buses:` is refused beside it.
  Without either, there is one bus with every drive, named by the command line or the environment.
"""
from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from drivers.protocol import node_span

#: the keys of one link (→ required)
LINK_KEYS: dict[str, bool] = {"interface": True, "channel": True, "bitrate": False, "nodes": True}
MAX_LINKS = 8
_RANGE = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*)?$")


@dataclass(frozen=True)
class BusLink:
    """One CAN bus of the robot: where it is (`interface`, `channel`; empty when the command line or the
    environment names it), its bitrate and the drives on it."""

    interface: str
    channel: str
    bitrate: int
    nodes: tuple[int, ...]

    @property
    def name(self) -> str:
        """`interface:channel`, as lines and errors print it."""
        return f"{self.interface}:{self.channel}"


def parse_nodes(value: Any, fail: Callable[[str], Exception], node_range: tuple[int, int]) -> tuple[int, ...]:
    """The node ids of `nodes:` (a list of ids, or a text of ids and ranges such as "1-4, 9-12"), in the
    order given; `fail(problem)` builds the error for the first bad item."""
    lo, hi = node_range
    if isinstance(value, str):
        ids: list[int] = []
        for part in value.split(","):
            m = _RANGE.match(part)
            if not m:
                raise fail(f"expected node ids and ranges such as \"1-8\" or \"1-4, 9-12\", got {part.strip()!r}")
            a, b = int(m.group(1)), int(m.group(2) or m.group(1))
            if a > b:
                raise fail(f"range {a}-{b} runs backwards")
            ids += range(a, b + 1)
    elif isinstance(value, (list, tuple)):
        ids = []
        for x in value:
            if isinstance(x, bool) or not isinstance(x, int):
                raise fail(f"node ids must be integers, got {x!r}")
            ids.append(x)
    else:
        raise fail(f"expected a list of node ids or a range text such as \"1-8\", got {type(value).__name__}")
    if not ids:
        raise fail("a link needs at least one drive")
    bad = [x for x in ids if not lo <= x <= hi]
    if bad:
        raise fail(f"node id {bad[0]} is outside {lo}..{hi}")
    twice = sorted({x for x in ids if ids.count(x) > 1})
    if twice:
        raise fail(f"node {twice[0]} is named twice")
    return tuple(ids)


def check_cover(links: Sequence[BusLink], drives: Iterable[int],
                fail: Callable[[int | None, str], Exception]) -> None:
    """Every drive on exactly one link and no link naming another node; `fail(link index or None for
    the whole list, problem)`."""
    drives = sorted(drives)
    seen: dict[int, int] = {}
    for i, link in enumerate(links):
        for node in link.nodes:
            if node not in drives:
                raise fail(i, f"node {node} is not a drive (carriages.rope_of_node has {node_span(drives)})")
            if node in seen:
                raise fail(i, f"node {node} is on {links[seen[node]].name} too: a drive is on one bus")
            seen[node] = i
    missing = [x for x in drives if x not in seen]
    if missing:
        raise fail(None, f"node{'s' if len(missing) > 1 else ''} {node_span(missing)} on no bus: every "
                                   f"drive needs a link")
    names = [(x.interface, x.channel) for x in links]
    for i, key in enumerate(names):
        if key in names[:i]:
            raise fail(i, f"{links[i].name} is named twice: each link is its own channel")


def links_of(cfg: Any) -> tuple[BusLink, ...]:
    """The robot's links: those of `buses:`, else one link with every drive on `bus:`'s interface and
    channel (empty when the command line or the environment names them)."""
    if cfg.buses:
        return tuple(BusLink(str(b["interface"]), str(b["channel"]), int(b["bitrate"]), tuple(b["nodes"]))
                     for b in cfg.buses)
    bus: Mapping[str, Any] = cfg.bus
    return (BusLink(str(bus.get("interface", "")), str(bus.get("channel", "")), int(bus["bitrate"]),
                    tuple(cfg.nodes)),)


def split_evenly(nodes: Sequence[int], n: int) -> list[tuple[int, ...]]:
    """`nodes` in `n` consecutive groups as even as they go (the demo's `--buses N`): ropes stay whole
    where the count allows, since a rope's two carriages are consecutive nodes."""
    if not 1 <= n <= min(MAX_LINKS, len(nodes)):
        raise ValueError(f"{n} buses for {len(nodes)} drives: expected 1 to {min(MAX_LINKS, len(nodes))}")
    size, extra = divmod(len(nodes), n)
    out, at = [], 0
    for i in range(n):
        k = size + (1 if i < extra else 0)
        out.append(tuple(nodes[at:at + k]))
        at += k
    return out
