"""A robot YAML is bounded before it is built (size, nodes with aliases expanded, depth, value length),
what the drives store in 32 bits is ranged at load time so that the written value fits, and an
impossible home pose or rope length names its key: one line each, exit 2, never a traceback."""
from __future__ import annotations

import copy
import re
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from bridge.config import load_config, parse_config
from bridge.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent
SKATEBOT = REPO / "config" / "skatebot.yaml"
MAX_YAML_DEPTH, MAX_YAML_NODES = 20, 20_000     # bridge.config's bounds


@pytest.fixture(scope="module")
def base() -> dict[str, Any]:
    return yaml.safe_load(SKATEBOT.read_text())


def refusal(tmp_path: Path, text: str | bytes) -> str:
    """The one-line ConfigError (exit 2) of a file with this content, after the file name."""
    path = tmp_path / "robot.yaml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 400, msg
    assert msg.startswith(f"{path}: ") and info.value.exit_code == 2, msg
    return msg[len(str(path)) + 2:]


def edited(tmp_path: Path, base: dict[str, Any], edit: Callable[[dict[str, Any]], Any]) -> str:
    doc = copy.deepcopy(base)
    edit(doc)
    return refusal(tmp_path, yaml.safe_dump(doc, sort_keys=False))


# --------------------------------------------------------------------------- the document's size

def test_deep_nesting_is_one_line_not_a_recursion_error(tmp_path: Path) -> None:
    msg = refusal(tmp_path, "a: " + "[" * 5000 + "]" * 5000 + "\n")
    assert msg == f"<top>: nested deeper than {MAX_YAML_DEPTH} levels (line 1)", msg


