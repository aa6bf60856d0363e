"""Fuzzing: random and mutated frames through every frame decoder and a cycling master, random and
mutated lines through every CAN-log reader. Nothing may escape: a decoder either takes a frame or
rejects it in its documented way (a counted kind: an `unexpected` SDO answer, a malformed TPDO, a
ValueError of a pure decoder, a bad log line by reason), and every rejection is counted by kind.

Frames come from templates of each protocol family (NMT, SYNC, EMCY, TPDO1/2, RPDO1, SDO both ways,
heartbeat, SocketCAN error frames, ids anywhere in 11 and 29 bits) and are then mutated: bits flipped,
cut short, lengthened with random bytes (up to the 64 of CAN FD), replaced by random bytes, moved to a
neighbouring or random id, flagged RTR, extended or error frame. Deterministic for a seed.
"""
from __future__ import annotations

import argparse
import functools
import json
import random
import re
import struct
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

NODES = tuple(range(1, 17))
_NUM = re.compile(r"0x[0-9A-Fa-f]+|\d+(\.\d+)?")


def kind_of(exc: BaseException) -> str:
    """An exception as a rejection kind: its type and message with the numbers taken out."""
    return f"{type(exc).__name__}: {_NUM.sub('N', str(exc))[:60]}"


@dataclass
class Tally:
    """One decoder's count: cases fed, outcomes by kind, exceptions that escaped (with a first example)."""

    name: str
    cases: int = 0
    outcomes: Counter[str] = field(default_factory=Counter)
    escaped: Counter[str] = field(default_factory=Counter)
    examples: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def escape(self, exc: BaseException, what: str) -> None:
        """An exception got out of the decoder: a finding."""
        k = kind_of(exc)
        self.escaped[k] += 1
        self.examples.setdefault(k, what)

    def line(self) -> str:
        """One line for the report."""
        top = ", ".join(f"{k} {n:,}" for k, n in self.outcomes.most_common())
        esc = sum(self.escaped.values())
        return f"  {self.name:24s} {self.cases:>10,}  escaped {esc:<3d} {top}"

    def as_json(self) -> dict[str, Any]:
        """Plain values."""
        return {"cases": self.cases, "outcomes": dict(self.outcomes), "escaped": dict(self.escaped),
                "examples": self.examples, "wall_s": self.wall_s, **self.extra}


# =========================================================================== frames

@dataclass(frozen=True)
class Frame:
    """A frame as the bus would hand it over."""

    aid: int
    data: bytes
    ext: bool = False
    rtr: bool = False
    err: bool = False

    def message(self, timestamp: float = 0.0) -> can.Message:
        """As a python-can Message (CAN FD when longer than 8 bytes)."""
        return can.Message(arbitration_id=self.aid, data=self.data, is_extended_id=self.ext, is_remote_frame=self.rtr,
                           is_error_frame=self.err, is_fd=len(self.data) > 8, timestamp=timestamp,
                           check=False)

    def __str__(self) -> str:
        flags = "".join(f for f, on in (("x", self.ext), ("r", self.rtr), ("e", self.err)) if on)
        return f"{self.aid:03X}{flags}#{self.data.hex()}"


