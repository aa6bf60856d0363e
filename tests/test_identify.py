"""`cdpr commission identify`: the fit (drivers/identify.py) against `DriveModel.respond`; the excitation's
bounds; a matrix of simulated drives (interpolation none/linear × delay 0/1/2 × τ 0/5/20/30 ms, feed-forward,
a mixed per-axis set) identified from a config whose model is wrong, at 10 and 40 ms SYNC, on the lockstep
rig; the command end to end on 16 simulated drives (python-can virtual, real time); the written config and
its `identification` section; the refusals; a stride on the identified config runs clean."""
from __future__ import annotations

import argparse
import itertools
import json
import re
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import yaml

from bridge.config import Config, default_config_path, load_config, parse_config
from bridge.demo import SimRig, run_on_rig
from bridge.errors import ConfigError, UserError
from bridge.homing import home_positions_mm
from bridge.trajectories import demo_stride
from drivers.drive_model import DriveModel
from drivers.identify import (
    PRIOR_LAG_S,
    STRUCTURES,
    chirp_shape,
    design_excitation,
    fit_drives,
    prior_spread,
    respond_batch,
)
from drivers.sim import SimNetwork, drive_params_from_mm
from drivers.sim.dynamics import DynamicsSpec
from tools.cli import main
from tools.commission import identify as ci
from tools.commission.cli import with_sync_period
from tools.commission.configfile import HEADER_MARK, identified_text, rebaser
from tools.commission.connect import bring_up, link_on

SHIPPED = load_config(None)
CPM = SHIPPED.carriage_list[0].counts_per_mm
VMAX = SHIPPED.carriage_list[0].max_speed_mm_s
AT_SPEED_RMS_MM = 0.02
MIXED = "tau_ms=3..28,delay=0;5-8:delay=1;9-12:interp=none,delay=2;13-16:interp=none,vff=on,delay=1"
GRID = [DriveModel(tau, d, i)
        for i, d, tau in itertools.product(("none", "linear"), (0, 1, 2), (0.0, 0.005, 0.02, 0.03))]
VFF = [DriveModel(tau, d, "none", True) for d, tau in itertools.product((0, 1), (0.005, 0.02, 0.03))] + \
      [DriveModel(0.02, 0, "linear", True), DriveModel(0.03, 2, "linear", True)]
SETS: dict[str, Any] = {
    "grid-a": dict(zip(range(1, 17), GRID[:16])),
    "grid-b+vff": dict(zip(range(1, 17), GRID[16:] + VFF)),
    "mixed": MIXED,
}


def wrong_text() -> str:
    """The shipped YAML (comments and all) with a drive model unlike every simulated drive's."""
    text = default_config_path().read_text()
    for old, new in (("lag_s: 0.02 ", "lag_s: 0.045"), ("delay_periods: 0 ", "delay_periods: 2 "),
                     ("interpolation: linear ", "interpolation: none   ")):
        assert old in text
        text = text.replace(old, new, 1)
    return text


def wrong_config(folder: Path) -> Path:
    p = folder / "robot.yaml"
    p.write_text(wrong_text())
    assert load_config(p).carriage(1).drive == DriveModel(0.045, 2, "none")
    return p


def field_config(folder: Path) -> Path:
    """wrong_config for the real-time tests: the drives watch the master's heartbeat for 1 s (the host is
    shared with other work; a stall must not fault them: that is not what these tests are about)."""
    p = wrong_config(folder)
    text = p.read_text()
    old = "  heartbeat_ms: 100 "
    assert old in text
    p.write_text(text.replace(old, "  master_consumer_ms: 1000\n" + old, 1))
    return p


