"""CAN bus budget of one SYNC cycle: bits per cycle from the PDO maps, load at the bitrate.

Before the drives are read the maps are the default ones (what the remap writes); once configured, the
start-up checks again with each node's own layout (`layouts`): a vendor's fixed maps may be longer.

Standard 11-bit frames take 47 + 8·n bits (n data bytes), plus up to ⌊(34 + 8·n − 1)/4⌋ stuff bits in
the worst case (a 6-byte PDO: 95 / 115 bits). Refused above 80 % worst case on a real bus, naming where
the SYNC period and the bitrate came from; on python-can `virtual` (no wire) only reported, with a
one-line warning above 100 % (benchmarks run there on purpose).

Drives on several buses (`buses:`, bridge/buslinks.py): each bus has its own budget, from its own drives,
its bitrate, and the SYNC and the master's heartbeat it carries as every bus does; each is gated alone.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from bridge.buslinks import BusLink, links_of
from bridge.errors import UserError
from drivers.pdo import RPDO1_MAP, TPDO1_MAP, TPDO1_TYPE, TPDO2_MAP, TPDO2_TYPE, NodeLayout, default_layout, frame_bits

if TYPE_CHECKING:
    from bridge.config import Config

MAX_LOAD_REAL_BUS = 0.80          # worst-case fraction refused above on a real bus
WARN_LOAD_VIRTUAL = 1.0           # worst-case fraction a virtual bus warns above (a real one would refuse)
HEARTBEAT_BYTES = 1               # NMT state byte
SYNC_BYTES = 0                    # SYNC without counter


def pdo_bytes(mapping: tuple[tuple[int, int, int], ...]) -> int:
    """Data bytes of a PDO from its map entries (index, sub, bits)."""
    bits = sum(e[2] for e in mapping)
    return (bits + 7) // 8


@dataclass(frozen=True)
class BusLoad:
    """Traffic of one SYNC cycle on one bus and the fraction of the bitrate it uses.

    `fraction`/`cycle_time_s` are nominal (no stuff bits); the `_worst` fields add worst-case bit
    stuffing. Cycle figures count SYNC + PDOs (TPDO2 averaged over its transmission type);
    the fractions also include the heartbeats averaged per cycle.
    """

    bitrate: int                    # bit/s
    sync_period_s: float
    nodes: int
    frames_per_cycle: float         # average, heartbeats included
    cycle_bits: float               # SYNC + RPDOs + TPDOs per cycle, nominal (average)
    cycle_bits_worst: float
    heartbeat_bits: float           # heartbeats averaged per cycle, nominal
    heartbeat_bits_worst: float
    peak_cycle_bits: float          # the cycle where every TPDO fires (TPDO2 on its n-th SYNC), nominal
    peak_cycle_bits_worst: float
    pdo_frame_bits: dict[str, tuple[int, int]]   # name → (nominal, worst-case) bits of one frame
    virtual: bool = False           # computed for a bus without a real bitrate (python-can virtual)
    link: str = ""                  # the bus's name where the drives are on several (else "")
    buses: tuple[BusLoad, ...] = ()  # every bus's load where there are several (this one the busiest)

    @property
    def cycle_time_s(self) -> float:
        """Bus time of one average cycle's SYNC + PDOs, nominal (s)."""
        return self.cycle_bits / self.bitrate

    @property
    def cycle_time_worst_s(self) -> float:
        """Bus time of one average cycle's SYNC + PDOs with worst-case stuffing (s)."""
        return self.cycle_bits_worst / self.bitrate

    @property
    def peak_cycle_time_worst_s(self) -> float:
        """Bus time of the busiest cycle (all TPDOs due), worst-case stuffing (s)."""
        return self.peak_cycle_bits_worst / self.bitrate

    @property
    def fraction(self) -> float:
        """Nominal share of the bus (0..1+) used by the cycle and the heartbeats."""
        return (self.cycle_bits + self.heartbeat_bits) / (self.bitrate * self.sync_period_s)

    @property
    def fraction_worst(self) -> float:
        """Worst-case (full bit stuffing) share of the bus: the figure the 80 % gate uses."""
        return (self.cycle_bits_worst + self.heartbeat_bits_worst) / (self.bitrate * self.sync_period_s)

    def describe(self) -> str:
        """One line: load range, bus time per cycle, bitrate and SYNC period; each bus's where there are several."""
        note = " (virtual bus: load the same traffic would put on this bitrate)" if self.virtual else ""
        if self.buses:
            return f"{len(self.buses)} buses: " + "; ".join(
                f"{b.link} {100 * b.fraction:.1f}-{100 * b.fraction_worst:.1f} % ({b.cycle_time_s * 1e3:.2f}-"
                f"{b.cycle_time_worst_s * 1e3:.2f} ms, {b.nodes} drives, {b.bitrate / 1e6:g} Mbit/s)"
                for b in self.buses) + f" per {self.sync_period_s * 1e3:g} ms SYNC cycle{note}"
        return (f"bus load {100 * self.fraction:.1f}-{100 * self.fraction_worst:.1f} % "
                f"({self.cycle_time_s * 1e3:.2f}-{self.cycle_time_worst_s * 1e3:.2f} ms of bus time per "
                f"{self.sync_period_s * 1e3:g} ms SYNC cycle, {self.nodes} drives, "
                f"{self.bitrate / 1e6:g} Mbit/s){note}")


