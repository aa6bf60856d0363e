"""The embedded simulator rig of `cdpr demo` and of the tests: 16 simulated drives on python-can
`virtual`, built from the robot YAML, parked at a known pose with their home marks there.

Two modes: `threaded` (the demo: SimNetwork on its own thread and bus object, real time) and
`lockstep` (tests: no thread; every frame the master sends is processed by the drives at once and
one stepped clock drives both sides, so runs are deterministic and faster than real time).
`FlakyBus` injects CAN send failures for the fault tests.
"""
from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import can
import numpy as np

from bridge.buslinks import split_evenly
from bridge.buslog import LoggedBus
from bridge.canlog import CanLogWriter
from bridge.config import Config
from bridge.homing import home_offsets_counts, home_positions_mm
from drivers.busgroup import BusGroup
from drivers.busproxy import ProxyBus
from drivers.closing import Closing
from drivers.drive_model import DriveModel
from drivers.events import MonotonicClock, SteppedClock
from drivers.sim import SimNetwork, drive_params_from_mm
from drivers.sim.dynamics import apply_dynamics
from drivers.sim.objects import scaling_defaults

_channels = itertools.count()


class LockstepBus(ProxyBus):
    """Master-side bus that lets the in-process drives handle every frame the moment it is sent."""

    def __init__(self, inner: can.BusABC, net: SimNetwork) -> None:
        super().__init__(inner)
        self.net = net
        self._last_tick: float | None = None

    def _pump(self) -> None:
        self.net.poll()
        now = self.net.clock()
        if now != self._last_tick:
            self._last_tick = now
            self.net.tick()
            self.net.poll()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send, then let the drives react (they answer into our receive queue)."""
        self.inner.send(msg, timeout)
        self._pump()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """What the drives sent so far (never waits: the drives have already answered)."""
        self._pump()
        return self.inner.recv(0.0), True


class FlakyBus(ProxyBus):
    """A bus whose sends fail (can.CanOperationError) while `failing` is set: the 'CAN send failure'
    trigger (transmit queue full / bus-off on a real interface).

    With an `owner` (a ProxyBus, e.g. the LoggedBus) it puts itself into the owner's chain only while
    failing, so a healthy run pays nothing for it. It never shuts its inner bus down: the owner does."""

    def __init__(self, inner: can.BusABC, owner: ProxyBus | None = None) -> None:
        super().__init__(inner, owns_inner=False)
        self._failing = False
        self.refused = 0
        self.owner = owner

    @property
    def failing(self) -> bool:
        """True while sends are refused."""
        return self._failing

    @failing.setter
    def failing(self, value: bool) -> None:
        self._failing = bool(value)
        if self.owner is not None:
            self.owner.inner = self if self._failing else self.inner

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Refuse while failing, else pass on."""
        if self._failing:
            self.refused += 1
            raise can.CanOperationError("transmit buffer full (injected)")
        self.inner.send(msg, timeout)


def _structure(model: DriveModel) -> dict[str, object]:
    """A DriveModel as drive_params_from_mm override keys."""
    return {"lag_s": model.lag_s, "delay_periods": model.delay_periods, "interpolation": model.interpolation,
            "velocity_feed_forward": model.velocity_feed_forward}


def split_over_buses(cfg: Config, n: int, channel: str) -> Config:
    """`cfg` with its drives split over `n` python-can virtual buses, `channel`-1 … `channel`-n, in even runs
    of consecutive nodes (`cdpr demo --buses N`; SimRig gives its drives the same channels). n = 1: `cfg`."""
    if n == 1:
        return cfg
    groups = split_evenly(cfg.nodes, n)
    buses = tuple({"interface": "virtual", "channel": f"{channel}-{i + 1}", "bitrate": int(cfg.bus["bitrate"]),
                   "nodes": list(g)} for i, g in enumerate(groups))
    return dataclasses.replace(cfg, buses=buses)


