"""Helpers shared by the tests/test_master_*.py files: settings from the shipped YAML, a tiny TPDO responder."""
from __future__ import annotations

import uuid
from pathlib import Path

import yaml

from drivers.settings import MasterSettings
from drivers.sim.echo import EchoResponder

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


Responder = EchoResponder   # the tests' name for the shared echo responder (drivers/sim/echo.py)