class FrameGen:
    """Templates of every protocol family, then mutations (see module doc)."""

    def __init__(self, seed: int) -> None:
        self.r = random.Random(seed)

    def _bytes(self, n: int) -> bytes:
        return self.r.getrandbits(8 * n).to_bytes(n, "little") if n else b""

    def template(self, family: str | None = None) -> Frame:
        """A well-formed frame of one family (random if not given)."""
        r = self.r
        fam = family or r.choice(("nmt", "sync", "emcy", "tpdo1", "tpdo2", "rpdo1", "sdo_tx", "sdo_rx", "heartbeat",
                                  "error", "any", "any"))
        node = r.choice(NODES) if r.random() < 0.9 else r.randint(0, 127)
        if fam == "nmt":
            return Frame(0x000, bytes((r.choice((1, 2, 0x80, 0x81, 0x82, r.randint(0, 255))), r.randint(0, 127))))
        if fam == "sync":
            return Frame(0x080, b"" if r.random() < 0.8 else bytes((r.randint(0, 255),)))
        if fam == "emcy":
            code = r.choice((0x0000, 0x8130, 0x8611, 0x2310, 0x5530, r.getrandbits(16)))
            return Frame(0x080 + node, struct.pack("<HB5s", code, r.getrandbits(8), self._bytes(5)))
        if fam == "tpdo1":
            return Frame(0x180 + node, struct.pack("<Hi", r.choice((0x1237, 0x0237, 0x0218, 0x0250, r.getrandbits(16))),
                                                   r.randint(-2**31, 2**31 - 1)))
        if fam == "tpdo2":
            return Frame(0x280 + node, struct.pack("<ih", r.randint(-2**31, 2**31 - 1), r.randint(-2**15, 2**15 - 1)))
        if fam == "rpdo1":
            return Frame(0x200 + node, struct.pack("<Hi", r.getrandbits(16), r.randint(-2**31, 2**31 - 1)))
        if fam in ("sdo_tx", "sdo_rx"):
            return Frame((0x580 if fam == "sdo_tx" else 0x600) + node, self.sdo_payload())
        if fam == "heartbeat":
            return Frame(0x700 + node if r.random() < 0.9 else 0x77F,
                         bytes((r.choice((0, 4, 5, 0x7F, 0x85, r.getrandbits(8))),)))
        if fam == "error":
            cls = r.choice((0x004, 0x040, 0x100, 0x200 | 0x004, 0x020, 0x080, r.getrandbits(12)))
            data = bytes((0, r.choice((0x04, 0x08, 0x10, 0x20, 0x40, r.getrandbits(8))), 0, 0, 0, 0,
                          r.getrandbits(8), r.getrandbits(8)))
            return Frame(cls, data, err=True)
        if r.random() < 0.2:
            return Frame(r.getrandbits(29), self._bytes(r.randint(0, 8)), ext=True)
        return Frame(r.getrandbits(11), self._bytes(r.randint(0, 8)))

    def sdo_payload(self) -> bytes:
        """An SDO frame of any command specifier: initiate, segment, abort, with a plausible multiplexer."""
        r = self.r
        cs = r.choice((0x40, 0x43, 0x47, 0x4B, 0x4F, 0x41, 0x60, 0x70, 0x00, 0x10, 0x01, 0x0B, 0x20, 0x30, 0x23,
                       0x2B, 0x2F, 0x21, 0x22, 0x60, 0x80, r.getrandbits(8)))
        index = r.choice((0x1000, 0x1008, 0x1016, 0x1017, 0x1018, 0x1400, 0x1600, 0x1800, 0x1A00, 0x6040, 0x6041,
                          0x6060, 0x6064, 0x607A, 0x6065, 0x2000, 0x603F, r.getrandbits(16)))
        return struct.pack("<BHB4s", cs, index, r.randint(0, 5) if r.random() < 0.9 else r.getrandbits(8),
                           self._bytes(4))

    def mutate(self, f: Frame) -> Frame:
        """Zero to three of the mutations of the module doc."""
        r = self.r
        aid, data, ext, rtr, err = f.aid, bytearray(f.data), f.ext, f.rtr, f.err
        for _ in range(r.choice((0, 1, 1, 2, 3))):
            op = r.randrange(9)
            if op == 0 and data:
                i = r.randrange(len(data))
                data[i] ^= 1 << r.randrange(8)
            elif op == 1:
                del data[r.randint(0, len(data)):]
            elif op == 2:
                data += self._bytes(r.randint(1, 8 - len(data) if len(data) < 8 else 1))
            elif op == 3:
                data = bytearray(self._bytes(r.randint(0, 8)))
            elif op == 4:
                aid = (aid + r.choice((-1, 1, -0x80, 0x80, 0x100))) & (0x1FFFFFFF if ext else 0x7FF)
            elif op == 5:
                ext = not ext
                aid &= 0x1FFFFFFF if ext else 0x7FF
            elif op == 6:
                rtr = not rtr
            elif op == 7 and r.random() < 0.2:
                err = not err
            elif op == 8 and r.random() < 0.1:
                data += self._bytes(r.choice((4, 8, 16, 24, 56)))    # CAN FD lengths, up to 64
        return Frame(aid, bytes(data[:64]), ext, rtr, err)

    def frames(self, n: int, family: str | None = None) -> Iterator[Frame]:
        """n frames: a template each, then its mutations (a quarter stay well-formed)."""
        for _ in range(n):
            f = self.template(family)
            yield f if self.r.random() < 0.25 else self.mutate(f)


# =========================================================================== the decoders

