"""The default viewer layout: the 3D robot beside the time series, events and drive states below.

Sent with every recording (live and replay) so the viewer opens on the same layout.
"""
from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb


def build_blueprint(node_ids: Sequence[int], n_ropes: int) -> rrb.Blueprint:
    """3D view of `world` on the left; tabs of pose / ropes / drives / bus plots on the right."""
    pose_tab = rrb.Vertical(
        rrb.TimeSeriesView(name="pose (actual)", origin="platform", contents=["/platform/pose"]),
        rrb.TimeSeriesView(name="pose (target)", origin="platform", contents=["/platform/pose_target"]),
        rrb.TimeSeriesView(name="FK residual", origin="platform", contents=["/platform/fk_residual"]),
        name="pose",
    )
    rope_tab = rrb.Vertical(
        rrb.TimeSeriesView(name="rope lengths", origin="cables",
                           contents=[f"/cables/{i}/length" for i in range(1, n_ropes + 1)]
                           + [f"/cables/{i}/target" for i in range(1, n_ropes + 1)]),
        rrb.TimeSeriesView(name="rope tensions", origin="cables",
                           contents=[f"/cables/{i}/tension" for i in range(1, n_ropes + 1)]),
        name="ropes",
    )
    drive_tab = rrb.Vertical(
        rrb.TimeSeriesView(name="carriage positions", origin="drives",
                           contents=[f"/drives/{n}/position" for n in node_ids]),
        rrb.TimeSeriesView(name="following errors", origin="drives",
                           contents=[f"/drives/{n}/following_error" for n in node_ids]),
        rrb.StateTimelineView(name="402 states", origin="drives",
                              contents=[f"/drives/{n}/state" for n in node_ids]),
        name="drives",
    )
    bus_tab = rrb.Vertical(
        rrb.TimeSeriesView(name="bus load", origin="bus", contents=["/bus/load"]),
        rrb.TimeSeriesView(name="cycle time", origin="bus", contents=["/bus/cycle_time"]),
        name="bus",
    )
    right = rrb.Vertical(
        rrb.Tabs(pose_tab, rope_tab, drive_tab, bus_tab),
        rrb.TextLogView(name="events", origin="events"),
        row_shares=[3, 1],
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(name="robot", origin="world"), right, column_shares=[3, 2]),
        rrb.TimePanel(state="expanded"),
        collapse_panels=False,
    )
