"""The telemetry data interface: one `CycleSample` per SYNC cycle, `Event`s, and their columnar form.

Live runs (the SYNC cycle) and replay (CAN logs) both hand these records to the same writer, so
both produce the same Rerun entities. `CycleColumns` is the stacked, validated form the writer sends.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.cia402 import State, decode_statusword


def statusword_state(statusword: int) -> str:
    """Name of the CiA 402 state a statusword encodes (`unknown 0x....` if none matches): the drivers'
    one decoding (`drivers.cia402.decode_statusword`), as the name telemetry shows."""
    state = decode_statusword(statusword)
    return f"unknown 0x{statusword:04X}" if state is State.UNKNOWN else state.value


@dataclass(slots=True)
class CycleSample:
    """What one SYNC cycle produced: poses (mm, rad), rope lengths (mm), carriages (mm), bus.

    Arrays are not copied: after `log_cycle(sample)` the writer owns them, so pass fresh arrays.
    Optional fields may be None when the cycle did not measure them (e.g. following error arrives
    only with TPDO2, every 10th SYNC). `drive_states` holds state names or raw statuswords (ints).
    `bus_load` is a fraction of the bus capacity (0..1).
    """

    cycle: int
    time_s: float
    pose: np.ndarray                 # (6,) actual pose [x, y, z, α, β, γ] from FK, mm / rad
    pose_target: np.ndarray          # (6,) commanded pose
    lengths: np.ndarray              # (n_ropes,) measured rope lengths l = l0 + K·s, mm
    lengths_target: np.ndarray       # (n_ropes,) IK rope lengths l*, mm
    positions_mm: np.ndarray         # (n_drives,) carriage position actual, mm
    targets_mm: np.ndarray           # (n_drives,) carriage target position, mm
    tensions: np.ndarray | None = None            # (n_ropes,) N
    following_error_mm: np.ndarray | None = None  # (n_drives,) mm
    drive_states: Sequence[str | int] | None = None
    bus_load: float | None = None
    cycle_time_s: float | None = None
    fk_residual_mm: float | None = None


@dataclass(slots=True)
class Event:
    """A discrete happening for the `events` TextLog: NMT, EMCY, 402 transition, fault, info.

    `kind` is free text; "EMCY", "FAULT" and "ERROR" are logged at level ERROR, "WARN" at WARN,
    everything else at INFO. `node` is the CANopen node id, or None for bus-wide events.
    The writer shows an event with a `cycle` at that cycle's own `time` (whatever clock `time_s`
    came from, e.g. the master's monotonic clock); `time_s` is used only when that cycle was never
    logged or `cycle` is None.
    """

    time_s: float
    cycle: int | None
    node: int | None
    kind: str
    text: str

    @classmethod
    def from_bus_event(cls, ev: Any, cycle: int | None) -> Event:
        """From a `drivers.events.Event` (time_s, node, kind enum, detail, is_fault), duck-typed."""
        kind = getattr(ev.kind, "value", ev.kind)
        kind = "FAULT" if getattr(ev, "is_fault", False) and str(kind).lower() != "emcy" else str(kind).upper()
        return cls(time_s=float(ev.time_s), cycle=None if cycle is None else int(cycle), node=ev.node, kind=kind,
                   text=str(ev.detail))

    @property
    def level(self) -> str:
        """The TextLog level this event is shown with."""
        k = self.kind.upper()
        if k in ("EMCY", "FAULT", "ERROR"):
            return "ERROR"
        if k in ("WARN", "WARNING"):
            return "WARN"
        return "INFO"

    def line(self) -> str:
        """One-line text shown in the viewer's log: `[KIND] node N: text`."""
        where = f" node {self.node}" if self.node is not None else ""
        return f"[{self.kind}]{where}: {self.text}"


