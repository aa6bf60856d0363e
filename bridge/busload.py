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

import numpy as np

from bridge.buslinks import BusLink, links_of
from bridge.errors import UserError
from drivers.pdo import TPDO2_TYPE, NodeLayout, default_layout, frame_bits, phases, sync_starts

if TYPE_CHECKING:
    from bridge.config import Config

MAX_LOAD_REAL_BUS = 0.80          # worst-case fraction refused above on a real bus
WARN_LOAD_VIRTUAL = 1.0           # worst-case fraction a virtual bus warns above (a real one would refuse)
HEARTBEAT_BYTES = 1               # NMT state byte
SYNC_BYTES = 0                    # SYNC without counter
SYNC_COUNTER_BYTES = 1            # SYNC with the counter (TPDO2 spread over its cycles, drivers/pdo.py)
BUSIEST_TARGET = 0.60             # share of a period the busiest cycle may take (worst case): RPDO2 spread to meet it
DECEL_MAX_EVERY = 2               # RPDO2 spread over at most this many SYNCs (0x6085 one period old at most)


def pdo_bytes(mapping: tuple[tuple[int, int, int], ...]) -> int:
    """Data bytes of a PDO from its map entries (index, sub, bits)."""
    bits = sum(e[2] for e in mapping)
    return (bits + 7) // 8


@dataclass(frozen=True)
class BusLoad:
    """Traffic of one SYNC cycle on one bus and the fraction of the bitrate it uses.

    `fraction`/`cycle_time_s` are nominal (no stuff bits); the `_worst` fields add worst-case bit
    stuffing. Cycle figures count SYNC + PDOs (TPDO2 and a spread RPDO2 averaged over their periods);
    the fractions also include the heartbeats averaged per cycle. The busiest cycle is the SYNC with
    the most PDOs due: with TPDO2 spread by the SYNC counter, one drive in n sends it on any one SYNC.
    """

    bitrate: int                    # bit/s
    sync_period_s: float
    nodes: int
    frames_per_cycle: float         # average, heartbeats included
    cycle_bits: float               # SYNC + RPDOs + TPDOs per cycle, nominal (average)
    cycle_bits_worst: float
    heartbeat_bits: float           # heartbeats averaged per cycle, nominal
    heartbeat_bits_worst: float
    peak_cycle_bits: float          # the busiest cycle (the most TPDO2s and RPDO2s due on one SYNC), nominal
    peak_cycle_bits_worst: float
    pdo_frame_bits: dict[str, tuple[int, int]]   # name → (nominal, worst-case) bits of one frame
    virtual: bool = False           # computed for a bus without a real bitrate (python-can virtual)
    link: str = ""                  # the bus's name where the drives are on several (else "")
    buses: tuple[BusLoad, ...] = ()  # every bus's load where there are several (this one the busiest)
    decel_every: int = 1            # RPDO2 (0x6085) of a drive on one SYNC in this many

    @property
    def busiest_fraction_worst(self) -> float:
        """Share of the period the busiest cycle's SYNC and PDOs take, worst-case stuffing (the
        heartbeats, not tied to the SYNC, are in `fraction_worst` as their average)."""
        return self.peak_cycle_bits_worst / (self.bitrate * self.sync_period_s)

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
        """Bus time of the busiest cycle (SYNC and the PDOs due on it), worst-case stuffing (s)."""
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


def _pdo_traffic(layouts: Sequence[NodeLayout], every: int) -> list[tuple[str, int, int, int]]:
    """(role, data bytes, period in SYNCs, phase) of every cyclic PDO of one bus, from each node's layout
    (the maps the drives run on, read back or written, or the default ones before configure). A frame
    goes on the SYNCs c with (c − phase) mod period = 0: TPDO2 on its transmission type from its SYNC
    start value (drivers/pdo.py), RPDO2 (the quick-stop deceleration) on one SYNC in `every`, the k-th
    of the bus on phase k mod every."""
    out: list[tuple[str, int, int, int]] = []
    rank = phases([lay.node for lay in layouts if lay.decel is not None], every)
    for lay in layouts:
        out += [("RPDO1", pdo_bytes(lay.rpdo.entries), 1, 0),
                ("TPDO1", pdo_bytes(lay.tpdo.entries), max(1, min(lay.tpdo.trans_type, 240)), 0)]
        if lay.aux is not None:
            tt = max(1, min(lay.aux.trans_type, 240))
            out.append(("TPDO2", pdo_bytes(lay.aux.entries), tt, (lay.aux.sync_start - 1) % tt))
        if lay.decel is not None:
            out.append(("RPDO2", pdo_bytes(lay.decel.entries), every, rank[lay.node]))
    return out


def _busiest(traffic: Sequence[tuple[str, int, int, int]], sync: tuple[int, int]) -> list[float]:
    """Bits (nominal, worst case) of the busiest SYNC cycle: SYNC and the PDOs due on it, over one
    common period of the frames' own."""
    span = math.lcm(*(t[2] for t in traffic)) if traffic else 1
    span = min(span, 2400)
    per = np.zeros((span, 2))
    for _, size, every, phase in traffic:
        per[phase % every::every] += _bits(size)
    return [sync[w] + float(per[:, w].max()) for w in (0, 1)]


