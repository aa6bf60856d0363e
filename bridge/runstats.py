"""The run's per-cycle record in bounded memory (bridge/cycle.py, the record phase) and the summary's
whole-run figures as running statistics (bridge/session.py `_summary`).

`CycleRecord` keeps the per-cycle rows in a ring of RECORD_CAPACITY cycles, one preallocated row-major
buffer: a run of up to RECORD_CAPACITY cycles (5 min 28 s at 10 ms, 32.8 s at 1 ms) keeps every row; beyond
it the oldest rows are overwritten (`dropped` counts them, `first_cycle` is the run's cycle of row 0). The
buffer (584 B a cycle for 16 drives: 19.1 MB) is allocated at the first row and its pages are written ahead
of the rows, all of it within PREFAULT_CYCLES cycles (20 s at 10 ms), so a long run's resident memory is
flat from then on; `trim` (the session's summary, after the shut-down) shrinks it to the rows kept.

`RunningFigures` is updated with every row (O(1), no buffers of its own beyond one fixed histogram):
maxima, minima and counts are exact (the same numbers as from the rows); the sums behind rms and mean are
compensated (Neumaier); the p99 of the lag-compensated FK residual comes from LogHistogram (HIST_PER_OCTAVE
bins an octave over [HIST_LO_MM, HIST_HI_MM) mm: within 0.28 % of the exact percentile). `CycleRecord.figures()`
gives the summary's figures: those that depend on summation order (rms, mean, p99) from the rows, exactly
as np computed them before, while the ring holds every cycle of the run; from the running statistics once
it has dropped some. The record phase's cost: ~5 µs a cycle (the row and the running figures).
"""
from __future__ import annotations

import math
from array import array
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

RECORD_CAPACITY = 32_768        # cycles the record keeps (a ring: the oldest rows go first)
PREFAULT_CYCLES = 2_000         # the ring's pages are all written within this many cycles of the first row
HIST_LO_MM = 1e-9               # the p99 histogram's range, mm (below: one bin reported as the run's minimum)
HIST_HI_MM = 1e6
HIST_PER_OCTAVE = 128           # bins an octave: a bin's geometric centre within 2^(1/256) − 1 = 0.27 %

#: the record's columns in order (`arrays()` keys) and what a row holds: "f" a float, "b" a bool, "s" the
#: supervisor's state string, "v" a vector (width and dtype those of the first row)
COLUMNS: tuple[tuple[str, str], ...] = (
    ("time_s", "f"),             # SYNC send time on the run's time base (RunStats.origin_s)
    ("tau_s", "f"),              # path time
    ("rate", "f"),               # path rate (1 on the path, to 0 in a stop)
    ("pose", "v"),               # FK pose of the measured ropes (6,)
    ("pose_target", "v"),        # the path's pose (6,)
    ("targets_mm", "v"),         # carriage targets sent (n,)
    ("positions_mm", "v"),       # carriage positions (n,): where a TPDO1 is missing, the lag model's
    ("residual_mm", "f"),        # FK residual of the measured ropes
    ("residual_comp_mm", "f"),   # ... of the ropes the lag model corrects (the alarm's)
    ("margin_n", "f"),           # tension margin (every MARGIN_EVERY-th cycle, else NaN)
    ("tension_n", "v"),          # [min, max] tension every TELEMETRY_TENSION_EVERY-th cycle, else NaN
    ("following_mm", "f"),       # max |actual − lag model| over the drives with a TPDO1
    ("controlwords", "v"),       # controlwords sent (n,)
    ("sent", "b"),               # new targets went out this cycle
    ("state", "s"),              # the supervisor's state
    ("work_s", "f"),             # the cycle's computation, both sides of the wait
    ("sync_late_s", "f"),        # SYNC send time − its deadline
    ("all_in", "b"),             # every TPDO1 fresh (none missing, late, stale)
    ("missed", "b"),             # counted in RunStats.missed_cycles
)
_KIND = dict(COLUMNS)


def _max(m: float, x: float) -> float:
    """np.max's rule over a stream: NaN once any value is NaN."""
    return x if x > m or (x != x and m == m) else m


def _min(m: float, x: float) -> float:
    return x if x < m or (x != x and m == m) else m


