"""Telemetry in Rerun (docs/telemetry.md): one writer for live runs and replay, same entities and timelines.

Public API: `TelemetryWriter`, `CycleSample`, `Event`, `CycleColumns`, `SceneGeometry`, `SinkSpec`,
`add_sink_arguments`, `read_rrd`, `length_error_scale_mm`.
"""
from __future__ import annotations

from .readback import RrdContents, read_rrd
from .records import CycleColumns, CycleSample, Event, SceneGeometry, statusword_state
from .sinks import DEFAULT_GRPC_URL, SinkSpec, add_sink_arguments
from .writer import APPLICATION_ID, TelemetryStats, TelemetryWriter, length_error_scale_mm

__all__ = [
    "APPLICATION_ID", "DEFAULT_GRPC_URL", "CycleColumns", "CycleSample", "Event", "RrdContents",
    "SceneGeometry", "SinkSpec", "TelemetryStats", "TelemetryWriter", "add_sink_arguments",
    "length_error_scale_mm", "read_rrd", "statusword_state",
]
