"""The master side of the vcan master tests and bench: bring 16 drives up and run CSP on a gentle sinusoid.

Run as its own process (`python -m tools.vcan.csp_master --channel vcan0 [--period-ms 20] [--cycles 0]
[--no-sync-watch]`) it prints one JSON line per milestone on stdout (`up`, `csp`, `progress` every
`--report-every` cycles, `done`), so a test can kill -9 it mid-CSP and watch the drives stop on
their own.  `start_sim` runs `cdpr sim` in another process and waits for every boot-up.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bridge.assembly import master_settings as run_settings  # noqa: E402
from bridge.config import load_config  # noqa: E402
from bridge.startup import StartUp  # noqa: E402
from drivers.cia402 import State  # noqa: E402
from drivers.master import ConfigureReport, Master, StateReport  # noqa: E402
from drivers.settings import MasterSettings  # noqa: E402

CONFIG = ROOT / "config" / "skatebot.yaml"
NODES = tuple(range(1, 17))
OD_SYNC_LOSS_PERIODS = 0x2000  # simulator object: SYNC-loss watch in periods (0 = off)


def cdpr_command() -> list[str]:
    """The cdpr entry point of this interpreter's environment."""
    exe = Path(sys.executable).with_name("cdpr")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "tools.cli"]


def start_sim(channel: str, nodes: Sequence[int] = NODES, *, config: Path = CONFIG, heartbeat_ms: int = 100,
              extra: Sequence[str] = (), timeout_s: float = 60.0) -> subprocess.Popen[str]:
    """`cdpr sim` for `nodes` in its own process (producer heartbeat from boot, so a master started later
    sees every node); returns once every node's boot-up was seen on `channel`. RuntimeError if not."""
    listener = can.Bus(interface="socketcan", channel=channel,
                       can_filters=[{"can_id": 0x700, "can_mask": 0x780, "extended": False}])
    cmd = [*cdpr_command(), "sim", "--config", str(config), "--interface", "socketcan", "--channel", channel,
           "--nodes", ",".join(str(n) for n in nodes), "--heartbeat-ms", str(heartbeat_ms), *extra]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    want = set(nodes)
    booted: set[int] = set()
    t0 = time.monotonic()
    try:
        while booted < want and time.monotonic() - t0 < timeout_s and proc.poll() is None:
            msg = listener.recv(timeout=0.5)
            if msg is not None and msg.arbitration_id - 0x700 in want and bytes(msg.data) == b"\x00":
                booted.add(msg.arbitration_id - 0x700)
    finally:
        listener.shutdown()
    if booted < want:
        out = ""
        if proc.poll() is None:
            proc.kill()
        out = proc.communicate(timeout=10)[0] or ""
        raise RuntimeError(f"cdpr sim: no boot-up from nodes {sorted(want - booted)} within {timeout_s:.0f} s "
                           f"(exit {proc.returncode}): {out.strip()[-300:]}")
    return proc