def _feed(tally: Tally, frames: Iterator[Frame], fn: Callable[[Frame], str],
          rejects: tuple[type[BaseException], ...] = ()) -> Tally:
    t0 = time.perf_counter()
    for f in frames:
        tally.cases += 1
        try:
            tally.outcomes[fn(f)] += 1
        except rejects as exc:
            tally.outcomes[kind_of(exc)] += 1
        except Exception as exc:  # noqa: BLE001 - an escape is the finding this counts
            tally.escape(exc, str(f))
    tally.wall_s = time.perf_counter() - t0
    return tally


def fuzz_pure(gen: FrameGen, n: int) -> list[Tally]:
    """The pure decoders: classify, NMT, heartbeat, EMCY (both), SocketCAN error frames."""
    from drivers import emcy, protocol as p
    from drivers.canerror import decode_socketcan_error

    def classify(f: Frame) -> str:
        return p.classify(f.aid if not f.ext else f.aid | 0x800)[0].value

    def nmt(f: Frame) -> str:
        p.decode_nmt(f.data)
        return "ok"

    def heartbeat(f: Frame) -> str:
        return p.decode_heartbeat(f.data).name.lower()

    def emcy_both(f: Frame) -> str:
        emcy.decode_emcy(f.data)            # the consumer's: a frame under 3 bytes reads as code 0xFFFF
        try:
            p.decode_emcy(f.data)
        except ValueError as exc:
            return "short: the consumer's code 0xFFFF, " + kind_of(exc)
        return "ok"

    def error(f: Frame) -> str:
        reading = decode_socketcan_error(f.message())
        return "restarted" if reading.restarted else (reading.tier.name.lower() if reading.tier else "no tier")

    return [_feed(Tally("protocol classify"), gen.frames(n), classify),
            _feed(Tally("NMT decode"), gen.frames(n, "nmt"), nmt, (ValueError,)),
            _feed(Tally("heartbeat decode"), gen.frames(n, "heartbeat"), heartbeat, (ValueError,)),
            _feed(Tally("EMCY decode"), gen.frames(n, "emcy"), emcy_both, (ValueError,)),
            _feed(Tally("error frame decode"), gen.frames(n, "error"), error)]


def fuzz_sdo_client(gen: FrameGen, n: int) -> Tally:
    """The SDO client (SdoEngine.on_frame) with a transfer in every state for the node the answer names."""
    from drivers.events import SteppedClock
    from drivers.sdo import SdoEngine

    eng = SdoEngine(lambda cob, data: None, SteppedClock(0.0), timeout_s=0.1, retries=0)
    r = gen.r
    finished: list[str] = []

    def start(node: int) -> None:
        kind = r.randrange(3)
        index = r.choice((0x6041, 0x1018, 0x1008, 0x1016))
        tr = (eng.upload(node, index, 0) if kind == 0 else
              eng.download(node, index, 0, gen._bytes(r.randint(1, 4))) if kind == 1 else
              eng.download(node, index, 0, gen._bytes(r.randint(5, 30))))
        tr.on_done = lambda t: finished.append(_sdo_outcome(t))

    def answer(f: Frame) -> tuple[int, bytes]:
        """Half the frames: an answer shaped for the node's transfer (its multiplexer, a command
        specifier of its phase, the toggle right or wrong), then maybe mutated; else the frame as it is."""
        node = f.aid - 0x580 if 0x581 <= f.aid <= 0x5FF else r.choice(NODES)
        if node in NODES and eng.pending(node) == 0:
            start(node)
        tr = eng._active.get(node)
        if tr is None or r.random() < 0.5:
            return node, f.data
        tog = tr.toggle << 4 if r.random() < 0.9 else (tr.toggle ^ 1) << 4
        if tr.phase.name == "INIT":
            cs = (r.choice((0x43, 0x47, 0x4B, 0x4F, 0x41, 0x40, 0x42) if tr.upload else (0x60, 0x61))
                  if r.random() < 0.85 else r.choice((0x80, r.getrandbits(8))))
            body = struct.pack("<I", r.randint(0, 40)) if cs == 0x41 else gen._bytes(4)
            data = struct.pack("<BHB4s", cs, tr.index, tr.sub, body)
        elif tr.upload:
            data = bytes((tog | r.randint(0, 7) << 1 | (r.random() < 0.3),)) + gen._bytes(7)
        else:
            data = bytes((0x20 | tog,)) + bytes(7)
        g = Frame(0x580 + node, data)
        return node, (g if r.random() < 0.7 else gen.mutate(g)).data

    def feed(f: Frame) -> str:
        node, data = answer(f)
        unexpected = eng.unexpected
        tr = eng._active.get(node)
        phase = tr.phase.name.lower() if tr is not None else "none"
        finished.clear()
        eng.on_frame(node, data)
        if eng.unexpected > unexpected:
            return "ignored (no transfer, short or stale)"
        if finished:
            return f"finished: {finished[0]}"
        return f"taken ({phase} phase)"

    return _feed(Tally("SDO client"), gen.frames(n, "sdo_tx"), feed)


