"""The second simulated drive type in the tests: a robot YAML for 16 drives of the other vendor
(`cdpr sim --vendor other`): its identity in `drives.expect_identity`, its EDS (tests/data/other_vendor.eds,
written by tests/data/make_other_vendor_eds.py) as `drives.eds`, relative to the YAML's folder."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

from drivers.sim.objects import OTHER

ROOT = Path(__file__).resolve().parents[1]
EDS = ROOT / "tests" / "data" / OTHER.eds_file
CONFIG = ROOT / "config" / "skatebot.yaml"


def other_vendor_yaml(text: str, eds: str) -> str:
    """skatebot.yaml text with the other vendor's identity and `drives.eds: EDS` (line edits)."""
    text, n1 = re.subn(r"(?m)^(    vendor_id:\s*)0x[0-9A-Fa-f]+", rf"\g<1>0x{OTHER.vendor_id:08X}", text)
    text, n2 = re.subn(r"(?m)^(    product_code:\s*)0x[0-9A-Fa-f]+", rf"\g<1>0x{OTHER.product_code:08X}", text)
    assert n1 == n2 == 1 and text.count("\ndrives:\n") == 1, "skatebot.yaml: no single drives.expect_identity"
    return text.replace("\ndrives:\n", f"\ndrives:\n  eds: {eds}\n")


def other_vendor_config(folder: Path, base: Path = CONFIG) -> Path:
    """A copy of `base` for the other vendor's drives in `folder`, with the EDS beside it."""
    shutil.copy2(EDS, folder / EDS.name)
    path = folder / f"{base.stem}-other.yaml"
    path.write_text(other_vendor_yaml(base.read_text(), EDS.name))
    return path


class VendorSim:
    """16 simulated drives of `vendor` ('cdpr' or 'other') parked at the home pose of `cfg` on a fresh
    python-can virtual channel, served by their own thread (as tests/test_commission.py's SimBus);
    `sniffer` sees every frame on the channel."""

    def __init__(self, cfg, vendor: str = "other", rt_priority: int = 0) -> None:  # type: ignore[no-untyped-def]
        import uuid

        import can

        from bridge.homing import home_positions_mm
        from drivers.sim import SimNetwork, drive_params_from_mm

        self.channel = f"vendor-{uuid.uuid4().hex[:10]}"
        park = home_positions_mm(cfg)
        d = cfg.carriage_list[0]
        ov = {n: {"initial_mm": float(park[j])} for j, n in enumerate(cfg.nodes)}
        ident = cfg.drives["expect_identity"] if vendor == "cdpr" else {}
        self.params = drive_params_from_mm(cfg.nodes, counts_per_mm=d.counts_per_mm, max_speed_mm_s=d.max_speed_mm_s,
                                           max_accel_mm_s2=d.max_accel_mm_s2, lag_s=d.lag_s, overrides=ov,
                                           vendor=vendor, vendor_id=ident.get("vendor_id"),
                                           product_code=ident.get("product_code"))
        for prm in self.params.values():   # as the demo's threaded rig: a host stall is not a dead master
            prm.extra_defaults[(0x2000, 0)] = 10
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.sniffer = can.Bus(interface="virtual", channel=self.channel)
        self.net = SimNetwork(self.bus, self.params)
        self.net.start(rt_priority)

    def args(self, *extra: str) -> list[str]:
        """--interface/--channel of this bus, after `extra`."""
        return [*extra, "--interface", "virtual", "--channel", self.channel]

    def frames(self) -> list:  # type: ignore[type-arg]
        """Every frame on the channel since the last call."""
        out = []
        while (msg := self.sniffer.recv(0.0)) is not None:
            out.append(msg)
        return out

    def sdo_downloads(self) -> list[tuple[int, int, int]]:
        """(node, index, sub) of every SDO download request the master sent since the last call."""
        return [(m.arbitration_id - 0x600, m.data[1] | m.data[2] << 8, m.data[3]) for m in self.frames()
                if 0x601 <= m.arbitration_id <= 0x67F and len(m.data) == 8 and m.data[0] >> 5 == 1]

    def close(self) -> None:
        self.net.stop()
        self.sniffer.shutdown()
        self.bus.shutdown()
