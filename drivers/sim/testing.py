"""A deterministic test rig: simulated drives on a python-can virtual bus, a stepped clock and a
bare 'master' bus to send raw frames and collect the answers (no threads)."""
from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import can

from drivers import protocol as p
from drivers.closing import Closing
from drivers.events import SteppedClock
from drivers.sim.dynamics import DynamicsSpec
from drivers.sim.network import SimNetwork
from drivers.sim.slave import SimDrive, SimDriveParams, drive_params_from_mm

_channel_ids = itertools.count()

# the skatebot carriage numbers (config/skatebot.yaml carriages.defaults), in counts
COUNTS_PER_MM = 131072 / 10.0


def default_params(nodes: Iterable[int] = range(1, 17), *, dynamics: str | None = None,
                   **kw: object) -> dict[int, SimDriveParams]:
    """Drive params of the skatebot carriages (lead 10 mm, 131072 counts/rev, 250 mm/s, 5000 mm/s², τ 20 ms,
    delay 0, linear, no feed-forward); `dynamics` a `cdpr sim --dynamics` SPEC (drivers/sim/dynamics.py);
    `vendor="other"` (passed on to drive_params_from_mm) the second drive type, with fixed PDO maps."""
    args: dict[str, Any] = dict(counts_per_mm=COUNTS_PER_MM, max_speed_mm_s=250.0, max_accel_mm_s2=5000.0,
                                lag_s=0.02)
    args.update(kw)
    params = drive_params_from_mm(list(nodes), **args)
    if dynamics is not None:
        models = DynamicsSpec.parse(dynamics).apply({n: prm.model for n, prm in params.items()})
        for n, prm in params.items():
            prm.with_model(models[n])
    return params


class Rig(Closing):
    """Drives + master bus on a fresh virtual channel. `sync()` sends SYNC and returns the frames
    the drives answered; `send`/`frames` for anything else; `step(dt)` moves the clock. `params` as
    SimNetwork takes them: node → params, or (node id, params) pairs (drives sharing an id: LSS)."""

    def __init__(self, params: Mapping[int, SimDriveParams] | Sequence[tuple[int, SimDriveParams]] | None = None, *,
                 sync_period: float = 0.01,
                 channel: str | None = None) -> None:
        self.channel = channel or f"rig-{next(_channel_ids)}"
        self.clock = SteppedClock(100.0)
        self.sim_bus = can.Bus(interface="virtual", channel=self.channel)
        self.master = can.Bus(interface="virtual", channel=self.channel)
        self.events: list[tuple[int, str, str]] = []
        self.net = SimNetwork(self.sim_bus, params or default_params(), clock=self.clock,
                              on_event=lambda n, k, t: self.events.append((n, k, t)))
        self.sync_period = sync_period

    @property
    def drives(self) -> dict[int, SimDrive]:
        """node -> SimDrive."""
        return self.net.drives

    def send(self, cob_id: int, data: bytes) -> None:
        """Send one frame from the master side and let the drives process it."""
        self.master.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
        self.net.poll()

    def frames(self) -> list[tuple[int, bytes]]:
        """Everything the drives sent since the last call."""
        out = []
        while (msg := self.master.recv(0)) is not None:
            out.append((msg.arbitration_id, bytes(msg.data)))
        return out

    def nmt(self, command: int, node: int = 0) -> None:
        """Send an NMT command."""
        self.send(p.NMT_COB_ID, p.encode_nmt(command, node))

    def step(self, dt: float) -> None:
        """Advance the clock and run the drives' timers."""
        self.net.step(dt)

    def sync(self, rpdos: Mapping[int, tuple[int, int]] | None = None) -> list[tuple[int, bytes]]:
        """One cycle: RPDO1 (controlword, target) per node, SYNC, clock += period; returns replies."""
        for node, (cw, target) in (rpdos or {}).items():
            self.master.send(can.Message(arbitration_id=p.rpdo_cob_id(1, node), data=p.pack_rpdo1(cw, target),
                                         is_extended_id=False))
        self.master.send(can.Message(arbitration_id=p.SYNC_COB_ID, data=b"", is_extended_id=False))
        self.net.step(self.sync_period)
        return self.frames()

    def tpdo1(self, frames: list[tuple[int, bytes]]) -> dict[int, tuple[int, int]]:
        """node -> (statusword, position) of the TPDO1s among `frames`."""
        out = {}
        for cob, data in frames:
            kind, node = p.classify(cob)
            if kind == p.Kind.TPDO1:
                out[node] = p.unpack_tpdo1(data)
        return out

    def close(self) -> None:
        """Stop and shut both buses down."""
        self.net.stop()
        self.sim_bus.shutdown()
        self.master.shutdown()
