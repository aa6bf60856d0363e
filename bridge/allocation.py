"""Ropes to ball screws (docs/kinematics.md): l = l0 + K·s, the bounded minimum-norm split, mm ↔ counts.

Rope i runs over two moving-pulley carriages; moving one by s shortens the free rope by 2·s, so
K (8×16, columns in sorted node order) holds −2 at (rope−1, column of each of its two nodes).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from bridge.errors import UserError, num

if TYPE_CHECKING:
    from bridge.config import Config

INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
PULLEY_GAIN = -2.0          # K entry: rope length change per mm of carriage travel
_FEAS_TOL_MM = 1e-9         # targets this close outside the feasible range count as on its edge


class AllocationError(UserError, ValueError):
    """A rope-length target no pair of carriages can reach; refused before any frame is sent."""

    def __init__(self, message: str, *, rope: int | None = None, required_mm: float | None = None,
                 feasible_mm: tuple[float, float] | None = None, sample: int | None = None) -> None:
        super().__init__(message, 1)
        self.rope = rope
        self.required_mm = required_mm
        self.feasible_mm = feasible_mm
        self.sample = sample


class ScalingError(AllocationError):
    """A carriage position that cannot become a drive target (non-finite, out of travel or int32)."""

    def __init__(self, message: str, *, node: int | None = None, value: float | None = None) -> None:
        super().__init__(message)
        self.node = node
        self.value = value


class Allocator:
    """Per-cycle allocation of 8 rope lengths to 16 carriage positions, and drive scaling.

    Build with `Allocator.from_config(cfg)`; arrays are indexed by column (node order `nodes`).
    """

    def __init__(self, l0_mm: np.ndarray, nodes: list[int], rope_of_col: np.ndarray,
                 travel_lo_mm: np.ndarray, travel_hi_mm: np.ndarray, counts_per_mm: np.ndarray) -> None:
        self.l0_mm = np.asarray(l0_mm, dtype=float).reshape(8)
        self.nodes = list(nodes)
        self.rope_of_col = np.asarray(rope_of_col, dtype=int)       # 1..8 per column
        self.lo = np.asarray(travel_lo_mm, dtype=float)
        self.hi = np.asarray(travel_hi_mm, dtype=float)
        self.counts_per_mm = np.asarray(counts_per_mm, dtype=float)
        n = len(self.nodes)
        if not (self.rope_of_col.shape == self.lo.shape == self.hi.shape == self.counts_per_mm.shape == (n,)):
            raise ValueError("Allocator: per-carriage arrays must all have one entry per node")
        if np.any(self.lo >= self.hi):
            raise ValueError("Allocator: travel lo must be < hi for every carriage")
        # columns of the two carriages of each rope: a[i] < b[i]
        pairs = [np.flatnonzero(self.rope_of_col == r) for r in range(1, 9)]
        if any(len(p) != 2 for p in pairs):
            raise ValueError("Allocator: every rope 1..8 needs exactly two carriages")
        self.col_a = np.array([p[0] for p in pairs])
        self.col_b = np.array([p[1] for p in pairs])
        self.mid = 0.5 * (self.lo + self.hi)
        self.K = np.zeros((8, n))
        self.K[self.rope_of_col - 1, np.arange(n)] = PULLEY_GAIN
        # carriage sum d = s_a + s_b that each rope needs: d = (l0 − l) / 2
        self._mid_a, self._mid_b = self.mid[self.col_a], self.mid[self.col_b]
        self._lo_a, self._lo_b = self.lo[self.col_a], self.lo[self.col_b]
        self._hi_a, self._hi_b = self.hi[self.col_a], self.hi[self.col_b]
        self._d_min = self._lo_a + self._lo_b
        self._d_max = self._hi_a + self._hi_b
        self._lo_counts = self.lo * self.counts_per_mm
        self._hi_counts = self.hi * self.counts_per_mm

    @classmethod
    def from_config(cls, cfg: Config) -> Allocator:
        """The allocator of a validated config (travel, scaling and node order per carriage)."""
        pc = cfg.per_carriage
        return cls(np.array(cfg.ropes["l0_mm"]), cfg.nodes, pc.ropes, pc.travel_lo_mm, pc.travel_hi_mm,
                   pc.counts_per_mm)

    def feasible_lengths_mm(self) -> np.ndarray:
        """(8, 2) rope-length range [min, max] the carriages' travel allows."""
        return np.stack([self.l0_mm + PULLEY_GAIN * self._d_max, self.l0_mm + PULLEY_GAIN * self._d_min], axis=1)

    def allocate(self, l_target_mm: np.ndarray) -> np.ndarray:
        """Carriage positions s (16,) or (N,16) with K·s = l* − l0, minimum norm about mid-travel
        within travel; a carriage at its limit passes the rest to its partner. AllocationError
        (rope, required length, feasible range) if both would saturate or l* is not finite."""
        l = np.asarray(l_target_mm, dtype=float)
        single = l.ndim == 1
        if l.shape[-1:] != (8,) or l.ndim not in (1, 2):
            raise ValueError(f"allocate: expected rope lengths of shape (8,) or (N, 8), got {l.shape}")
        L = l.reshape(-1, 8)
        d = 0.5 * (self.l0_mm - L)                         # (N, 8) required s_a + s_b
        bad = ~np.isfinite(d) | (d < self._d_min - _FEAS_TOL_MM) | (d > self._d_max + _FEAS_TOL_MM)
        if bad.any():
            self._refuse(L, bad, single)
        # minimise (s_a−m_a)² + (s_b−m_b)² on s_a + s_b = d: the unconstrained split, clipped to
        # the interval of s_a that keeps both carriages inside their travel.
        t_lo = np.maximum(self._lo_a, d - self._hi_b)
        t_hi = np.minimum(self._hi_a, d - self._lo_b)
        s_a = np.minimum(np.maximum(self._mid_a + 0.5 * (d - self._mid_a - self._mid_b), t_lo), t_hi)
        s_b = np.minimum(np.maximum(d - s_a, self._lo_b), self._hi_b)
        s_a = np.minimum(np.maximum(s_a, self._lo_a), self._hi_a)
        s = np.empty((L.shape[0], len(self.nodes)))
        s[:, self.col_a] = s_a
        s[:, self.col_b] = s_b
        return s[0] if single else s

    def _refuse(self, L: np.ndarray, bad: np.ndarray, single: bool) -> None:
        k, i = (int(x[0]) for x in np.nonzero(bad))
        rng = self.feasible_lengths_mm()[i]
        nodes = (self.nodes[self.col_a[i]], self.nodes[self.col_b[i]])
        where = "" if single else f"sample {k}: "
        req = float(L[k, i])
        if not np.isfinite(req):
            msg = f"{where}rope {i + 1}: target length is {req}, not a number"
        else:
            msg = (f"{where}rope {i + 1}: required length {num(req, 3)} mm is outside the feasible range "
                   f"[{num(rng[0], 3)}, {num(rng[1], 3)}] mm of carriages {nodes[0]} and {nodes[1]}")
        raise AllocationError(msg, rope=i + 1, required_mm=req, feasible_mm=(float(rng[0]), float(rng[1])),
                              sample=None if single else k)

    def lengths_from_carriages(self, s_mm: np.ndarray) -> np.ndarray:
        """Rope lengths l = l0 + K·s for carriage positions (16,) or (N,16)."""
        s = np.asarray(s_mm, dtype=float)
        if s.shape[-1:] != (len(self.nodes),) or s.ndim not in (1, 2):
            raise ValueError(f"lengths_from_carriages: expected shape ({len(self.nodes)},) or (N, "
                             f"{len(self.nodes)}), got {s.shape}")
        S = s.reshape(-1, len(self.nodes))
        l = self.l0_mm + PULLEY_GAIN * (S[:, self.col_a] + S[:, self.col_b])
        return l[0] if s.ndim == 1 else l

    def mm_to_counts(self, s_mm: np.ndarray, *, tol_counts: float = 0.5) -> np.ndarray:
        """Drive targets (int64 counts, within int32) for carriage mm (16,) or (N,16). Raises
        ScalingError for a non-finite value or one outside travel by more than `tol_counts`."""
        s = np.asarray(s_mm, dtype=float)
        if s.shape[-1:] != (len(self.nodes),):
            raise ValueError(f"mm_to_counts: expected last axis {len(self.nodes)}, got shape {s.shape}")
        x = s * self.counts_per_mm
        ok = np.isfinite(x) & (x >= self._lo_counts - tol_counts) & (x <= self._hi_counts + tol_counts)
        ok &= (x >= INT32_MIN) & (x <= INT32_MAX)
        if not ok.all():
            idx = np.unravel_index(int(np.flatnonzero(~ok.ravel())[0]), ok.shape)
            col = int(idx[-1])
            val = float(s[idx])
            node = self.nodes[col]
            if not np.isfinite(val):
                why = f"position is {val}, not a number"
            elif not (INT32_MIN <= x[idx] <= INT32_MAX):
                why = f"{val:.6g} mm = {x[idx]:.6g} counts does not fit a 32-bit target"
            else:
                why = f"{num(val, 6)} mm is outside travel [{num(self.lo[col])}, {num(self.hi[col])}] mm"
            raise ScalingError(f"node {node}: target {why}", node=node, value=val)
        return np.rint(x).astype(np.int64)

    def counts_to_mm(self, counts: np.ndarray) -> np.ndarray:
        """Carriage positions (mm) from drive counts (16,) or (N,16); ScalingError outside int32."""
        c = np.asarray(counts)
        if c.shape[-1:] != (len(self.nodes),):
            raise ValueError(f"counts_to_mm: expected last axis {len(self.nodes)}, got shape {c.shape}")
        if c.dtype.kind not in "iu":
            cf = c.astype(float)
            if not np.all(np.isfinite(cf)) or not np.all(cf == np.rint(cf)):
                col = int(np.flatnonzero(~(np.isfinite(cf) & (cf == np.rint(cf))).reshape(-1, c.shape[-1]).any(0))[0])
                raise ScalingError(f"node {self.nodes[col]}: position counts must be whole numbers",
                                   node=self.nodes[col])
            c = cf
        if c.size and (np.min(c) < INT32_MIN or np.max(c) > INT32_MAX):
            col = int(np.flatnonzero(((c < INT32_MIN) | (c > INT32_MAX)).reshape(-1, c.shape[-1]).any(0))[0])
            raise ScalingError(f"node {self.nodes[col]}: position counts outside the int32 range",
                               node=self.nodes[col])
        return c.astype(float) / self.counts_per_mm


_CACHE: dict[tuple[str, str], Allocator] = {}


def allocator_for(cfg: Config) -> Allocator:
    """The (cached) Allocator of a config, keyed by its file path and sha256."""
    key = (str(cfg.path), cfg.sha256)
    alloc = _CACHE.get(key)
    if alloc is None:
        alloc = _CACHE[key] = Allocator.from_config(cfg)
    return alloc


def allocate(cfg: Config, l_target_mm: np.ndarray) -> np.ndarray:
    """`Allocator.allocate` for a config: rope lengths (8,)/(N,8) → carriage mm (16,)/(N,16)."""
    return allocator_for(cfg).allocate(l_target_mm)


def lengths_from_carriages(cfg: Config, s_mm: np.ndarray) -> np.ndarray:
    """`Allocator.lengths_from_carriages` for a config: l = l0 + K·s."""
    return allocator_for(cfg).lengths_from_carriages(s_mm)