def _sdo_outcome(tr: Any) -> str:
    err = tr.error
    if err is None:
        return "ok"
    code = getattr(err, "code", None)
    who = "server" if getattr(err, "by_server", True) else "client"
    return f"aborted by {who}" + (f" 0x{code:08X}" if code is not None and who == "client" else "")


def _sim_drive() -> Any:
    """One simulated drive (node 1, default parameters), its frames collected instead of sent."""
    from drivers.events import SteppedClock
    from drivers.sim import drive_params_from_mm
    from drivers.sim.slave import SimDrive

    params = drive_params_from_mm([1], counts_per_mm=13107.2, max_speed_mm_s=250.0, max_accel_mm_s2=5000.0,
                                  lag_s=0.02)
    sent: list[tuple[int, bytes]] = []
    d = SimDrive(1, params[1], lambda cob, data: sent.append((cob, bytes(data))), SteppedClock(0.0))
    d.boot()
    d.sent = sent  # type: ignore[attr-defined]  # the fuzz target's frames, read by its checks
    return d


def fuzz_sdo_server(gen: FrameGen, n: int) -> Tally:
    """The simulated drive's SDO server (every request answered or ignored, never raised)."""
    from drivers import protocol as p, sdo_codec as sc

    d = _sim_drive()
    fresh = [0]

    def feed(f: Frame) -> str:
        nonlocal d
        fresh[0] += 1
        if fresh[0] % 5000 == 0:        # random writes wander the drive's settings: a fresh one now and then
            d = _sim_drive()
        d.sent.clear()
        d.sdo.handle(f.data)
        if not d.sent:
            return "ignored" if len(f.data) != 8 else "no answer"
        data = d.sent[-1][1]
        if sc.command(data) == sc.CS_ABORT:
            return "abort: " + p.abort_text(sc.decode_abort(data)[2])[:40]
        return {sc.SCS_UPLOAD_INITIATE: "upload response", sc.SCS_DOWNLOAD_INITIATE: "download response",
                sc.SCS_UPLOAD_SEGMENT: "upload segment", sc.SCS_DOWNLOAD_SEGMENT: "download segment"}.get(
            sc.command(data), "other")

    return _feed(Tally("SDO server (sim)"), gen.frames(n, "sdo_rx"), feed)


class _NullBus:
    """A bus that takes every frame and has none to give."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Taken."""

    def recv(self, timeout: float | None = None) -> None:
        """Nothing."""
        return None

    def shutdown(self) -> None:
        """Nothing."""


@functools.lru_cache(maxsize=1)
def _settings() -> Any:
    from bridge.assembly import master_settings
    from bridge.config import load_config

    return master_settings(load_config(None), 0.01)


def _master(bus: Any, clock: Any = None) -> Any:
    from drivers.master import Master

    return Master(bus, _settings(), clock=clock)


def fuzz_master_dispatch(gen: FrameGen, n: int) -> Tally:
    """Master._dispatch: every frame the cycle does not consume (heartbeat, EMCY, SDO, NMT, errors …)."""
    from drivers.events import SteppedClock

    clock = SteppedClock(0.0)
    m = _master(_NullBus(), clock)
    events: Counter[str] = Counter()
    m.events.subscribe(lambda ev: events.update([ev.kind.value]))
    t = [0.0]

    def feed(f: Frame) -> str:
        t[0] += 0.0001
        clock.set(t[0])
        m._dispatch(f.message(t[0]), t[0])
        m._service(t[0])
        return "dispatched"

    tally = _feed(Tally("master dispatch"), gen.frames(n), feed)
    del tally.outcomes["dispatched"]
    tally.outcomes.update({f"counted {k}": v for k, v in m.stats.by_kind.items()})
    tally.extra["events"] = dict(events)
    tally.extra["foreign"] = m.stats.foreign
    tally.extra["second_master"] = m.stats.second_master
    m.close()
    return tally