class LogHistogram:
    """Counts of positive values in log-spaced bins (`per_octave` an octave over [lo, hi)), one bin below
    and one above; quantiles by np.percentile's linear rule on the bins' geometric centres, clamped to the
    exact minimum and maximum (which the ends of the ranking are). Fixed size: (octaves·per_octave + 2) counts."""

    def __init__(self, lo: float = HIST_LO_MM, hi: float = HIST_HI_MM, per_octave: int = HIST_PER_OCTAVE) -> None:
        self.lo, self.hi, self.per_octave = float(lo), float(hi), int(per_octave)
        self.bins = int(math.ceil(math.log2(self.hi / self.lo) * self.per_octave))
        self.counts = array("q", bytes(8 * (self.bins + 2)))   # [below lo, bins…, at or above hi]
        self.n = 0
        self.nan = 0
        self.vmin = math.inf
        self.vmax = -math.inf

    def add(self, x: float) -> None:
        if x != x:
            self.nan += 1
            return
        self.n += 1
        if x < self.vmin:
            self.vmin = x
        if x > self.vmax:
            self.vmax = x
        if x < self.lo:
            self.counts[0] += 1
        elif x >= self.hi:
            self.counts[self.bins + 1] += 1
        else:
            self.counts[min(1 + int(math.log2(x / self.lo) * self.per_octave), self.bins)] += 1

    def _order_stat(self, r: int, cum: np.ndarray) -> float:
        """The r-th smallest value (0-based), as its bin's centre within [min, max]."""
        if r <= 0:
            return self.vmin
        if r >= self.n - 1:
            return self.vmax
        i = int(np.searchsorted(cum, r, side="right"))
        if i == 0:
            v = self.vmin
        elif i > self.bins:
            v = self.vmax
        else:
            v = self.lo * 2.0 ** ((i - 0.5) / self.per_octave)
        return min(max(v, self.vmin), self.vmax)

    def percentile(self, p: float) -> float:
        """np.percentile(values, p) within the bins' resolution (NaN with no value or any NaN, as numpy)."""
        if self.n == 0 or self.nan:
            return math.nan
        h = p / 100.0 * (self.n - 1)
        r = int(math.floor(h))
        cum = np.cumsum(np.frombuffer(self.counts, dtype=np.int64))
        a = self._order_stat(r, cum)
        if h == r:
            return a
        b = self._order_stat(r + 1, cum)
        return a + (b - a) * (h - r)


class RunningFigures:
    """The summary's whole-run figures, updated once a cycle (see the module doc)."""

    def __init__(self) -> None:
        self.cycles = 0
        self.track_max_mm = -math.inf
        self.track_max_mrad = -math.inf
        self._sq_mm = [0.0, 0.0]       # Neumaier sum and its compensation
        self._sq_mrad = [0.0, 0.0]
        self.all_in = 0                 # cycles with every TPDO1 in (the residual figures')
        self.residual_max_mm = -math.inf
        self.residual_comp_max_mm = -math.inf
        self.comp = LogHistogram()
        self.following_max_mm = -math.inf
        self._following_seen = False
        self.tension_min_n = math.inf
        self.tension_max_n = -math.inf
        self._tension_seen = False
        self.margin_min_n = math.inf
        self._margin_seen = False
        self.work_max_s = -math.inf
        self._work = [0.0, 0.0]

    @staticmethod
    def _sum(acc: list[float], x: float) -> None:
        s = acc[0]
        t = s + x
        acc[1] += (s - t) + x if abs(s) >= abs(x) else (x - t) + s
        acc[0] = t

    def add(self, dp_mm: float, da_mrad: float, residual_mm: float, residual_comp_mm: float, all_in: bool,
            following_mm: float, tension_lo_n: float, tension_hi_n: float, margin_n: float, work_s: float) -> None:
        """One cycle: pose tracking error (position mm, rotation mrad), FK residuals (counted only with every
        TPDO1 in), following error (NaN: none), the tension range (NaN: not this cycle), margin, work."""
        self.cycles += 1
        self.track_max_mm = _max(self.track_max_mm, dp_mm)
        self.track_max_mrad = _max(self.track_max_mrad, da_mrad)
        self._sum(self._sq_mm, dp_mm * dp_mm)
        self._sum(self._sq_mrad, da_mrad * da_mrad)
        if all_in:
            self.all_in += 1
            self.residual_max_mm = _max(self.residual_max_mm, residual_mm)
            self.residual_comp_max_mm = _max(self.residual_comp_max_mm, residual_comp_mm)
            self.comp.add(residual_comp_mm)
        if following_mm == following_mm:             # np.nanmax: NaN left out
            self._following_seen = True
            if following_mm > self.following_max_mm:
                self.following_max_mm = following_mm
        if math.isfinite(tension_lo_n) and math.isfinite(tension_hi_n):
            self._tension_seen = True
            if tension_lo_n < self.tension_min_n:
                self.tension_min_n = tension_lo_n
            if tension_hi_n > self.tension_max_n:
                self.tension_max_n = tension_hi_n
        if margin_n == margin_n:                     # np.nanmin
            self._margin_seen = True
            if margin_n < self.margin_min_n:
                self.margin_min_n = margin_n
        self.work_max_s = _max(self.work_max_s, work_s)
        self._sum(self._work, work_s)

    def figures(self) -> dict[str, Any]:
        """The summary's record figures (bridge/session.py `_summary` keys), all from the running statistics."""
        n, nan = self.cycles, math.nan
        some = n > 0
        out = {
            "track_max_mm": self.track_max_mm if some else nan,
            "track_rms_mm": math.sqrt(sum(self._sq_mm) / n) if some else nan,
            "track_max_mrad": self.track_max_mrad if some else nan,
            "track_rms_mrad": math.sqrt(sum(self._sq_mrad) / n) if some else nan,
            "residual_max_mm": self.residual_max_mm if self.all_in else nan,
            "residual_comp_max_mm": self.residual_comp_max_mm if self.all_in else nan,
            "residual_comp_p99_mm": self.comp.percentile(99.0),
            "following_max_mm": self.following_max_mm if self._following_seen else nan,
            "tension_min_n": self.tension_min_n if self._tension_seen else nan,
            "tension_max_n": self.tension_max_n if self._tension_seen else nan,
            "margin_min_n": self.margin_min_n if self._margin_seen else nan,
            "work_max_ms": self.work_max_s * 1e3 if some else nan,
            "work_mean_ms": sum(self._work) / n * 1e3 if some else nan,
        }
        out = {k: float(v) for k, v in out.items()}
        out["residual_excluded_cycles"] = n - self.all_in
        return out


