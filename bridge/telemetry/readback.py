"""Read an .rrd back into per-entity columns (`rerun.chunk.RrdReader`): for tests and live/replay checks.

`read_rrd(path).scalars("platform/pose")` gives (cycle indices, values (n, 6) float64) sorted
by cycle, merged over all chunks, so recordings can be compared value by value.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader

_CONTROL = "rerun.controls.RowId"


@dataclass
class _Part:
    """One chunk's columns: timelines (numpy) and components (pyarrow)."""

    timelines: dict[str, np.ndarray]
    components: dict[str, pa.Array]


def _timeline_values(arr: pa.Array) -> np.ndarray:
    """Sequence timelines as int64; durations/timestamps as float seconds."""
    if pa.types.is_duration(arr.type) or pa.types.is_timestamp(arr.type):
        return arr.cast(pa.int64()).to_numpy(zero_copy_only=False).astype(np.float64) / 1e9
    return arr.to_numpy(zero_copy_only=False)


@dataclass
class RrdContents:
    """Everything in the first recording of an .rrd, by entity path (without the leading '/')."""

    application_id: str
    recording_count: int
    blueprint_count: int
    temporal: dict[str, list[_Part]] = field(default_factory=dict)
    static: dict[str, dict[str, pa.Array]] = field(default_factory=dict)

    def entity_paths(self) -> set[str]:
        """All entity paths with temporal or static data."""
        return set(self.temporal) | set(self.static)

    def timelines(self, entity: str) -> set[str]:
        """Timeline names used by an entity's temporal data."""
        return {t for p in self.temporal.get(entity, []) for t in p.timelines}

    def components(self, entity: str) -> set[str]:
        """Component column names (e.g. `Scalars:scalars`) an entity has, temporal or static."""
        names = {c for p in self.temporal.get(entity, []) for c in p.components}
        return names | set(self.static.get(entity, {}))

    def column(self, entity: str, component: str, timeline: str = "cycle") -> tuple[np.ndarray, list[Any]]:
        """(index values, Python values) of one component on one timeline, sorted by index."""
        idx: list[np.ndarray] = []
        vals: list[Any] = []
        for p in self.temporal.get(entity, []):
            if component in p.components and timeline in p.timelines:
                idx.append(p.timelines[timeline])
                vals.extend(p.components[component].to_pylist())
        if not idx:
            raise KeyError(f"{entity}: no component {component!r} on timeline {timeline!r}")
        index = np.concatenate(idx)
        order = np.argsort(index, kind="stable")
        return index[order], [vals[i] for i in order]

    def scalars(self, entity: str, timeline: str = "cycle") -> tuple[np.ndarray, np.ndarray]:
        """(index values, float64 values (n, k)) of a Scalars entity, sorted by index."""
        idx: list[np.ndarray] = []
        vals: list[np.ndarray] = []
        for p in self.temporal.get(entity, []):
            col = p.components.get("Scalars:scalars")
            if col is None or timeline not in p.timelines:
                continue
            n = len(col)
            flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
            vals.append(flat.reshape(n, -1) if n else flat.reshape(0, 1))
            idx.append(p.timelines[timeline])
        if not idx:
            raise KeyError(f"{entity}: no Scalars on timeline {timeline!r}")
        index = np.concatenate(idx)
        values = np.concatenate(vals, axis=0)
        order = np.argsort(index, kind="stable")
        return index[order], values[order]

    def static_value(self, entity: str, component: str) -> list[Any]:
        """The static value of one component, as a Python list (one entry per instance)."""
        try:
            return self.static[entity][component].to_pylist()[-1]
        except KeyError:
            raise KeyError(f"{entity}: no static component {component!r}") from None


def read_rrd(path: str | Path) -> RrdContents:
    """Load the first recording of an .rrd file into an `RrdContents`."""
    reader = RrdReader(str(path))
    recordings = reader.recordings()
    if not recordings:
        raise ValueError(f"{path}: no recording in this .rrd")
    out = RrdContents(application_id=str(recordings[0].application_id), recording_count=len(recordings),
                      blueprint_count=len(reader.blueprints()))
    for chunk in reader.stream(store=recordings[0]):
        entity = chunk.entity_path.lstrip("/")
        batch = chunk.to_record_batch()
        comps: dict[str, pa.Array] = {}
        tls: dict[str, np.ndarray] = {}
        for fld, arr in zip(batch.schema, batch.columns):
            meta = fld.metadata or {}
            kind = meta.get(b"rerun:kind", b"")
            if fld.name == _CONTROL or kind == b"control":
                continue
            if kind == b"index":
                tls[fld.name] = _timeline_values(arr)
            else:
                comps[fld.name] = arr
        if chunk.is_static:
            out.static.setdefault(entity, {}).update(comps)
        else:
            out.temporal.setdefault(entity, []).append(_Part(tls, comps))
    return out