def tau_observable(m: DriveModel, T: float, within: float = 1e-3) -> bool:
    """τ shows in the sampled response (τ ≥ 2 ms): no other structure of the same delay (a pure delay,
    the other interpolation, feed-forward on or off) with any τ' gives a step response within `within`
    of it at every SYNC, so the fit cannot trade τ for structure."""
    if m.lag_s < 0.002:
        return False
    step = np.r_[0.0, np.ones(13)][:, None]
    sr = m.respond(step[:, 0], T)
    taus = np.linspace(0.0, 0.1, 4001)[:, None]
    for i, f in itertools.product(("none", "linear"), (False, True)):
        if (i, f) == (m.interpolation, m.velocity_feed_forward):
            continue
        alt = respond_batch(step, T, taus, m.delay_periods, i == "linear", f)[:, :, 0]   # (14, τ)
        if float(np.min(np.max(np.abs(alt - sr[:, None]), axis=0))) <= within:
            return False
    return not m.equivalent(DriveModel(0.0, m.delay_periods))


def at_speed_rms(true: DriveModel, got: DriveModel, T: float, vmax: float = VMAX) -> float:
    """rms difference of the two sampled responses to a smooth multisine at 0.8 of the speed limit."""
    t = np.arange(int(round(3.0 / T))) * T
    ramp = np.clip(t / 0.5, 0.0, 1.0)
    w = ramp * ramp * (3 - 2 * ramp)
    u = w * (0.5 * vmax / (2 * np.pi) * np.sin(2 * np.pi * t) + 0.3 * vmax / (6 * np.pi) * np.sin(6 * np.pi * t))
    u = np.r_[np.zeros(5), u]
    return float(np.sqrt(np.mean((true.respond(u, T) - got.respond(u, T)) ** 2)))


def check_models(truth: dict[int, DriveModel], got: dict[int, DriveModel], T: float) -> dict[str, float]:
    """The matrix's acceptance per node; returns the case's worst figures."""
    worst = {"rms_at_speed_mm": 0.0, "tau_err_ms": 0.0, "tau_err_rel": 0.0}
    for n, m in truth.items():
        g = got[n]
        rms = at_speed_rms(m, g, T)
        assert rms <= AT_SPEED_RMS_MM, (n, m.describe(), g.describe(), rms)
        assert g.delay_periods == m.delay_periods, (n, m.describe(), g.describe())
        worst["rms_at_speed_mm"] = max(worst["rms_at_speed_mm"], rms)
        if tau_observable(m, T):
            err = abs(g.lag_s - m.lag_s)
            assert err <= max(0.1 * m.lag_s, 0.001), (n, m.describe(), g.describe())
            worst["tau_err_ms"] = max(worst["tau_err_ms"], err * 1e3)
            worst["tau_err_rel"] = max(worst["tau_err_rel"], err / m.lag_s)
        else:
            assert g.equivalent(m) or rms <= AT_SPEED_RMS_MM / 10, (n, m.describe(), g.describe())
    return worst


class AloneAt:
    """Bus wrapper: before the SYNCs numbered in `at` every simulated drive runs one period of its own
    (what a stalled simulator thread does), while the master's clock shows no gap."""

    def __init__(self, rig: SimRig, at: set[int]) -> None:
        self.rig, self.at, self.syncs = rig, at, 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == 0x080:
            self.syncs += 1
            if self.syncs in self.at:
                for d in self.rig.net.drives.values():
                    d._integrate(d.interpolation_period_s)
        self.rig.bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.rig.bus.recv(timeout)

    def shutdown(self) -> None:
        pass


def lockstep_identify(cfg: Config, dynamics: Any, T: float, *, chirp_s: float = 1.0,
                      before: Any = None, alone_at: set[int] | None = None
                      ) -> tuple[ci.Identification, dict[int, DriveModel]]:
    """Identify every carriage of `cfg` on a lockstep SimRig with these drives (stepped clock)."""
    c = with_sync_period(cfg, T * 1e3)
    with SimRig(c, mode="lockstep", dynamics=dynamics) as rig:
        rig.start()
        if before is not None:
            before(rig)
        bus = rig.bus if alone_at is None else AloneAt(rig, alone_at)
        with link_on(c, bus, c.nodes, clock=rig.clock) as lk:
            rep = bring_up(lk)
            m = lk.master
            m.enable_all()
            m.run_hold(2)
            ex = ci.plan(c, c.nodes, {n: m.hold[m.nodes.index(n)] for n in c.nodes}, T, chirp_s=chirp_s)
            ident = ci.identify(lk, c.nodes, ex, {n: v[3] for n, v in rep.identities.items()})
        return ident, dict(rig.models)


