"""Load and validate one robot YAML (docs/config.md) once, and hand each layer its part.

Every problem raises `ConfigError` with one line: `FILE: key.path[i]: problem (line N)`.
List indices in key paths are 0-based (`frame_anchors[3]` is the 4th anchor). The document is bounded
before it is built (`MAX_FILE_BYTES`, `MAX_YAML_NODES` with aliases expanded, `MAX_YAML_DEPTH`,
`MAX_SCALAR_CHARS`); values that drives store in 32 bits are ranged so that what is written fits;
the home pose must lie in the workspace and be reachable; safety keys must lie in their plausible
ranges (bridge/safety_ranges.py) unless the top-level `overrides_safety` lists them. Every key:
docs/config.md.
"""
from __future__ import annotations

import dataclasses
import difflib
import functools
import hashlib
import math
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from bridge.buslinks import LINK_KEYS, MAX_LINKS, BusLink, check_cover, parse_nodes
from bridge.errors import ConfigError, num, text
from bridge.safety_ranges import check_safety, parse_overrides
from drivers.drive_model import DELAY_PERIODS_RANGE, INTERPOLATIONS, LAG_S_RANGE, DriveModel

N_ROPES = 8
NODE_ID_RANGE = (1, 127)          # CANopen node ids
INT32 = (-(2**31), 2**31 - 1)     # drive positions, targets, soft limits, home offset (0x607A/D, 0x607C)
U32_MAX = 0xFFFFFFFF              # following-error window 0x6065
# the size of a robot YAML, bounded before it is built (a shipped one: 6 kB, ~350 nodes, 6 levels)
MAX_FILE_BYTES = 1 << 20
MAX_YAML_NODES = 20_000           # scalars, lists and mappings, every alias counted as what it repeats
MAX_YAML_DEPTH = 20
MAX_SCALAR_CHARS = 1000
_PACKAGE_DIR = Path(__file__).resolve().parent


def shipped_config_dir() -> Path:
    """Where the shipped robot YAMLs are: `bridge/configs/` in an installed wheel (package data),
    else the repository's `config/` (a checkout or an editable install)."""
    installed = _PACKAGE_DIR / "configs"
    return installed if installed.is_dir() else _PACKAGE_DIR.parent / "config"


_CONFIG_DIR = shipped_config_dir()


# --------------------------------------------------------------------------- typed views

@dataclass(frozen=True)
class Carriage:
    """One ball-screw carriage (one CiA 402 drive): its rope, travel and scaling, overrides applied."""

    node: int
    rope: int                       # 1..8
    travel_mm: tuple[float, float]  # (lo, hi)
    lead_mm: float                  # mm per screw revolution
    counts_per_rev: int
    counts_per_mm: float            # counts_per_rev / lead_mm
    max_speed_mm_s: float
    max_accel_mm_s2: float
    lag_s: float                    # first-order lag tau of the drive's position loop
    delay_periods: int = 0          # SYNC periods before a latched target is interpolated
    interpolation: str = "linear"   # of the target over its period: "linear" | "none"
    velocity_feed_forward: bool = False
    polarity: int = 0               # 0x607E as the drive must have it (bit 7 position, bit 6 velocity inverted)

    @property
    def drive(self) -> DriveModel:
        """The drive's CSP response structure (drivers/drive_model.py), as the lag model uses it."""
        return DriveModel(lag_s=self.lag_s, delay_periods=self.delay_periods, interpolation=self.interpolation,
                          velocity_feed_forward=self.velocity_feed_forward)


@dataclass(frozen=True)
class CarriageArrays:
    """The carriages' settings as arrays in node order, one column per drive (the structure matrix's
    columns), for the vectorised code: read-only, built once per Config (`Config.per_carriage`)."""

    nodes: tuple[int, ...]
    ropes: np.ndarray            # 1..8
    travel_lo_mm: np.ndarray
    travel_hi_mm: np.ndarray
    counts_per_mm: np.ndarray
    max_speed_mm_s: np.ndarray
    max_accel_mm_s2: np.ndarray
    lag_s: np.ndarray
    drives: tuple[DriveModel, ...]

    @classmethod
    def of(cls, carriages: Sequence[Carriage]) -> CarriageArrays:
        """The arrays of `carriages` (in their order)."""
        def col(get: Callable[[Carriage], float]) -> np.ndarray:
            a = np.array([get(c) for c in carriages])
            a.setflags(write=False)
            return a
        return cls(nodes=tuple(c.node for c in carriages), ropes=col(lambda c: c.rope),
                   travel_lo_mm=col(lambda c: c.travel_mm[0]), travel_hi_mm=col(lambda c: c.travel_mm[1]),
                   counts_per_mm=col(lambda c: c.counts_per_mm), max_speed_mm_s=col(lambda c: c.max_speed_mm_s),
                   max_accel_mm_s2=col(lambda c: c.max_accel_mm_s2), lag_s=col(lambda c: c.lag_s),
                   drives=tuple(c.drive for c in carriages))


