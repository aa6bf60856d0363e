"""Replay a CAN log into the same Rerun recording a live run makes (docs/telemetry.md).

Frames are decoded in file order (NMT, SYNC, PDOs by the current PDO mapping — the default layout
defaults, or a fixed-map drive's own maps from its EDS, updated by SDO remap writes and by the
upload responses of map read-backs seen in the log, with the types of each node's EDS — EMCY,
heartbeat, SDO). Each SYNC closes a cycle: carriage counts → mm (`bridge.allocation`) → rope lengths
l = l0 + K·s → pose by batched, warm-started FK. Undecodable frames are skipped and counted by reason.
"""
from __future__ import annotations

import struct
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from bridge.allocation import allocator_for
from bridge.canlog import CanRecord, LogStats, read_log
from bridge.config import Config
from bridge.errors import UserError
from bridge.outfiles import refuse_clashes
from bridge.telemetry import CycleColumns, Event, SinkSpec, TelemetryWriter, statusword_state
from drivers import sdo_codec as sc
from drivers.attribution import DUPLICATE, LATE, owe_missing, take_held, tpdo1_in_window
from drivers.errors import EdsError
from drivers.od import DriveOd, load_od
from drivers.pdo import CIA_SIGNED, default_maps, frame_bits
from drivers.protocol import (
    EMCY_BASE,
    HEARTBEAT_BASE,
    RPDO_BASES,
    SDO_RX_BASE,
    SDO_TX_BASE,
    SYNC_COB_ID,
    TPDO_BASES,
    abort_text,
    emcy_text,
)
from drivers.settings import eds_files
from kinematics.forward import forward_kinematics_batch, forward_kinematics_cold
from kinematics.geometry import Geometry
from kinematics.tension import TensionCheck, TensionLimits, gated_load_set, load_sets

OBJ_CONTROLWORD, OBJ_STATUSWORD, OBJ_POSITION = 0x6040, 0x6041, 0x6064
OBJ_TARGET, OBJ_FOLLOWING_ERROR, OBJ_TORQUE = 0x607A, 0x60F4, 0x6077
#: objects decoded signed where a node's EDS does not say (CiA 402 types)
SIGNED_OBJECTS = CIA_SIGNED
NMT_STATES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}
NMT_COMMANDS = {0x01: "start", 0x02: "stop", 0x80: "enter pre-operational", 0x81: "reset node",
                0x82: "reset communication"}
_FMT = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h", (32, False): "I", (32, True): "i",
        (64, False): "Q", (64, True): "q"}
#: tensions are computed on every 10th cycle, as the live cycle sends them (bridge.cycle)
TENSION_EVERY = 10
# frame kinds in the dispatch table
_K_SYNC, _K_NMT, _K_EMCY, _K_PDO, _K_SDO_RX, _K_SDO_TX, _K_HB, _K_OTHER = range(8)
# what a mapped PDO field writes
_F_NONE, _F_SW, _F_POS, _F_CW, _F_TGT, _F_FERR, _F_TORQUE = range(7)
_FIELD_OF = {OBJ_STATUSWORD: _F_SW, OBJ_POSITION: _F_POS, OBJ_CONTROLWORD: _F_CW, OBJ_TARGET: _F_TGT,
             OBJ_FOLLOWING_ERROR: _F_FERR, OBJ_TORQUE: _F_TORQUE}


@dataclass
class DriveStats:
    """Per-drive statistics over the replayed window (`cdpr replay --summary`)."""

    node: int
    tpdo1: int = 0
    tpdo2: int = 0
    rpdo: int = 0
    missing_tpdo1: int = 0
    late_tpdo1: int = 0          # answers to an earlier, unanswered SYNC (not used for their window)
    duplicate_tpdo1: int = 0     # a second TPDO1 in one SYNC window with none owed: dropped
    emcy: int = 0
    heartbeats: int = 0
    nmt_state: str = "-"
    state: str = "-"
    transitions: int = 0
    pos_min_mm: float = float("nan")
    pos_max_mm: float = float("nan")
    max_abs_following_error_mm: float = float("nan")