def test_billion_laughs_stops_at_the_node_limit_at_once(tmp_path: Path) -> None:
    lines = ['l0: &a0 ["lol"]'] + [f"l{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 9)]
    started = time.perf_counter()
    msg = refusal(tmp_path, "\n".join(lines) + "\n")
    assert time.perf_counter() - started < 5.0
    assert re.fullmatch(rf"<top>: document too large: more than {MAX_YAML_NODES} YAML nodes \(aliases expanded\) "
                        r"\(line \d\)", msg), msg


def test_recursive_alias_and_long_values_and_big_files(tmp_path: Path) -> None:
    assert (refusal(tmp_path, "a: &x [1, *x]\n")
            == "<top>: alias *x inside its own anchor (a recursive document) (line 1)")
    assert refusal(tmp_path, "name: " + "1" * 5000 + "\n").startswith("<top>: a value of 5000 characters")
    assert refusal(tmp_path, b"#" * (2 << 20)).startswith("<top>: file too large: more than 1048576 bytes")
    assert "more than" in refusal(tmp_path, "a: [" + ",".join(["1"] * (MAX_YAML_NODES + 5)) + "]\n")


def test_aliases_within_the_limit_still_load(base: dict[str, Any]) -> None:
    """Anchors and aliases are fine in a robot YAML; only their expanded size counts."""
    text = SKATEBOT.read_text().replace("  defaults:\n", "  defaults: &d\n", 1)
    text = text.replace("  overrides: {}", "  overrides: {3: *d}", 1)
    assert text != SKATEBOT.read_text()
    cfg = parse_config(text, file="robot.yaml")
    assert cfg.carriage(3).travel_mm == tuple(base["carriages"]["defaults"]["travel_mm"])


def test_a_huge_integer_is_echoed_short(tmp_path: Path, base: dict[str, Any]) -> None:
    msg = edited(tmp_path, base, lambda d: d["drives"].__setitem__("heartbeat_ms", 10 ** 400))
    assert msg.startswith("drives.heartbeat_ms: must be <= 65535, got 1e+400"), msg


# --------------------------------------------------------------------------- what the drives store

def test_following_window_plus_lag_allowance_fits_the_drives_u32(tmp_path: Path, base: dict[str, Any]) -> None:
    msg = edited(tmp_path, base, lambda d: d["drives"].__setitem__("following_error_window_counts", 4294967295))
    # 250 mm/s · 0.02 s · 13107.2 counts/mm = 65536 counts of lag allowance go on top in 0x6065
    assert msg.startswith("drives.following_error_window_counts: must be <= 4294901759 (the drives' u32 0x6065 "
                          "gets it plus the lag allowance v_max·lag_s = 65536 counts), got 4294967295 (line"), msg


@pytest.mark.parametrize("key,value,expected", [
    ("counts_per_rev", 2147483647, "carriages.defaults.counts_per_rev: must be <= 53687091 so that travel [0, 400] mm "
                                   "at lead_mm 10 fits int32 counts, got 2147483647"),
    ("lead_mm", 1e-9, "carriages.defaults.lead_mm: must be >= 0.0244141 so that travel [0, 400] mm at counts_per_rev "
                      "131072 fits int32 counts, got 1e-09"),
])
def test_travel_in_counts_fits_int32(tmp_path: Path, base: dict[str, Any], key: str, value: Any, expected: str) -> None:
    msg = edited(tmp_path, base, lambda d: d["carriages"]["defaults"].__setitem__(key, value))
    assert msg.startswith(expected + " (line"), msg


def test_an_override_is_named_where_it_is_set(tmp_path: Path, base: dict[str, Any]) -> None:
    msg = edited(tmp_path, base, lambda d: d["carriages"].__setitem__("overrides", {5: {"lead_mm": 1e-6}}))
    assert msg.startswith("carriages.overrides.5.lead_mm: must be >= 0.0244141"), msg
    msg = edited(tmp_path, base, lambda d: d["carriages"].__setitem__("overrides", {5: {"travel_mm": [0, 1e9]}}))
    assert msg.startswith("carriages.overrides.5.travel_mm: must lie within [-163840, 163840] mm"), msg


def test_homing_offset_is_ranged_by_the_travel(tmp_path: Path, base: dict[str, Any]) -> None:
    msg = edited(tmp_path, base, lambda d: d["drives"]["homing"].__setitem__("offset_mm", 1e6))
    m = re.match(r"drives\.homing\.offset_mm: must lie in \[(-?[\d.]+), (-?[\d.]+)\] mm so that every carriage's "
                 r"home position \(at carriages\.home_pose\) stays in its travel, got 1e\+06 \(line \d+\)$", msg)
    assert m, msg
    lo, hi = float(m.group(1)), float(m.group(2))
    assert -400 < lo < 0 < hi < 400
    # inside the range the config loads, and every drive's home offset packs as the int32 0x607C
    from bridge.assembly import master_settings
    from drivers.pdo import config_plan

    doc = copy.deepcopy(base)
    doc["drives"]["homing"]["offset_mm"] = round(hi, 3) - 0.001
    cfg = parse_config(yaml.safe_dump(doc), file="robot.yaml")
    from bridge.homing import home_offsets_counts
    s = master_settings(cfg, 0.01, home_offsets_counts(cfg))
    for node in cfg.nodes:
        for w in config_plan(s, node):
            struct.pack("<" + w.fmt, w.value)


# --------------------------------------------------------------------------- impossible geometry

def test_home_pose_outside_the_workspace_names_its_key(tmp_path: Path, base: dict[str, Any]) -> None:
    msg = edited(tmp_path, base, lambda d: d["carriages"].__setitem__("home_pose", [0, 0, 3000, 0, 0, 0]))
    assert re.fullmatch(r"carriages\.home_pose\[2\]: z must lie in the workspace \[1200, 1800\] mm "
                        r"\(workspace\.z_mm\), got 3000 \(line \d+\)", msg), msg
    msg = edited(tmp_path, base, lambda d: d["carriages"].__setitem__("home_pose", [0, 0, 1400, 0, 0.4, 0]))
    assert msg.startswith("carriages.home_pose[4]: beta must lie in the workspace [-0.26, 0.26] rad"), msg


def test_ropes_too_short_to_reach_name_l0_with_its_range(tmp_path: Path, base: dict[str, Any]) -> None:
    msg = edited(tmp_path, base, lambda d: d["ropes"].__setitem__("l0_mm", [100.0] * 8))
    assert re.fullmatch(r"ropes\.l0_mm\[0\]: must lie in \[1443\.2, 3043\.2\] mm for rope 1 to reach "
                        r"carriages\.home_pose \(1443\.2 mm there\) within the travel of carriages 1 and 2, "
                        r"got 100 \(line \d+\)", msg), msg


def test_cli_exit_code_is_2_for_impossible_geometry(tmp_path: Path, base: dict[str, Any], capsys) -> None:
    from tools.cli import main

    doc = copy.deepcopy(base)
    doc["ropes"]["l0_mm"][6] = 500.0
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(doc))
    rc = main(["run", "--config", str(path), "--interface", "virtual", "--channel", "cfglim"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "ropes.l0_mm[6]: must lie in [" in err[0], err