class _ScriptBus:
    """The exchange's bus: hands out the frames queued for this cycle (a None in between ends the window
    early, as a deadline would); sends are taken."""

    def __init__(self) -> None:
        self.queue: list[can.Message | None] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Taken."""

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next queued frame (None when empty)."""
        return self.queue.pop(0) if self.queue else None


def fuzz_exchange(gen: FrameGen, n: int) -> Tally:
    """TPDO decode in the exchange (CyclicExchange): per cycle 0–48 frames, mostly TPDO1/TPDO2 of the
    16 nodes with mutated payloads, some before the window, some after a None (the deadline)."""
    from drivers.cycle import CyclicExchange
    from drivers.events import EventStream

    bus = _ScriptBus()
    dispatched = [0]
    events: Counter[str] = Counter()
    ev = EventStream()
    ev.subscribe(lambda e: events.update([e.kind.value]))
    limits = {x: (-2**31, 2**31 - 1) for x in NODES}
    cx = CyclicExchange(bus, NODES, limits,  # type: ignore[arg-type]  # _ScriptBus: a duck-typed bus
                        lambda msg, now: dispatched.__setitem__(0, dispatched[0] + 1), ev,
                        deadline_s=0.008)
    r = gen.r
    cw = np.full(16, 0x0F, dtype=np.int64)
    tg = np.zeros(16, dtype=np.int64)
    tally = Tally("TPDO decode (exchange)")
    t0 = time.perf_counter()
    now = 0.0
    while tally.cases < n:
        k = min(r.randint(0, 48), n - tally.cases)
        msgs: list[can.Message | None] = []
        for _ in range(k):
            fam = r.choice(("tpdo1", "tpdo1", "tpdo1", "tpdo2", None))
            f = gen.template(fam)
            f = f if r.random() < 0.3 else gen.mutate(f)
            msgs.append(f.message(time.time() + r.choice((0.0, 0.0, -1.0, 1.0))))
            if r.random() < 0.03:
                msgs.append(None)
        bus.queue = msgs
        tally.cases += k
        now += 0.01
        before = (cx.counters.malformed, sum(cx.counters.duplicates), sum(cx.counters.late), dispatched[0])
        try:
            res = cx.exchange(cw, tg, now)
        except Exception as exc:  # noqa: BLE001 - the fuzzer counts whatever escapes
            tally.escape(exc, " ".join(str(m.arbitration_id) for m in msgs if m is not None)[:200])
            continue
        after = (cx.counters.malformed, sum(cx.counters.duplicates), sum(cx.counters.late), dispatched[0])
        for name, b, a in zip(("malformed", "duplicate", "late/owed", "dispatched"), before, after):
            tally.outcomes[name] += a - b
        tally.outcomes["TPDO1 missing (node-cycles)"] += int(res.missing_mask.sum())
        tally.outcomes["cycles"] += 1
    tally.wall_s = time.perf_counter() - t0
    tally.extra["events"] = dict(events)
    cx.close()
    return tally


def fuzz_sim_network(gen: FrameGen, n: int) -> Tally:
    """The simulated drives' side (SimNetwork.dispatch: NMT, SYNC, RPDO, SDO, heartbeats) on 16 drives."""
    from bridge.config import load_config
    from bridge.demo import SimRig

    rig = SimRig(load_config(None))
    rig.start()
    net = rig.net
    stats0 = dict(net.stats)

    def feed(f: Frame) -> str:
        if f.ext or f.rtr or f.err:
            return "not a standard data frame (the receive loop drops it)"
        net.dispatch(f.aid, f.data)
        rig.clock.advance(0.0005)
        if net.stats["rx"] % 8 == 0:
            net.tick()
        return "dispatched"

    def frames() -> Iterator[Frame]:
        yield from gen.frames(n)
    tally = _feed(Tally("sim network (drives)"), frames(), feed)
    tally.extra["stats"] = {k: v - stats0.get(k, 0) for k, v in net.stats.items()}
    for k, v in tally.extra["stats"].items():
        tally.outcomes[f"net {k}"] = v
    rig.close()
    return tally


# =========================================================================== a running master