def _period(cfg: Config, sync_period_s: float | None) -> float:
    if sync_period_s is None:
        return float(cfg.bus["sync_period_ms"]) / 1e3
    p = float(sync_period_s)
    if not (math.isfinite(p) and p > 0):
        raise UserError(f"SYNC period: expected a positive number of seconds, got {sync_period_s!r}", 2)
    return p


def _bits(data_bytes: int) -> tuple[int, int]:
    return frame_bits(data_bytes), frame_bits(data_bytes, worst_case=True)


def _pdo_traffic(layouts: Sequence[NodeLayout] | None, n: int) -> list[tuple[str, int, float]]:
    """(role, data bytes, transmission type) of every cyclic PDO of the bus, one per node and role:
    from each node's layout (the maps the drives run on, read back or written) or, without them, the
    default maps for `n` nodes. Type 1..240: every type-th SYNC."""
    if layouts is None:
        return [("RPDO1", pdo_bytes(RPDO1_MAP), 1), ("TPDO1", pdo_bytes(TPDO1_MAP), TPDO1_TYPE),
                ("TPDO2", pdo_bytes(TPDO2_MAP), TPDO2_TYPE)] * n
    out: list[tuple[str, int, float]] = []
    for lay in layouts:
        out += [("RPDO1", pdo_bytes(lay.rpdo.entries), 1),
                ("TPDO1", pdo_bytes(lay.tpdo.entries), max(1, min(lay.tpdo.trans_type, 240)))]
        if lay.aux is not None:
            out.append(("TPDO2", pdo_bytes(lay.aux.entries), max(1, min(lay.aux.trans_type, 240))))
        if lay.decel is not None:     # the quick-stop deceleration, every SYNC
            out.append(("RPDO2", pdo_bytes(lay.decel.entries), 1))
    return out


def bus_load(cfg: Config, *, sync_period_s: float | None = None,
             layouts: Mapping[int, NodeLayout] | None = None, link: BusLink | None = None) -> BusLoad:
    """The bus budget of the configured drives at cfg.bus.bitrate and the SYNC period (default
    cfg.bus.sync_period_ms): from each node's PDO layout where given (`layouts`, the maps the master
    configured or read back: a vendor's fixed maps may be longer; a node it lacks on the default ones),
    else from the default maps. With `link`, of that bus only: its drives, its bitrate."""
    period = _period(cfg, sync_period_s)
    bitrate = int(cfg.bus["bitrate"]) if link is None else link.bitrate
    nodes = cfg.nodes if link is None else list(link.nodes)
    n = len(nodes)
    decel = cfg.quick_stop_per_cycle   # before configure: RPDO2 on every drive
    traffic = _pdo_traffic([(layouts or {}).get(x) or default_layout(x, decel) for x in nodes], n)
    fb: dict[str, tuple[int, int]] = {"SYNC": _bits(SYNC_BYTES), "heartbeat": _bits(HEARTBEAT_BYTES)}
    for role, size, _ in traffic:     # one frame of each role (the longest, where layouts differ)
        fb[role] = max(fb.get(role, (0, 0)), _bits(size))
    sync = fb["SYNC"]
    per_cycle = [sync[w] + sum(_bits(size)[w] / tt for _, size, tt in traffic) for w in (0, 1)]
    peak = [sync[w] + sum(_bits(size)[w] for _, size, _ in traffic) for w in (0, 1)]
    # heartbeats: every drive at drives.heartbeat_ms, the master at bus.master_heartbeat_ms
    hb_per_cycle = n * period / (cfg.drives["heartbeat_ms"] / 1e3) + period / (cfg.bus["master_heartbeat_ms"] / 1e3)
    return BusLoad(
        bitrate=bitrate, sync_period_s=period, nodes=n,
        frames_per_cycle=1.0 + sum(1.0 / tt for _, _, tt in traffic) + hb_per_cycle,
        cycle_bits=per_cycle[0], cycle_bits_worst=per_cycle[1],
        heartbeat_bits=hb_per_cycle * fb["heartbeat"][0], heartbeat_bits_worst=hb_per_cycle * fb["heartbeat"][1],
        peak_cycle_bits=peak[0], peak_cycle_bits_worst=peak[1],
        pdo_frame_bits=fb, virtual=str(cfg.bus.get("interface", "virtual") if link is None
                                       else link.interface) == "virtual",
        link="" if link is None else link.name,
    )


