"""The second simulated drive type in the tests: a robot YAML for 16 drives of the other vendor
(`cdpr sim --vendor other`): its identity in `drives.expect_identity`, its EDS (tests/data/other_vendor.eds,
written by tests/data/make_other_vendor_eds.py) as `drives.eds`, relative to the YAML's folder."""
from __future__ import annotations

from pathlib import Path

from drivers.sim.objects import OTHER
from tools.vendor_config import other_vendor_config, other_vendor_yaml

ROOT = Path(__file__).resolve().parents[1]
EDS = ROOT / "tests" / "data" / OTHER.eds_file
CONFIG = ROOT / "config" / "skatebot.yaml"
__all__ = ["CONFIG", "EDS", "ROOT", "VendorSim", "other_vendor_config", "other_vendor_yaml"]


class VendorSim:
    """16 simulated drives of `vendor` ('cdpr' or 'other') parked at the home pose of `cfg` on a fresh
    python-can virtual channel, served by their own thread (as tests/test_commission.py's SimBus);
    `sniffer` sees every frame on the channel."""

    def __init__(self, cfg, vendor: str = "other", rt_priority: int = 0) -> None:
        import uuid

        import can

        from bridge.assembly import master_settings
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
        self.net.answers.budget_s = master_settings(cfg, float(cfg.bus["sync_period_ms"]) / 1000).tpdo_deadline_s
        self.net.start(rt_priority)

    def args(self, *extra: str) -> list[str]:
        """--interface/--channel of this bus, after `extra`."""
        return [*extra, "--interface", "virtual", "--channel", self.channel]

    def frames(self) -> list:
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