class SimRig(Closing):
    """16 simulated drives + the master's bus object on one fresh virtual channel (see module doc).

    `bus` is what the Master gets (logged into `can_log` if given); `clock` is the clock to give
    the Master and the cycle; `home_offsets` (counts) are the config's (bridge.homing). `dynamics`
    gives the drives a CSP response other than the YAML's: a `cdpr sim --dynamics` SPEC or a
    node → DriveModel map (drivers/sim/dynamics.py); `models` is what they got. `vendor` = the drive
    type (`cdpr sim --vendor`): 'cdpr' takes the YAML's identity, 'other' is a second vendor's drive
    with its own identity and fixed PDO maps (its EDS: tests/data/other_vendor.eds). `links`: the node ids
    of each bus, for drives split over several virtual channels (`channel`-1, `channel`-2, …), the
    master's and the drives' side each a BusGroup (drivers/busgroup.py); None = `cfg.buses`'s (on their
    channels where they are virtual), else one bus.
    """

    def __init__(self, cfg: Config, *, mode: str = "lockstep", channel: str | None = None,
                 park_pose: np.ndarray | None = None, can_log: CanLogWriter | None = None,
                 dynamics: str | Mapping[int, DriveModel] | None = None, vendor: str = "cdpr",
                 links: Sequence[Sequence[int]] | None = None) -> None:
        if mode not in ("lockstep", "threaded"):
            raise ValueError(f"SimRig mode must be 'lockstep' or 'threaded', got {mode!r}")

        self.cfg = cfg
        self.mode = mode
        self.channel = channel or f"cdpr-rig-{next(_channels)}"
        # the drives power up with the platform at the park pose (default: the home pose, where
        # homing method 35 then gives each carriage its home offset)
        park = home_positions_mm(cfg, park_pose)
        self.park_mm = park
        self.home_offsets = home_offsets_counts(cfg)
        d = cfg.carriage_list[0]
        self.models = apply_dynamics(dynamics, {c.node: c.drive for c in cfg.carriage_list})
        overrides = {c.node: {"travel_mm": c.travel_mm, "max_speed_mm_s": c.max_speed_mm_s,
                              "max_accel_mm_s2": c.max_accel_mm_s2, **_structure(self.models[c.node]),
                              "counts_per_mm": c.counts_per_mm, "initial_mm": float(park[j])}
                     for j, c in enumerate(cfg.carriage_list)}
        ident = cfg.drives.get("expect_identity", {}) if vendor == "cdpr" else {}
        params = drive_params_from_mm(cfg.nodes, counts_per_mm=d.counts_per_mm, max_speed_mm_s=d.max_speed_mm_s,
                                      max_accel_mm_s2=d.max_accel_mm_s2, lag_s=d.lag_s, overrides=overrides,
                                      vendor_id=ident.get("vendor_id"), product_code=ident.get("product_code"),
                                      vendor=vendor)
        for c in cfg.carriage_list:   # polarity and factor group as the YAML expects them (drivers/scaling.py)
            params[c.node].extra_defaults.update(scaling_defaults(c.counts_per_rev, c.polarity))
        if mode == "threaded":
            # the simulator shares the host's CPUs with everything else: its SYNC-loss watchdog (0x2000)
            # allows 10 periods instead of 3, so a host stall does not read as a dead master
            for prm in params.values():
                prm.extra_defaults[(0x2000, 0)] = 10
        named: list[str] = []
        if links is None and cfg.buses:
            links = [tuple(b["nodes"]) for b in cfg.buses]
            if all(b["interface"] == "virtual" for b in cfg.buses):   # the YAML's own virtual channels
                named = [str(b["channel"]) for b in cfg.buses]
        self.links = [tuple(x) for x in links] if links and len(links) > 1 else [tuple(cfg.nodes)]
        self.channels = [self.channel] if len(self.links) == 1 else \
            named or [f"{self.channel}-{i + 1}" for i in range(len(self.links))]
        self.sim_bus = self._side()
        self.master_bus = self._side()
        if mode == "lockstep":
            self.clock: Any = SteppedClock(1000.0)   # one stepped clock for master and drives
            self.net = SimNetwork(self.sim_bus, params, clock=self.clock, boot=False, segments=self._segments())
            base: Any = LockstepBus(self.master_bus, self.net)
        else:
            self.clock = MonotonicClock()
            self.net = SimNetwork(self.sim_bus, params, boot=False, segments=self._segments())
            base = self.master_bus
        self.bus = LoggedBus(base, can_log)
        self.flaky = FlakyBus(base, owner=self.bus)
        self._started = False

    def start(self, rt_priority: int = 0, answer_budget_s: float | None = None) -> None:
        """Power the drives up (each sends its boot-up); threaded mode starts the simulator thread
        (SCHED_FIFO at `rt_priority` if permitted: `net.rt_status` says what it got). With
        `answer_budget_s` (the master's TPDO deadline) the simulator counts its SYNCs answered later than
        that (`net.answers`): on a busy host that, not a drive, is what a stop on missing TPDOs means."""
        if self._started:
            return
        self._started = True
        self.net.boot()  # before the simulator thread: its timers must never see a drive half booted
        if self.mode == "threaded":
            self.net.answers.budget_s = answer_budget_s
            self.net.start(rt_priority)

    def _side(self) -> can.BusABC:
        """One side's bus object: the rig's virtual channel, or a BusGroup over its channels."""
        if len(self.channels) == 1:
            return can.Bus(interface="virtual", channel=self.channel)
        return BusGroup([can.Bus(interface="virtual", channel=c) for c in self.channels], self.channels,
                        self.links)

    def _segments(self) -> dict[str, tuple[int, ...]] | None:
        """The drives' side of a rig on several buses: channel → its node ids (SimNetwork); None on one bus."""
        return None if len(self.channels) == 1 else dict(zip(self.channels, self.links, strict=True))

    def other_bus(self) -> can.BusABC:
        """A further bus object on the rig's channel or channels (a second master, a sniffer)."""
        return self._side()

    def close(self) -> None:
        """Stop the simulator thread and shut both bus objects down."""
        self.net.stop()
        self.sim_bus.shutdown()
        self.master_bus.shutdown()