def fuzz_running_master(gen: FrameGen, n: int, rate_fps: float) -> Tally:
    """A Master on python-can virtual cycling at 10 ms (real time) while a second bus object feeds it
    `n` random and mutated frames at `rate_fps` (a 1 Mbit/s bus carries about 9,000 frames/s)."""
    from drivers.events import MonotonicClock

    channel = f"cdpr-fuzz-{id(gen)}"
    mbus = can.Bus(interface="virtual", channel=channel)
    src = can.Bus(interface="virtual", channel=channel)
    clock = MonotonicClock()
    m = _master(mbus, clock)
    events: Counter[str] = Counter()
    m.events.subscribe(lambda ev: events.update([ev.kind.value]))
    frames = gen.frames(n)              # made as they are sent: every one new
    state = {"sent": 0, "stop": False, "send_errors": 0}

    def source() -> None:
        t0 = time.perf_counter()
        i = 0
        while i < n and not state["stop"]:
            due = int((time.perf_counter() - t0) * rate_fps) + 1
            while i < min(due, n):
                msg = next(frames).message(time.time())
                try:
                    src.send(msg)
                except can.CanError:
                    state["send_errors"] += 1
                i += 1
            state["sent"] = i
            time.sleep(0.001)
        state["sent"] = i

    tally = Tally("running master")
    th = threading.Thread(target=source, name="fuzz-source", daemon=True)
    cw = np.full(16, 0x0F, dtype=np.int64)
    tg = np.zeros(16, dtype=np.int64)
    cycles = 0
    t0 = time.perf_counter()
    th.start()
    next_t = time.perf_counter()
    try:
        while th.is_alive() or mbus.recv(0.0) is not None:
            next_t += 0.01
            try:
                m.exchange(cw, tg)
            except Exception as exc:  # noqa: BLE001 - the fuzzer counts whatever escapes
                tally.escape(exc, "exchange")
            cycles += 1
            time.sleep(max(0.0, next_t - time.perf_counter()))
        for _ in range(3):               # what came in after the source ended
            m.exchange(cw, tg)
            cycles += 1
    finally:
        state["stop"] = True
        th.join(5.0)
        wall = time.perf_counter() - t0
        m.close()
        mbus.shutdown()
        src.shutdown()
    tally.cases = state["sent"]
    tally.wall_s = wall
    tally.outcomes.update({f"received {k}": v for k, v in m.stats.by_kind.items()})
    tally.outcomes["TPDO1/TPDO2 taken by the exchange"] = max(0, tally.cases - m.stats.received)
    tally.extra.update(events=dict(events), cycles=cycles, rate_fps=tally.cases / wall if wall else 0.0,
                       malformed=m.cycle.counters.malformed, send_errors=state["send_errors"])
    return tally


# =========================================================================== log readers

class LineGen:
    """Log lines of each text format from random frames, then mutated (characters flipped, cut,
    doubled, spaces and tabs inserted, random latin-1 garbage, very long lines)."""

    def __init__(self, seed: int) -> None:
        self.r = random.Random(seed)
        self.frames = FrameGen(seed + 1)

    def candump(self) -> str:
        from bridge.canlog import format_line

        f = self.frames.template()
        ts = self.r.uniform(0, 2e9)
        try:
            return format_line(ts, "can0", f.aid & (0x1FFFFFFF if f.ext else 0x7FF), f.data[:8], is_extended=f.ext,
                               is_rtr=f.rtr, is_error=f.err)
        except (ValueError, TypeError):
            return f"({ts:.6f}) can0 123#"

    def asc(self) -> str:
        r = self.r
        f = self.frames.template()
        ts = r.uniform(0, 1e5)
        if r.random() < 0.05:
            return r.choice(("date Mon Jan 1 00:00:00 2024", "base hex  timestamps absolute",
                             "base dec timestamps relative", "// comment", "Begin Triggerblock", "End TriggerBlock",
                             f"{ts:.6f} 1 ErrorFrame",
                             f"{ts:.6f} Start of measurement", "no internal events logged"))
        aid = f"{f.aid & 0x1FFFFFFF:X}x" if f.ext else f"{f.aid & 0x7FF:X}"
        if r.random() < 0.1:
            d = f.data[:64]
            return (f"{ts:.6f} CANFD 1 Rx {aid} 1 0 {len(d):x} {len(d)} " + " ".join(f"{b:02X}" for b in d)
                    + " 0 0 0 0 0")
        d = f.data[:8]
        return f"{ts:.6f} 1 {aid} {r.choice(('Rx', 'Tx'))} d {len(d)} " + " ".join(f"{b:02X}" for b in d)

    def mutate(self, line: str) -> str:
        r = self.r
        s = list(line)
        for _ in range(r.choice((0, 1, 1, 2, 3))):
            op = r.randrange(8)
            if op == 0 and s:
                s[r.randrange(len(s))] = chr(r.randrange(256))
            elif op == 1:
                del s[r.randint(0, len(s)):]
            elif op == 2 and s:
                i = r.randrange(len(s))
                s.insert(i, s[i])
            elif op == 3:
                s.insert(r.randint(0, len(s)), r.choice((" ", "\t", "  ", "#", "(", ")", "_", "R", "x", "-", ".")))
            elif op == 4 and s:
                del s[r.randrange(len(s))]
            elif op == 5:
                s = [chr(r.randrange(256)) for _ in range(r.randint(0, 40))]
            elif op == 6 and r.random() < 0.05:
                s += ["A"] * r.randint(100, 5000)
            elif op == 7 and r.random() < 0.2:
                s.insert(r.randint(0, len(s)), "\r")
        return "".join(s).replace("\n", " ")

    def lines(self, kind: str, n: int) -> Iterator[str]:
        """n lines of `kind` (a third left well-formed)."""
        make = self.candump if kind == "candump" else self.asc
        for _ in range(n):
            line = make()
            yield line if self.r.random() < 0.33 else self.mutate(line)


