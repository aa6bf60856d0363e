"""Every safety key has a plausible range (bridge/safety_ranges.py, listed in docs/config.md): a value
outside it is refused naming the key and the range, unless the top-level `overrides_safety` lists the
key, which every run summary and the start of `cdpr run` then report."""
from __future__ import annotations

import copy
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from bridge.config import load_config, parse_config
from bridge.errors import ConfigError
from bridge.summary import format_summary

REPO = Path(__file__).resolve().parent.parent
SKATEBOT = REPO / "config" / "skatebot.yaml"


@pytest.fixture(scope="module")
def base() -> dict[str, Any]:
    return yaml.safe_load(SKATEBOT.read_text())


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(doc: dict[str, Any]) -> None:
        keys: list[Any] = [int(k) if k.isdigit() else k for k in path.split(".")]
        node = doc
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return edit


def load(base: dict[str, Any], *edits: Callable[[dict[str, Any]], None]):
    doc = copy.deepcopy(base)
    for e in edits:
        e(doc)
    return parse_config(yaml.safe_dump(doc, sort_keys=False), file="robot.yaml")


def refused(base: dict[str, Any], *edits: Callable[[dict[str, Any]], None]) -> str:
    with pytest.raises(ConfigError) as info:
        load(base, *edits)
    msg = str(info.value)
    assert "\n" not in msg and info.value.exit_code == 2 and re.search(r"\(line \d+\)$", msg), msg
    return msg.removeprefix("robot.yaml: ")


# key path, a value that defeats it, a piece of the range the message must give
BEYOND: list[tuple[str, Any, str]] = [
    ("fk.residual_alarm_mm", 1e9, "must lie in 0.001 … 0.5 mm"),
    ("drives.heartbeat_ms", 65535, "must lie in 10 … 1000 ms"),
    ("drives.master_consumer_ms", 65535, "must lie in 10 … 2500 ms"),
    ("drives.following_error_window_counts", 13107 * 100, "must be <= 65536 counts, 5 mm of carriage at node 1"),
    ("drives.following_error_timeout_ms", 65535, "must lie in 0 … 100 ms"),
    ("drives.quick_stop_option", 0, "must lie in 5 … 8"),
    ("bus.master_heartbeat_ms", 65535, "must lie in 10 … 1000 ms"),
    ("bus.missing_tpdo_limit", 1000, "must lie in 1 … 10 cycles"),
    ("bus.tpdo_deadline_ms", 1000, "must lie in 0.1 … 100 ms"),
    ("bus.error_passive_limit_ms", 10000, "must lie in 0 … 1000 ms"),
    ("ropes.max_speed_mm_s", 1e6, "must be <= 2000 mm/s"),
    ("carriages.defaults.max_speed_mm_s", 1e6, "must be <= 1000 mm/s"),
    ("carriages.defaults.max_accel_mm_s2", 1e7, "must be <= 20000 mm/s²"),
    ("tension.min_n", 0.001, "must be >= 1 N"),
    ("tension.max_n", 1e6, "must be <= 10000 N"),
    ("clearance_mm", 0.0, "must be >= 1 mm"),
    ("workspace.x_mm", [-3000.0, 300.0], "must lie inside the frame, [-1501, 1501] mm"),
    ("workspace.z_mm", [1200.0, 2900.0], "must lie inside the frame, [0, 2700] mm"),
    ("workspace.angle_rad", 1.2, "must be <= 0.5 rad"),
]


@pytest.mark.parametrize("key,value,needle", BEYOND, ids=[b[0] for b in BEYOND])
def test_a_safety_key_beyond_its_range_is_refused(base: dict[str, Any], key: str, value: Any, needle: str) -> None:
    msg = refused(base, _set(key, value))
    assert msg.startswith(f"{key}: {needle}"), msg
    assert "safety range" in msg and "overrides_safety" in msg, msg


@pytest.mark.parametrize("key,value,needle", BEYOND, ids=[b[0] for b in BEYOND])
def test_overrides_safety_lets_it_through_and_says_so(base: dict[str, Any], key: str, value: Any, needle: str) -> None:
    cfg = load(base, _set(key, value), _set("overrides_safety", [key]))
    assert cfg.overrides_safety == (key,)
    (note,) = cfg.overrides_safety_notes
    assert note.startswith(f"{key} = ") and "(outside " in note, note


def test_every_safety_key_of_the_brief_is_in_the_table() -> None:
    from bridge.safety_ranges import SAFETY_RANGES, range_of

    keys = {r.key for r in SAFETY_RANGES}
    assert {k for k, _, _ in BEYOND} <= keys
    assert range_of("carriages.overrides.7.max_speed_mm_s") is range_of("carriages.defaults.max_speed_mm_s")


def test_a_carriage_override_is_checked_and_overridden_per_node(base: dict[str, Any]) -> None:
    ov = _set("carriages.overrides", {7: {"max_speed_mm_s": 5000.0}})
    msg = refused(base, ov)
    assert msg.startswith("carriages.overrides.7.max_speed_mm_s: must be <= 1000 mm/s"), msg
    # listing the defaults' key does not cover node 7's own value
    assert refused(base, ov, _set("overrides_safety", ["carriages.defaults.max_speed_mm_s"])).startswith(
        "carriages.overrides.7.max_speed_mm_s")
    cfg = load(base, ov, _set("overrides_safety", ["carriages.overrides.7.max_speed_mm_s"]))
    assert cfg.carriage(7).max_speed_mm_s == 5000.0