class Column(Sequence):
    """One column of a CycleRecord, oldest row first, as the list it used to be: an index gives a Python
    float / bool / str or a row (a copy), a slice a list; np.asarray(column) the array `arrays()` has."""

    __slots__ = ("_rec", "_name")

    def __init__(self, rec: CycleRecord, name: str) -> None:
        self._rec = rec
        self._name = name

    def __len__(self) -> int:
        return self._rec.rows

    def __getitem__(self, i: Any) -> Any:
        if isinstance(i, slice):
            return self._list()[i]
        return self._rec._item(self._name, i)

    def __iter__(self) -> Iterator[Any]:
        return iter(self._list())

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        a = self._rec.column(self._name)
        return a if dtype is None else a.astype(dtype)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, (Sequence, np.ndarray)) and not isinstance(other, str) and self._list() == list(other)

    __hash__ = None  # type: ignore[assignment]  # mutable and compared by value: unhashable, as list

    def _list(self) -> list[Any]:
        a = self._rec.column(self._name)
        return list(a) if a.ndim > 1 else a.tolist()

    def __repr__(self) -> str:
        return f"Column({self._name!r}, {len(self)} rows)"


class CycleRecord:
    """Per-cycle history of one run (row k = cycle first_cycle + k), read by the summary and the tests.

    A ring of `capacity` cycles (default RECORD_CAPACITY): one row-major buffer (a numpy structured array,
    a row per cycle) allocated at the first row, holding every row of a run of up to `capacity` cycles;
    beyond that the oldest are dropped (`dropped` of them, so row 0 is cycle `first_cycle` = dropped).
    `add` is the record phase's only call: it writes the row, writes the buffer's next pages ahead of the
    rows (all of it within PREFAULT_CYCLES cycles) and updates `running` (RunningFigures), allocating
    nothing that lasts. Columns (COLUMNS) read as attributes like the lists they were (`record.sent[-1]`,
    `max(record.tau_s)`), `arrays()` gives them all as numpy arrays, `figures()` the summary's figures
    (module doc)."""

    def __init__(self, capacity: int | None = None) -> None:
        self.capacity = int(RECORD_CAPACITY if capacity is None else capacity)
        if self.capacity < 1:
            raise ValueError(f"CycleRecord: capacity must be at least 1 cycle, got {self.capacity}")
        self.cycles = 0                 # rows added (the run's cycles so far)
        self.running = RunningFigures()
        self._ring: np.ndarray | None = None          # (size,) structured: a row per cycle
        self._cols: dict[str, np.ndarray] = {}        # its fields (views), for the writes
        self._flat: np.ndarray | None = None          # its bytes, for the page writes ahead
        self._size = 0                  # rows the buffer holds (capacity, or fewer once trimmed)
        self._start = 0                 # physical row of the oldest row
        self._touched = 0               # bytes of the buffer written ahead so far
        self._touch_step = 0
        self._states: dict[str, int] = {}
        self._state_names: list[str] = []

    # -- shape -------------------------------------------------------------------------------------
    @property
    def rows(self) -> int:
        """Rows held (the last min(cycles, capacity) cycles)."""
        return min(self.cycles, self.capacity)

    @property
    def dropped(self) -> int:
        """Rows dropped from the front: the run's cycles beyond the capacity."""
        return self.cycles - self.rows

    @property
    def first_cycle(self) -> int:
        """The run's cycle index of row 0."""
        return self.dropped

    @property
    def row_bytes(self) -> int:
        """Bytes of one row (0 before the first)."""
        return 0 if self._ring is None else self._ring.dtype.itemsize

    @property
    def nbytes(self) -> int:
        """Bytes of the row buffer (preallocated: the whole ring while the run goes on)."""
        return 0 if self._ring is None else self._ring.nbytes

    @staticmethod
    def _dtype(first: dict[str, Any]) -> np.dtype:
        fields: list[tuple[Any, ...]] = []
        for name, kind in COLUMNS:
            if kind == "f":
                fields.append((name, np.float64))
            elif kind == "b":
                fields.append((name, np.bool_))
            elif kind == "s":
                fields.append((name, np.uint8))
            else:
                a = np.asarray(first[name])
                fields.append((name, a.dtype, a.shape))
        return np.dtype(fields, align=True)

    def _layout(self, size: int, dtype: np.dtype, ring: np.ndarray | None = None) -> None:
        """The buffer: `size` rows of `dtype`, new (or `ring`, rows already in order)."""
        self._ring = ring = np.empty(size, dtype=dtype) if ring is None else ring
        self._cols = {name: ring[name] for name, _ in COLUMNS}
        self._flat = ring.view(np.uint8).reshape(-1)
        self._size = size
        self._touched = 0
        self._touch_step = -(-ring.nbytes // PREFAULT_CYCLES)

    def _to_ring(self) -> None:
        """A trimmed record that gets another row: back to a full ring, its rows in order from 0."""
        assert self._ring is not None
        old = self._ordered()
        self._layout(self.capacity, old.dtype)
        assert self._ring is not None
        self._ring[:len(old)] = old
        self._start = 0

    # -- the record phase ---------------------------------------------------------------------------
    def add(self, time_s: float, tau_s: float, rate: float, pose: Any, pose_target: Any, targets_mm: Any,
            positions_mm: Any, residual_mm: float, residual_comp_mm: float, margin_n: float, tension_n: Any,
            following_mm: float, controlwords: Any, sent: bool, state: str, work_s: float, sync_late_s: float,
            all_in: bool, missed: bool) -> None:
        """One cycle's row (the record phase): written over the oldest once the ring is full. The vectors
        (np.ndarray: pose (6,), targets and positions (n,), tension [min, max], controlwords (n,)) keep the
        width and dtype of the first row's."""
        if self._size < self.capacity:      # the first row (or a trimmed record goes on)
            if self._ring is None:
                self._layout(self.capacity, self._dtype({
                    "pose": pose, "pose_target": pose_target, "targets_mm": targets_mm, "positions_mm": positions_mm,
                    "tension_n": tension_n, "controlwords": controlwords}))
            else:
                self._to_ring()
        k = self.cycles
        if k < self.capacity:
            i = k
        else:
            i = self._start
            self._start = (i + 1) % self.capacity
        code = self._states.get(state)
        if code is None:
            code = self._states[state] = len(self._state_names)
            self._state_names.append(state)
        cols = self._cols
        cols["time_s"][i] = time_s
        cols["tau_s"][i] = tau_s
        cols["rate"][i] = rate
        cols["pose"][i] = pose
        cols["pose_target"][i] = pose_target
        cols["targets_mm"][i] = targets_mm
        cols["positions_mm"][i] = positions_mm
        cols["residual_mm"][i] = residual_mm
        cols["residual_comp_mm"][i] = residual_comp_mm
        cols["margin_n"][i] = margin_n
        cols["tension_n"][i] = tension_n
        cols["following_mm"][i] = following_mm
        cols["controlwords"][i] = controlwords
        cols["sent"][i] = sent
        cols["state"][i] = code
        cols["work_s"][i] = work_s
        cols["sync_late_s"][i] = sync_late_s
        cols["all_in"][i] = all_in
        cols["missed"][i] = missed
        self.cycles = k = k + 1
        flat = self._flat
        if flat is not None and self._touched < flat.size:   # commit the ring's pages ahead of the rows
            if k >= self._size:
                self._touched = flat.size                    # every row written once
            else:
                a = max(self._touched, k * self._ring.dtype.itemsize)   # type: ignore[union-attr]  # set with _flat
                self._touched = b = min(flat.size, a + self._touch_step)
                flat[a:b] = 0
        # the running figures: the pose error as the summary computes it (norm of the rows' difference)
        dx, dy, dz, ra, rb, rc = (pose - pose_target).tolist()
        lo, hi = tension_n.tolist()
        self.running.add(math.sqrt(dx * dx + dy * dy + dz * dz), math.sqrt(ra * ra + rb * rb + rc * rc) * 1e3,
                         residual_mm, residual_comp_mm, all_in, following_mm, lo, hi, margin_n, work_s)

    def trim(self) -> None:
        """Shrink the buffer to the rows held, in order (once the run is over: a copy of the rows, ~10 ms for
        a full ring; another `add` makes it a ring again)."""
        if self._ring is None or self._size == self.rows:
            return
        rows = self._ordered()
        self._layout(len(rows), rows.dtype, rows)
        self._start = 0
        self._touched = self.nbytes

    # -- reading -------------------------------------------------------------------------------------
    def _ordered(self) -> np.ndarray:
        """The rows held, oldest first (a copy of the structured rows)."""
        assert self._ring is not None
        a, n, s = self._ring, self.rows, self._start
        return a[:n].copy() if s == 0 else np.concatenate([a[s:n], a[:s]])

    def column_raw(self, name: str) -> np.ndarray:
        """Column `name` as stored (the state as codes), oldest row first: a contiguous copy."""
        if name not in _KIND:
            raise KeyError(name)
        if self._ring is None:
            return np.asarray([])
        a, n, s = self._cols[name], self.rows, self._start
        return np.ascontiguousarray(a[:n]) if s == 0 else np.concatenate([a[s:n], a[:s]])

    def column(self, name: str) -> np.ndarray:
        """Column `name` as `arrays()` has it: np.asarray of the list it used to be (float64, bool, str,
        or the rows' dtype and shape; an empty record's columns are np.asarray([]))."""
        if name not in _KIND:
            raise KeyError(name)
        if self._ring is None or self.rows == 0:
            return np.asarray([])
        a = self.column_raw(name)
        if _KIND[name] == "s":
            names = np.array(self._state_names)
            width = max(len(self._state_names[c]) for c in np.unique(a).tolist())
            return names[a].astype(f"<U{max(width, 1)}")
        return a

    def _item(self, name: str, i: int) -> Any:
        n = self.rows
        j = int(i)
        if j < 0:
            j += n
        if not 0 <= j < n:
            raise IndexError(f"CycleRecord.{name}: row {i} of {n}")
        v = self._cols[name][(self._start + j) % self._size]
        kind = _KIND[name]
        if kind == "s":
            return self._state_names[int(v)]
        return v.copy() if kind == "v" else v.item()

    def arrays(self) -> dict[str, np.ndarray]:
        """Every column as a numpy array (the rows held, oldest first)."""
        return {name: self.column(name) for name, _ in COLUMNS}

    def figures(self) -> dict[str, Any]:
        """The summary's figures of the record (module doc): the running statistics, with rms, mean and p99
        from the rows (exactly as np computes them) while the ring holds every cycle."""
        f = self.running.figures()
        if self.dropped or self.rows == 0:
            return f
        pose, tgt = self.column("pose"), self.column("pose_target")
        dp = np.linalg.norm(pose[:, :3] - tgt[:, :3], axis=1)
        da = np.linalg.norm(pose[:, 3:] - tgt[:, 3:], axis=1) * 1e3
        f["track_rms_mm"] = float(np.sqrt(np.mean(dp ** 2)))
        f["track_rms_mrad"] = float(np.sqrt(np.mean(da ** 2)))
        comp = self.column("residual_comp_mm")[self.column("all_in")]
        f["residual_comp_p99_mm"] = float(np.percentile(comp, 99)) if comp.size else math.nan
        f["work_mean_ms"] = float(np.mean(self.column("work_s")) * 1e3)
        return f

    def __repr__(self) -> str:
        return (f"CycleRecord({self.rows} rows of {self.cycles} cycles, capacity {self.capacity}, "
                f"{self.dropped} dropped)")


def _column_property(name: str) -> property:
    return property(lambda self: Column(self, name), doc=f"the `{name}` column (Column: a list-like view)")


for _name, _ in COLUMNS:
    setattr(CycleRecord, _name, _column_property(_name))
del _name

__all__ = ["COLUMNS", "Column", "CycleRecord", "HIST_LO_MM", "HIST_HI_MM", "HIST_PER_OCTAVE", "LogHistogram",
           "PREFAULT_CYCLES", "RECORD_CAPACITY", "RunningFigures"]