@dataclass
class ReplayResult:
    """What a replay found and wrote."""

    log: LogStats
    frames: int = 0
    decoded: int = 0
    undecodable: Counter[str] = field(default_factory=Counter)
    cycles: int = 0
    cycles_written: int = 0
    events: int = 0
    fk_not_converged: int = 0
    fk_max_residual_mm: float = float("nan")
    cycles_before_positions: int = 0
    drives: dict[int, DriveStats] = field(default_factory=dict)
    rrd: Path | None = None
    rrd_error: str | None = None      # an .rrd was asked for and not written: why (FILE.part kept)
    elapsed_s: float = 0.0
    log_duration_s: float = 0.0
    buses: tuple[str, ...] = ()       # the channels whose SYNCs the log holds, the first the cycles' own
    sync_skew_max_s: float = float("nan")   # another bus's SYNC after the first bus's, at most (several buses)

    @property
    def skipped(self) -> int:
        """Undecodable frames plus bad lines the log reader skipped."""
        return sum(self.undecodable.values()) + self.log.bad_lines

    def report(self) -> str:
        """One paragraph for stderr: decoded, skipped by reason, speed."""
        parts = [f"replayed {self.frames} frames ({self.decoded} decoded), {self.cycles} SYNC cycles, "
                 f"{self.cycles_written} written, {self.events} events"]
        if self.undecodable:
            parts.append("undecodable frames skipped: "
                         + ", ".join(f"{r} {n}" for r, n in sorted(self.undecodable.items())))
        parts.append(self.log.summary())
        if self.cycles_before_positions:
            parts.append(f"{self.cycles_before_positions} SYNC cycles before every drive had reported a "
                         f"position: no pose, not written")
        if self.fk_not_converged:
            parts.append(f"FK did not converge on {self.fk_not_converged} cycles")
        if np.isfinite(self.fk_max_residual_mm):
            parts.append(f"FK residual max {self.fk_max_residual_mm:.4f} mm")
        if len(self.buses) > 1:
            skew = f"{self.sync_skew_max_s * 1e6:.0f} µs" if np.isfinite(self.sync_skew_max_s) else "not seen"
            parts.append(f"{len(self.buses)} buses ({', '.join(self.buses)}): each cycle opens at the SYNC on "
                         f"{self.buses[0]}; the other buses' SYNCs at most {skew} after it")
        if self.elapsed_s > 0 and self.log_duration_s > 0:
            parts.append(f"{self.log_duration_s:.1f} s of log in {self.elapsed_s:.2f} s "
                         f"({self.log_duration_s / self.elapsed_s:.0f}x real time)")
        return "\n".join(parts)


class _Layout:
    """The PDO mapping per (node, PDO): at the start each node's own maps where its EDS gives them as
    read-only (a fixed-map drive), else the default layout; then what the log shows: SDO writes to 0x1400–0x1A03
    (undone when the drive aborts them) and upload responses of 0x1600–0x1A03 (a master reading the
    maps back). `signed(node, index, sub)` says how a mapped object decodes (from the node's EDS)."""

    def __init__(self, nodes: list[int], ods: dict[int, DriveOd] | None = None) -> None:
        self.maps: dict[tuple[int, str, int], tuple[tuple[int, int, int], ...]] = {}
        self.cob: dict[tuple[int, str, int], int] = {}
        self.pending: dict[tuple[int, str, int], dict[int, int]] = {}
        self.counts: dict[tuple[int, str, int], int] = {}     # sub0 read back, entries to come
        self.ods = ods or {}
        self._undo: dict[int, tuple[int, int, tuple]] = {}   # node → (index, sub, state before its last write)
        for node in nodes:
            od = self.ods.get(node)
            own = od.default_maps() if od is not None and od.maps_fixed else default_maps()
            for (rx, n), entries in own.items():
                self.maps[(node, "rpdo" if rx else "tpdo", n)] = entries
            for k in range(4):
                self.cob[(node, "rpdo", k + 1)] = RPDO_BASES[k] + node
                self.cob[(node, "tpdo", k + 1)] = TPDO_BASES[k] + node

    def signed(self, node: int, index: int, sub: int) -> bool:
        """How a mapped object decodes: the node's EDS type, else the CiA 402 one."""
        od = self.ods.get(node)
        s = od.signed(index, sub) if od is not None else None
        return index in SIGNED_OBJECTS if s is None else s

    @staticmethod
    def _key(node: int, index: int) -> tuple[int, str, int]:
        rx = 0x1400 <= index <= 0x1403 or 0x1600 <= index <= 0x1603
        return node, "rpdo" if rx else "tpdo", (index & 0x3) + 1

    def _snapshot(self, key: tuple[int, str, int]) -> tuple:
        return (key, self.maps.get(key), self.cob.get(key), dict(self.pending.get(key, {})))

    def sdo_write(self, node: int, index: int, sub: int, value: int) -> bool:
        """Apply one expedited SDO download; True if it changed a mapping or COB-ID."""
        if 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
            key = self._key(node, index)
            self._undo[node] = (index, sub, self._snapshot(key))
            entries = self.pending.setdefault(key, {})
            if sub == 0:
                if value == 0:
                    entries.clear()
                    self.maps[key] = ()
                    return True
                self.maps[key] = tuple(((entries.get(i, 0) >> 16) & 0xFFFF, (entries.get(i, 0) >> 8) & 0xFF,
                                        entries.get(i, 0) & 0xFF) for i in range(1, value + 1))
                return True
            entries[sub] = value
            return False
        if (0x1400 <= index <= 0x1403 or 0x1800 <= index <= 0x1803) and sub == 1:
            key = self._key(node, index)
            self._undo[node] = (index, sub, self._snapshot(key))
            if value & 0x80000000:
                self.cob.pop(key, None)
            else:
                self.cob[key] = value & 0x7FF
            return True
        return False

    def refused(self, node: int, index: int, sub: int) -> bool:
        """The drive aborted a write: undo it if it was the node's last one; True if a map or COB-ID changed."""
        last = self._undo.pop(node, None)
        if last is None or last[:2] != (index, sub):
            return False
        key, maps, cob, pending = last[2]
        changed = self.maps.get(key) != maps or self.cob.get(key) != cob
        for d, v in ((self.maps, maps), (self.cob, cob)):
            if v is None:
                d.pop(key, None)
            else:
                d[key] = v
        self.pending[key] = pending
        return changed

    def sdo_read(self, node: int, index: int, sub: int, value: int) -> bool:
        """An upload response of a mapping object (the master reading the maps back): the map is set
        once sub0 and its entries are in; True if it changed."""
        if not (0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03):
            return False
        key = self._key(node, index)
        got = self.pending.setdefault(key, {})
        if sub == 0:
            self.counts[key] = value & 0xFF
        else:
            got[sub] = value
        count = self.counts.get(key)
        if count is None or any(i not in got for i in range(1, count + 1)):
            return False
        new = tuple(((got[i] >> 16) & 0xFFFF, (got[i] >> 8) & 0xFF, got[i] & 0xFF) for i in range(1, count + 1))
        del self.counts[key]
        changed = self.maps.get(key) != new
        self.maps[key] = new
        return changed