def _vector(value: Any, n: int, what: str, cycle: int) -> np.ndarray:
    """`value` as a float64 (n,) array, or a one-line error naming the field and the cycle."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"CycleSample cycle {cycle}: {what}: expected {n} numbers, got shape {arr.shape}")
    return arr


@dataclass
class CycleColumns:
    """Many cycles stacked into columns (row k = one cycle), the form the writer sends.

    Missing optional values are NaN (numbers) or "" (states); `has_*` masks say which rows carry
    them. Replay builds this directly from decoded arrays; live runs build it from `CycleSample`s.
    """

    cycle: np.ndarray                # (n,) int64
    time_s: np.ndarray               # (n,) float64
    pose: np.ndarray                 # (n, 6)
    pose_target: np.ndarray          # (n, 6)
    lengths: np.ndarray              # (n, n_ropes)
    lengths_target: np.ndarray       # (n, n_ropes)
    positions_mm: np.ndarray         # (n, n_drives)
    targets_mm: np.ndarray           # (n, n_drives)
    tensions: np.ndarray | None = None             # (n, n_ropes), NaN rows where absent
    following_error_mm: np.ndarray | None = None   # (n, n_drives), NaN rows where absent
    drive_states: np.ndarray | None = None         # (n, n_drives) str objects, "" = unknown
    bus_load: np.ndarray | None = None             # (n,), NaN where absent
    cycle_time_s: np.ndarray | None = None         # (n,)
    fk_residual_mm: np.ndarray | None = None       # (n,)
    extra: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.cycle.shape[0])

    @property
    def n_ropes(self) -> int:
        """Number of ropes per row."""
        return int(self.lengths.shape[1])

    @property
    def n_drives(self) -> int:
        """Number of drives per row."""
        return int(self.positions_mm.shape[1])

    def validate(self, n_ropes: int, n_drives: int) -> None:
        """Check every column's shape against n rows, n_ropes, n_drives; one-line error if not."""
        n = len(self)
        if self.cycle.ndim != 1:
            raise ValueError(f"CycleColumns: cycle: expected a 1-D array, got shape {self.cycle.shape}")
        wanted: dict[str, tuple[int, ...]] = {
            "time_s": (n,), "pose": (n, 6), "pose_target": (n, 6),
            "lengths": (n, n_ropes), "lengths_target": (n, n_ropes),
            "positions_mm": (n, n_drives), "targets_mm": (n, n_drives),
            "tensions": (n, n_ropes), "following_error_mm": (n, n_drives),
            "drive_states": (n, n_drives), "bus_load": (n,), "cycle_time_s": (n,),
            "fk_residual_mm": (n,),
        }
        for name, shape in wanted.items():
            arr = getattr(self, name)
            if arr is not None and arr.shape != shape:
                raise ValueError(f"CycleColumns: {name}: expected shape {shape}, got {arr.shape}")

    @classmethod
    def from_samples(cls, samples: Sequence[CycleSample], n_ropes: int, n_drives: int) -> CycleColumns:
        """Stack and validate samples; a bad one raises ValueError naming its cycle and field."""
        n = len(samples)
        cycle = np.empty(n, dtype=np.int64)
        time_s = np.empty(n, dtype=np.float64)
        pose = np.empty((n, 6))
        pose_target = np.empty((n, 6))
        lengths = np.empty((n, n_ropes))
        lengths_target = np.empty((n, n_ropes))
        positions = np.empty((n, n_drives))
        targets = np.empty((n, n_drives))
        tensions: np.ndarray | None = None
        ferr: np.ndarray | None = None
        states: np.ndarray | None = None
        scalars = {k: np.full(n, np.nan) for k in ("bus_load", "cycle_time_s", "fk_residual_mm")}
        seen = dict.fromkeys(scalars, False)
        for k, s in enumerate(samples):
            c = int(s.cycle)
            cycle[k] = c
            time_s[k] = float(s.time_s)
            pose[k] = _vector(s.pose, 6, "pose", c)
            pose_target[k] = _vector(s.pose_target, 6, "pose_target", c)
            lengths[k] = _vector(s.lengths, n_ropes, "lengths", c)
            lengths_target[k] = _vector(s.lengths_target, n_ropes, "lengths_target", c)
            positions[k] = _vector(s.positions_mm, n_drives, "positions_mm", c)
            targets[k] = _vector(s.targets_mm, n_drives, "targets_mm", c)
            if s.tensions is not None:
                if tensions is None:
                    tensions = np.full((n, n_ropes), np.nan)
                tensions[k] = _vector(s.tensions, n_ropes, "tensions", c)
            if s.following_error_mm is not None:
                if ferr is None:
                    ferr = np.full((n, n_drives), np.nan)
                ferr[k] = _vector(s.following_error_mm, n_drives, "following_error_mm", c)
            if s.drive_states is not None:
                if len(s.drive_states) != n_drives:
                    raise ValueError(f"CycleSample cycle {c}: drive_states: expected {n_drives} states, "
                                     f"got {len(s.drive_states)}")
                if states is None:
                    states = np.full((n, n_drives), "", dtype=object)
                states[k] = [st if isinstance(st, str) else statusword_state(int(st)) for st in s.drive_states]
            for name, col in scalars.items():
                v = getattr(s, name)
                if v is not None:
                    col[k] = float(v)
                    seen[name] = True
        optional: dict[str, Any] = {k: (v if seen[k] else None) for k, v in scalars.items()}
        return cls(cycle=cycle, time_s=time_s, pose=pose, pose_target=pose_target, lengths=lengths,
                   lengths_target=lengths_target, positions_mm=positions, targets_mm=targets,
                   tensions=tensions, following_error_mm=ferr, drive_states=states, **optional)

    @classmethod
    def concat(cls, parts: Sequence[CycleColumns]) -> CycleColumns:
        """The rows of `parts`, in order, as one set of columns (same shapes). An optional column that
        only some parts carry is NaN ("" for states) on the other parts' rows, which the writer treats
        exactly as absent: the columns send the same rows as the parts one by one."""
        if not parts:
            raise ValueError("CycleColumns.concat: expected at least one part")
        if len(parts) == 1:
            return parts[0]

        def stack(name: str) -> np.ndarray:
            return np.concatenate([getattr(p, name) for p in parts])

        def optional(name: str, fill: Any, dtype: Any) -> np.ndarray | None:
            arrs = [getattr(p, name) for p in parts]
            like = next((a for a in arrs if a is not None), None)
            if like is None:
                return None
            return np.concatenate([a if a is not None else np.full((len(p),) + like.shape[1:], fill, dtype=dtype)
                                   for p, a in zip(parts, arrs)])

        extra: dict[str, Any] = {}
        for p in parts:
            extra.update(p.extra)
        return cls(cycle=stack("cycle"), time_s=stack("time_s"), pose=stack("pose"), pose_target=stack("pose_target"),
                   lengths=stack("lengths"), lengths_target=stack("lengths_target"),
                   positions_mm=stack("positions_mm"), targets_mm=stack("targets_mm"),
                   tensions=optional("tensions", np.nan, np.float64),
                   following_error_mm=optional("following_error_mm", np.nan, np.float64),
                   drive_states=optional("drive_states", "", object),
                   bus_load=optional("bus_load", np.nan, np.float64),
                   cycle_time_s=optional("cycle_time_s", np.nan, np.float64),
                   fk_residual_mm=optional("fk_residual_mm", np.nan, np.float64), extra=extra)


