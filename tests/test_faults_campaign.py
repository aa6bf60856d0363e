"""`cdpr faults`: a few rows of the reliability campaign through the same code path as the full table
(reference run, injection at the moment, figures, files, recovery), and the table's columns."""
from __future__ import annotations

import json

import pytest

from tools.faults.campaign import Env
from tools.faults.matrix import MOMENTS, TRIGGERS, all_rows, select_rows
from tools.faults.report import HEADER, cells, markdown, run_campaign, write_json

pytestmark = pytest.mark.lockstep   # no wall-clock timing: runs beside other tests (tools/run_tests.py)

ROWS = "heartbeat/bottom/ramp-down,sigint/-/ramp-in,master-killed/-/ramp-in"   # in table order


def test_the_matrix_has_every_trigger_at_every_moment() -> None:
    rows = all_rows()
    per_node = [t for t in TRIGGERS if t.per_node]
    assert len(rows) == 9 * len(per_node) + 3 * (len(TRIGGERS) - len(per_node))
    assert {r.moment for r in rows} == set(MOMENTS)
    assert {r.where for r in rows if r.trigger.per_node} == {"top", "bottom", "pair"}
    assert len({r.id for r in rows}) == len(rows)
    assert [r.id for r in select_rows("*/pair/fastest")] == [f"{t.key}/pair/fastest" for t in per_node]
    assert {r.trigger.key for r in select_rows("bus-off,sigterm")} == {"bus-off", "sigterm"}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    env = Env.create(tmp_path_factory.mktemp("faults"), rrd_rows="fastest")
    results, ref = run_campaign(select_rows(ROWS), env)
    return env, results, ref


def test_rows_pass_with_every_column_filled(campaign) -> None:
    env, results, ref = campaign
    assert [r.id for r in results] == ROWS.split(",")
    assert 0.0 < ref < env.residual_bound_mm
    for r in results:
        assert r.ok, (r.id, r.failures, r.notes)
        assert r.detected and r.k_inject is not None
        assert r.periods is not None and r.periods <= r.periods_bound
        assert r.residual_mm is not None and r.residual_mm <= env.residual_bound_mm
        assert r.tension_ok and 20.0 <= r.tension_min_n <= r.tension_max_n <= 2000.0
        assert r.targets_after == 0
        assert r.log.startswith("ok") and r.recovered.startswith("yes")
    heartbeat, sigint, killed = results
    assert sigint.cause == "interrupted" and sigint.exit_code == 130 and sigint.periods == 0
    # the heartbeat deadline (last heartbeat, ≤ 100 ms before the injection, + 250 ms) is the detectable cycle
    assert heartbeat.cause == "heartbeat_lost" and heartbeat.cause_node == 14
    assert 15 <= heartbeat.k_detect - heartbeat.k_inject <= 26 and heartbeat.k_trip == heartbeat.k_detect
    assert killed.cause == "EMCY 0x8130 on all 16" and 0.0 <= killed.periods <= 2
    assert any("vcan" in n for n in killed.notes)


def test_the_table_and_its_json(campaign, tmp_path) -> None:
    env, results, ref = campaign
    text = markdown(results)
    head, rule, *lines = text.splitlines()
    assert head == "| " + " | ".join(HEADER) + " |" and rule.count("---") == len(HEADER)
    assert len(lines) == len(results)
    for line, r in zip(lines, results):
        assert line.count(" | ") == len(HEADER) - 1 and line.startswith(f"| {r.id} |")
        assert line.endswith("| pass |")
    assert cells(results[1])[3] == "0 (≤ 2)"
    out = tmp_path / "faults.json"
    write_json(out, results, ref, env, 1.0)
    doc = json.loads(out.read_text())
    assert [row["id"] for row in doc["rows"]] == [r.id for r in results]
    assert doc["residual_bound_mm"] == env.residual_bound_mm and doc["rows"][0]["cause"] == "heartbeat_lost"


def test_the_drives_own_stop_states_the_ropes_and_does_not_gate_them(tmp_path) -> None:
    """Bus-off at the fastest point: the master cannot command the drives, which stop on their own watches
    (held targets, then their quick-stop ramp). The row passes on what the master does (detection, the
    drives' stop within their watch, no target after standstill, files, recovery); the ropes' and the
    tensions' figures of that unsynchronised stop are stated, with a note where they pass the bounds."""
    env = Env.create(tmp_path, rrd_rows="none")
    (r,), _ = run_campaign(select_rows("bus-off/-/fastest"), env)
    assert r.ok, (r.failures, r.notes)
    assert r.ropes_stated and r.residual_mm is not None and r.tension_min_n is not None
    assert "(own stop: stated)" in cells(r)[4]
    if r.residual_mm > env.residual_bound_mm or not r.tension_ok:
        assert any("stated, not gated" in n for n in r.notes), r.notes
    print(f"bus-off at the fastest point: healthy ropes {r.residual_mm:.3f} mm from one pose "
          f"(cap {env.residual_bound_mm:.3f} mm), tensions {r.tension_min_n:.0f}–{r.tension_max_n:.0f} N")