def fuzz_text_reader(gen: LineGen, kind: str, n: int, folder: Path, chunk: int = 20_000) -> Tally:
    """`n` lines of one text format through its reader (`read_log`), in files of `chunk` lines; the
    last line of each file is sometimes left without its newline (a cut-off write)."""
    from bridge.canlog import read_log

    tally = Tally(f"CAN-log reader: {kind}")
    suffix = ".log" if kind == "candump" else ".asc"
    path = folder / f"fuzz{suffix}"
    t0 = time.perf_counter()
    left, files = n, 0
    while left > 0:
        k = min(chunk, left)
        text = "\n".join(gen.lines(kind, k))
        if gen.r.random() < 0.7:
            text += "\n"
        path.write_text(text, encoding="latin-1", errors="replace")
        files += 1
        try:
            records, stats = read_log(path, kind)
            frames = sum(1 for _ in records)
            tally.outcomes["frames"] += frames
            for reason, count in stats.bad.items():
                tally.outcomes[f"bad line: {reason}"] += count
            tally.outcomes["ignored (header, event, blank)"] += stats.ignored
            tally.outcomes["error frames (counted)"] += stats.error_frames
            tally.outcomes["out of time order (kept)"] += stats.out_of_order
            if not stats.complete or stats.lines != text.count("\n") + (0 if text.endswith("\n") else 1):
                tally.escape(RuntimeError(f"stopped at line {stats.lines} of {k}"), f"file {files}")
        except Exception as exc:  # noqa: BLE001 - the fuzzer counts whatever escapes
            tally.escape(exc, f"file {files} ({k} lines)")
        tally.cases += k
        left -= k
    tally.wall_s = time.perf_counter() - t0
    tally.extra["files"] = files
    return tally


def fuzz_blf(gen: FrameGen, n: int, folder: Path, per_file: int = 2_000) -> Tally:
    """`n` frames in BLF files written by python-can, each then damaged (bytes flipped, cut short,
    a block overwritten) and read back with `read_log`: frames up to the damage, its place reported."""
    from bridge.canlog import read_log

    tally = Tally("CAN-log reader: blf")
    r = gen.r
    path = folder / "fuzz.blf"
    t0 = time.perf_counter()
    left = n
    while left > 0:
        k = min(per_file, left)
        with can.BLFWriter(str(path)) as w:
            for i, f in enumerate(gen.frames(k)):
                msg = f.message(1.7e9 + i * 1e-4)
                if msg.is_fd or len(msg.data) > 8:
                    msg = can.Message(arbitration_id=msg.arbitration_id, data=msg.data[:8],
                                      is_extended_id=msg.is_extended_id, timestamp=msg.timestamp, check=False)
                w.on_message_received(msg)
        raw = bytearray(path.read_bytes())
        damage = r.randrange(4)
        if damage == 1 and raw:
            for _ in range(r.randint(1, 20)):
                raw[r.randrange(len(raw))] ^= 1 << r.randrange(8)
        elif damage == 2:
            del raw[r.randint(0, len(raw)):]
        elif damage == 3 and len(raw) > 200:
            i = r.randrange(len(raw) - 100)
            raw[i:i + 100] = gen._bytes(100)
        path.write_bytes(bytes(raw))
        try:
            records, stats = read_log(path, "blf")
            frames = sum(1 for _ in records)
            tally.outcomes["frames"] += frames
            tally.outcomes["files whole" if stats.complete else "files stopped at damage (reported)"] += 1
            if stats.corruption:
                tally.outcomes["corruption: " + _NUM.sub("N", stats.corruption.split(": ", 1)[-1])[:50]] += 1
        except Exception as exc:  # noqa: BLE001 - the fuzzer counts whatever escapes
            tally.escape(exc, f"damage {damage}")
        tally.cases += k
        left -= k
    tally.wall_s = time.perf_counter() - t0
    return tally