@dataclass(frozen=True)
class SceneGeometry:
    """The fixed geometry drawn in 3D: frame anchors A_i, platform points a_i (mm), box size (mm).

    The platform frame's origin is the centre of the box's lower face (docs/kinematics.md), so the box is
    centred at (0, 0, h/2) in the platform frame.
    """

    frame_anchors: np.ndarray        # (n_ropes, 3), fixed frame
    platform_points: np.ndarray      # (n_ropes, 3), platform frame
    box_size_mm: np.ndarray          # (3,) a × b × h

    def __post_init__(self) -> None:
        anchors = np.asarray(self.frame_anchors, dtype=np.float64)
        points = np.asarray(self.platform_points, dtype=np.float64)
        size = np.asarray(self.box_size_mm, dtype=np.float64)
        if anchors.ndim != 2 or anchors.shape[1] != 3 or anchors.shape[0] < 1:
            raise ValueError(f"SceneGeometry: frame_anchors: expected (n, 3) numbers, got shape {anchors.shape}")
        if points.shape != anchors.shape:
            raise ValueError(f"SceneGeometry: platform_points: expected shape {anchors.shape} "
                             f"(one per anchor), got {points.shape}")
        if size.shape != (3,) or not np.all(size > 0):
            raise ValueError(f"SceneGeometry: box_size_mm: expected 3 positive numbers, got {size.tolist()}")
        object.__setattr__(self, "frame_anchors", anchors)
        object.__setattr__(self, "platform_points", points)
        object.__setattr__(self, "box_size_mm", size)

    @property
    def n_ropes(self) -> int:
        """Number of ropes (= anchors)."""
        return int(self.frame_anchors.shape[0])

    @classmethod
    def from_config(cls, cfg: Any) -> SceneGeometry:
        """From a parsed robot YAML (plain dict) or any object with a `geometry` mapping/attributes."""
        geo = cfg["geometry"] if isinstance(cfg, Mapping) else getattr(cfg, "geometry", cfg)

        def get(obj: Any, key: str) -> Any:
            return obj[key] if isinstance(obj, Mapping) else getattr(obj, key)

        platform = get(geo, "platform")
        return cls(np.asarray(get(geo, "frame_anchors"), dtype=float),
                   np.asarray(get(geo, "platform_points"), dtype=float),
                   np.asarray(get(platform, "size_mm"), dtype=float))
