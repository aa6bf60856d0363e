"""What the session assembles from the YAML for the layers below it: the safety limits of the cycle,
the master's settings (drivers/settings.py), and the lines that name what a drive does on its own."""
from __future__ import annotations

import dataclasses
import math
from typing import Any

from bridge.config import Config
from bridge.safety import SafetyLimits


def safety_limits(cfg: Config) -> SafetyLimits:
    """The per-cycle thresholds from the YAML (carriages, ropes, drives, fk sections)."""
    pc = cfg.per_carriage
    return SafetyLimits(
        rope_max_speed_mm_s=float(cfg.ropes["max_speed_mm_s"]),
        carriage_vmax_mm_s=pc.max_speed_mm_s.copy(), carriage_amax_mm_s2=pc.max_accel_mm_s2.copy(),
        travel_lo_mm=pc.travel_lo_mm.copy(), travel_hi_mm=pc.travel_hi_mm.copy(),
        following_window_mm=cfg.drives["following_error_window_counts"] / pc.counts_per_mm,
        residual_alarm_mm=float(cfg.fk["residual_alarm_mm"]))


def unknown_reaction_lines(master: Any) -> list[str]:
    """One line per thing the drives decide on their own that their EDS does not let the master set
    (drivers/reactions.py) or check (their polarity and position unit: drivers/scaling.py), the nodes
    sharing it named together."""
    from drivers import od as odlib
    from drivers.reactions import unknown_reactions
    from drivers.scaling import missing_scaling

    ods = {n: odlib.load_od(master.settings.eds_file(n)) for n in master.nodes}
    probs = [(n, t) for n, od in ods.items() for t in (*unknown_reactions(od), *missing_scaling(od))]
    return odlib.group(probs)


def master_settings(cfg: Config, period_s: float, home_offsets: dict[int, int] | None = None,
                    quick_stop: Any = None) -> Any:
    """MasterSettings from the YAML. The drives' own following-error window is widened by the nominal
    lag at full speed (v_max·τ): a first-order-lag drive lags by v·τ, so the YAML window is the
    allowed deviation beyond it; the master checks that same YAML window against its lag model. The
    quick-stop decelerations (0x6085) are `quick_stop`'s (a path's, bridge/quickstop.py), else one stop
    time from every carriage's speed limit."""
    from bridge.busload import decel_every
    from bridge.quickstop import decel_counts, quick_stop_decels
    from drivers.settings import MasterSettings

    cl = cfg.carriage_list
    limits = {c.node: (int(math.ceil(c.travel_mm[0] * c.counts_per_mm)),
                       int(math.floor(c.travel_mm[1] * c.counts_per_mm)))
              for c in cl}
    lag_counts = max(c.max_speed_mm_s * c.lag_s * c.counts_per_mm for c in cl)
    drives = dict(cfg.drives)
    drives["following_error_window_counts"] = int(cfg.drives["following_error_window_counts"] + math.ceil(lag_counts))
    bus = dict(cfg.bus)
    bus["sync_period_ms"] = period_s * 1000.0
    decel = quick_stop.decel_mm_s2 if quick_stop is not None else quick_stop_decels(cfg)[0]
    settings = MasterSettings.from_sections(bus, drives, cfg.nodes, limits, home_offsets=home_offsets,
                                            quick_stop_decel=decel_counts(cfg, decel))
    return dataclasses.replace(settings, position_units={c.node: (c.counts_per_rev, c.polarity) for c in cl},
                               decel_every=decel_every(cfg, sync_period_s=period_s))