class _Cycles:
    """The cycle assembler of a replay: the drives' latest PDO values, closed into one row per SYNC
    window as the master gathers them (`drivers.cycle.CyclicExchange`: a second TPDO1 in a window is
    dropped, a late answer to an earlier SYNC is held and taken when it is the only one); the events
    and the per-drive counts of the window [lo, hi] (s)."""

    def __init__(self, nodes: list[int], first_cycle: int, lo: float, hi: float) -> None:
        n = len(nodes)
        self.nodes, self.lo, self.hi = nodes, lo, hi
        self.sw, self.pos, self.cw, self.tgt, self.ferr = [0] * n, [0] * n, [0] * n, [0] * n, [0] * n
        self.got_pos = [False] * n        # a TPDO1 since this SYNC
        self.sync_skew_max_s = float("nan")   # the other buses' SYNCs behind the first's (several buses)
        self.buses: list[str] = []        # the channels SYNCs came on, the first the cycles' own
        self.have_pos = [False] * n       # a position ever
        self.have_tgt = [False] * n
        self.ferr_seen = False
        self.owed = [0] * n               # per drive: SYNCs left without a TPDO1 (answers still owed)
        self.held: dict[int, tuple[struct.Struct, tuple[int, ...], bytes]] = {}   # late TPDO1s of this window
        self.missing = [0] * n
        self.last_state = [""] * n
        self.t: list[float] = []
        self.pos_rows: list[list[int]] = []
        self.tgt_rows: list[list[int]] = []
        self.sw_rows: list[list[int]] = []
        self.ferr_rows: list[list[int] | None] = []
        self.bits_rows: list[int] = []
        self.complete: list[bool] = []      # per cycle: every drive has reported a position by then
        self.tgt_complete: list[bool] = []  # per cycle: an RPDO target of every drive seen by its SYNC
        self.stats = {node: DriveStats(node) for node in nodes}
        self.pdo_counts: list[Counter[str]] = [Counter() for _ in nodes]
        self.events: list[Event] = []
        self.hb_state: dict[int, int] = {}
        self.in_cycle = False
        self.in_window = False
        self.bits = 0                     # this cycle's bits on the first bus (on the only one)
        self.other_bits: dict[str, int] = {}   # several buses: the others' bits this cycle, by channel
        self.channel = ""                 # the channel of the frame being decoded
        self.cycle_no = first_cycle - 1

    def _inside(self, t: float) -> bool:
        return self.lo <= t <= self.hi

    def add_bits(self, n: int) -> None:
        """A frame's bits, on the bus it came from: a cycle's load is its busiest bus's."""
        if not self.buses or self.channel == self.buses[0]:
            self.bits += n
        else:
            self.other_bits[self.channel] = self.other_bits.get(self.channel, 0) + n

    def on_pdo(self, j: int, node: int, codec: struct.Struct, fields: tuple[int, ...], label: str, data: bytes,
               t: float) -> None:
        """A PDO of drive column j: its fields taken (a TPDO1 by the master's rules: see the class doc)."""
        self.add_bits(47 + 8 * len(data))
        if label == "tpdo1":
            verdict = tpdo1_in_window(j, self.got_pos, self.owed)   # the master's rule (drivers/attribution.py)
            if verdict == DUPLICATE:    # a second TPDO1 since the SYNC: dropped, as the master does
                if self._inside(t):
                    self.pdo_counts[j]["tpdo1 duplicate"] += 1
                return
            if verdict == LATE:         # the late answer to an earlier SYNC: the next one is this cycle's
                self.held[j] = (codec, fields, data)
                if self._inside(t):
                    self.pdo_counts[j]["tpdo1 late"] += 1
                return
        for f, v in zip(fields, codec.unpack(data)):
            if f == _F_POS:
                self.pos[j] = v
                self.got_pos[j] = self.have_pos[j] = True
            elif f == _F_SW:
                self._statusword(j, node, v, t)
            elif f == _F_TGT:
                self.tgt[j] = v
                self.have_tgt[j] = True
            elif f == _F_CW:
                self.cw[j] = v
            elif f == _F_FERR:
                self.ferr[j] = v
                self.ferr_seen = True
        if self._inside(t):
            self.pdo_counts[j][label] += 1

    def _statusword(self, j: int, node: int, v: int, t: float) -> None:
        """A statusword: an event (and a FAULT event) when the 402 state it decodes to changes."""
        last = self.last_state[j]
        if v != self.sw[j] or not last:
            name = statusword_state(v)
            if name != last:
                if last:
                    self.events.append(Event(t, self.cycle_no, node, "402", f"{last} → {name} (statusword 0x{v:04X})"))
                    if self._inside(t):
                        self.stats[node].transitions += 1
                    if name in ("fault", "fault reaction active"):
                        self.events.append(Event(t, self.cycle_no, node, "FAULT", f"drive entered {name}"))
                self.last_state[j] = name
        self.sw[j] = v

    def on_bus_sync(self, t: float, size: int) -> None:
        """A SYNC on another bus than the first: the same cycle's SYNC there (the master sends one on every
        bus); its bits count on its bus and its lag behind the first bus's is the skew."""
        self.add_bits(frame_bits(size))
        if self.in_cycle:
            skew = t - self.t[-1]
            self.sync_skew_max_s = skew if not skew <= self.sync_skew_max_s else self.sync_skew_max_s

    def on_sync(self, t: float, size: int) -> None:
        """A SYNC: the window before it closes, a new cycle opens with the targets seen so far."""
        self.close()
        self.in_window = self._inside(t)
        self.cycle_no += 1
        self.in_cycle = True
        self.t.append(t)
        self.tgt_rows.append(self.tgt.copy())
        self.tgt_complete.append(all(self.have_tgt))
        self.bits = frame_bits(size)
        self.other_bits = {}
        self.ferr_seen = False
        self.got_pos = [False] * len(self.nodes)

    def close(self) -> None:
        """End the open cycle (if any): the held late answers settled, a row of what the drives reported
        since its SYNC (the last value where one is missing)."""
        if not self.in_cycle:
            return
        self._settle_owed()
        self.pos_rows.append(self.pos.copy())
        self.complete.append(all(self.have_pos))
        self.sw_rows.append(self.sw.copy())
        self.ferr_rows.append(self.ferr.copy() if self.ferr_seen else None)
        self.bits_rows.append(max(self.bits, *self.other_bits.values()) if self.other_bits else self.bits)
        if self.in_window:
            for k, ok in enumerate(self.got_pos):
                if not ok and self.have_pos[k]:
                    self.missing[k] += 1

    def _settle_owed(self) -> None:
        """End of a SYNC window, as `drivers.cycle.CyclicExchange` does it: a drive that sent only late
        answers gets the last one as this cycle's position (the master flags it ambiguous); a drive
        that sent nothing owes one more answer (up to OWED_MAX)."""
        for j in take_held(self.got_pos, self.owed, self.held):
            codec, fields, data = self.held[j]
            self.got_pos[j] = False   # this SYNC's only where the held frame carries the position
            for f, v in zip(fields, codec.unpack(data)):
                if f == _F_POS:
                    self.pos[j] = v
                    self.got_pos[j] = self.have_pos[j] = True
        self.held.clear()
        owe_missing(self.got_pos, self.owed, known=self.have_pos)

    def on_heartbeat(self, node: int, state: int, t: float) -> None:
        """A heartbeat: counted, and an NMT event when the node's state changes."""
        if node in self.stats and self._inside(t):
            self.stats[node].heartbeats += 1
            self.stats[node].nmt_state = NMT_STATES[state]
        prev = self.hb_state.get(node)
        if prev != state:
            text = (f"heartbeat: {NMT_STATES[state]}" if prev is None
                    else f"NMT state {NMT_STATES[prev]} → {NMT_STATES[state]}")
            self.events.append(Event(t, self.cycle_no, node, "NMT", text))
            self.hb_state[node] = state

    def on_emcy(self, node: int, data: bytes, t: float) -> None:
        """An EMCY: counted and an event (an error reset one of its own)."""
        code = data[0] | data[1] << 8
        if node in self.stats and self._inside(t):
            self.stats[node].emcy += 1
        if code == 0:
            self.events.append(Event(t, self.cycle_no, node, "EMCY reset", "error reset / no error"))
        else:
            self.events.append(Event(t, self.cycle_no, node, "EMCY",
                                     f"0x{code:04X} {emcy_text(code)} (error register 0x{data[2]:02X})"))

    def drive_stats(self) -> dict[int, DriveStats]:
        """Each drive's counts over the window, and its last 402 state."""
        for j, node in enumerate(self.nodes):
            st, c = self.stats[node], self.pdo_counts[j]
            st.missing_tpdo1 = self.missing[j]
            st.tpdo1, st.tpdo2, st.rpdo = c["tpdo1"], c["tpdo2"], c["rpdo"]
            st.duplicate_tpdo1, st.late_tpdo1 = c["tpdo1 duplicate"], c["tpdo1 late"]
            st.state = self.last_state[j] or "-"
        return self.stats