def run_on_rig(cfg: Config, trajectory: Any, *, mode: str = "lockstep", period_s: float = 0.01,
               hooks: list[Any] | None = None, rig_hooks: list[Any] | None = None,
               can_log: CanLogWriter | None = None, telemetry: Any = None, stop_after_s: float | None = None,
               handle_signals: bool = True, rt_priority: int = 0,
               dynamics: str | Mapping[int, DriveModel] | None = None,
               vendor: str = "cdpr", feed_forward: bool = True,
               links: Sequence[Sequence[int]] | None = None) -> tuple[Any, SimRig, list[str]]:
    """One Session on a fresh SimRig (tests, bench): returns (SessionResult, rig, log lines).

    `dynamics`: the drives' CSP response, if not the YAML's (SimRig); the session models the YAML's.
    `links`: the node ids of each bus, for drives on more than one (SimRig).
    `vendor`: the simulated drive type (SimRig). `feed_forward` False sends the path as is (Session).
    `rig_hooks` are called as hook(rig, runner, cycle) at the start of every cycle (fault injection).
    `rt_priority`: SCHED_FIFO for the cycle and (threaded) simulator threads, if permitted (0 = off).
    The rig is closed on return; its drives stay readable (`rig.net.drives`).
    """
    from bridge.assembly import master_settings
    from bridge.session import Session

    lines: list[str] = []
    rig = SimRig(cfg, mode=mode, can_log=can_log, dynamics=dynamics, vendor=vendor, links=links)
    all_hooks = list(hooks or [])
    for h in rig_hooks or []:
        all_hooks.append(lambda runner, k, h=h: h(rig, runner, k))
    try:
        rig.start(rt_priority, master_settings(cfg, period_s).tpdo_deadline_s)
        sess = Session(cfg, rig.bus, period_s=period_s, clock=rig.clock, home_offsets=rig.home_offsets,
                       telemetry=telemetry, hooks=all_hooks, log=lines.append, handle_signals=handle_signals,
                       rt_priority=rt_priority, feed_forward=feed_forward)
        result = sess.run(trajectory, stop_after_s=stop_after_s)
        lines.extend(result.messages)
        if rig.net.answers.late:
            lines.append(f"simulated drives: {rig.net.answers.describe()}")
        if result.reason is not None:
            lines.append(f"stopped: {result.reason}")
        return result, rig, lines
    finally:
        rig.close()