# --------------------------------------------------------------------------- the maths

def test_respond_batch_is_drive_model_respond() -> None:
    rng = np.random.default_rng(7)
    tg = np.cumsum(rng.normal(size=(40, 2)), axis=0)
    for T in (0.01, 0.04):
        for (interp, d, ff), tau in itertools.product(STRUCTURES, (0.0, 0.004, 0.02, 0.1)):
            m = DriveModel(tau, d, interp, ff)
            got = respond_batch(tg, T, tau, d, interp == "linear", ff)
            for j in range(2):
                np.testing.assert_allclose(got[:, j], m.respond(tg[:, j], T), atol=1e-9, err_msg=m.describe())
    # batched over τ × structures × carriages at once: the same numbers
    lin = np.array([i == "linear" for i, _, _ in STRUCTURES])[None, :, None]
    dl = np.array([d for _, d, _ in STRUCTURES])[None, :, None]
    ff = np.array([f for _, _, f in STRUCTURES])[None, :, None]
    taus = np.array([0.0, 0.013])[:, None, None]
    big = respond_batch(tg, 0.01, taus, dl, lin, ff)
    assert big.shape == (40, 2, len(STRUCTURES), 2)
    i, d, f = STRUCTURES[7]
    np.testing.assert_allclose(big[:, 1, 7, 0], DriveModel(0.013, d, i, f).respond(tg[:, 0], 0.01), atol=1e-9)
    with pytest.raises(ValueError, match="lag_s"):
        respond_batch(tg, 0.01, 0.5)
    with pytest.raises(ValueError, match="delay_periods"):
        respond_batch(tg, 0.01, 0.01, 3)
    with pytest.raises(ValueError, match=r"targets\[3, 1\]"):
        respond_batch(np.where(np.arange(80).reshape(40, 2) == 7, np.nan, tg), 0.01, 0.01)


@pytest.mark.parametrize("T", [0.01, 0.04], ids=["10ms", "40ms"])
def test_excitation_keeps_its_limits_and_starts_and_ends_at_rest(T: float) -> None:
    ex = design_excitation(T, max_speed_mm_s=175.0, max_accel_mm_s2=3500.0, max_amplitude_mm=50.0,
                           max_spread_mm=0.25)
    u = ex.signal_mm
    assert np.max(np.abs(np.diff(u))) / T == pytest.approx(ex.peak_speed_mm_s) and ex.peak_speed_mm_s <= 175.0
    assert np.max(np.abs(np.diff(u, 2))) / T ** 2 <= 3500.0 and np.max(np.abs(u)) <= 50.0
    assert ex.bound_by == "pair consistency" and ex.spread_mm == pytest.approx(0.25)
    assert prior_spread(u, T) == pytest.approx(0.25)
    # the same order as the lag spread times the speed, (30 ms + 2T)·v, which it refines (it is the
    # exact envelope of the prior's sampled responses to this signal)
    closed = (PRIOR_LAG_S[1] + 2 * T) * ex.peak_speed_mm_s
    assert 0.6 * closed <= ex.spread_mm <= 1.2 * closed
    assert np.all(u[:5] == 0) and np.all(u[-int(0.25 / T):] == 0)
    assert ex.f_hi_hz == pytest.approx(min(0.25 / T, 25.0)) and ex.duration_s < 2.7
    # a tight travel sets the size instead
    small = design_excitation(T, max_speed_mm_s=175.0, max_accel_mm_s2=3500.0, max_amplitude_mm=0.05,
                              max_spread_mm=0.25)
    assert small.bound_by == "amplitude" and np.max(np.abs(small.signal_mm)) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="chirp"):
        chirp_shape(T, 1.0, 1.0, 1.0 / T)