@dataclass(frozen=True)
class Config:
    """A validated robot configuration: each section a plain dict, plus typed per-node views."""

    path: Path
    name: str
    sha256: str
    geometry: dict[str, Any]
    workspace: dict[str, Any]
    tension: dict[str, Any]
    loads: dict[str, Any]
    clearance_mm: float
    ropes: dict[str, Any]
    carriages: dict[str, Any]
    bus: dict[str, Any]
    drives: dict[str, Any]
    fk: dict[str, Any]
    carriage_list: tuple[Carriage, ...] = field(default=())
    overrides_safety: tuple[str, ...] = ()        # safety keys allowed outside their range (bridge/safety_ranges.py)
    overrides_safety_notes: tuple[str, ...] = ()  # each as `key = value (outside range …)`, for the run summary
    identification: dict[str, Any] = field(default_factory=dict)  # what `cdpr commission identify` measured
    buses: tuple[dict[str, Any], ...] = ()   # `buses:` links, each with its nodes (bridge/buslinks.py); () = one bus

    @property
    def nodes(self) -> list[int]:
        """Sorted drive node ids (the column order of the structure matrix K)."""
        return [c.node for c in self.carriage_list]

    @functools.cached_property
    def per_carriage(self) -> CarriageArrays:
        """Every carriage's settings as arrays in node order (see `CarriageArrays`)."""
        return CarriageArrays.of(self.carriage_list)

    @property
    def quick_stop_per_cycle(self) -> bool:
        """`drives.quick_stop_decel: per_cycle`: 0x6085 in RPDO2 with every SYNC (bridge/quickstop.py)."""
        return self.drives.get("quick_stop_decel") == "per_cycle"

    def carriage(self, node: int) -> Carriage:
        """The carriage driven by `node`; KeyError naming the known nodes otherwise."""
        for c in self.carriage_list:
            if c.node == node:
                return c
        raise KeyError(f"{self.path}: node {node} is not a carriage (nodes: {self.nodes})")

    def nodes_of_rope(self, rope: int) -> tuple[int, int]:
        """The two nodes (ascending) whose carriages set rope `rope` (1..8)."""
        pair = tuple(c.node for c in self.carriage_list if c.rope == rope)
        if len(pair) != 2:
            raise KeyError(f"{self.path}: rope {rope} is not a rope (ropes 1..{N_ROPES})")
        return pair

    def as_dict(self) -> dict[str, Any]:
        """The validated YAML sections as one plain dict (defaults filled in)."""
        keys = ("name", "geometry", "workspace", "tension", "loads", "clearance_mm", "ropes",
                "carriages", "bus", "drives", "fk")
        return {**{k: getattr(self, k) for k in keys}, "overrides_safety": list(self.overrides_safety),
                **({"buses": [dict(b) for b in self.buses]} if self.buses else {})}


# --------------------------------------------------------------------------- paths

def default_config_path() -> Path:
    """The shipped `skatebot.yaml`, found relative to this package (any CWD, checkout or wheel)."""
    return _CONFIG_DIR / "skatebot.yaml"


def resolve_config_path(user_path: str | Path | None) -> Path:
    """Resolve a user-given `--config` value: None → default; a path (CWD first); a bare name like
    `paper` → the shipped `paper.yaml`; `config/NAME.yaml` → the shipped file from any folder.
    Raises ConfigError if no file is found."""
    if user_path is None or str(user_path) == "":
        path = default_config_path()
        if not path.is_file():
            raise ConfigError(f"{path}: default config file not found")
        return path
    given = Path(str(user_path)).expanduser()
    candidates = [given]
    if not given.is_absolute():
        if len(given.parts) == 2 and given.parts[0] == "config":
            candidates.append(_CONFIG_DIR / given.parts[1])
        if given.suffix == "" and len(given.parts) == 1:
            candidates.append(_CONFIG_DIR / f"{given}.yaml")
    for cand in candidates:
        if cand.is_file():
            return cand
    if given.is_dir():
        raise ConfigError(f"{given}: is a directory, expected a robot YAML file")
    shipped = sorted(p.stem for p in _CONFIG_DIR.glob("*.yaml"))
    raise ConfigError(f"{given}: config file not found (shipped configs: {', '.join(shipped)})")


# --------------------------------------------------------------------------- YAML reading

class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate mapping keys (pyyaml silently keeps the last one)."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    loader.flatten_mapping(node)
    out: dict = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, f"unhashable key {key!r}", key_node.start_mark) from None
        if key in out:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        out[key] = loader.construct_object(value_node, deep=deep)
    return out


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


class _TooBig(Exception):
    """A document past one of the size bounds, at its 1-based `line`."""

    def __init__(self, problem: str, line: int) -> None:
        super().__init__(problem, line)
        self.problem, self.line = problem, line


