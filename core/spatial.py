"""A uniform XY grid over points, for "what is within r of here" queries without Python loops.

Used for the surface below a layer (overlap flow), raised beads near a travel (lift height)
and neighbouring paths (interference). Cells are one query radius wide, so a query looks at
its 3x3 block of cells.
"""
from __future__ import annotations

import numpy as np


class PointGrid:
    def __init__(self, xy: np.ndarray, values: np.ndarray, radius: float) -> None:
        self.radius = float(radius)
        self.xy = np.asarray(xy, float).reshape(-1, 2)
        self.values = np.asarray(values, float).reshape(-1)
        self.cell = max(self.radius, 1e-6)
        if len(self.xy) == 0:
            self.origin = np.zeros(2)
            self.shape = (1, 1)
            self.order = np.zeros(0, np.int64)
            self.starts = np.zeros(2, np.int64)
            return
        self.origin = self.xy.min(axis=0) - self.cell
        ij = np.floor((self.xy - self.origin) / self.cell).astype(np.int64)
        self.shape = (int(ij[:, 0].max()) + 2, int(ij[:, 1].max()) + 2)
        key = ij[:, 0] * self.shape[1] + ij[:, 1]
        self.order = np.argsort(key, kind="stable")
        counts = np.bincount(key, minlength=self.shape[0] * self.shape[1])
        self.starts = np.concatenate([[0], np.cumsum(counts)])

    def __len__(self) -> int:
        return len(self.xy)

    def pairs(self, q: np.ndarray, radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """All (query index, point index) pairs closer than radius (<= the grid's radius)."""
        r = self.radius if radius is None else float(radius)
        q = np.asarray(q, float).reshape(-1, 2)
        if len(self.xy) == 0 or len(q) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        ij = np.floor((q - self.origin) / self.cell).astype(np.int64)
        qi_all, pi_all = [], []
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                ci = ij[:, 0] + dx
                cj = ij[:, 1] + dy
                ok = (ci >= 0) & (cj >= 0) & (ci < self.shape[0]) & (cj < self.shape[1])
                qidx = np.nonzero(ok)[0]
                key = ci[qidx] * self.shape[1] + cj[qidx]
                lo, hi = self.starts[key], self.starts[key + 1]
                cnt = hi - lo
                if cnt.sum() == 0:
                    continue
                rep_q = np.repeat(qidx, cnt)
                # Offsets inside each cell's run: a vectorised "arange per row".
                run = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
                pts = self.order[np.repeat(lo, cnt) + run]
                qi_all.append(rep_q)
                pi_all.append(pts)
        if not qi_all:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        qi = np.concatenate(qi_all)
        pi = np.concatenate(pi_all)
        d = q[qi] - self.xy[pi]
        near = np.einsum("ij,ij->i", d, d) <= r * r
        return qi[near], pi[near]

    def max_within(self, q: np.ndarray, radius: float | None = None, default: float = -np.inf) -> np.ndarray:
        """Largest value among points within radius of each query (default where none)."""
        q = np.asarray(q, float).reshape(-1, 2)
        out = np.full(len(q), default, float)
        qi, pi = self.pairs(q, radius)
        if len(qi):
            np.maximum.at(out, qi, self.values[pi])
        return out


def sample_segments(a: np.ndarray, b: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every <= step along segments a[i]->b[i] (ends included) and the segment of each."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    length = np.linalg.norm(b - a, axis=1)
    n = np.maximum(1, np.ceil(length / step).astype(np.int64))
    seg = np.repeat(np.arange(len(a)), n + 1)
    t = np.arange((n + 1).sum()) - np.repeat(np.cumsum(n + 1) - (n + 1), n + 1)
    t = t / np.repeat(n, n + 1)
    pts = a[seg] + (b[seg] - a[seg]) * t[:, None]
    return pts, seg