def test_hard_bounds_hold_even_when_overridden(base: dict[str, Any]) -> None:
    msg = refused(base, _set("drives.heartbeat_ms", 70000), _set("overrides_safety", ["drives.heartbeat_ms"]))
    assert msg.startswith("drives.heartbeat_ms: must be <= 65535"), msg
    msg = refused(base, _set("carriages.defaults.lag_s", 10),
                  _set("overrides_safety", ["carriages.defaults.max_speed_mm_s"]))
    assert msg.startswith("carriages.defaults.lag_s: must be <= 0.1, got 10"), msg


@pytest.mark.parametrize("entries,needle", [
    (["fk.residual_alarm"], r"^overrides_safety\[0\]: 'fk\.residual_alarm' is not a safety key; did you mean "
                            r"'fk\.residual_alarm_mm'\?"),
    (["fk.residual_converged_mm"], r"^overrides_safety\[0\]: 'fk\.residual_converged_mm' is not a safety key"),
    (["drives.heartbeat_ms", "drives.heartbeat_ms"], r"^overrides_safety\[1\]: 'drives\.heartbeat_ms' is listed twice"),
    (["carriages.overrides.3.max_speed_mm_s"], r"^overrides_safety\[0\]: 'carriages\.overrides\.3\.max_speed_mm_s' "
                                               r"is not a node with carriages\.overrides"),
    ("fk.residual_alarm_mm", r"^overrides_safety: expected a list, got string"),
    ([5], r"^overrides_safety\[0\]: expected a non-empty string, got int 5"),
])
def test_bad_overrides_are_one_line(base: dict[str, Any], entries: Any, needle: str) -> None:
    msg = refused(base, _set("overrides_safety", entries))
    assert re.search(needle, msg), msg


def test_shipped_configs_are_inside_every_range() -> None:
    for name in ("skatebot", "paper"):
        cfg = load_config(name)
        assert cfg.overrides_safety == () and cfg.overrides_safety_notes == ()


def test_docs_list_the_table() -> None:
    """docs/config.md lists every safety key with the range the code uses."""
    from bridge.safety_ranges import SAFETY_RANGES

    doc = (REPO / "docs" / "config.md").read_text()
    for r in SAFETY_RANGES:
        row = next((ln for ln in doc.splitlines() if ln.startswith(f"| `{r.key}`")), None)
        assert row is not None, f"docs/config.md: no row for {r.key}"
        assert "safety" in row and r.describe() in row, (r.key, r.describe(), row)
    assert "overrides_safety" in doc


def _summary(overrides: str) -> str:
    s = {"cycles": 1, "missed_cycles": 0, "late_starts": 0, "overruns": 0, "missing_tpdo_cycles": 0,
         "track_max_mm": 0.0, "track_rms_mm": 0.0, "bound_mm": 1.0, "track_max_mrad": 0.0, "track_rms_mrad": 0.0,
         "bound_mrad": 1.0, "residual_max_mm": 0.0, "residual_comp_max_mm": 0.0, "residual_comp_p99_mm": 0.0,
         "following_max_mm": 0.0, "tension_min_n": 1.0, "tension_max_n": 2.0, "margin_min_n": 1.0,
         "bus_load": 0.3, "peak_carriage_fraction": 0.8, "work_mean_ms": 1.0, "work_max_ms": 2.0,
         "safety_overrides": overrides}
    return format_summary(s, None)


def test_the_run_summary_has_a_safety_overrides_row(base: dict[str, Any]) -> None:
    assert re.search(r"^  safety overrides +none$", _summary("none"), re.MULTILINE)
    from bridge.demo import run_on_rig
    from bridge.homing import home_pose
    from bridge.trajectories import TimedPath

    cfg = load(base, _set("bus.missing_tpdo_limit", 20), _set("overrides_safety", ["bus.missing_tpdo_limit"]))
    q0 = home_pose(cfg)
    path = TimedPath(np.array([0.0, 0.6]), np.stack([q0, q0 + np.array([20.0, 0, 0, 0, 0, 0])]))
    result, _, _ = run_on_rig(cfg, path, handle_signals=False)
    assert result.exit_code == 0, result.reason
    table = format_summary(result.summary, result.reason)
    assert re.search(r"^  safety overrides +bus\.missing_tpdo_limit = 20 cycles \(outside 1 … 10 cycles\)$", table,
                     re.MULTILINE), table


def test_cdpr_run_says_so_at_the_start(base: dict[str, Any], tmp_path: Path, capsys) -> None:
    """The overrides line comes before anything is sent (here the run then finds no drives on its bus)."""
    from tools.cli import main

    doc = copy.deepcopy(base)
    doc["drives"]["heartbeat_ms"] = 2000
    doc["drives"]["timeouts_ms"]["boot"] = 200
    doc["overrides_safety"] = ["drives.heartbeat_ms"]
    path = tmp_path / "slow_heartbeat.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    csv = tmp_path / "still.csv"
    csv.write_text("t,x,y,z,alpha,beta,gamma\n0,0,0,1400,0,0,0\n0.5,0,0,1400,0,0,0\n")
    rc = main(["run", "--config", str(path), "--interface", "virtual", "--channel", "overrides-start",
               "--trajectory", str(csv), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "start-up failed" in err, err
    lines = err.splitlines()
    assert lines[1] == (f"cdpr run: safety overrides in {path}: drives.heartbeat_ms = 2000 ms "
                        f"(outside 10 … 1000 ms)"), lines