class LogReplayer:
    """Decodes one CAN log against a robot config into per-cycle columns, events and statistics."""

    def __init__(self, cfg: Config, *, first_cycle: int = 1, tension_every: int = TENSION_EVERY) -> None:
        self.cfg = cfg
        self.tension_every = int(tension_every)
        self.cycles_before_positions = 0
        self.nodes = list(cfg.nodes)
        self.col = {n: j for j, n in enumerate(self.nodes)}
        self.alloc = allocator_for(cfg)
        self.first_cycle = first_cycle
        try:
            ods = {n: load_od(path) for n, path in eds_files(cfg.drives, self.nodes).items()}
        except EdsError as exc:
            raise UserError(str(exc), 1) from None
        self.layout = _Layout(self.nodes, ods)
        self.bitrate = float(cfg.bus.get("bitrate") or 1_000_000)
        self._build_table()

    def _build_table(self) -> None:
        """cob_id → (kind, node, decoder): every id this bus uses, by the current PDO layout."""
        table: dict[int, tuple[int, int, Any]] = {SYNC_COB_ID: (_K_SYNC, 0, None), 0: (_K_NMT, 0, None)}
        for node in range(1, 128):
            table[EMCY_BASE + node] = (_K_EMCY, node, None)
            table[HEARTBEAT_BASE + node] = (_K_HB, node, None)
            table[SDO_RX_BASE + node] = (_K_SDO_RX, node, None)
            table[SDO_TX_BASE + node] = (_K_SDO_TX, node, None)
        for (node, _, _), cob in self.layout.cob.items():
            table.setdefault(cob, (_K_OTHER, node, None))
        for key, cob in self.layout.cob.items():
            mapping = self.layout.maps.get(key)
            if not mapping:
                continue
            node = key[0]
            fmt = "<" + "".join(_FMT.get((bits, self.layout.signed(node, idx, sub)), "") for idx, sub, bits in mapping)
            if len(fmt) != len(mapping) + 1:
                continue   # a mapping with odd sizes: left undecodable, counted
            fields = tuple(_FIELD_OF.get(idx, _F_NONE) for idx, _, _ in mapping)
            # the cycle's TPDO (TPDO1 of the default layout) is the one with position actual, in any field order
            label = "rpdo" if key[1] == "rpdo" else (
                "tpdo1" if any(idx == OBJ_POSITION for idx, _, _ in mapping) else "tpdo2")
            table[cob] = (_K_PDO, node, (struct.Struct(fmt), fields, self.col.get(node), label))
        table[0x100] = (_K_OTHER, 0, None)   # TIME
        table[0x7E4] = (_K_OTHER, 0, None)   # LSS
        table[0x7E5] = (_K_OTHER, 0, None)
        self.table = table

    def run(self, records: Iterable[CanRecord], *, t_from: float | None = None, t_to: float | None = None,
            progress: Callable[[int, int, float], None] | None = None
            ) -> tuple[CycleColumns, list[Event], ReplayResult]:
        """Decode every record; return the columns of cycles inside [t_from, t_to] (s from the first frame).
        The frame decoder (`_decode`) checks each frame and hands it to the cycle assembler (`_Cycles`)."""
        lo = -np.inf if t_from is None else t_from
        hi = np.inf if t_to is None else t_to
        cyc = _Cycles(self.nodes, self.first_cycle, lo, hi)
        undecodable: Counter[str] = Counter()
        t0: float | None = None
        t = 0.0
        frames = decoded = 0
        for rec in records:
            frames += 1
            if progress is not None and frames & 0x3FFF == 0:
                progress(frames, len(cyc.t), t)
            if t0 is None:
                t0 = rec.timestamp
            t = rec.timestamp - t0
            why = self._decode(rec, t, cyc)
            if why is None:
                decoded += 1
            elif why:
                undecodable[why] += 1
        cyc.close()
        res = ReplayResult(log=LogStats(path="", format=""))
        res.frames, res.decoded, res.undecodable, res.cycles = frames, decoded, undecodable, len(cyc.t)
        res.log_duration_s = t
        res.buses, res.sync_skew_max_s = tuple(cyc.buses), cyc.sync_skew_max_s
        self._complete, self._tgt_complete = cyc.complete, cyc.tgt_complete
        cols = self._columns(cyc.t, cyc.pos_rows, cyc.tgt_rows, cyc.sw_rows, cyc.ferr_rows, cyc.bits_rows,
                             t_from, t_to, cyc.stats)
        res.drives = cyc.drive_stats()
        events = [e for e in cyc.events if lo <= e.time_s <= hi]
        res.events = len(events)
        res.cycles_written = len(cols)
        return cols, events, res

    def _decode(self, rec: CanRecord, t: float, cyc: _Cycles) -> str | None:
        """One frame at log time `t`: None when decoded (and handed to `cyc`), else why not ('' for a
        frame that is decoded and counts as such, but carries nothing the cycle uses)."""
        if rec.is_extended:
            return "extended (29-bit) id"
        if rec.is_rtr:
            return "remote frame"
        entry = self.table.get(rec.arbitration_id)
        if entry is None:
            return "unknown COB-ID"
        kind, node, dec = entry
        data = rec.data
        cyc.channel = rec.channel
        if kind == _K_PDO:
            codec, fields, j, label = dec
            if len(data) != codec.size:
                return "PDO with wrong length"
            if j is None:
                return "PDO of a node not in the config"
            cyc.on_pdo(j, node, codec, fields, label, data, t)
            return None
        if kind == _K_SYNC:
            if len(data) > 1:
                return "SYNC with wrong length"
            if rec.channel not in cyc.buses:
                cyc.buses.append(rec.channel)
            if rec.channel != cyc.buses[0]:   # drives on several buses: one SYNC per bus and cycle
                cyc.on_bus_sync(t, len(data))
            else:
                cyc.on_sync(t, len(data))
            return None
        cyc.add_bits(47 + 8 * len(data))
        if kind == _K_HB:
            if len(data) != 1 or (data[0] & 0x7F) not in NMT_STATES:
                return "heartbeat with wrong length or state"
            cyc.on_heartbeat(node, data[0] & 0x7F, t)
        elif kind == _K_EMCY:
            if len(data) < 3:
                return "EMCY shorter than 3 bytes"
            cyc.on_emcy(node, data, t)
        elif kind == _K_NMT:
            if len(data) != 2 or data[0] not in NMT_COMMANDS:
                return "NMT with wrong length or command"
            target = "all nodes" if data[1] == 0 else f"node {data[1]}"
            cyc.events.append(Event(t, cyc.cycle_no, None, "NMT", f"{NMT_COMMANDS[data[0]]} {target}"))
        elif kind in (_K_SDO_RX, _K_SDO_TX):
            if len(data) != 8:
                return "SDO with wrong length"
            self._sdo(kind, node, data, t, cyc.cycle_no, cyc.events)   # a remap changes self.table
        return None

    def _sdo(self, kind: int, node: int, data: bytes, t: float, cycle: int, events: list[Event]) -> bool:
        """Expedited writes become events and may remap PDOs, upload responses of the maps set them
        (both return True when the PDO decoding changed); aborts become warnings, and a drive's abort
        of a write undoes it."""
        cs = sc.command(data)
        index, sub = sc.multiplexer(data)
        changed = False
        if kind == _K_SDO_RX and cs == sc.CCS_DOWNLOAD_INITIATE and sc.is_expedited(data):
            value = int.from_bytes(sc.expedited_data(data), "little")
            events.append(Event(t, cycle, node, "SDO", f"write 0x{index:04X}:{sub} = {value} (0x{value:X})"))
            changed = self.layout.sdo_write(node, index, sub, value)
        elif kind == _K_SDO_TX and cs == sc.SCS_UPLOAD_INITIATE and sc.is_expedited(data):
            changed = self.layout.sdo_read(node, index, sub, int.from_bytes(sc.expedited_data(data), "little"))
        elif cs == sc.CS_ABORT:
            code = sc.decode_abort(data)[2]
            who = "master" if kind == _K_SDO_RX else "drive"
            events.append(Event(t, cycle, node, "WARN",
                                f"SDO abort by {who} on 0x{index:04X}:{sub}: 0x{code:08X} {abort_text(code)}"))
            changed = kind == _K_SDO_TX and self.layout.refused(node, index, sub)
        if changed:
            self._build_table()
        return changed

    def _columns(self, cyc_t: list[float], cyc_pos: list[list[int]], cyc_tgt: list[list[int]], cyc_sw: list[list[int]],
                 cyc_ferr: list[list[int] | None], cyc_bits: list[int], t_from: float | None, t_to: float | None,
                 stats: dict[int, DriveStats]) -> CycleColumns:
        """Counts → mm → lengths → FK, for the cycles inside the window."""
        t = np.asarray(cyc_t, dtype=np.float64)
        keep = np.ones(t.shape, dtype=bool)
        complete = np.asarray(self._complete, dtype=bool)
        if complete.any():   # SYNCs before every drive has reported a position have no pose: skipped
            keep[:int(np.argmax(complete))] = False
        self.cycles_before_positions = int(np.argmax(complete)) if complete.any() else 0
        if t_from is not None:
            keep &= t >= t_from
        if t_to is not None:
            keep &= t <= t_to
        idx = np.flatnonzero(keep)
        n_d = len(self.nodes)
        m = idx.size
        cycle = (self.first_cycle + idx).astype(np.int64)
        pos_counts = np.asarray(cyc_pos, dtype=np.int64).reshape(-1, n_d)[idx]
        tgt_counts = np.asarray(cyc_tgt, dtype=np.int64).reshape(-1, n_d)[idx]
        s = self.alloc.counts_to_mm(pos_counts) if m else np.empty((0, n_d))
        s_t = self.alloc.counts_to_mm(tgt_counts) if m else np.empty((0, n_d))
        lengths = self.alloc.lengths_from_carriages(s) if m else np.empty((0, 8))
        if m:   # a SYNC before every drive's first RPDO (a log cut mid-run) has no target: NaN, not 0 counts
            s_t = np.where(np.asarray(self._tgt_complete, dtype=bool)[idx, None], s_t, np.nan)
        lengths_t = self.alloc.lengths_from_carriages(s_t) if m else np.empty((0, 8))
        pose, resid, ok = self._fk(lengths)
        pose_t, _, _ = self._fk(lengths_t)
        if m:
            self.fk_not_converged = int((~ok).sum())
            self.fk_max_residual = float(np.nanmax(resid)) if np.isfinite(resid).any() else float("nan")
        tensions = self._tensions(cycle, pose)
        sw = np.asarray(cyc_sw, dtype=np.int64).reshape(-1, n_d)[idx]
        states = np.empty(sw.shape, dtype=object)
        for v in np.unique(sw):
            states[sw == v] = statusword_state(int(v))
        fe = np.full((m, n_d), np.nan)
        have_fe = False
        cpm = self.alloc.counts_per_mm
        for r, k in enumerate(idx):
            row = cyc_ferr[k]
            if row is not None:
                fe[r] = np.asarray(row, dtype=float) / cpm
                have_fe = True
        cycle_time = np.full(m, np.nan)
        if m:
            prev = np.concatenate([[np.nan], t[:-1]])[idx]
            cycle_time = t[idx] - prev
            period = np.where(np.isfinite(cycle_time), cycle_time, np.nan)
            load = np.asarray(cyc_bits, dtype=float)[idx] / (self.bitrate * period)
        else:
            load = np.empty(0)
        for j, node in enumerate(self.nodes):
            st = stats[node]
            if m:
                st.pos_min_mm, st.pos_max_mm = float(s[:, j].min()), float(s[:, j].max())
                col = fe[:, j]
                if np.isfinite(col).any():
                    st.max_abs_following_error_mm = float(np.nanmax(np.abs(col)))
        return CycleColumns(cycle=cycle, time_s=t[idx], pose=pose, pose_target=pose_t, lengths=lengths,
                            lengths_target=lengths_t, positions_mm=s, targets_mm=s_t,
                            tensions=tensions, following_error_mm=fe if have_fe else None, drive_states=states,
                            bus_load=load, cycle_time_s=cycle_time, fk_residual_mm=resid)

    def _tensions(self, cycle: np.ndarray, pose: np.ndarray) -> np.ndarray | None:
        """Tension vectors (N) as the live cycle computes them (max-margin model, first load vertex),
        on every `tension_every`-th cycle whose pose is known and feasible; NaN rows elsewhere."""
        if self.tension_every <= 0 or cycle.size == 0:
            return None
        rows = np.flatnonzero((cycle % self.tension_every == 0) & np.isfinite(pose).all(axis=1))
        if rows.size == 0:
            return None
        geom = Geometry.from_dict(self.cfg.geometry)
        check = TensionCheck(geom, gated_load_set(load_sets(geom, self.cfg.loads)),
                             TensionLimits.from_dict(self.cfg.tension))
        out = np.full((cycle.size, self.alloc.K.shape[0]), np.nan)
        for r in rows:
            feas = check.check(pose[r])
            if feas.feasible:
                out[r] = feas.tensions_n[0]
        return out

    def _fk(self, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched FK, first good row cold-started, every later row warm-started from the row before
        (the live cycle's chain); converged = the step fell below xtol (the residual is reported on
        its own: in motion the drives' lag makes it 0.1–0.6 mm). Rows with impossible lengths
        (≤ 0 or not finite, e.g. from a corrupt frame) get NaN and count as not converged."""
        n = lengths.shape[0]
        pose = np.full((n, 6), np.nan)
        resid = np.full(n, np.nan)
        ok = np.zeros(n, dtype=bool)
        good = np.flatnonzero(np.all(np.isfinite(lengths) & (lengths > 0), axis=1))
        if good.size == 0:
            return pose, resid, ok
        geom = Geometry.from_dict(self.cfg.geometry)
        first = forward_kinematics_cold(geom, lengths[good[0]], workspace=self.cfg.workspace)
        batch = forward_kinematics_batch(geom, lengths[good], first.pose, residual_tol_mm=1e6)
        pose[good], resid[good], ok[good] = batch.pose, batch.residual_mm, batch.converged
        return pose, resid, ok

    fk_not_converged = 0
    fk_max_residual = float("nan")


def _progress_printer(stream: TextIO) -> Callable[[int, int, float], None]:
    """A one-line progress display on a terminal (\\r-updated)."""
    def show(frames: int, cycles: int, t: float) -> None:
        print(f"\rreplay: {frames:,} frames, {cycles:,} cycles, {t:8.2f} s of log", end="", file=stream, flush=True)
    return show


def replay_log(path: str | Path, cfg: Config, sinks: SinkSpec | None = None, *, t_from: float | None = None,
               t_to: float | None = None, progress: bool | None = None, write: bool = True,
               meta: dict[str, object] | None = None) -> ReplayResult:
    """Replay a CAN log: decode, rebuild poses, write through `TelemetryWriter` (unless write=False).
    An .rrd that would be the log or the config (any link to them) is refused before anything is read."""
    start = time.perf_counter()
    if write and sinks is not None and sinks.rrd is not None:
        refuse_clashes([("--rrd/-o", sinks.rrd)], [("LOG", Path(path)), ("--config", cfg.path)])
        sinks.check_rrd_dir()
    records, log_stats = read_log(path)
    show = progress if progress is not None else sys.stderr.isatty()
    replayer = LogReplayer(cfg)
    cols, events, res = replayer.run(records, t_from=t_from, t_to=t_to,
                                     progress=_progress_printer(sys.stderr) if show else None)
    if show:
        print("", file=sys.stderr)
    res.log = log_stats
    res.fk_not_converged = replayer.fk_not_converged
    res.fk_max_residual_mm = replayer.fk_max_residual
    res.cycles_before_positions = replayer.cycles_before_positions
    if write and sinks is not None and sinks.enabled and res.decoded:
        info = {"source_log": str(path), "config_hash": cfg.sha256, "config": str(cfg.path), "replayed": True}
        info.update(meta or {})
        writer = TelemetryWriter.for_config(cfg, sinks, meta=info)
        try:
            writer.write_columns(cols, events)
        finally:
            st = writer.close()
            res.rrd, res.rrd_error = st.rrd, st.write_error
    res.elapsed_s = time.perf_counter() - start
    return res


def iter_summary(res: ReplayResult) -> Iterator[str]:
    """Lines of the per-drive statistics table for `--summary`."""
    yield (f"{'node':>4} {'TPDO1':>7} {'missing':>7} {'late':>4} {'dup':>4} {'TPDO2':>6} {'RPDO':>7} "
           f"{'EMCY':>5} {'HB':>5} {'NMT':>15} {'402 state':>22} {'trans':>5} {'pos min mm':>11} {'pos max mm':>11} "
           f"{'|ferr| max mm':>13}")
    for node, d in sorted(res.drives.items()):
        yield (f"{node:>4} {d.tpdo1:>7} {d.missing_tpdo1:>7} {d.late_tpdo1:>4} {d.duplicate_tpdo1:>4} "
               f"{d.tpdo2:>6} {d.rpdo:>7} {d.emcy:>5} {d.heartbeats:>5} "
               f"{d.nmt_state:>15} {d.state:>22} {d.transitions:>5} {d.pos_min_mm:>11.3f} {d.pos_max_mm:>11.3f} "
               f"{d.max_abs_following_error_mm:>13.4f}")
