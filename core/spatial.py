"""A uniform XY grid over points, for "what is within r of here" queries without Python loops.

Used for the surface below a layer (overlap flow), raised beads near a travel (lift height)
and neighbouring paths (interference). Cells are one query radius wide, so a query looks at
its 3x3 block of cells.
"""
from __future__ import annotations

import numpy as np


_DX = np.arange(-1, 2).repeat(3)
_DY = np.tile(np.arange(-1, 2), 3)


def stable_order(key: np.ndarray, n: int) -> np.ndarray:
    """np.argsort(key, kind="stable") for integers in [0, n): on 16-bit keys numpy sorts by
    radix, several times faster than its merge sort on int64 (two passes below 2**32)."""
    if n <= 1 << 16:
        return key.astype(np.uint16).argsort(kind="stable")
    if n <= 1 << 32:
        o = (key & 0xFFFF).astype(np.uint16).argsort(kind="stable")
        return o[(key[o] >> 16).astype(np.uint16).argsort(kind="stable")]
    return key.argsort(kind="stable")


def ranges(start, cnt: np.ndarray) -> np.ndarray:
    """start[i], start[i] + 1, .., start[i] + cnt[i] - 1 for every i, concatenated (start may be
    one integer for all): the rows of runs given by their first row and length, in one repeat."""
    return (start - cnt.cumsum() + cnt).repeat(cnt) + np.arange(int(cnt.sum()))


