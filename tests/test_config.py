"""Tests of bridge.config: both shipped robots load, and every class of bad YAML gives one line
naming the file, the exact key path and the problem."""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from bridge.config import Carriage, Config, default_config_path, load_config, parse_config, resolve_config_path
from bridge.errors import ConfigError

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

REPO = Path(__file__).resolve().parent.parent
SKATEBOT = REPO / "config" / "skatebot.yaml"
PAPER = REPO / "config" / "paper.yaml"


@pytest.fixture(scope="module")
def base() -> dict[str, Any]:
    """The default robot's YAML as a plain dict, to mutate per test."""
    return yaml.safe_load(SKATEBOT.read_text())


def write(tmp_path: Path, doc: dict[str, Any], name: str = "robot.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def error_of(tmp_path: Path, base: dict[str, Any], mutate: Callable[[dict[str, Any]], None]) -> str:
    doc = copy.deepcopy(base)
    mutate(doc)
    path = write(tmp_path, doc)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert "\n" not in msg, "config errors are one line"
    assert msg.startswith(f"{path}: "), msg
    assert info.value.exit_code == 2
    return msg[len(str(path)) + 2:]


# --------------------------------------------------------------------------- shipped configs

@pytest.mark.parametrize("path", [SKATEBOT, PAPER], ids=["skatebot", "paper"])
def test_shipped_configs_load(path: Path) -> None:
    raw = yaml.safe_load(path.read_text())
    cfg = load_config(path)
    assert isinstance(cfg, Config)
    assert cfg.name == raw["name"]
    assert cfg.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert cfg.geometry["frame_anchors"] == [[float(x) for x in r] for r in raw["geometry"]["frame_anchors"]]
    assert cfg.ropes["l0_mm"] == [float(x) for x in raw["ropes"]["l0_mm"]]
    assert cfg.nodes == sorted(int(n) for n in raw["carriages"]["rope_of_node"])
    d = raw["carriages"]["defaults"]
    c = cfg.carriage(cfg.nodes[0])
    assert isinstance(c, Carriage)
    assert c.counts_per_mm == d["counts_per_rev"] / d["lead_mm"]
    assert c.travel_mm == tuple(float(x) for x in d["travel_mm"])
    for rope in range(1, 9):
        a, b = cfg.nodes_of_rope(rope)
        assert cfg.carriage(a).rope == cfg.carriage(b).rope == rope
    assert cfg.bus["sync_period_ms"] == raw["bus"]["sync_period_ms"]
    assert isinstance(cfg.bus["bitrate"], int)
    assert cfg.drives["expect_identity"]["vendor_id"] == raw["drives"]["expect_identity"]["vendor_id"]


def test_default_path_and_resolution_from_any_cwd(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert default_config_path() == SKATEBOT
    monkeypatch.chdir(tmp_path)
    assert load_config().name == "skatebot"
    assert resolve_config_path("config/paper.yaml").resolve() == PAPER
    assert resolve_config_path("paper").resolve() == PAPER
    assert load_config("config/paper.yaml").name == "paper"
    with pytest.raises(ConfigError, match=r"^nothere\.yaml: config file not found \(shipped configs: .*skatebot"):
        resolve_config_path("nothere.yaml")
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)


def test_config_is_frozen() -> None:
    cfg = load_config(SKATEBOT)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.name = "other"
    assert set(cfg.as_dict()) >= {"geometry", "bus", "fk"}


def test_optional_sections_get_defaults(tmp_path: Path, base: dict[str, Any]) -> None:
    doc = copy.deepcopy(base)
    del doc["fk"], doc["bus"]["master_node_id"], doc["bus"]["missing_tpdo_limit"]
    del doc["drives"]["following_error_timeout_ms"], doc["drives"]["quick_stop_option"], doc["name"]
    del doc["carriages"]["overrides"]
    cfg = load_config(write(tmp_path, doc, "mini.yaml"))
    assert cfg.name == "mini"
    assert cfg.fk["residual_converged_mm"] > 0 and cfg.fk["residual_alarm_mm"] > 0
    assert cfg.bus["master_node_id"] == 127 and cfg.bus["missing_tpdo_limit"] == 3
    assert cfg.drives["following_error_timeout_ms"] >= 0 and cfg.drives["quick_stop_option"] == 6
    assert cfg.carriages["overrides"] == {}


def test_overrides_apply_per_node(tmp_path: Path, base: dict[str, Any]) -> None:
    doc = copy.deepcopy(base)
    doc["carriages"]["overrides"] = {3: {"travel_mm": [5.0, 350.0], "lead_mm": 5.0}, 16: {"lag_s": 0.05}}
    cfg = load_config(write(tmp_path, doc))
    d = doc["carriages"]["defaults"]
    assert cfg.carriage(3).travel_mm == (5.0, 350.0)
    assert cfg.carriage(3).counts_per_mm == d["counts_per_rev"] / 5.0
    assert cfg.carriage(4).travel_mm == tuple(d["travel_mm"])
    assert cfg.carriage(16).lag_s == 0.05 and cfg.carriage(15).lag_s == d["lag_s"]
    with pytest.raises(KeyError, match="node 99 is not a carriage"):
        cfg.carriage(99)


# --------------------------------------------------------------------------- errors, one per class

def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """Mutator setting a dotted path (list indices as integers) in the document."""
    def mutate(doc: dict[str, Any]) -> None:
        keys: list[Any] = [int(k) if k.isdigit() else k for k in path.split(".")]
        node = doc
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
    return mutate


def _del(path: str) -> Callable[[dict[str, Any]], None]:
    def mutate(doc: dict[str, Any]) -> None:
        keys: list[Any] = [int(k) if k.isdigit() else k for k in path.split(".")]
        node = doc
        for k in keys[:-1]:
            node = node[k]
        del node[keys[-1]]
    return mutate


CASES: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
    ("vector length", _set("geometry.frame_anchors.3", [1.0, 2.0]),
     r"^geometry\.frame_anchors\[3\]: expected 3 numbers, got 2"),
    ("rope count", lambda d: d["geometry"]["platform_points"].pop(),
     r"^geometry\.platform_points: expected 8 points \(one per rope\), got 7"),
    ("unknown top key", lambda d: d.__setitem__("geometri", d.pop("geometry")),
     r"^geometri: unknown key 'geometri'; did you mean 'geometry'\?"),
    ("unknown nested key", lambda d: d["bus"].__setitem__("sync_periode_ms", d["bus"].pop("sync_period_ms")),
     r"^bus\.sync_periode_ms: unknown key 'sync_periode_ms'; did you mean 'sync_period_ms'\?"),
    ("missing key", _del("drives.heartbeat_ms"), r"^drives\.heartbeat_ms: missing required key"),
    ("wrong type", _set("tension.min_n", "twenty"), r"^tension\.min_n: expected a number, got string 'twenty'"),
    ("yaml 1.1 exponent", _set("ropes.max_speed_mm_s", "8e2"),
     r"^ropes\.max_speed_mm_s: expected a number, got string '8e2' \(YAML 1\.1"),
    ("bool is not a number", _set("clearance_mm", True), r"^clearance_mm: expected a number, got boolean True"),
    ("nan", _set("geometry.platform.mass_kg", math.nan), r"^geometry\.platform\.mass_kg: must be finite, got nan"),
    ("inf in list", _set("ropes.l0_mm.2", math.inf), r"^ropes\.l0_mm\[2\]: must be finite, got inf"),
    ("negative mass", _set("geometry.platform.mass_kg", -8.0),
     r"^geometry\.platform\.mass_kg: must be >= 0, got -8"),
    ("negative athlete mass", _set("loads.athlete.mass_kg", -1.0), r"^loads\.athlete\.mass_kg: must be >= 0"),
    ("min_n >= max_n", _set("tension.min_n", 2000.0), r"^tension\.min_n: must be < max_n \(2000\), got 2000"),
    ("travel lo >= hi", _set("carriages.defaults.travel_mm", [400.0, 0.0]),
     r"^carriages\.defaults\.travel_mm: expected \[lo, hi\] with lo < hi, got \[400, 0\]"),
    ("override travel", _set("carriages.overrides", {3: {"travel_mm": [10.0, 10.0]}}),
     r"^carriages\.overrides\.3\.travel_mm: expected \[lo, hi\] with lo < hi"),
    ("override unknown key", _set("carriages.overrides", {3: {"lead": 5.0}}),
     r"^carriages\.overrides\.3\.lead: unknown key 'lead'; did you mean 'lead_mm'\?"),
    ("override of no node", _set("carriages.overrides", {42: {"lead_mm": 5.0}}),
     r"^carriages\.overrides\.42: node 42 is not in carriages\.rope_of_node"),
    ("workspace interval", _set("workspace.z_mm", [1800.0, 1200.0]), r"^workspace\.z_mm: expected \[lo, hi\]"),
    ("angle range", _set("workspace.angle_rad", 2.0), r"^workspace\.angle_rad: must be < 1\.5708, got 2"),
    ("rope with one node", _set("carriages.rope_of_node.16", 7),
     r"^carriages\.rope_of_node: rope 7 needs exactly 2 nodes \(carriages\), got nodes \[13, 14, 16\]"),
    ("rope uncovered", _del("carriages.rope_of_node.15"),
     r"^carriages\.rope_of_node: rope 8 needs exactly 2 nodes \(carriages\), got nodes \[16\]"),
    ("rope out of range", _set("carriages.rope_of_node.16", 9), r"^carriages\.rope_of_node\.16: must be <= 8, got 9"),
    ("node id out of range",
     lambda d: d["carriages"]["rope_of_node"].__setitem__(200, d["carriages"]["rope_of_node"].pop(16)),
     r"^carriages\.rope_of_node\.200: must be <= 127, got 200"),
    ("sync period zero", _set("bus.sync_period_ms", 0), r"^bus\.sync_period_ms: must be > 0, got 0"),
    ("sync period negative", _set("bus.sync_period_ms", -10), r"^bus\.sync_period_ms: must be > 0, got -10"),
    ("integer expected", _set("carriages.defaults.counts_per_rev", 1.5),
     r"^carriages\.defaults\.counts_per_rev: expected an integer, got float 1\.5"),
    ("bitrate range", _set("bus.bitrate", 2_000_000), r"^bus\.bitrate: must be <= 1000000, got 2000000"),
    ("master collides with drive", _set("bus.master_node_id", 5),
     r"^bus\.master_node_id: node 5 is also a drive in carriages\.rope_of_node"),
    ("heartbeat u16", _set("drives.heartbeat_ms", 70000), r"^drives\.heartbeat_ms: must be <= 65535"),
    ("push direction", _set("loads.push.directions", ["+x", "+w"]),
     r"^loads\.push\.directions\[1\]: '\+w' is not one of \+x, -x, \+y, -y, \+z, -z"),
    ("push without directions", _del("loads.push.directions"), r"^loads\.push\.directions: missing required key"),
    ("load kind", _set("loads.athlete", {"gate": True}), r"^loads\.athlete: a load needs mass_kg"),
    ("section type", _set("bus", [1, 2]), r"^bus: expected a mapping, got a list of 2"),
    ("fk residual", _set("fk.residual_alarm_mm", 0.0), r"^fk\.residual_alarm_mm: must be > 0, got 0"),
    ("unknown fk key", _set("fk.residual_alarm", 0.3),
     r"^fk\.residual_alarm: unknown key 'residual_alarm'; did you mean 'residual_alarm_mm'\?"),
]