def _bus_layouts(cfg: Config, nodes: Sequence[int], layouts: Mapping[int, NodeLayout] | None) -> list[NodeLayout]:
    """Each node's layout, or before configure the default one with TPDO2 spread by the SYNC counter
    (as the master plans it where the drives take it)."""
    decel = cfg.quick_stop_per_cycle   # before configure: RPDO2 on every drive
    starts = sync_starts(nodes, TPDO2_TYPE)
    out = []
    for x in nodes:
        lay = (layouts or {}).get(x)
        if lay is None:
            lay = default_layout(x, decel)
            lay = replace(lay, aux=replace(lay.aux, sync_start=starts[x])) if lay.aux is not None else lay
        out.append(lay)
    return out


def bus_load(cfg: Config, *, sync_period_s: float | None = None,
             layouts: Mapping[int, NodeLayout] | None = None, link: BusLink | None = None,
             rpdo2_every: int | None = None) -> BusLoad:
    """The bus budget of the configured drives at cfg.bus.bitrate and the SYNC period (default
    cfg.bus.sync_period_ms): from each node's PDO layout where given (`layouts`, the maps the master
    configured or read back: a vendor's fixed maps may be longer; a node it lacks on the default ones),
    else from the default maps. With `link`, of that bus only: its drives, its bitrate. `rpdo2_every`:
    one RPDO2 per drive in that many SYNCs (default: as `decel_every` picks for this period)."""
    period = _period(cfg, sync_period_s)
    bitrate = int(cfg.bus["bitrate"]) if link is None else link.bitrate
    nodes = cfg.nodes if link is None else list(link.nodes)
    n = len(nodes)
    lays = _bus_layouts(cfg, nodes, layouts)
    every = rpdo2_every if rpdo2_every is not None else decel_every(cfg, sync_period_s=period, layouts=layouts)
    traffic = _pdo_traffic(lays, every)
    counted = any(lay.aux is not None and lay.aux.sync_start for lay in lays)
    fb: dict[str, tuple[int, int]] = {"SYNC": _bits(SYNC_COUNTER_BYTES if counted else SYNC_BYTES),
                                      "heartbeat": _bits(HEARTBEAT_BYTES)}
    for role, size, _, _ in traffic:     # one frame of each role (the longest, where layouts differ)
        fb[role] = max(fb.get(role, (0, 0)), _bits(size))
    sync = fb["SYNC"]
    per_cycle = [sync[w] + sum(_bits(size)[w] / tt for _, size, tt, _ in traffic) for w in (0, 1)]
    peak = _busiest(traffic, sync)
    # heartbeats: every drive at drives.heartbeat_ms, the master at bus.master_heartbeat_ms
    hb_per_cycle = n * period / (cfg.drives["heartbeat_ms"] / 1e3) + period / (cfg.bus["master_heartbeat_ms"] / 1e3)
    return BusLoad(
        bitrate=bitrate, sync_period_s=period, nodes=n,
        frames_per_cycle=1.0 + sum(1.0 / tt for _, _, tt, _ in traffic) + hb_per_cycle,
        cycle_bits=per_cycle[0], cycle_bits_worst=per_cycle[1],
        heartbeat_bits=hb_per_cycle * fb["heartbeat"][0], heartbeat_bits_worst=hb_per_cycle * fb["heartbeat"][1],
        peak_cycle_bits=peak[0], peak_cycle_bits_worst=peak[1],
        pdo_frame_bits=fb, virtual=str(cfg.bus.get("interface", "virtual") if link is None
                                       else link.interface) == "virtual",
        link="" if link is None else link.name, decel_every=every,
    )


def decel_every(cfg: Config, *, sync_period_s: float | None = None,
                layouts: Mapping[int, NodeLayout] | None = None) -> int:
    """How many SYNCs apart each drive's quick-stop deceleration RPDO2 goes (`drives.quick_stop_decel:
    per_cycle`): 1, or where the busiest cycle of a bus would take more than BUSIEST_TARGET of the period
    with RPDO2 on every SYNC, the fewest up to DECEL_MAX_EVERY that bring every bus within it. A spread
    0x6085 is older when a stop comes: measured on the demo stride at 4 ms on 2 buses, the ropes end
    0.09 mm from one pose with RPDO2 on every SYNC, 0.27 mm over 2 SYNCs and 1.33 mm over 3, so no more
    than 2; the pre-flight measures the stop with the spread the cycle uses (bridge/quickstop.py)."""
    period = _period(cfg, sync_period_s)
    if not cfg.quick_stop_per_cycle:
        return 1
    for every in range(1, DECEL_MAX_EVERY + 1):
        loads = [bus_load(cfg, sync_period_s=period, layouts=layouts, link=x, rpdo2_every=every)
                 for x in links_of(cfg)]
        if all(x.busiest_fraction_worst <= BUSIEST_TARGET + 1e-9 for x in loads):
            return every
    return DECEL_MAX_EVERY


