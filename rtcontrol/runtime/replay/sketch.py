"""Percentiles of integer samples (ns) in bounded memory, exact as long as the tail is short.

Counts live in a histogram with one bin per integer below 2^20 (1.05 ms when the samples are
nanoseconds: lateness and compute times normally fall there). Samples above are kept as they are
while there are at most `TAIL_CAP` of them (the tail of a timing distribution); past that they
move to 2^16 bins per power of two, each allocated when first hit, a bin standing for its
midpoint. So a percentile equals numpy's `percentile` (linear method) bit for bit unless more
than TAIL_CAP samples exceed 2^20, and is then within a relative 2^-17 (7.6e-6) of it where it
falls above 2^20. Memory: at most 8 MB for the exact range, 8 MB for the tail, 0.5 MB per power
of two in use above, whatever the number of samples. Negative samples get a mirrored histogram.
"""

from __future__ import annotations

import numpy as np

EXACT_BITS = 20
SUB_BITS = 16
EXACT = 1 << EXACT_BITS
SUB = 1 << SUB_BITS
TAIL_CAP = 1 << 20


class _Half:
    """Counts of non-negative integers."""

    def __init__(self, tail_cap: int = TAIL_CAP) -> None:
        self.exact = np.zeros(0, np.int64)
        self.tail: list[np.ndarray] | None = []        # samples >= 2^20 as they are, while few
        self.tail_n = 0
        self.tail_cap = tail_cap
        self.levels: dict[int, np.ndarray] = {}      # bit length -> counts of its 2^16 bins

    def add(self, v: np.ndarray) -> None:
        small = v < EXACT
        s = v[small]
        if len(s):
            c = np.bincount(s)
            if len(c) > len(self.exact):
                self.exact = np.concatenate([self.exact, np.zeros(len(c) - len(self.exact), np.int64)])
            self.exact[:len(c)] += c
        big = v[~small]
        if len(big) and self.tail is not None:
            self.tail.append(big.copy())
            self.tail_n += len(big)
            if self.tail_n <= self.tail_cap:
                return
            big = np.concatenate(self.tail)
            self.tail = None
        self._bin(big.astype(np.uint64))

    def _bin(self, big: np.ndarray) -> None:
        if len(big):
            # bit length from the float exponent, corrected where rounding went up a power of two
            _, e = np.frexp(big.astype(np.float64))
            bits = e.astype(np.int64)
            over = (big >> (bits - 1).astype(np.uint64)) == 0
            bits[over] -= 1
            shift = (bits - SUB_BITS - 1).astype(np.uint64)
            sub = (big >> shift).astype(np.int64) - SUB
            for b in np.unique(bits).tolist():
                sel = bits == b
                lev = self.levels.get(b)
                if lev is None:
                    lev = self.levels[b] = np.zeros(SUB, np.int64)
                lev += np.bincount(sub[sel], minlength=SUB)

    def bins(self) -> tuple[np.ndarray, np.ndarray]:
        """(values, counts) in ascending order, non-empty bins only."""
        vals = [np.flatnonzero(self.exact).astype(np.float64)]
        cnts = [self.exact[self.exact > 0]]
        if self.tail:
            tv, tc = np.unique(np.concatenate(self.tail), return_counts=True)
            vals.append(tv.astype(np.float64))
            cnts.append(tc.astype(np.int64))
        for b in sorted(self.levels):
            lev = self.levels[b]
            nz = np.flatnonzero(lev)
            shift = b - SUB_BITS - 1
            lo = (nz + SUB).astype(np.float64) * float(1 << shift)
            vals.append(lo + ((1 << shift) - 1) / 2.0)
            cnts.append(lev[nz])
        return np.concatenate(vals), np.concatenate(cnts)


class QuantileSketch:
    """Streaming count, min, max and percentiles of int64 samples."""

    def __init__(self, tail_cap: int = TAIL_CAP) -> None:
        self.pos = _Half(tail_cap)
        self.neg = _Half(tail_cap)
        self.n = 0
        self.min: int | None = None
        self.max: int | None = None

    def add(self, values: np.ndarray) -> None:
        v = np.asarray(values).astype(np.int64, copy=False).ravel()
        if len(v) == 0:
            return
        self.n += len(v)
        lo, hi = int(v.min()), int(v.max())
        self.min = lo if self.min is None else min(self.min, lo)
        self.max = hi if self.max is None else max(self.max, hi)
        neg = v < 0
        if neg.any():
            m = v[neg]
            self.neg.add(-np.maximum(m, -np.iinfo(np.int64).max))
            v = v[~neg]
        self.pos.add(v)

    def bins(self) -> tuple[np.ndarray, np.ndarray]:
        """(values, counts) of every non-empty bin, ascending (binned tail at the bins' midpoints)."""
        nv, nc = self.neg.bins()
        pv, pc = self.pos.bins()
        return np.concatenate([-nv[::-1], pv]), np.concatenate([nc[::-1], pc])

    def percentiles(self, q: list[float], scale: float = 1.0) -> list[float]:
        """numpy.percentile(samples / scale, q) (linear method), from the histogram."""
        if self.n == 0:
            raise ValueError("no samples")
        vals, cnts = self.bins()
        vals = vals / scale
        cum = np.cumsum(cnts)
        qs = np.true_divide(np.asarray(q, dtype=np.float64), 100)
        virtual = (self.n - 1) * qs
        prev = np.floor(virtual)
        nxt = prev + 1
        prev_i = np.clip(prev, 0, self.n - 1).astype(np.int64)
        nxt_i = np.clip(nxt, 0, self.n - 1).astype(np.int64)
        gamma = virtual - prev
        a = vals[np.searchsorted(cum, prev_i, side="right")]
        b = vals[np.searchsorted(cum, nxt_i, side="right")]
        # numpy's _lerp, operation for operation
        diff = b - a
        out = a + diff * gamma
        hi = gamma >= 0.5
        out[hi] = (b - diff * (1 - gamma))[hi]
        return [float(x) for x in out]