def bus_loads(cfg: Config, *, sync_period_s: float | None = None,
              layouts: Mapping[int, NodeLayout] | None = None) -> tuple[BusLoad, ...]:
    """`bus_load` of every bus the drives are on (one on a single bus)."""
    links = links_of(cfg)
    if len(links) == 1:
        return (bus_load(cfg, sync_period_s=sync_period_s, layouts=layouts),)
    return tuple(bus_load(cfg, sync_period_s=sync_period_s, layouts=layouts, link=x) for x in links)


def load_warning(load: BusLoad, period_from: str = "--sync-ms", bitrate_from: str = "bus.bitrate") -> str | None:
    """The one-line warning of a virtual bus whose worst-case load is above 100 % (None otherwise):
    it goes on, but a real bus would refuse the same traffic."""
    if not load.virtual or load.fraction_worst <= WARN_LOAD_VIRTUAL:
        return None
    return (f"warning: bus load {100 * load.fraction_worst:.0f} % (worst case; {100 * load.fraction:.0f} % nominal) "
            f"at a {load.sync_period_s * 1e3:g} ms SYNC ({period_from}) and {load.bitrate} bit/s ({bitrate_from}) "
            f"is above 100 %: a real bus would refuse it; going on, the bus is virtual")


def check_bus_load(cfg: Config, *, real_bus: bool, sync_period_s: float | None = None,
                   period_from: str = "--sync-ms", bitrate_from: str = "bus.bitrate",
                   layouts: Mapping[int, NodeLayout] | None = None) -> BusLoad:
    """`bus_load`, refused with UserError (exit 2) on a real bus above 80 % worst case, or when the
    busiest cycle (every TPDO due) does not fit in one SYNC period; on a virtual bus it is only
    reported (`load_warning`). `period_from`, `bitrate_from`: where the two came from, for the message."""
    loads = [replace(x, virtual=not real_bus)
             for x in bus_loads(cfg, sync_period_s=sync_period_s, layouts=layouts)]
    if real_bus:
        for x in loads:
            _gate(x, period_from, bitrate_from)
    busiest = max(loads, key=lambda x: x.fraction_worst)
    return busiest if len(loads) == 1 else replace(busiest, buses=tuple(loads))


def _gate(load: BusLoad, period_from: str, bitrate_from: str) -> None:
    """Refuse one real bus's load above the limit, or a busiest cycle longer than the period."""
    if load.fraction_worst > MAX_LOAD_REAL_BUS or load.peak_cycle_time_worst_s > load.sync_period_s:
        why = (f"bus load {100 * load.fraction_worst:.0f} % (worst case; {100 * load.fraction:.0f} % nominal) "
               f"is above the {100 * MAX_LOAD_REAL_BUS:.0f} % limit"
               if load.fraction_worst > MAX_LOAD_REAL_BUS else
               f"the busiest cycle (all TPDOs due) needs {load.peak_cycle_time_worst_s * 1e3:.2f} ms of bus time "
               f"(worst case), more than the period")
        on = f" on {load.link}" if load.link else ""
        raise UserError(
            f"{why}{on} at a {load.sync_period_s * 1e3:g} ms SYNC ({period_from}) for {load.nodes} drives at "
            f"{load.bitrate / 1e6:g} Mbit/s ({bitrate_from}): {_remedy(load)}", 2)


def _remedy(load: BusLoad) -> str:
    """What would fit: the shortest SYNC period that keeps the worst case within the limit (the heartbeats
    do not scale with it), or a higher bitrate where the heartbeats alone are past the limit."""
    hb_rate = load.heartbeat_bits_worst / load.sync_period_s
    room = MAX_LOAD_REAL_BUS * load.bitrate - hb_rate
    if room <= 0:
        return (f"the heartbeats alone need {100 * hb_rate / load.bitrate:.0f} % of it: use a higher bitrate "
                f"or split the drives over more buses")
    min_period = max(load.cycle_bits_worst / room, load.peak_cycle_time_worst_s)
    return (f"use a SYNC period of at least {math.ceil(min_period * 1e4) / 10:g} ms (--sync-ms), a higher bitrate "
            f"or split the drives over more buses")