def test_fit_keeps_the_simplest_equivalent_structure() -> None:
    T = 0.01
    ex = design_excitation(T, max_speed_mm_s=175.0, max_accel_mm_s2=3500.0, max_amplitude_mm=50.0,
                           max_spread_mm=0.25, chirp_s=1.0)
    truth = [DriveModel(0.02, 1, "linear", True), DriveModel(0.0, 2, "none"), DriveModel(0.017, 0, "none", True)]
    u = np.rint(np.tile(ex.signal_mm[:, None], (1, 3)) * CPM) / CPM
    y = np.stack([np.rint(m.respond(u[:, j], T) * CPM) / CPM for j, m in enumerate(truth)], axis=1)
    fits = fit_drives(u, y, T, resolution_mm=1 / CPM)
    assert fits[0].model == DriveModel(0.0, 1) and fits[1].model == DriveModel(0.0, 2)   # canonical
    assert fits[2].model.interpolation == "none" and fits[2].model.velocity_feed_forward
    assert fits[2].model.lag_s == pytest.approx(0.017, abs=2e-5)
    assert all(f.rms_mm < 0.5 / CPM for f in fits)          # the rounding to counts, no more
    with pytest.raises(ValueError, match="shape"):
        fit_drives(u, y[:, :2], T)


# --------------------------------------------------------------------------- the matrix

@pytest.mark.parametrize("T", [0.01, 0.04], ids=["10ms", "40ms"])
@pytest.mark.parametrize("case", list(SETS))
def test_identify_recovers_the_drives(case: str, T: float, tmp_path: Path) -> None:
    cfg = load_config(wrong_config(tmp_path))
    t0 = time.perf_counter()
    ident, truth = lockstep_identify(cfg, SETS[case], T)
    took = time.perf_counter() - t0
    assert not ident.refusals, ident.refusals
    got = ident.models
    assert sorted(got) == cfg.nodes
    w = check_models(truth, got, T)
    assert ident.rope_change_mm <= 2 * ident.excitation.spread_mm
    worst_fit = max(r.rms_mm for r in ident.results)
    print(f"{case} at {T * 1e3:g} ms: at-speed rms <= {w['rms_at_speed_mm'] * 1e3:.2f} µm, "
          f"τ error <= {w['tau_err_ms']:.4f} ms ({100 * w['tau_err_rel']:.3f} %), delays exact, fit rms <= "
          f"{worst_fit * 1e6:.1f} nm, ropes <= {ident.rope_change_mm:.3f} mm, {took:.1f} s")


def test_periods_the_drives_ran_alone_are_left_out_of_the_fit() -> None:
    """All drives run a period of their own twice mid-excitation (no gap the master could see): the
    moments are found from the residuals and the fit is as good as without them."""
    T = 0.01
    clean, truth = lockstep_identify(SHIPPED, MIXED, T)
    # the excitation is SYNC 21-154 of this rig (before it: boot, configure, enable)
    ident, _ = lockstep_identify(SHIPPED, MIXED, T, alone_at={60, 110})
    assert clean.disturbed == 0 and ident.disturbed == 2 and not ident.refusals, ident.refusals
    check_models(truth, ident.models, T)
    assert max(r.rms_mm for r in ident.results) < 0.5 / CPM
    assert "2 moment(s) drives left their models together" in ci.format_identification(ident)


