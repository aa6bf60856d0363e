"""Helpers shared by the tests/test_master_*.py files: settings from the shipped YAML, a tiny TPDO responder."""
from __future__ import annotations

import threading
import uuid
from pathlib import Path

import can
import yaml

from drivers.pdo import RPDO1, TPDO1, TPDO2
from drivers.settings import MasterSettings

ROOT = Path(__file__).resolve().parents[1]
NODES = tuple(range(1, 17))
COUNTS_PER_MM = 131072 / 10.0
LIMITS = {n: (0, int(400 * COUNTS_PER_MM)) for n in NODES}


def yaml_sections(name: str = "skatebot.yaml") -> tuple[dict, dict]:
    """The `bus` and `drives` sections of a shipped config, as plain dicts."""
    cfg = yaml.safe_load((ROOT / "config" / name).read_text())
    return cfg["bus"], cfg["drives"]


def settings(**bus_over) -> MasterSettings:
    """MasterSettings for 16 nodes from config/skatebot.yaml, with bus overrides."""
    bus, drives = yaml_sections()
    bus = {**bus, **bus_over}
    return MasterSettings.from_sections(bus, drives, NODES, LIMITS)


def channel() -> str:
    """A unique python-can virtual channel name."""
    return f"m-{uuid.uuid4().hex[:10]}"


class Responder:
    """A stand-in for 16 drives' PDO side: answers each SYNC with TPDO1 (statusword, position = last target)
    and TPDO2 every 10th SYNC; nodes in `silent` send nothing."""

    def __init__(self, ch: str, nodes=NODES, statusword: int = 0x0237, start: int = 1000) -> None:
        self.bus = can.Bus(interface="virtual", channel=ch)
        self.nodes = tuple(nodes)
        self.statusword = statusword
        self.pos = {n: start + n for n in self.nodes}
        self.silent: set[int] = set()
        self.syncs = 0
        self.rpdos = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(0.02)
            if m is None:
                continue
            aid = m.arbitration_id
            if 0x200 < aid <= 0x27F and len(m.data) == 6:
                self.rpdos += 1
                cw, tgt = RPDO1.unpack(m.data)
                if aid - 0x200 in self.pos:
                    self.pos[aid - 0x200] = tgt
            elif aid == 0x080:
                self.syncs += 1
                for n in self.nodes:
                    if n in self.silent:
                        continue
                    self.bus.send(can.Message(arbitration_id=0x180 + n, is_extended_id=False,
                                              data=TPDO1.pack(self.statusword, self.pos[n])))
                    if self.syncs % 10 == 0:
                        self.bus.send(can.Message(arbitration_id=0x280 + n, is_extended_id=False,
                                                  data=TPDO2.pack(n, -n)))

    def close(self) -> None:
        self._stop.set()
        self._t.join(1.0)
        self.bus.shutdown()