def bus_loads(cfg: Config, *, sync_period_s: float | None = None,
              layouts: Mapping[int, NodeLayout] | None = None, rpdo2_every: int | None = None) -> tuple[BusLoad, ...]:
    """`bus_load` of every bus the drives are on (one on a single bus)."""
    links = links_of(cfg)
    if rpdo2_every is None:
        rpdo2_every = decel_every(cfg, sync_period_s=sync_period_s, layouts=layouts)
    if len(links) == 1:
        return (bus_load(cfg, sync_period_s=sync_period_s, layouts=layouts, rpdo2_every=rpdo2_every),)
    return tuple(bus_load(cfg, sync_period_s=sync_period_s, layouts=layouts, link=x, rpdo2_every=rpdo2_every)
                 for x in links)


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
                   layouts: Mapping[int, NodeLayout] | None = None, rpdo2_every: int | None = None) -> BusLoad:
    """`bus_load`, refused with UserError (exit 2) on a real bus above 80 % worst case, or when the
    busiest cycle does not fit in one SYNC period; on a virtual bus it is only reported
    (`load_warning`). `period_from`, `bitrate_from`: where the two came from, for the message."""
    loads = [replace(x, virtual=not real_bus)
             for x in bus_loads(cfg, sync_period_s=sync_period_s, layouts=layouts, rpdo2_every=rpdo2_every)]
    if real_bus:
        for x in loads:
            if _refused(x):
                _gate(x, period_from, bitrate_from, _shortest_period(cfg, x, layouts))
    busiest = max(loads, key=lambda x: x.fraction_worst)
    return busiest if len(loads) == 1 else replace(busiest, buses=tuple(loads))


def _refused(load: BusLoad) -> bool:
    """Whether a real bus refuses this load: above the limit, or a busiest cycle longer than the period."""
    return load.fraction_worst > MAX_LOAD_REAL_BUS or load.peak_cycle_time_worst_s > load.sync_period_s


def _gate(load: BusLoad, period_from: str, bitrate_from: str, remedy: str) -> None:
    """Refuse one real bus's load above the limit, or a busiest cycle longer than the period."""
    why = (f"bus load {100 * load.fraction_worst:.0f} % (worst case; {100 * load.fraction:.0f} % nominal) "
           f"is above the {100 * MAX_LOAD_REAL_BUS:.0f} % limit"
           if load.fraction_worst > MAX_LOAD_REAL_BUS else
           f"the busiest cycle needs {load.peak_cycle_time_worst_s * 1e3:.2f} ms of bus time "
           f"(worst case), more than the period")
    on = f" on {load.link}" if load.link else ""
    raise UserError(
        f"{why}{on} at a {load.sync_period_s * 1e3:g} ms SYNC ({period_from}) for {load.nodes} drives at "
        f"{load.bitrate / 1e6:g} Mbit/s ({bitrate_from}): {remedy}", 2)


def _shortest_period(cfg: Config, load: BusLoad, layouts: Mapping[int, NodeLayout] | None) -> str:
    """What would fit this bus: the shortest SYNC period (0.1 ms steps) the gate passes (the heartbeats
    do not scale with it; RPDO2 spread as `decel_every` picks at each), or a higher bitrate where the
    heartbeats alone are past the limit."""
    hb_rate = load.heartbeat_bits_worst / load.sync_period_s
    room = MAX_LOAD_REAL_BUS * load.bitrate - hb_rate
    if room <= 0:
        return (f"the heartbeats alone need {100 * hb_rate / load.bitrate:.0f} % of it: use a higher bitrate "
                f"or split the drives over more buses")
    link = next((x for x in links_of(cfg) if x.name == load.link), None) if load.link else None
    every_sync = bus_load(cfg, sync_period_s=load.sync_period_s, layouts=layouts, link=link, rpdo2_every=1)
    # RPDO2 on every SYNC passes from here on; spread RPDO2 may pass earlier, down to its own floor
    upper = max(every_sync.cycle_bits_worst / room, every_sync.peak_cycle_time_worst_s)
    lower = min(upper, max(load.cycle_bits_worst / room, load.peak_cycle_time_worst_s))
    tenths = math.ceil(lower * 1e4 - 1e-6)
    while tenths < math.ceil(upper * 1e4 - 1e-6):
        if not _refused(bus_load(cfg, sync_period_s=tenths / 1e4, layouts=layouts, link=link)):
            break
        tenths += 1
    return (f"use a SYNC period of at least {tenths / 10:g} ms (--sync-ms), a higher bitrate "
            f"or split the drives over more buses")


def decel_phases(cfg: Config, every: int) -> dict[int, int]:
    """{node: phase} of each drive's RPDO2 spread over `every` SYNCs, bus by bus (as the cycle sends them)."""
    out: dict[int, int] = {}
    for x in links_of(cfg):
        out.update(phases(list(x.nodes), every))
    return out