@pytest.mark.parametrize("mutate,pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_config_names_key_path(tmp_path: Path, base: dict[str, Any], mutate: Callable, pattern: str) -> None:
    import re
    msg = error_of(tmp_path, base, mutate)
    assert re.search(pattern, msg), msg
    assert re.search(r"\(line \d+\)$", msg), f"message should end with the line number: {msg}"


def test_error_line_number_points_at_the_key(tmp_path: Path) -> None:
    text = SKATEBOT.read_text().replace("sync_period_ms: 10", "sync_period_ms: -1")
    lineno = next(i for i, line in enumerate(text.splitlines(), 1) if "sync_period_ms: -1" in line)
    path = tmp_path / "r.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=rf"bus\.sync_period_ms: must be > 0, got -1 \(line {lineno}\)$"):
        load_config(path)


def test_duplicate_node_id(tmp_path: Path) -> None:
    text = SKATEBOT.read_text().replace("{1: 1, 2: 1,", "{1: 1, 1: 2, 2: 1,")
    assert text != SKATEBOT.read_text()
    path = tmp_path / "dup.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError,
                       match=r"^.*dup\.yaml: carriages\.rope_of_node\.1: duplicate key, given twice \(line \d+\)$"):
        load_config(path)


def test_invalid_yaml_reports_its_line(tmp_path: Path) -> None:
    text = SKATEBOT.read_text().splitlines()
    idx = next(i for i, line in enumerate(text) if line.startswith("tension:"))
    text.insert(idx + 1, "  min_n: [20.0, ")
    path = tmp_path / "broken.yaml"
    path.write_text("\n".join(text) + "\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: invalid YAML: line ") and "\n" not in msg
    line = int(msg.split("line ")[1].split(",")[0])
    assert idx + 2 <= line <= idx + 4, msg


def test_missing_file_and_empty_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"missing\.yaml: config file not found"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "empty.yaml").write_text("# nothing\n")
    with pytest.raises(ConfigError, match=r"empty\.yaml: <top>: file is empty"):
        load_config(tmp_path / "empty.yaml")
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00geometry")
    with pytest.raises(ConfigError, match=r"bin\.yaml: not UTF-8 text"):
        load_config(tmp_path / "bin.yaml")


def test_parse_config_from_text_names_given_file() -> None:
    with pytest.raises(ConfigError, match=r"^inline: <top>: expected a mapping"):
        parse_config("- 1\n- 2\n", file="inline")