def test_stuck_drive_and_bad_fit_are_refused(tmp_path: Path) -> None:
    def stick(rig: SimRig) -> None:
        rig.net.drives[5].axis.stuck = True

    ident, _ = lockstep_identify(SHIPPED, None, 0.04, before=stick)
    assert len(ident.refusals) == 1 and ident.refusals[0].startswith("node 5 did not move: 0.0000 mm")
    assert "REFUSED" in ci.format_identification(ident)
    # a response no model explains: the figure and the cap are named
    ok, _ = lockstep_identify(SHIPPED, None, 0.04)
    ex = ok.excitation
    n = len(ex.signal_mm)
    tg = np.rint(np.tile(ex.signal_mm[:, None], (1, 2)) * CPM).astype(np.int64)
    rng = np.random.default_rng(3)
    pos = tg + np.rint(rng.normal(scale=200.0, size=tg.shape)).astype(np.int64)    # 15 µm of noise
    rec = ci.Recording([1, 2], np.zeros(2, dtype=np.int64), tg, pos, np.ones(tg.shape, dtype=bool))
    bad = ci.fit(SHIPPED, rec, ex)
    assert len(bad.refusals) == 2 and n > 10
    assert re.match(r"node 1: no drive model fits: rms error \d+\.\d{3} mm at 250 mm/s .* above the 0\.05 mm cap",
                    bad.refusals[0]), bad.refusals[0]
    # a drive whose TPDO1s mostly missed their deadline: refused as such, not as "did not move"
    m = DriveModel()
    pos = np.rint(np.stack([m.respond(tg[:, j], 0.04) for j in range(2)], axis=1)).astype(np.int64)
    valid = np.ones(tg.shape, dtype=bool)
    valid[10:, 0] = False
    sparse = ci.fit(SHIPPED, ci.Recording([1, 2], np.zeros(2, dtype=np.int64), tg, pos, valid), ex)
    assert [r.startswith("node 1: only ") and "brought its TPDO1 in time" in r for r in sparse.refusals] == [True]


def test_a_fit_whose_window_exceeds_its_cap_is_refused_naming_node_and_figure() -> None:
    """Worst error at speed 0.3 mm on node 2 (within the fit cap's reach at speed, beyond what a rope
    tolerates at the home pose): refused with the window, its cap and the node; node 1 kept."""
    m = DriveModel()
    rs = [ci.NodeResult(1, m, 1e-5, 1e-5, 250.0, 10.0, 5.0, 5.0, 1),
          ci.NodeResult(2, m, 1e-5, 0.03, 250.0, 10.0, 5.0, 5.0, 2)]
    ci.refuse_over_caps(SHIPPED, rs, 0.01)
    assert rs[0].refused is None
    assert rs[1].refused is not None and re.match(
        r"node 2 \(rope 1\): model check window 0\.3\d+ mm at 250 mm/s \(.*\) exceeds its cap 0\.3168 mm .*"
        r"run cdpr commission identify \(caps at the home pose\)$", rs[1].refused), rs[1].refused


# --------------------------------------------------------------------------- the command

@dataclass
class Field:
    """16 simulated drives of mixed dynamics on a fresh virtual channel, served by their own thread."""

    channel: str
    models: dict[int, DriveModel]
    net: SimNetwork
    bus: can.BusABC

    def args(self, *extra: str) -> list[str]:
        return ["commission", "identify", *extra, "--interface", "virtual", "--channel", self.channel]

    def positions(self) -> dict[int, int]:
        return {n: int(d.read_value((0x6064, 0))) for n, d in self.net.drives.items()}


@pytest.fixture()
def field() -> Iterator[Field]:
    park = home_positions_mm(SHIPPED)
    d = SHIPPED.carriage_list[0]
    params = drive_params_from_mm(SHIPPED.nodes, counts_per_mm=d.counts_per_mm, max_speed_mm_s=d.max_speed_mm_s,
                                  max_accel_mm_s2=d.max_accel_mm_s2, lag_s=d.lag_s,
                                  overrides={n: {"initial_mm": float(park[n - 1])} for n in SHIPPED.nodes})
    models = DynamicsSpec.parse(MIXED).apply({n: p.model for n, p in params.items()})
    for n, p in params.items():
        p.with_model(models[n])
        p.extra_defaults[(0x2000, 0)] = 10   # SYNC-loss watch of 10 periods, as the demo's rig: the host is shared
    channel = f"id-{uuid.uuid4().hex[:10]}"
    bus = can.Bus(interface="virtual", channel=channel)
    net = SimNetwork(bus, params)
    net.start(20)      # SCHED_FIFO where permitted, as the demo's simulator thread: the host is shared
    yield Field(channel, models, net, bus)
    net.stop()
    bus.shutdown()