class _BoundedLoader(_UniqueKeyLoader):
    """The config loader, bounded while it composes: nesting depth, node count with every alias
    counted as the nodes it repeats (a billion-laughs file stops at the limit, not after minutes),
    scalar length, and no alias inside its own anchor (a recursive document)."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0
        self._nodes = 0
        self._expanded: dict[int, int] = {}   # id of each finished node → nodes in it, aliases expanded

    def _count(self, n: int, mark: Any) -> None:
        self._nodes += n
        if self._nodes > MAX_YAML_NODES:
            raise _TooBig(f"document too large: more than {MAX_YAML_NODES} YAML nodes (aliases expanded)",
                          mark.line + 1)

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            node = super().compose_node(parent, index)
            if id(node) not in self._expanded:   # its anchor is still open: the alias is inside it
                raise _TooBig(f"alias *{event.anchor} inside its own anchor (a recursive document)",
                              event.start_mark.line + 1)
            self._count(self._expanded[id(node)], event.start_mark)
            return node
        if self._depth >= MAX_YAML_DEPTH:
            raise _TooBig(f"nested deeper than {MAX_YAML_DEPTH} levels", event.start_mark.line + 1)
        if isinstance(event, yaml.ScalarEvent) and len(event.value) > MAX_SCALAR_CHARS:
            raise _TooBig(f"a value of {len(event.value)} characters, more than {MAX_SCALAR_CHARS}",
                          event.start_mark.line + 1)
        self._count(1, event.start_mark)
        start = self._nodes
        self._depth += 1
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
        self._expanded[id(node)] = 1 + self._nodes - start
        return node


class _DuplicateKey(Exception):
    """A mapping key given twice (found with its key path while mapping lines)."""

    def __init__(self, path: str, line: int) -> None:
        super().__init__(path, line)
        self.path, self.line = path, line


def _line_map(node: yaml.Node | None, prefix: str = "", out: dict[str, int] | None = None) -> dict[str, int]:
    """Key path → 1-based line number, from the composed YAML node tree."""
    out = {} if out is None else out
    if node is None:
        return out
    out.setdefault(prefix, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        seen: set[str] = set()
        for k, v in node.value:
            key = k.value
            path = f"{prefix}.{key}" if prefix else str(key)
            if isinstance(k, yaml.ScalarNode):
                if key in seen:
                    raise _DuplicateKey(path, k.start_mark.line + 1)
                seen.add(key)
            out[path] = k.start_mark.line + 1
            _line_map(v, path, out)
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            path = f"{prefix}[{i}]"
            out[path] = v.start_mark.line + 1
            _line_map(v, path, out)
    return out


# --------------------------------------------------------------------------- validation helpers

class _V:
    """Validation context: the file name for messages and the key-path → line map."""

    def __init__(self, file: str, lines: dict[str, int]) -> None:
        self.file = file
        self.lines = lines

    def fail(self, path: str, problem: str) -> ConfigError:
        line = self.lines.get(path)
        if line is None:  # the nearest enclosing key that has a line
            p = path
            while p and line is None:
                cut = max(p.rfind("."), p.rfind("["))
                p = p[:cut] if cut > 0 else ""
                line = self.lines.get(p)
        where = f" (line {line})" if line is not None else ""
        return ConfigError(f"{self.file}: {path or '<top>'}: {problem}{where}")

    # -- containers
    def mapping(self, value: Any, path: str, allowed: Mapping[str, bool], *, name_keys: bool = True) -> dict:
        """A dict whose keys are all in `allowed` (key → required); unknown keys get a did-you-mean."""
        if not isinstance(value, dict):
            raise self.fail(path, f"expected a mapping, got {_kind(value)}")
        for key in value:
            if key not in allowed:
                sub = _join(path, key)
                close = difflib.get_close_matches(str(key), [str(a) for a in allowed], n=1, cutoff=0.6)
                hint = f"; did you mean '{close[0]}'?" if close else f" (allowed: {', '.join(allowed)})"
                raise self.fail(sub, f"unknown key '{key}'{hint}")
        for key, required in allowed.items():
            if required and key not in value:
                raise self.fail(_join(path, key), "missing required key")
        return value

    def seq(self, value: Any, path: str, length: int | None = None, what: str = "items") -> list:
        if not isinstance(value, (list, tuple)):
            raise self.fail(path, f"expected a list, got {_kind(value)}")
        if length is not None and len(value) != length:
            raise self.fail(path, f"expected {length} {what}, got {len(value)}")
        return list(value)

    # -- scalars
    def number(self, value: Any, path: str, *, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, hi_open: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            hint = ""
            if isinstance(value, str) and _looks_numeric(value):
                hint = " (YAML 1.1 reads exponents without a dot as text: write e.g. 1.0e+6)"
            raise self.fail(path, f"expected a number, got {_kind(value)}{hint}")
        x = float(value)
        if not math.isfinite(x):
            raise self.fail(path, f"must be finite, got {value}")
        _check_range(self, path, x, lo, hi, lo_open, hi_open)
        return x

    def integer(self, value: Any, path: str, *, lo: int | None = None, hi: int | None = None) -> int:
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            hint = ""
            if isinstance(value, str) and _looks_numeric(value):
                hint = " (write it as a plain number, e.g. 1000000)"
            raise self.fail(path, f"expected an integer, got {_kind(value)}{hint}")
        _check_range(self, path, value, lo, hi, False, False)
        return int(value)

    def boolean(self, value: Any, path: str) -> bool:
        if not isinstance(value, bool):
            raise self.fail(path, f"expected true or false, got {_kind(value)}")
        return value

    def string(self, value: Any, path: str, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.fail(path, f"expected a non-empty string, got {_kind(value)}")
        if choices is not None and value not in choices:
            close = difflib.get_close_matches(value, choices, n=1, cutoff=0.5)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise self.fail(path, f"'{value}' is not one of {', '.join(choices)}{hint}")
        return value

    # -- composites
    def vector(self, value: Any, path: str, n: int, **num: Any) -> list[float]:
        if not isinstance(value, (list, tuple)):
            raise self.fail(path, f"expected {n} numbers, got {_kind(value)}")
        if len(value) != n:
            raise self.fail(path, f"expected {n} numbers, got {len(value)}")
        return [self.number(v, f"{path}[{i}]", **num) for i, v in enumerate(value)]

    def interval(self, value: Any, path: str, **num: Any) -> list[float]:
        lo, hi = self.vector(value, path, 2, **num)
        if not lo < hi:
            raise self.fail(path, f"expected [lo, hi] with lo < hi, got [{_fmt(lo)}, {_fmt(hi)}]")
        return [lo, hi]


def _check_range(v: _V, path: str, x: float, lo: float | None, hi: float | None,
                 lo_open: bool, hi_open: bool) -> None:
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise v.fail(path, f"must be {'>' if lo_open else '>='} {_fmt(lo)}, got {_fmt(x)}")
    if hi is not None and (x > hi or (hi_open and x == hi)):
        raise v.fail(path, f"must be {'<' if hi_open else '<='} {_fmt(hi)}, got {_fmt(x)}")


def _join(path: str, key: Any) -> str:
    return f"{path}.{key}" if path else str(key)


def _fmt(x: float) -> str:
    """A number in a message, bounded in width (bridge.errors.num)."""
    return num(x)


def _kind(value: Any) -> str:
    if value is None:
        return "nothing (null)"
    if isinstance(value, bool):
        return f"boolean {value}"
    if isinstance(value, str):
        return f"string '{value[:40]}'"
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)}"
    if isinstance(value, (int, float)):
        return f"{type(value).__name__} {num(value)}"
    return f"{type(value).__name__} {text(value)}"


def _looks_numeric(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


# --------------------------------------------------------------------------- sections

_CARRIAGE_KEYS = ("travel_mm", "lead_mm", "counts_per_rev", "max_speed_mm_s", "max_accel_mm_s2", "lag_s")
# the drive model beyond lag_s (drivers/drive_model.py): optional, these defaults when not given
_DRIVE_MODEL_DEFAULTS: dict[str, Any] = {"delay_periods": 0, "interpolation": "linear", "velocity_feed_forward": False}
# optional per-carriage keys: the drive model beyond lag_s, and the drive's polarity (0x607E) the YAML expects
_OPTIONAL_CARRIAGE: dict[str, Any] = {**_DRIVE_MODEL_DEFAULTS, "polarity": 0}
_DIRECTIONS = ("+x", "-x", "+y", "-y", "+z", "-z")
_LOAD_POINTS = ("top_face", "com")


def _carriage_field(v: _V, key: str, value: Any, path: str) -> Any:
    if key == "travel_mm":
        return v.interval(value, path)
    if key == "counts_per_rev":
        return v.integer(value, path, lo=1, hi=2**31 - 1)
    if key == "lag_s":
        return v.number(value, path, lo=LAG_S_RANGE[0], hi=LAG_S_RANGE[1])
    if key == "delay_periods":
        return v.integer(value, path, lo=DELAY_PERIODS_RANGE[0], hi=DELAY_PERIODS_RANGE[1])
    if key == "interpolation":
        return v.string(value, path, INTERPOLATIONS)
    if key == "velocity_feed_forward":
        return v.boolean(value, path)
    if key == "polarity":
        return v.integer(value, path, lo=0, hi=255)
    return v.number(value, path, lo=0.0, lo_open=True)


def _geometry(v: _V, g: Any) -> dict:
    p = "geometry"
    v.mapping(g, p, {"frame_anchors": True, "platform_points": True, "platform": True})
    out: dict[str, Any] = {}
    for key in ("frame_anchors", "platform_points"):
        rows = v.seq(g[key], f"{p}.{key}", N_ROPES, "points (one per rope)")
        out[key] = [v.vector(r, f"{p}.{key}[{i}]", 3) for i, r in enumerate(rows)]
        for i in range(N_ROPES):
            for j in range(i):
                if out[key][i] == out[key][j]:
                    raise v.fail(f"{p}.{key}[{i}]", f"same point as {key}[{j}]")
    pl = v.mapping(g["platform"], f"{p}.platform", {"size_mm": True, "mass_kg": True, "com_mm": True})
    out["platform"] = {
        "size_mm": v.vector(pl["size_mm"], f"{p}.platform.size_mm", 3, lo=0.0, lo_open=True),
        "mass_kg": v.number(pl["mass_kg"], f"{p}.platform.mass_kg", lo=0.0),
        "com_mm": v.vector(pl["com_mm"], f"{p}.platform.com_mm", 3),
    }
    return out


def _workspace(v: _V, w: Any) -> dict:
    p = "workspace"
    v.mapping(w, p, {"x_mm": True, "y_mm": True, "z_mm": True, "angle_rad": True})
    out: dict[str, Any] = {k: v.interval(w[k], f"{p}.{k}") for k in ("x_mm", "y_mm", "z_mm")}
    out["angle_rad"] = v.number(w["angle_rad"], f"{p}.angle_rad", lo=0.0, hi=math.pi / 2, hi_open=True)
    return out


def _tension(v: _V, t: Any) -> dict:
    p = "tension"
    v.mapping(t, p, {"min_n": True, "max_n": True})
    lo = v.number(t["min_n"], f"{p}.min_n", lo=0.0, lo_open=True)
    hi = v.number(t["max_n"], f"{p}.max_n", lo=0.0, lo_open=True)
    if not lo < hi:
        raise v.fail(f"{p}.min_n", f"must be < max_n ({_fmt(hi)}), got {_fmt(lo)}")
    return {"min_n": lo, "max_n": hi}


def _loads(v: _V, loads: Any) -> dict:
    """Wrench sets: a mass load {mass_kg, com_above_top_mm} or a push {force_n, at, directions}."""
    p = "loads"
    if loads is None:
        return {}
    if not isinstance(loads, dict):
        raise v.fail(p, f"expected a mapping of load sets, got {_kind(loads)}")
    out: dict[str, Any] = {}
    allowed = {"mass_kg": False, "com_above_top_mm": False, "force_n": False, "at": False,
               "directions": False, "gate": False}
    for name, load in loads.items():
        lp = f"{p}.{name}"
        if not isinstance(name, str):
            raise v.fail(lp, f"load set names must be text, got {_kind(name)}")
        v.mapping(load, lp, allowed)
        gate = v.boolean(load.get("gate", True), f"{lp}.gate")
        if "mass_kg" in load and "force_n" in load:
            raise v.fail(lp, "give either mass_kg (a weight) or force_n (a push), not both")
        if "mass_kg" in load:
            for k in ("at", "directions"):
                if k in load:
                    raise v.fail(f"{lp}.{k}", "only for a push (force_n) load")
            out[name] = {"mass_kg": v.number(load["mass_kg"], f"{lp}.mass_kg", lo=0.0),
                         "com_above_top_mm": v.number(load.get("com_above_top_mm", 0.0),
                                                      f"{lp}.com_above_top_mm"),
                         "gate": gate}
        elif "force_n" in load:
            if "com_above_top_mm" in load:
                raise v.fail(f"{lp}.com_above_top_mm", "only for a mass (mass_kg) load")
            if "directions" not in load:
                raise v.fail(f"{lp}.directions", "missing required key (a push needs directions)")
            dirs = v.seq(load["directions"], f"{lp}.directions")
            if not dirs:
                raise v.fail(f"{lp}.directions", "expected at least one direction")
            dirs = [v.string(d, f"{lp}.directions[{i}]", _DIRECTIONS) for i, d in enumerate(dirs)]
            out[name] = {"force_n": v.number(load["force_n"], f"{lp}.force_n", lo=0.0),
                         "at": v.string(load.get("at", "top_face"), f"{lp}.at", _LOAD_POINTS),
                         "directions": dirs, "gate": gate}
        else:
            raise v.fail(lp, "a load needs mass_kg (a weight) or force_n (a push)")
    return out


def _ropes(v: _V, r: Any) -> dict:
    p = "ropes"
    v.mapping(r, p, {"l0_mm": True, "max_speed_mm_s": True})
    return {"l0_mm": v.vector(r["l0_mm"], f"{p}.l0_mm", N_ROPES, lo=0.0, lo_open=True),
            "max_speed_mm_s": v.number(r["max_speed_mm_s"], f"{p}.max_speed_mm_s", lo=0.0, lo_open=True)}


def _node_key(v: _V, key: Any, path: str) -> int:
    if isinstance(key, str) and key.strip().isdigit():
        key = int(key)
    if isinstance(key, bool) or not isinstance(key, int):
        raise v.fail(path, f"node ids must be integers, got {_kind(key)}")
    return v.integer(key, path, lo=NODE_ID_RANGE[0], hi=NODE_ID_RANGE[1])


def _node_items(v: _V, m: Any, path: str, nodes: Collection[int], what: str) -> list[tuple[int, Any, str]]:
    """The entries of a mapping node id → `what` at `path`, as (node, value, the entry's path): each key
    a node id of `nodes`, given once (`1` and `"1"` are the same node)."""
    if not isinstance(m, dict):
        raise v.fail(path, f"expected a mapping node → {what}, got {_kind(m)}")
    out: list[tuple[int, Any, str]] = []
    for key, x in m.items():
        kp = f"{path}.{key}"
        node = _node_key(v, key, kp)
        if node not in nodes:
            raise v.fail(kp, f"node {node} is not in carriages.rope_of_node")
        if any(node == n for n, _, _ in out):
            raise v.fail(kp, f"duplicate node id {node}")
        out.append((node, x, kp))
    return out


def _carriages(v: _V, c: Any) -> dict:
    p = "carriages"
    v.mapping(c, p, {"defaults": True, "overrides": False, "rope_of_node": True, "home_pose": False})
    d = v.mapping(c["defaults"], f"{p}.defaults", {**{k: True for k in _CARRIAGE_KEYS},
                                                      **{k: False for k in _OPTIONAL_CARRIAGE}})
    d = {**_OPTIONAL_CARRIAGE, **d}
    defaults = {k: _carriage_field(v, k, d[k], f"{p}.defaults.{k}") for k in (*_CARRIAGE_KEYS, *_OPTIONAL_CARRIAGE)}

    ron = c["rope_of_node"]
    if not isinstance(ron, dict):
        raise v.fail(f"{p}.rope_of_node", f"expected a mapping node → rope, got {_kind(ron)}")
    rope_of_node: dict[int, int] = {}
    for key, rope in ron.items():
        node = _node_key(v, key, f"{p}.rope_of_node.{key}")
        if node in rope_of_node:
            raise v.fail(f"{p}.rope_of_node.{key}", f"duplicate node id {node}")
        rope_of_node[node] = v.integer(rope, f"{p}.rope_of_node.{key}", lo=1, hi=N_ROPES)
    for rope in range(1, N_ROPES + 1):
        nodes = sorted(n for n, r in rope_of_node.items() if r == rope)
        if len(nodes) != 2:
            got = f"nodes {nodes}" if nodes else "no node"
            raise v.fail(f"{p}.rope_of_node",
                         f"rope {rope} needs exactly 2 nodes (carriages), got {got}")
    rope_of_node = dict(sorted(rope_of_node.items()))

    overrides: dict[int, dict] = {}
    for node, ov, op in _node_items(v, c.get("overrides") or {}, f"{p}.overrides", rope_of_node, "settings"):
        v.mapping(ov, op, {k: False for k in (*_CARRIAGE_KEYS, *_OPTIONAL_CARRIAGE)})
        overrides[node] = {k: _carriage_field(v, k, ov[k], f"{op}.{k}") for k in ov}
    home_pose = v.vector(c.get("home_pose", [0.0, 0.0, 1400.0, 0.0, 0.0, 0.0]), f"{p}.home_pose", 6)
    return {"defaults": defaults, "overrides": dict(sorted(overrides.items())), "rope_of_node": rope_of_node,
            "home_pose": home_pose}


def _bus(v: _V, b: Any) -> dict:
    p = "bus"
    v.mapping(b, p, {"interface": False, "channel": False, "bitrate": True, "sync_period_ms": True,
                     "master_node_id": False, "master_heartbeat_ms": True, "missing_tpdo_limit": False,
                     "tpdo_deadline_ms": False, "error_passive_limit_ms": False, "restart_after_bus_off": False})
    if "channel" in b and "interface" not in b:
        raise v.fail(f"{p}.channel", "a channel needs bus.interface beside it")
    link = {}
    if "interface" in b:   # optional: a robot's own YAML may name its bus (bridge/canbus.py)
        channel = b.get("channel", "")
        if isinstance(channel, int) and not isinstance(channel, bool):
            channel = str(channel)
        link = {"interface": v.string(b["interface"], f"{p}.interface"),
                **({"channel": v.string(channel, f"{p}.channel")} if "channel" in b else {})}
    return {
        **link,
        "bitrate": v.integer(b["bitrate"], f"{p}.bitrate", lo=10_000, hi=1_000_000),
        "sync_period_ms": v.number(b["sync_period_ms"], f"{p}.sync_period_ms", lo=0.0, lo_open=True,
                                   hi=1000.0),
        "master_node_id": v.integer(b.get("master_node_id", 127), f"{p}.master_node_id",
                                    lo=NODE_ID_RANGE[0], hi=NODE_ID_RANGE[1]),
        "master_heartbeat_ms": v.integer(b["master_heartbeat_ms"], f"{p}.master_heartbeat_ms", lo=1, hi=65535),
        "missing_tpdo_limit": v.integer(b.get("missing_tpdo_limit", 3), f"{p}.missing_tpdo_limit", lo=1),
        **({"tpdo_deadline_ms": v.number(b["tpdo_deadline_ms"], f"{p}.tpdo_deadline_ms", lo=0.0, lo_open=True,
                                         hi=1000.0)} if "tpdo_deadline_ms" in b else {}),
        "error_passive_limit_ms": v.number(b.get("error_passive_limit_ms", 500.0), f"{p}.error_passive_limit_ms",
                                           lo=0.0, hi=10_000.0),
        "restart_after_bus_off": v.boolean(b.get("restart_after_bus_off", False), f"{p}.restart_after_bus_off"),
    }


def _buses(v: _V, value: Any, bus: dict, drives: Iterable[int]) -> tuple[dict[str, Any], ...]:
    """`buses:`: the links and the drives on each (bridge/buslinks.py); () without it. A `bus:` that names
    its own interface is one bus, so both together are refused."""
    if value is None:
        return ()
    if "interface" in bus:
        raise v.fail("buses", "bus.interface names one bus already: name the links in buses: or in bus:, "
                              "not in both")
    items = v.seq(value, "buses")
    if not 1 <= len(items) <= MAX_LINKS:
        raise v.fail("buses", f"expected 1 to {MAX_LINKS} links, got {len(items)}")
    out: list[BusLink] = []
    for i, item in enumerate(items):
        p = f"buses[{i}]"
        v.mapping(item, p, LINK_KEYS)
        channel = str(item["channel"]) if isinstance(item["channel"], int) and not isinstance(
            item["channel"], bool) else item["channel"]
        nodes = parse_nodes(item["nodes"], functools.partial(v.fail, f"{p}.nodes"), NODE_ID_RANGE)
        out.append(BusLink(v.string(item["interface"], f"{p}.interface"), v.string(channel, f"{p}.channel"),
                           v.integer(item.get("bitrate", bus["bitrate"]), f"{p}.bitrate", lo=10_000,
                                     hi=1_000_000), nodes))
    check_cover(out, drives, lambda i, problem: v.fail("buses" if i is None else f"buses[{i}]", problem))
    return tuple({"interface": x.interface, "channel": x.channel, "bitrate": x.bitrate, "nodes": list(x.nodes)}
                 for x in out)


#: keys of one `drives.nodes.N` entry (→ required): what differs per drive
_DRIVE_NODE_KEYS: dict[str, bool] = {"eds": False, "serial_number": False, "revision_number": False}


def _eds_path(v: _V, value: Any, path: str, base: Path) -> str:
    """An EDS/DCF path of the YAML, relative to the YAML's folder, as an absolute path that exists."""
    f = (base / v.string(value, path)).expanduser()
    if not f.is_file():
        raise v.fail(path, f"EDS file not found: {f}")
    return str(f.resolve())


def _drive_files(v: _V, d: dict, base: Path, nodes: Iterable[int]) -> dict:
    """`drives.eds` (every drive's EDS) and `drives.nodes: {N: {eds: FILE, serial_number: u32,
    revision_number: u32}}` (per node: its EDS, the identity of the one drive that belongs there), validated."""
    out: dict[str, Any] = {}
    if "eds" in d:
        out["eds"] = _eds_path(v, d["eds"], "drives.eds", base)
    if "nodes" in d:
        known = set(nodes)
        per: dict[int, dict] = {}
        if not isinstance(d["nodes"], dict):
            raise v.fail("drives.nodes", f"expected a mapping node id → settings, got {_kind(d['nodes'])}")
        for n, entry in d["nodes"].items():
            key = _join("drives.nodes", n)
            if isinstance(n, bool) or not isinstance(n, int) or n not in known:
                raise v.fail(key, f"not a drive node of carriages.rope_of_node "
                                  f"({sorted(known)[0]}-{sorted(known)[-1]})")
            e = v.mapping(entry, key, _DRIVE_NODE_KEYS)
            per[n] = {"eds": _eds_path(v, e["eds"], f"{key}.eds", base)} if "eds" in e else {}
            for k in ("serial_number", "revision_number"):
                if k in e:
                    per[n][k] = v.integer(e[k], f"{key}.{k}", lo=0, hi=0xFFFFFFFF)
        out["nodes"] = per
    return out


def _drives(v: _V, d: Any, base: Path = Path("."), nodes: Iterable[int] = ()) -> dict:
    p = "drives"
    v.mapping(d, p, {"expect_identity": True, "heartbeat_ms": True, "timeouts_ms": True, "homing": True,
                     "following_error_window_counts": True, "following_error_timeout_ms": False,
                     "quick_stop_option": False, "sdo_retries": False, "master_consumer_ms": False,
                     "eds": False, "nodes": False, "holding_brake": True, "quick_stop_decel": False})
    u32 = {"lo": 0, "hi": 0xFFFFFFFF}
    ident_keys = ("vendor_id", "product_code", "revision_number", "serial_number")
    ei = v.mapping(d["expect_identity"], f"{p}.expect_identity",
                   {"vendor_id": True, "product_code": True, "revision_number": False, "serial_number": False})
    identity = {k: v.integer(ei[k], f"{p}.expect_identity.{k}", **u32) for k in ident_keys if k in ei}
    tk = ("sdo", "boot", "enable", "homing")
    to = v.mapping(d["timeouts_ms"], f"{p}.timeouts_ms", {k: True for k in tk})
    timeouts = {k: v.number(to[k], f"{p}.timeouts_ms.{k}", lo=0.0, lo_open=True) for k in tk}
    h = v.mapping(d["homing"], f"{p}.homing", {"method": True, "offset_mm": False, "speeds_counts_s": False})
    homing: dict[str, Any] = {"method": v.integer(h["method"], f"{p}.homing.method", lo=-128, hi=127),
                              "offset_mm": v.number(h.get("offset_mm", 0.0), f"{p}.homing.offset_mm")}
    if "speeds_counts_s" in h:
        sp = v.seq(h["speeds_counts_s"], f"{p}.homing.speeds_counts_s", 2, "numbers")
        homing["speeds_counts_s"] = [v.integer(x, f"{p}.homing.speeds_counts_s[{i}]", lo=1, **{"hi": u32["hi"]})
                                     for i, x in enumerate(sp)]
    return {
        "expect_identity": identity,
        "heartbeat_ms": v.integer(d["heartbeat_ms"], f"{p}.heartbeat_ms", lo=1, hi=65535),
        "timeouts_ms": timeouts,
        "homing": homing,
        "following_error_window_counts": v.integer(d["following_error_window_counts"],
                                                   f"{p}.following_error_window_counts", lo=1, **{"hi": u32["hi"]}),
        "following_error_timeout_ms": v.integer(d.get("following_error_timeout_ms", 20),
                                                f"{p}.following_error_timeout_ms", lo=0, hi=65535),
        "quick_stop_option": v.integer(d.get("quick_stop_option", 6), f"{p}.quick_stop_option", lo=0, hi=8),
        "quick_stop_decel": v.string(d.get("quick_stop_decel", "per_cycle"), f"{p}.quick_stop_decel",
                                     ("per_cycle", "fixed")),
        "holding_brake": v.boolean(d["holding_brake"], f"{p}.holding_brake"),
        **({"sdo_retries": v.integer(d["sdo_retries"], f"{p}.sdo_retries", lo=0, hi=10)} if "sdo_retries" in d else {}),
        **({"master_consumer_ms": v.integer(d["master_consumer_ms"], f"{p}.master_consumer_ms", lo=1, hi=65535)}
           if "master_consumer_ms" in d else {}),
        **_drive_files(v, d, base, nodes),
    }


def _fk(v: _V, f: Any) -> dict:
    p = "fk"
    f = {} if f is None else f
    v.mapping(f, p, {"residual_converged_mm": False, "residual_alarm_mm": False})
    return {"residual_converged_mm": v.number(f.get("residual_converged_mm", 0.01),
                                              f"{p}.residual_converged_mm", lo=0.0, lo_open=True),
            "residual_alarm_mm": v.number(f.get("residual_alarm_mm", 0.25),
                                          f"{p}.residual_alarm_mm", lo=0.0, lo_open=True)}


_TOP: dict[str, bool] = {"name": False, "geometry": True, "workspace": True, "tension": True, "loads": True,
                         "clearance_mm": True, "ropes": True, "carriages": True, "bus": True,
                         "drives": True, "fk": False, "overrides_safety": False, "identification": False,
                         "buses": False}


def _identification(v: _V, s: Any, nodes: Mapping[int, int]) -> dict:
    """The optional record `cdpr commission identify` writes: the SYNC period it measured at and, per
    identified node, the drive's serial number (0x1018:4) and the fit's rms and worst-at-speed errors."""
    p = "identification"
    if s is None:
        return {}
    v.mapping(s, p, {"sync_period_ms": True, "serial_numbers": False, "fit_rms_mm": False,
                     "worst_at_speed_mm": False})
    out: dict[str, Any] = {"sync_period_ms": v.number(s["sync_period_ms"], f"{p}.sync_period_ms", lo=0.0,
                                                      lo_open=True, hi=1000.0)}
    for key, hi in (("serial_numbers", None), ("fit_rms_mm", 1.0), ("worst_at_speed_mm", 10.0)):
        got: dict[int, Any] = {}
        for node, x, kp in _node_items(v, s.get(key) or {}, f"{p}.{key}", nodes, "value"):
            got[node] = (v.integer(x, kp, lo=0, hi=U32_MAX) if hi is None else v.number(x, kp, lo=0.0, hi=hi))
        out[key] = dict(sorted(got.items()))
    return out


# --------------------------------------------------------------------------- across sections

def _carriage_key(c: dict, node: int, keys: tuple[str, ...], default: str) -> str:
    """The key path that sets a carriage's value: the first of `keys` its override gives, else
    `carriages.defaults.<default>`."""
    ov = c["overrides"].get(node, {})
    for k in keys:
        if k in ov:
            return f"carriages.overrides.{node}.{k}"
    return f"carriages.defaults.{default}"


def _check_counts(v: _V, c: dict, cl: tuple[Carriage, ...]) -> None:
    """Each carriage's travel in counts must fit int32 (targets, positions, soft limits 0x607D). The key
    named is the one the carriage's override sets, else counts_per_rev if it is past a 24-bit encoder's
    16777216, else lead_mm; the message gives the range that key must lie in."""
    for car in cl:
        lo, hi = car.travel_mm
        if INT32[0] <= lo * car.counts_per_mm and hi * car.counts_per_mm <= INT32[1]:
            continue
        # the largest counts/mm that keeps both ends of the travel within int32
        cpm_max = min(INT32[1] / hi if hi > 0 else math.inf, INT32[0] / lo if lo < 0 else math.inf)
        travel = f"travel [{_fmt(lo)}, {_fmt(hi)}] mm"
        blame = "counts_per_rev" if car.counts_per_rev > 2**24 else "lead_mm"
        key = _carriage_key(c, car.node, ("counts_per_rev", "lead_mm", "travel_mm"), blame)
        if key.endswith("counts_per_rev"):
            raise v.fail(key, f"must be <= {math.floor(cpm_max * car.lead_mm)} so that {travel} at lead_mm "
                              f"{_fmt(car.lead_mm)} fits int32 counts, got {_fmt(car.counts_per_rev)}")
        if key.endswith("lead_mm"):
            raise v.fail(key, f"must be >= {_fmt(car.counts_per_rev / cpm_max)} so that {travel} at counts_per_rev "
                              f"{car.counts_per_rev} fits int32 counts, got {_fmt(car.lead_mm)}")
        raise v.fail(key, f"must lie within [{_fmt(INT32[0] / car.counts_per_mm)}, "
                          f"{_fmt(INT32[1] / car.counts_per_mm)}] mm so that it fits int32 counts at "
                          f"{_fmt(car.counts_per_mm)} counts/mm, got "
                          f"[{_fmt(lo)}, {_fmt(hi)}]")


def _check_window(v: _V, drives: dict, cl: tuple[Carriage, ...]) -> None:
    """Each drive's 0x6065 (u32) gets the YAML window plus the lag allowance v_max·lag_s in counts
    (bridge/session.py master_settings): the sum must fit."""
    lag = math.ceil(max(car.max_speed_mm_s * car.lag_s * car.counts_per_mm for car in cl))
    key = "drives.following_error_window_counts"
    window = drives["following_error_window_counts"]
    if window + lag <= U32_MAX:
        return
    if lag >= U32_MAX:
        raise v.fail(key, f"the lag allowance v_max·lag_s alone is {_fmt(lag)} counts, more than the drives' "
                          f"u32 0x6065 holds: lower carriages max_speed_mm_s or lag_s")
    raise v.fail(key, f"must be <= {U32_MAX - lag} (the drives' u32 0x6065 gets it plus the lag allowance "
                      f"v_max·lag_s = {lag} counts), got {_fmt(window)}")


_POSE_KEYS = (("x", "x_mm"), ("y", "y_mm"), ("z", "z_mm"), ("alpha", "angle_rad"), ("beta", "angle_rad"),
              ("gamma", "angle_rad"))


def _check_home(v: _V, cfg: Config) -> None:
    """The home pose lies in the workspace; each rope reaches it within its carriages' travel (else
    `ropes.l0_mm[i]`, with the range it must lie in); `drives.homing.offset_mm` keeps every carriage's
    home position in its travel (so the home offsets 0x607C fit int32 as the travel does)."""
    from bridge.allocation import Allocator
    from kinematics.geometry import Geometry
    from kinematics.inverse import inverse_kinematics

    q = cfg.carriages["home_pose"]
    ws = cfg.workspace
    for j, (name, key) in enumerate(_POSE_KEYS):
        lo, hi = (ws[key][0], ws[key][1]) if j < 3 else (-ws[key], ws[key])
        if not lo - 1e-9 <= q[j] <= hi + 1e-9:
            unit = "mm" if j < 3 else "rad"
            raise v.fail(f"carriages.home_pose[{j}]", f"{name} must lie in the workspace [{_fmt(lo)}, {_fmt(hi)}] "
                                                      f"{unit} (workspace.{key}), got {_fmt(q[j])}")
    try:
        geom = Geometry.from_dict(cfg.geometry)
    except ValueError as exc:
        raise v.fail("geometry", str(exc)) from None
    alloc = Allocator.from_config(cfg)
    length = inverse_kinematics(geom, np.asarray(q, dtype=float))
    feas = alloc.feasible_lengths_mm()
    l0 = np.asarray(cfg.ropes["l0_mm"])
    for i in range(N_ROPES):
        if not feas[i, 0] - 1e-9 <= length[i] <= feas[i, 1] + 1e-9:
            a, b = cfg.nodes_of_rope(i + 1)
            lo, hi = length[i] + l0[i] - feas[i, 1], length[i] + l0[i] - feas[i, 0]
            raise v.fail(f"ropes.l0_mm[{i}]", f"must lie in [{num(lo, 1)}, {num(hi, 1)}] mm for rope {i + 1} to reach "
                                              f"carriages.home_pose ({num(length[i], 1)} mm there) within the travel "
                                              f"of carriages {a} and {b}, got {_fmt(l0[i])}")
    s = alloc.allocate(length)
    off = float(cfg.drives["homing"]["offset_mm"])
    lo, hi = float(np.max(alloc.lo - s)), float(np.min(alloc.hi - s))
    if not lo - 1e-9 <= off <= hi + 1e-9:
        raise v.fail("drives.homing.offset_mm", f"must lie in [{num(lo, 3)}, {num(hi, 3)}] mm so that every "
                                                f"carriage's home position (at carriages.home_pose) stays in its "
                                                f"travel, got {_fmt(off)}")


def _carriage_views(c: dict) -> tuple[Carriage, ...]:
    out = []
    for node, rope in c["rope_of_node"].items():
        s = {**c["defaults"], **c["overrides"].get(node, {})}
        out.append(Carriage(node=node, rope=rope, travel_mm=(s["travel_mm"][0], s["travel_mm"][1]),
                            lead_mm=s["lead_mm"], counts_per_rev=s["counts_per_rev"],
                            counts_per_mm=s["counts_per_rev"] / s["lead_mm"],
                            max_speed_mm_s=s["max_speed_mm_s"], max_accel_mm_s2=s["max_accel_mm_s2"],
                            lag_s=s["lag_s"], delay_periods=s["delay_periods"], interpolation=s["interpolation"],
                            velocity_feed_forward=s["velocity_feed_forward"], polarity=s["polarity"]))
    return tuple(out)


def _read_yaml(src: str, file: str) -> tuple[dict[str, int], Any]:
    """(key path → line, document) of YAML text, composed once by the bounded loader; ConfigError
    (one line) for invalid YAML, a duplicate key or a document past the size bounds."""
    loader = _BoundedLoader(src)
    try:
        node = loader.get_single_node()
        lines = _line_map(node)
        doc = loader.construct_document(node) if node is not None else None
    except _TooBig as big:
        raise ConfigError(f"{file}: <top>: {big.problem} (line {big.line})") from None
    except _DuplicateKey as dup:
        raise ConfigError(f"{file}: {dup.path}: duplicate key, given twice (line {dup.line})") from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = " ".join(str(x) for x in (exc.context, exc.problem) if x)
        raise ConfigError(f"{file}: invalid YAML: {where}{problem[:200]}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{file}: invalid YAML: {str(exc).splitlines()[0][:200]}") from None
    finally:
        loader.dispose()
    return lines, doc


def parse_config(text: str | bytes, file: str = "<config>", path: Path | None = None) -> Config:
    """Validate YAML text (as `load_config` does for a file); `file` names it in messages."""
    raw = text.encode() if isinstance(text, str) else text
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"{file}: <top>: file too large: more than {MAX_FILE_BYTES} bytes (a robot YAML "
                          f"is a few kB)")
    try:
        src = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{file}: not UTF-8 text (byte {exc.start})") from None
    lines, doc = _read_yaml(src, file)
    v = _V(file, lines)
    if doc is None:
        raise v.fail("", "file is empty, expected a robot configuration")
    v.mapping(doc, "", _TOP)
    stem = path.stem if path is not None else "config"
    carriages = _carriages(v, doc["carriages"])
    bus = _bus(v, doc["bus"])
    if bus["master_node_id"] in carriages["rope_of_node"]:
        raise v.fail("bus.master_node_id", f"node {bus['master_node_id']} is also a drive in carriages.rope_of_node")
    overrides = parse_overrides(v, doc.get("overrides_safety"), list(carriages["overrides"]))
    cfg = Config(
        path=path if path is not None else Path(file),
        name=v.string(doc.get("name", stem), "name"),
        sha256=hashlib.sha256(raw).hexdigest(),
        geometry=_geometry(v, doc["geometry"]),
        workspace=_workspace(v, doc["workspace"]),
        tension=_tension(v, doc["tension"]),
        loads=_loads(v, doc["loads"]),
        clearance_mm=v.number(doc["clearance_mm"], "clearance_mm", lo=0.0),
        ropes=_ropes(v, doc["ropes"]),
        carriages=carriages,
        bus=bus,
        drives=_drives(v, doc["drives"], (path or Path(file)).parent, carriages["rope_of_node"]),
        fk=_fk(v, doc.get("fk")),
        carriage_list=_carriage_views(carriages),
        overrides_safety=overrides,
        identification=_identification(v, doc.get("identification"), carriages["rope_of_node"]),
        buses=_buses(v, doc.get("buses"), bus, carriages["rope_of_node"]),
    )
    # across sections: what the drives store in 32 bits, the home pose; then the safety ranges
    _check_counts(v, carriages, cfg.carriage_list)
    _check_window(v, cfg.drives, cfg.carriage_list)
    _check_home(v, cfg)
    notes = check_safety(v.fail, {**cfg.as_dict(), "carriage_list": cfg.carriage_list}, overrides)
    return dataclasses.replace(cfg, overrides_safety_notes=notes)


def load_config(path: str | Path | None = None) -> Config:
    """Read and validate one robot YAML (None → the default); ConfigError on any problem."""
    p = resolve_config_path(path)
    file = str(path) if path is not None else str(p)
    try:
        with p.open("rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)   # no more than one byte past the bound is read
    except FileNotFoundError:
        raise ConfigError(f"{file}: config file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{file}: is a directory, expected a robot YAML file") from None
    except OSError as exc:
        raise ConfigError(f"{file}: cannot read: {exc.strerror}") from None
    return parse_config(raw, file=file, path=p)