def stop_process(proc: subprocess.Popen[str], timeout_s: float = 10.0) -> int:
    """SIGINT, then SIGKILL after timeout_s; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(2)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
    if proc.stdout is not None:
        proc.stdout.close()
    return proc.returncode


def make_master(bus: can.BusABC, settings: MasterSettings) -> Master:
    """A Master on `bus` with `settings`."""
    return Master(bus, settings)


def master_settings(period_ms: float, nodes: Sequence[int] = NODES, config: Path = CONFIG,
                    sdo_timeout_ms: float | None = None, **bus_overrides: float) -> MasterSettings:
    """The settings `cdpr run` gives the master (bridge/assembly.py) for `nodes`, with the SYNC period,
    any `bus` key of the robot YAML and (if given) the SDO timeout overridden."""
    cfg = load_config(config)
    cfg = dataclasses.replace(cfg, bus={**cfg.bus, **bus_overrides})
    settings = dataclasses.replace(run_settings(cfg, period_ms / 1000.0), nodes=tuple(nodes))
    if sdo_timeout_ms is not None:
        settings = dataclasses.replace(settings, sdo_timeout_s=sdo_timeout_ms / 1000.0)
    return settings


@dataclass
class BringUp:
    """What bringing the drives up took: the configure and enable reports, and real seconds per step."""

    configure: ConfigureReport
    enable: StateReport
    boot_s: float
    start_s: float
    hold_before: list[int]


def bring_up(master: Master, extra_writes: Sequence[tuple[int, int, bytes]] = ()) -> BringUp:
    """The start-up of `cdpr run` (bridge/startup.py) for drives that are booting now: wait for every
    boot-up, configure (read back), write `extra_writes` (index, sub, data) to every node, NMT start and
    CSP, enable all in parallel."""
    t0 = time.perf_counter()
    su = StartUp(master)
    try:
        su.boot(reset=False)
        t1 = time.perf_counter()
        rep = su.configure()
        _write_all(master, extra_writes)
        t2 = time.perf_counter()
        su.operational()
        hold = list(master.cycle.positions)
        en = su.enable()
    finally:
        su.close()
    return BringUp(rep, en, t1 - t0, time.perf_counter() - t2, hold)


def _write_all(master: Master, writes: Sequence[tuple[int, int, bytes]]) -> None:
    """SDO download of each (index, sub, data) to every node; RuntimeError naming each that failed."""
    if not writes:
        return
    trs = master.sdo_batch(downloads=[(n, i, s, d) for n in master.nodes for i, s, d in writes])
    bad = [f"node {t.node}: {t.error}" for t in trs if t.error is not None]
    if bad:
        raise RuntimeError("extra writes failed: " + "; ".join(bad))


def _pct(xs: Sequence[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


@dataclass
class CspStats:
    """Counters and timing of a CSP run: TPDOs missing/late, cycle intervals and exchange times (s)."""

    period_s: float
    cycles: int = 0
    missing: int = 0
    late: int = 0
    max_lag_counts: int = 0
    max_travel_counts: int = 0
    overruns: int = 0
    intervals: list[float] = field(default_factory=list)
    exchange_s: list[float] = field(default_factory=list)
    rx_s: list[float] = field(default_factory=list)
    faulted: list[int] = field(default_factory=list)

    def summary(self) -> dict[str, float | int]:
        """The numbers as a flat dict (ms for times), for JSON lines and `vcan measurement:` properties."""
        ms = 1000.0
        iv = self.intervals or [float("nan")]
        return {"period_ms": round(self.period_s * ms, 3), "cycles": self.cycles, "missing": self.missing,
                "late": self.late, "overruns": self.overruns, "max_lag_counts": self.max_lag_counts,
                "max_travel_counts": self.max_travel_counts,
                "interval_mean_ms": round(statistics.fmean(iv) * ms, 3),
                "interval_min_ms": round(min(iv) * ms, 3), "interval_max_ms": round(max(iv) * ms, 3),
                "interval_p99_ms": round(_pct(iv, 0.99) * ms, 3),
                "exchange_median_ms": round(_pct(self.exchange_s, 0.5) * ms, 3),
                "exchange_p99_ms": round(_pct(self.exchange_s, 0.99) * ms, 3),
                "rx_median_ms": round(_pct(self.rx_s, 0.5) * ms, 3), "rx_max_ms": round(max(self.rx_s or [0]) * ms, 3)}


def sinusoid_targets(hold: Sequence[int], master: Master, amplitude_counts: int) -> Callable[[float], np.ndarray]:
    """t -> targets: each axis moves amp·(1 − cos(2π t / 2 s)) away from its hold position, towards the middle
    of its software limits (starts with zero speed: no jump); axis i gets amp·(1 + i/16)."""
    start = np.asarray(hold, dtype=np.int64)
    lo = np.array([master.settings.soft_limits[n][0] for n in master.nodes], dtype=np.int64)
    hi = np.array([master.settings.soft_limits[n][1] for n in master.nodes], dtype=np.int64)
    sign = np.where(start < (lo + hi) // 2, 1, -1)
    amp = amplitude_counts * (1.0 + np.arange(len(start)) / len(start)) / 2.0 * sign

    def at(t: float) -> np.ndarray:
        return np.clip(start + np.rint(amp * (1.0 - math.cos(math.pi * t))), lo, hi).astype(np.int32)

    return at


def run_csp(master: Master, cycles: int, *, amplitude_counts: int = 26214,
            on_cycle: Callable[[int, CspStats], None] | None = None) -> CspStats:
    """`cycles` paced SYNC cycles (period from the settings) in CSP on a sinusoid from the hold positions;
    counts missing/late TPDO1s and drives that left OPERATION ENABLED."""
    period = master.settings.sync_period_s
    st = CspStats(period)
    hold = [int(p) for p in master.hold]
    target_at = sinusoid_targets(hold, master, amplitude_counts)
    cw = np.full(len(master.nodes), 0x0F, dtype=np.int64)
    c = master.cycle.counters
    miss0, late0 = sum(c.missing), sum(c.late)
    start = np.asarray(hold, dtype=np.int64)
    prev_tg: np.ndarray | None = None
    t0 = time.perf_counter()
    last = None
    for k in range(cycles):
        due = t0 + k * period
        wait = due - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        elif k and -wait > period:
            st.overruns += 1
        ts = time.perf_counter()
        if last is not None:
            st.intervals.append(ts - last)
        last = ts
        tg = target_at(k * period)
        res = master.exchange(cw, tg)
        st.exchange_s.append(time.perf_counter() - ts)
        st.rx_s.append(res.rx_s)
        st.cycles += 1
        pos = res.positions.astype(np.int64)
        if prev_tg is not None:  # the TPDO of this SYNC reports the motion toward the previous target
            st.max_lag_counts = max(st.max_lag_counts, int(np.abs(pos - prev_tg).max()))
        st.max_travel_counts = max(st.max_travel_counts, int(np.abs(pos - start).max()))
        prev_tg = tg.astype(np.int64)
        for i, s in enumerate(res.states):
            if s is not State.OPERATION_ENABLED and master.nodes[i] not in st.faulted:
                st.faulted.append(master.nodes[i])
        st.missing, st.late = sum(c.missing) - miss0, sum(c.late) - late0
        if on_cycle is not None:
            on_cycle(k, st)
    master.hold = [int(p) for p in master.cycle.positions]  # hold where the axes ended up
    return st


def _emit(kind: str, **data: object) -> None:
    print(json.dumps({"event": kind, "t": time.time(), **data}), flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: bring up, CSP for --cycles (0: until killed), disable, stop; JSON lines on stdout."""
    ap = argparse.ArgumentParser(prog="python -m tools.vcan.csp_master", description=__doc__.splitlines()[0])
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--config", type=Path, default=CONFIG)
    ap.add_argument("--period-ms", type=float, default=20.0)
    ap.add_argument("--cycles", type=int, default=0, help="CSP cycles (0: run until killed)")
    ap.add_argument("--report-every", type=int, default=25)
    ap.add_argument("--sdo-timeout-ms", type=float, default=None, help="SDO timeout (default: the YAML's)")
    ap.add_argument("--no-sync-watch", action="store_true",
                    help="switch the simulated drives' SYNC-loss watch off (0x2000 = 0): only 0x1016 can stop them")
    args = ap.parse_args(argv)
    settings = master_settings(args.period_ms, config=args.config, sdo_timeout_ms=args.sdo_timeout_ms)
    bus = can.Bus(interface="socketcan", channel=args.channel)
    master = make_master(bus, settings)
    try:
        extra = [(OD_SYNC_LOSS_PERIODS, 0, b"\x00")] if args.no_sync_watch else []
        up = bring_up(master, extra)
        _emit("up", nodes=list(master.nodes), enable_cycles=up.enable.cycles,
              master_consumer_ms=settings.master_consumer_ms, master_heartbeat_ms=settings.master_heartbeat_s * 1000)
        _emit("csp", period_ms=args.period_ms)

        def report(k: int, st: CspStats) -> None:
            if (k + 1) % args.report_every == 0:
                _emit("progress", cycles=st.cycles, missing=st.missing, late=st.late)

        chunk = args.cycles or 1_000_000
        st = run_csp(master, chunk, on_cycle=report)
        master.disable_all(check=False)
        master.stop()
        _emit("done", **st.summary())
        return 0 if st.missing == 0 and not st.faulted else 1
    finally:
        master.close()
        bus.shutdown()


if __name__ == "__main__":
    sys.exit(main())