def run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_identifies_16_drives_and_writes_a_copy(field: Field, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    src = field_config(tmp_path)
    before = src.read_bytes()
    (tmp_path / "out").mkdir()
    dst = tmp_path / "out" / "identified.yaml"
    t0 = time.perf_counter()
    code, out, err = run(capsys, field.args("--config", str(src), "--yes", "--write-config", str(dst)))
    took = time.perf_counter() - t0
    assert code == 0, err
    rows = {int(ln.split()[0]): ln.split() for ln in out.splitlines()
            if re.match(r"^\d+\s+(pure delay|linear|none)", ln)}
    assert sorted(rows) == list(range(1, 17)) and all(r[-1] == "ok" for r in rows.values())
    assert "rope-length inconsistency within a pair <= 0.50 mm" in out and "16 of 16 drive(s) identified" in out
    assert f"wrote {dst}" in out and "comments kept" in out
    assert src.read_bytes() == before and not (tmp_path / "out" / "identified.yaml.part").exists()
    cfg = load_config(dst)
    check_models(field.models, {c.node: c.drive for c in cfg.carriage_list}, 0.01)
    ident = cfg.identification
    assert ident["sync_period_ms"] == 10 and ident["serial_numbers"] == {n: n for n in range(1, 17)}
    assert max(ident["fit_rms_mm"].values()) < 1e-4 and max(ident["worst_at_speed_mm"].values()) < 0.01
    text = dst.read_text()
    assert text.startswith(HEADER_MARK) and "# The drive model: how each drive's TPDO position" in text
    assert "serial_numbers: {1: 0x00000001" in text
    # the rest of the config is the input's
    a, b = yaml.safe_load(before), yaml.safe_load(text)
    for k in a:
        if k != "carriages":
            assert a[k] == b[k], k
    assert a["carriages"]["defaults"] == b["carriages"]["defaults"]
    print(f"cdpr commission identify, 16 drives at 10 ms: {took:.1f} s")


def test_cli_json_in_place_on_a_subset_at_40ms(field: Field, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    src = field_config(tmp_path)
    code, out, err = run(capsys, field.args("--config", str(src), "--nodes", "1-4", "--sync-ms", "40", "--yes",
                                            "--json", "--in-place"))
    assert code == 0, err
    doc = json.loads(out)
    assert doc["result"] == "ok" and doc["sync_period_ms"] == 40 and sorted(doc["drives"]) == ["1", "2", "3", "4"]
    assert doc["written"] == str(src) and doc["excitation"]["rope_inconsistency_mm"] <= 0.5 + 1e-9
    assert "identified at 40 ms; the YAML runs at bus.sync_period_ms 10" in err
    cfg = load_config(src)
    check_models({n: field.models[n] for n in (1, 2, 3, 4)}, {n: cfg.carriage(n).drive for n in (1, 2, 3, 4)}, 0.04)
    assert cfg.carriage(5).drive == DriveModel(0.045, 2, "none")           # not identified: the defaults
    assert cfg.identification["sync_period_ms"] == 40 and sorted(cfg.identification["fit_rms_mm"]) == [1, 2, 3, 4]
    assert cfg.bus["sync_period_ms"] == 10


def test_cli_refusals_are_one_line_and_move_nothing(field: Field, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    src = field_config(tmp_path)
    exists = tmp_path / "exists.yaml"
    exists.write_text("x")
    cases = [
        (["--config", str(src), "--nodes", "1", "--yes"], 2, "--nodes 1 splits rope 1"),
        (["--config", str(src), "--nodes", "1-3", "--yes"], 2, "select node 4 too"),
        (["--config", str(src)], 2, "add --yes to confirm (no terminal to ask on)"),
        (["--config", str(src), "--yes", "--write-config", str(exists)], 2, "exists: refusing to overwrite"),
        (["--config", str(src), "--yes", "--write-config", str(src)], 2, "is the input config"),
        (["--yes", "--in-place"], 2, "is a shipped config"),
        (["--config", str(src), "--yes", "--in-place", "--write-config", str(tmp_path / "n.yaml")], 2, "give one"),
        (["--config", str(src), "--yes", "--sync-ms", "0.5"], 2, "--sync-ms 0.5"),
    ]
    before = field.positions()
    text = src.read_text()
    for argv, want, needle in cases:
        code, out, err = run(capsys, field.args(*argv))
        lines = err.strip().splitlines()
        assert code == want and needle in lines[-1], (argv, code, err)
        assert [ln for ln in lines if ln.startswith("cdpr commission:")] == [lines[-1]]
        assert len([ln for ln in lines if "error" in ln]) == 1, lines
    assert field.positions() == before and src.read_text() == text and exists.read_text() == "x"


def test_run_identify_refuses_and_writes_nothing_when_a_fit_is_refused(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    cfg = load_config(wrong_config(tmp_path))
    dst = tmp_path / "never.yaml"
    args = argparse.Namespace(yes=True, json=False, in_place=False, write_config=str(dst))
    with SimRig(cfg, mode="lockstep") as rig:
        rig.start()
        rig.net.drives[8].axis.stuck = True
        with link_on(cfg, rig.bus, cfg.nodes, clock=rig.clock) as lk:
            code = ci.run_identify(args, lk, cfg.nodes)
    out, err = capsys.readouterr()
    assert code == 1 and not dst.exists()
    assert "cdpr commission identify: node 8 did not move" in err and "REFUSED" in out


# --------------------------------------------------------------------------- the written config

UNLIKE_SHIPPED = "tau_ms=14,delay=1,interp=none"   # one response for all (feed-forward leads alike), not the YAML's


def test_identified_config_runs_a_stride_clean_at_40ms(tmp_path: Path) -> None:
    T = 0.04
    cfg = load_config(wrong_config(tmp_path))
    ident, truth = lockstep_identify(cfg, UNLIKE_SHIPPED, T)
    dst = tmp_path / "identified.yaml"
    text, kept, _ = ci.config_text(cfg, ident, dst)
    ci.write_text(dst, text)
    assert kept
    run_cfg = load_config(dst)
    assert any(truth[c.node] != c.drive for c in SHIPPED.carriage_list)
    res, rig, lines = run_on_rig(run_cfg, demo_stride(run_cfg, 3.0, T), period_s=T, dynamics=UNLIKE_SHIPPED)
    s = res.summary
    assert res.exit_code == 0 and res.reason is None, lines[-3:]
    assert s["peak_carriage_fraction"] >= 0.8 and s["following_max_mm"] < 0.01 and s["residual_comp_max_mm"] < 0.01, s
    print(f"stride at 40 ms on the identified config: 0 alarms, following max {s['following_max_mm'] * 1e3:.3f} µm, "
          f"compensated residual max {s['residual_comp_max_mm'] * 1e3:.3f} µm")


def test_identification_section_is_validated() -> None:
    doc = yaml.safe_load(default_config_path().read_text())
    doc["identification"] = {"sync_period_ms": 10, "serial_numbers": {1: 0x1234}, "fit_rms_mm": {1: 2e-5},
                             "worst_at_speed_mm": {1: 0.002}}
    cfg = parse_config(yaml.safe_dump(doc), file="robot.yaml")
    assert cfg.identification == {"sync_period_ms": 10.0, "serial_numbers": {1: 0x1234}, "fit_rms_mm": {1: 2e-5},
                                  "worst_at_speed_mm": {1: 0.002}}
    assert SHIPPED.identification == {}
    bad = [({"sync_period_ms": 0}, "identification.sync_period_ms: must be > 0"),
           ({"fit_rms_mm": {1: 0.001}}, "identification.sync_period_ms: missing required key"),
           ({"sync_period_ms": 10, "serial_numbers": {99: 1}}, "identification.serial_numbers.99: node 99 is not in"),
           ({"sync_period_ms": 10, "serial_numbers": {1: -1}}, "identification.serial_numbers.1: must be >= 0"),
           ({"sync_period_ms": 10, "fit_rms_mm": {1: 5.0}}, "identification.fit_rms_mm.1: must be <= 1"),
           ({"sync_period_ms": 10, "fit_rms_mm": [1]}, "identification.fit_rms_mm: expected a mapping"),
           ({"sync_period_ms": 10, "fit_rms": {}}, "did you mean 'fit_rms_mm'")]
    for sec, needle in bad:
        doc["identification"] = sec
        with pytest.raises(ConfigError) as info:
            parse_config(yaml.safe_dump(doc), file="robot.yaml")
        assert needle in str(info.value) and "\n" not in str(info.value), (sec, str(info.value))


def test_copy_keeps_paths_valid_merges_and_falls_back(tmp_path: Path) -> None:
    src = tmp_path / "a" / "robot.yaml"
    dst = tmp_path / "b" / "c" / "robot.yaml"
    rebase = rebaser(src, dst)
    assert rebase("eds/drive.eds") == "../../a/eds/drive.eds" and rebase("/abs/x.eds") == "/abs/x.eds"
    text = ("# robot\neds: [eds/one.eds, /abs/two.eds]   # a list of paths\ncarriages:\n  defaults: {lag_s: 0.02}\n"
            "  overrides:\n    3: {travel_mm: [0, 350]}   # keep me\n  rope_of_node: {1: 1}\n"
            "drives:\n  eds: 'vendor/x.eds'\n  nodes:\n    3: {eds: n3.eds}   # node 3's own\n"
            "    4: {eds: /abs/n4.eds}\n")
    sec = {"sync_period_ms": 10, "serial_numbers": {3: 7}, "fit_rms_mm": {3: 1.5e-05}, "worst_at_speed_mm": {3: 0.001}}
    ov = {3: {"lag_s": 0.0123, "delay_periods": 1, "interpolation": "none", "velocity_feed_forward": False}}
    out, kept = identified_text(text, src, dst, ov, sec, f"{HEADER_MARK}: test")
    assert kept and "# keep me" in out and "# a list of paths" in out
    doc = yaml.safe_load(out)
    assert doc["eds"] == ["../../a/eds/one.eds", "/abs/two.eds"] and doc["drives"]["eds"] == "../../a/vendor/x.eds"
    assert doc["drives"]["nodes"] == {3: {"eds": "../../a/n3.eds"}, 4: {"eds": "/abs/n4.eds"}}
    assert "# node 3's own" in out
    assert doc["carriages"]["overrides"][3] == {"travel_mm": [0, 350], **ov[3]}
    assert doc["identification"] == sec
    # identified again: one header, the section replaced, other nodes' overrides kept
    again, kept = identified_text(out, dst, dst, {4: ov[3]}, {**sec, "sync_period_ms": 20}, f"{HEADER_MARK}: again")
    assert kept and again.count(HEADER_MARK) == 1 and again.startswith(f"{HEADER_MARK}: again")
    doc2 = yaml.safe_load(again)
    assert sorted(doc2["carriages"]["overrides"]) == [3, 4] and doc2["identification"]["sync_period_ms"] == 20
    assert doc2["eds"] == doc["eds"]
    # a layout the text edit does not handle (flow-style carriages) is dumped whole, with the same data
    flowed = "carriages: {defaults: {lag_s: 0.02}, rope_of_node: {1: 1}}\n"
    dumped, kept = identified_text(flowed, src, src, ov, sec, f"{HEADER_MARK}: flow")
    assert not kept and yaml.safe_load(dumped)["carriages"]["overrides"] == ov and dumped.startswith(HEADER_MARK)


def test_demo_identify_path_is_the_command_one() -> None:
    """`cdpr demo` calls identify_in_process, which runs `identify`, the command's record and fit."""
    import inspect

    from tools import cli_run

    assert "identify_in_process" in inspect.getsource(cli_run._demo_identify)
    assert "ident = identify(lk, ns, ex" in inspect.getsource(ci.identify_in_process)
    with pytest.raises(UserError, match="splits rope 1"):
        ci.rope_pairs(SHIPPED, [1, 3, 4])