class PointGrid:
    """Points in cells one radius wide. rank (a non-negative integer per point): a cell's points
    are held in ascending rank, so that within(below=) takes only the points ranked below a
    bound without looking at the others."""

    def __init__(self, xy: np.ndarray, values: np.ndarray, radius: float, rank: np.ndarray | None = None) -> None:
        self.radius = float(radius)
        self.rank = None if rank is None else np.asarray(rank, np.int64).reshape(-1)
        self._ck = None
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
        n_cells = self.shape[0] * self.shape[1]
        if self.rank is None:
            self.order = stable_order(key, n_cells)
        else:
            # By cell, then by rank: (cell, rank) keys ascend over the whole grid.
            n_rank = int(self.rank.max()) + 1
            by_rank = stable_order(self.rank, n_rank)
            self.order = by_rank[stable_order(key[by_rank], n_cells)]
            self._ck = key[self.order] * (n_rank + 1) + self.rank[self.order]
            self._n_rank = n_rank
        counts = np.bincount(key, minlength=n_cells)
        self.starts = np.concatenate([[0], counts.cumsum()])

    def __len__(self) -> int:
        return len(self.xy)

    def _candidates(self, q: np.ndarray, bound: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(query, point) of every point in each query's 3x3 block of cells; bound (one per
        query, with ranks): only the points ranked below it."""
        ij = np.floor((q - self.origin) / self.cell).astype(np.int64)
        # The 3x3 block of every query at once, pass by pass (dx, dy), queries in order within
        # a pass: the order the pairs have always come in.
        ci = ij[None, :, 0] + _DX[:, None]
        cj = ij[None, :, 1] + _DY[:, None]
        ok = ((ci >= 0) & (cj >= 0) & (ci < self.shape[0]) & (cj < self.shape[1])).ravel()
        key = (ci * self.shape[1] + cj).ravel()[ok]
        lo = self.starts[key]
        if bound is None:
            cnt = self.starts[key + 1] - lo
        elif self._ck is None:
            raise ValueError("PointGrid: a bound needs a grid made with ranks")
        else:
            # The bound is looked up only in cells with points in them: a ranked grid holds
            # sparse points (the raised beads a layer's travels ask about), most cells empty.
            at = ok.nonzero()[0]
            full = (self.starts[key + 1] > lo).nonzero()[0]
            at, key, lo = at[full], key[full], lo[full]
            qa = at % len(q)
            b = np.minimum(np.maximum(np.asarray(bound, np.int64), 0), self._n_rank)
            cnt = self._ck.searchsorted(key * (self._n_rank + 1) + b[qa]) - lo
            total = int(cnt.sum())
            if total == 0:
                return np.zeros(0, np.int64), np.zeros(0, np.int64)
            return qa.repeat(cnt), self.order[ranges(lo, cnt)]
        total = int(cnt.sum())
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        qi = np.tile(np.arange(len(q)), 9)[ok].repeat(cnt)
        pi = self.order[ranges(lo, cnt)]
        return qi, pi

    def _d2(self, q: np.ndarray, qi: np.ndarray, pi: np.ndarray) -> np.ndarray:
        # Per coordinate on flat columns: a gather of (n, 2) rows costs several times more.
        if getattr(self, "_cols", None) is None:
            self._cols = self.xy[:, 0].copy(), self.xy[:, 1].copy()
        px, py = self._cols
        dx = q[:, 0][qi]
        dx -= px[pi]
        dy = q[:, 1][qi]
        dy -= py[pi]
        dx *= dx
        dy *= dy
        dx += dy                    # einsum's sum of the two squares, without its wrapper
        return dx

    def pairs(self, q: np.ndarray, radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """All (query index, point index) pairs closer than radius (<= the grid's radius)."""
        qi, pi, _ = self._near(q, radius, None)
        return qi, pi

    def within(self, q: np.ndarray, radius: float | None = None,
               below: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """pairs(q, radius) with the distance of each. below (one integer per query, on a grid
        made with ranks): only the points ranked below it, in (cell, rank) order within each
        query's block (the others are never looked at)."""
        qi, pi, d2 = self._near(q, radius, below)
        return qi, pi, np.sqrt(d2)

    def _near(self, q: np.ndarray, radius: float | None, below: np.ndarray | None) -> tuple:
        """(query, point, squared distance) of the pairs within radius."""
        r = self.radius if radius is None else float(radius)
        q = np.asarray(q, float).reshape(-1, 2)
        if len(self.xy) == 0 or len(q) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        qi, pi = self._candidates(q, below)
        if len(qi) == 0:
            return qi, pi, np.zeros(0)
        d2 = self._d2(q, qi, pi)
        near = (d2 <= r * r).nonzero()[0]
        return qi[near], pi[near], d2[near]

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
    ax, ay = a[:, 0], a[:, 1]
    dx, dy = b[:, 0] - ax, b[:, 1] - ay
    length = np.sqrt(dx * dx + dy * dy)         # np.linalg.norm's, to the bit
    n = np.maximum(1, np.ceil(length / step).astype(np.int64))
    m = n + 1
    seg = np.arange(len(a)).repeat(m)
    t = ranges(0, m) / n.repeat(m)
    # Per coordinate: gathers of (n, 2) rows cost several times more.
    pts = np.empty((len(seg), 2))
    pts[:, 0] = ax[seg] + dx[seg] * t
    pts[:, 1] = ay[seg] + dy[seg] * t
    return pts, seg


class SegmentGrid:
    """Segments a[i] -> b[i] registered in every cell of a uniform XY grid that their radius-r
    neighbourhood can reach, so that a query looks at its own cell only: each (query, segment)
    candidate comes up once (no dedupe) and in (query, segment) order.

    A segment is registered column by column: in the column's strip, the cells between the
    lowest and highest Y of the part of the segment within r of the strip, widened by r. Cells
    are 3/4 r wide: smaller cells keep the candidates closer to the true reach but cost more
    registrations (measured on the Kitten job, 1/2 to 1 r are within 15%).
    """

    def __init__(self, a: np.ndarray, b: np.ndarray, radius: float, cell: float | None = None,
                 max_cells: int = 1 << 22, use: np.ndarray | None = None) -> None:
        """use (a mask over the segments): only these are registered (the others are never
        paired), numbered as among all."""
        self.a = np.asarray(a, float).reshape(-1, 2)
        self.b = np.asarray(b, float).reshape(-1, 2)
        self.radius = float(radius)
        # Registered a hair wider than the radius: a pair at exactly r is never lost to rounding.
        r = self.radius * (1 + 1e-9) + 1e-12
        ids = None if use is None else use.nonzero()[0]
        ra, rb = (self.a, self.b) if ids is None else (self.a[ids], self.b[ids])
        S = len(ra)
        c = max(float(cell) if cell else 0.75 * r, 1e-6)
        if S == 0:
            self.cell, self.origin, self.shape = c, np.zeros(2), (1, 1)
            self.seg, self.starts = np.zeros(0, np.int64), np.zeros(2, np.int64)
            return
        lo = np.minimum(ra, rb).min(axis=0) - r
        hi = np.maximum(ra, rb).max(axis=0) + r
        ext = hi - lo
        # A huge, sparse extent (a few far segments) must not make a huge grid.
        c = max(c, float(np.sqrt(ext[0] * ext[1] / max_cells)))
        self.cell, self.origin = c, lo
        nx, ny = int(ext[0] // c) + 1, int(ext[1] // c) + 1
        self.shape = (nx, ny)
        ax, ay, bx, by = ra[:, 0], ra[:, 1], rb[:, 0], rb[:, 1]
        i0 = np.floor((np.minimum(ax, bx) - r - lo[0]) / c).astype(np.int64)
        i1 = np.floor((np.maximum(ax, bx) + r - lo[0]) / c).astype(np.int64)
        # (np.minimum/np.maximum: np.clip's own overhead is most of its cost on these sizes.)
        i0, i1 = np.minimum(np.maximum(i0, 0), nx - 1), np.minimum(np.maximum(i1, 0), nx - 1)
        ncol = i1 - i0 + 1
        s = np.arange(S).repeat(ncol)
        col = ranges(i0, ncol)             # i0[s] + (0 .. ncol[s] - 1)
        # The part of segment s whose X is within r of the column's strip.
        x0 = lo[0] + col * c - r
        x1 = x0 + c + 2 * r
        dx, dy = (bx - ax)[s], (by - ay)[s]
        flat = np.abs(dx) < 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = np.where(flat, 0.0, (x0 - ax[s]) / dx)
            tb = np.where(flat, 1.0, (x1 - ax[s]) / dx)
        # (Only cells come of these: a zero's sign cannot matter.)
        t0 = np.minimum(np.maximum(np.minimum(ta, tb), 0.0), 1.0)
        t1 = np.minimum(np.maximum(np.maximum(ta, tb), 0.0), 1.0)
        y0, y1 = ay[s] + dy * t0, ay[s] + dy * t1
        j0 = np.floor((np.minimum(y0, y1) - r - lo[1]) / c).astype(np.int64)
        j1 = np.floor((np.maximum(y0, y1) + r - lo[1]) / c).astype(np.int64)
        j0, j1 = np.minimum(np.maximum(j0, 0), ny - 1), np.minimum(np.maximum(j1, 0), ny - 1)
        nrow = j1 - j0 + 1
        k = ranges(col * ny + j0, nrow)
        seg = s.repeat(nrow)
        # Stable: within a cell, segments stay in ascending order.
        o = stable_order(k, nx * ny)
        # (ids ascending: a cell's segments stay in ascending order.)
        self.seg = seg[o] if ids is None else ids[seg[o]]
        self.starts = np.concatenate([[0], np.cumsum(np.bincount(k, minlength=nx * ny))])

    def reach_heights(self, q: np.ndarray, zq: np.ndarray, za: np.ndarray, zb: np.ndarray) -> np.ndarray:
        """For each query at height zq, the largest |z - zq| over the heights z of every
        segment registered in its cell (each segment's heights between za[i] and zb[i]): a
        bound on the height difference to any segment the query can be paired with (-inf
        where it has none)."""
        q = np.asarray(q, float).reshape(-1, 2)
        out = np.full(len(q), -np.inf)
        if len(self.seg) == 0 or len(q) == 0:
            return out
        n_cells = len(self.starts) - 1
        lo_c, hi_c = np.full(n_cells, np.inf), np.full(n_cells, -np.inf)
        filled = (self.starts[1:] > self.starts[:-1]).nonzero()[0]
        at = self.starts[:-1][filled]
        lo_c[filled] = np.minimum.reduceat(np.minimum(za, zb)[self.seg], at)
        hi_c[filled] = np.maximum.reduceat(np.maximum(za, zb)[self.seg], at)
        ij = np.floor((q - self.origin) / self.cell).astype(np.int64)
        ok = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] < self.shape[1])
        key = ij[ok, 0] * self.shape[1] + ij[ok, 1]
        zo = np.asarray(zq, float)[ok]
        out[ok] = np.maximum(hi_c[key] - zo, zo - lo_c[key])
        return out

    def candidates(self, q: np.ndarray, below: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(query index, segment index) of every segment registered in each query's cell:
        a superset of the pairs within the radius, each once, sorted by query then segment.
        below (one integer per query): only the segments numbered below it."""
        q = np.asarray(q, float).reshape(-1, 2)
        if len(self.seg) == 0 or len(q) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        ij = np.floor((q - self.origin) / self.cell).astype(np.int64)
        ok = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] < self.shape[1])
        qidx = ok.nonzero()[0]
        key = ij[qidx, 0] * self.shape[1] + ij[qidx, 1]
        lo = self.starts[key]
        if below is None:
            cnt = self.starts[key + 1] - lo
        else:
            # A cell's segments are ascending, so (cell, segment) keys are sorted over the whole
            # registry: one search finds where each query's own cell passes its bound.
            S = len(self.a)
            b = np.minimum(np.maximum(np.asarray(below, np.int64)[qidx], 0), S)
            cnt = self._keys().searchsorted(key * S + b) - lo
        qi = qidx.repeat(cnt)
        si = self.seg[ranges(lo, cnt)]
        return qi, si

    def closest(self, q: np.ndarray, radius: float | None = None,
                skip: tuple[np.ndarray, np.ndarray] | None = None, segs: np.ndarray | None = None,
                only: tuple[np.ndarray, np.ndarray] | None = None,
                level: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None,
                below: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every (query, segment) pair whose XY distance is <= radius (<= the grid's): query
        index, segment index, distance and the parameter t in [0, 1] of the segment's closest
        point, sorted by query then segment. skip = (key per query, key per segment): pairs
        whose two keys are equal are not wanted (left out before any distance is taken); segs
        (a mask over the segments) limits the pairs to those segments; only = (key per query,
        key per segment) keeps the pairs whose keys are equal; level = (height per query, lowest
        and highest height per segment, h; lowest None: no segment is below its queries): pairs
        whose segment's heights all lie within h of the query's are left out (they are not
        wanted: see split.interference_pairs); below (one integer per query): only the
        segments numbered below it (see candidates)."""
        r = self.radius if radius is None else float(radius)
        q = np.asarray(q, float).reshape(-1, 2)
        qi, si = self.candidates(q, below)
        if skip is not None and len(qi):
            want = np.asarray(skip[0])[qi] != np.asarray(skip[1])[si]
            qi, si = qi[want], si[want]
        if segs is not None and len(qi):
            want = np.asarray(segs, bool)[si]
            qi, si = qi[want], si[want]
        if only is not None and len(qi):
            want = np.asarray(only[0])[qi] == np.asarray(only[1])[si]
            qi, si = qi[want], si[want]
        if level is not None and len(qi):
            zq = np.asarray(level[0])[qi]
            above = np.asarray(level[2])[si] - zq
            want = (above if level[1] is None else np.maximum(above, zq - np.asarray(level[1])[si])) > level[3]
            qi, si = qi[want], si[want]
        if len(qi) == 0:
            return qi, si, np.zeros(0), np.zeros(0)
        # Per coordinate on flat arrays (a gather per term beats (n, 2) rows and einsum), in
        # place where the arithmetic allows: t = clip((p . d) / |d|^2), d = |q - (a + d t)|.
        ax, ay, dx, dy, l2, degenerate = self._flat()
        qx, qy = q[:, 0][qi], q[:, 1][qi]
        ax, ay, dx, dy = ax[si], ay[si], dx[si], dy[si]
        px = np.subtract(qx, ax)
        py = np.subtract(qy, ay)
        px *= dx
        py *= dy
        t = np.add(px, py, out=px)
        if degenerate:
            l2s = l2[si]
            t = np.where(l2s > 1e-18, t / np.maximum(l2s, 1e-18), 0.0)
        else:
            t /= l2[si]
        np.minimum(np.maximum(t, 0.0, out=t), 1.0, out=t)      # np.clip, without its wrapper
        ex = np.multiply(dx, t, out=dx)
        ex += ax
        np.subtract(qx, ex, out=ex)
        ey = np.multiply(dy, t, out=dy)
        ey += ay
        np.subtract(qy, ey, out=ey)
        ex *= ex
        ey *= ey
        d = np.add(ex, ey, out=ex)
        np.sqrt(d, out=d)
        ok = d <= r
        # (One index for the four: a boolean mask is found anew by each, slowly when mixed.)
        ok = ok.nonzero()[0]
        return qi[ok], si[ok], d[ok], t[ok]

    def _keys(self) -> np.ndarray:
        """cell * S + segment of every registration, ascending (made on first use)."""
        if getattr(self, "_ck", None) is None:
            n = self.starts[1:] - self.starts[:-1]
            self._ck = np.repeat(np.arange(len(n), dtype=np.int64) * len(self.a), n) + self.seg
        return self._ck

    def _flat(self) -> tuple:
        if getattr(self, "_cols", None) is None:
            d = self.b - self.a
            l2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
            self._cols = (self.a[:, 0].copy(), self.a[:, 1].copy(), d[:, 0].copy(), d[:, 1].copy(),
                          l2, bool((l2 <= 1e-18).any()))
        return self._cols