# =========================================================================== the run

def run_all(frames: int, lines: int, seed: int, *, master_frames: int | None = None, rate_fps: float = 9000.0,
            blf_frames: int | None = None, log: Callable[[str], None] | None = None) -> list[Tally]:
    """Every decoder, the running master and every reader; returns their tallies."""
    say = log or (lambda s: None)
    gen = FrameGen(seed)
    out: list[Tally] = []

    def step(t: Tally | list[Tally]) -> None:
        for x in t if isinstance(t, list) else [t]:
            out.append(x)
            say(x.line())
    step(fuzz_pure(gen, frames))
    step(fuzz_sdo_client(gen, frames))
    step(fuzz_sdo_server(gen, frames))
    step(fuzz_master_dispatch(gen, frames))
    step(fuzz_exchange(gen, frames))
    step(fuzz_sim_network(gen, frames))
    mf = frames if master_frames is None else master_frames
    if mf:
        step(fuzz_running_master(gen, mf, rate_fps))
    with tempfile.TemporaryDirectory(prefix="cdpr-fuzz-") as d:
        lg = LineGen(seed)
        step(fuzz_text_reader(lg, "candump", lines, Path(d)))
        step(fuzz_text_reader(lg, "asc", lines, Path(d)))
        nb = max(lines // 10, 1) if blf_frames is None else blf_frames
        if nb:
            step(fuzz_blf(gen, nb, Path(d)))
    return out


def report(tallies: list[Tally]) -> str:
    """The whole count, one decoder a line, every rejection by kind, then the escapes."""
    lines = [f"  {'decoder / reader':24s} {'cases':>10s}  outcomes by kind"]
    lines += [t.line() for t in tallies]
    rm = next((t for t in tallies if t.name == "running master"), None)
    if rm is not None:
        e = rm.extra
        lines.append(f"  running master: {rm.cases:,} frames in {rm.wall_s:.1f} s ({e['rate_fps']:,.0f} frames/s) over "
                     f"{e['cycles']:,} SYNC cycles; events: "
                     + ", ".join(f"{k} {v:,}" for k, v in sorted(e["events"].items())))
    escaped = sum(sum(t.escaped.values()) for t in tallies)
    for t in tallies:
        for k, v in t.escaped.items():
            lines.append(f"  ESCAPED in {t.name}: {k} ×{v} (first: {t.examples[k]})")
    frames = sum(t.cases for t in tallies if not t.name.startswith("CAN-log"))
    log_lines = sum(t.cases for t in tallies if t.name.startswith("CAN-log"))
    lines.append(f"{escaped} exceptions escaped ({frames:,} frames, {log_lines:,} log lines/BLF frames)")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    """`cdpr faults fuzz`."""
    from bridge.errors import UserError

    for name in ("frames", "lines"):
        if getattr(args, name) < 0:
            raise UserError(f"--{name} {getattr(args, name)}: expected a count >= 0", 2)
    if not 0 < args.rate <= 100_000:
        raise UserError(f"--rate {args.rate:g}: expected frames/s in (0, 100000]", 2)
    t0 = time.monotonic()
    print(f"cdpr faults fuzz: seed {args.seed}, {args.frames:,} frames per decoder, {args.lines:,} lines per reader",
          file=sys.stderr)
    tallies = run_all(args.frames, args.lines, args.seed, master_frames=args.master_frames, rate_fps=args.rate,
                      log=lambda s: print(s, file=sys.stderr, flush=True))
    print(report(tallies))
    print(f"{time.monotonic() - t0:.0f} s wall")
    if args.json:
        Path(args.json).write_text(json.dumps({t.name: t.as_json() for t in tallies}, indent=1) + "\n")
    return 1 if any(t.escaped for t in tallies) else 0
