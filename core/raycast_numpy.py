"""Vertical ray casting in plain numpy: a triangle table and a uniform XY grid with z slabs.

Every ray is vertical, so a triangle is a 2D triangle in XY (point-in-triangle test) plus a
height (barycentric interpolation of its vertex z). The grid maps (x cell, y cell, z slab) to
the triangles that really overlap that cell (not just their bounding box) within the z range
they can have there. Slabs of one XY column are stored contiguously, so a query's window
[z+dz_lo, z+dz_hi] is one contiguous range of triangle ids. No Python loop runs over points or
triangles: a call is a fixed ~40 numpy calls plus work proportional to the candidate count.
"""
from __future__ import annotations

import numpy as np

from .spatial import ranges

# |unit normal z| at or below this: the triangle is vertical (a segment seen from above), skipped.
VERTICAL_NZ = 1e-9
# Cap on grid entries (int32 triangle ids): the grid is coarsened until it fits.
MAX_ENTRIES = 8_000_000
# Cap on XY columns of the grid (three small ints each).
MAX_COLUMNS = 2_000_000
# XY cell size as a fraction of the median triangle's XY extent (tuned on kitten and Benchy).
CELL_FACTOR = 0.5
# z slab height (mm): a layer's window (~0.6 mm) spans one or two slabs. 1 mm and 2 mm query
# equally fast on kitten and Benchy; 2 mm stores fewer entries (42 vs 48 MB on Benchy).
SLAB = 2.0


class TriangleTable:
    """Per non-vertical triangle, what a vertical ray needs: 3 edge functions and 3 vertex z.

    Edge k (opposite vertex k) is e_k(x, y) = A_k x + B_k y + C_k, >= 0 on the inside. A, B, C
    are computed from the edge's lexicographically smaller (x, y) endpoint, whatever the
    triangle's winding, and the inside sign is applied last (negation is exact). Two triangles
    sharing an edge thus evaluate bit-identical, opposite edge functions, and a point near or on
    the shared edge is inside at least one of them: no ray slips through the crack.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        tri = vertices[faces]  # (F, 3, 3)
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(normal, axis=1)
        nz = np.divide(normal[:, 2], length, out=np.zeros(len(tri)), where=length > 0)
        keep = np.abs(nz) > VERTICAL_NZ
        self.face_ids = np.flatnonzero(keep)  # input face of each row
        self.row_of_face = np.full(len(tri), -1, dtype=np.int64)  # -1: vertical, never hit
        self.row_of_face[keep] = np.arange(len(self.face_ids))
        self.nz = nz[keep]
        tri = tri[keep]
        orient = np.sign(normal[keep, 2])  # +1: counter-clockwise seen from above
        rows = []
        for k in range(3):
            a, b = tri[:, (k + 1) % 3, :2], tri[:, (k + 2) % 3, :2]
            swap = (a[:, 0] > b[:, 0]) | ((a[:, 0] == b[:, 0]) & (a[:, 1] > b[:, 1]))
            o = np.where(swap[:, None], b, a)
            d = np.where(swap[:, None], a - b, b - a)
            sign = np.where(swap, -orient, orient)
            # e = d x (p - o) = -dy px + dx py + (dy ox - dx oy)
            rows += [-d[:, 1] * sign, d[:, 0] * sign, (d[:, 1] * o[:, 0] - d[:, 0] * o[:, 1]) * sign]
        self.edges = np.ascontiguousarray(np.stack(rows))  # (9, T)
        self.z = np.ascontiguousarray(tri[:, :, 2].T)  # (3, T)

    def __len__(self) -> int:
        return len(self.nz)

    def reorder(self, order: np.ndarray) -> None:
        """Renumber the triangles: row i becomes old row order[i]."""
        self.edges = np.ascontiguousarray(self.edges[:, order])
        self.z = np.ascontiguousarray(self.z[:, order])
        self.nz = self.nz[order]
        self.face_ids = self.face_ids[order]
        self.row_of_face[self.face_ids] = np.arange(len(order))

    def edge_functions(self, rows: np.ndarray, x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
        """e_0, e_1, e_2 of triangles rows at points (x, y); all >= 0 inside."""
        g = np.take(self.edges, rows, axis=1)
        return [g[3 * k] * x + g[3 * k + 1] * y + g[3 * k + 2] for k in range(3)]

    def height(self, rows: np.ndarray, e: list[np.ndarray]) -> np.ndarray:
        """Barycentric height from the edge functions: stays in the vertex z range for slivers."""
        z = np.take(self.z, rows, axis=1)
        return (e[0] * z[0] + e[1] * z[1] + e[2] * z[2]) / (e[0] + e[1] + e[2])


def segmented_nearest(seg: np.ndarray, absdz: np.ndarray) -> np.ndarray:
    """Positions of the smallest absdz within each run of equal, sorted seg values."""
    first = np.empty(len(seg), dtype=bool)
    first[:1] = True
    np.not_equal(seg[1:], seg[:-1], out=first[1:])
    run = np.cumsum(first) - 1
    best = np.minimum.reduceat(absdz, np.flatnonzero(first))
    at_best = np.flatnonzero(absdz == best[run])
    keep = np.empty(len(at_best), dtype=bool)
    keep[:1] = True
    np.not_equal(run[at_best[1:]], run[at_best[:-1]], out=keep[1:])
    return at_best[keep]


def _expand(count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ranges of the given lengths: the owner of each element and its rank in its range."""
    owner = np.repeat(np.arange(len(count)), count)
    return owner, ranges(0, count)


class NumpyCaster:
    backend = "numpy"

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, cell: float | None = None,
                 slab: float = SLAB, max_entries: int = MAX_ENTRIES) -> None:
        """cell: XY cell size (mm), None picks it from the mesh; slab: z slab height (mm)."""
        self.table = table = TriangleTable(vertices, faces)
        tri = vertices[faces[table.face_ids]] if len(table) else np.zeros((1, 3, 3))
        lo, hi = tri.min(axis=1), tri.max(axis=1)
        self.origin = lo.min(axis=0)
        self.extent = np.maximum(hi.max(axis=0) - self.origin, 1e-9)
        if cell is None:
            # half a median triangle across a cell: few candidates, few entries per triangle
            cell = CELL_FACTOR * float(np.median(np.maximum(hi[:, 0] - lo[:, 0], hi[:, 1] - lo[:, 1])))
        self.cell = max(float(cell), float(np.sqrt(self.extent[0] * self.extent[1] / MAX_COLUMNS)), 1e-6)
        self.slab = float(slab)
        # rounding of the barycentric height may leave a hit a hair outside its triangle's z range
        self._zpad = 1e-9 * float(self.extent.max()) + 1e-12
        if len(table):
            # number triangles along the grid so that one cell's candidates sit close in memory:
            # the candidate gather is bound by cache misses, not arithmetic
            key = np.floor(((lo + hi) / 2 - self.origin) / [self.cell, self.cell, self.slab])
            order = np.lexsort((key[:, 2], key[:, 1], key[:, 0]))
            table.reorder(order)
            tri, lo, hi = tri[order], lo[order], hi[order]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        # the plane z = px x + py y + pz of each (non-vertical) triangle
        with np.errstate(divide="ignore", invalid="ignore"):  # only the no-triangle placeholder
            px, py = -normal[:, 0] / normal[:, 2], -normal[:, 1] / normal[:, 2]
        plane = np.stack([px, py, tri[:, 0, 2] - px * tri[:, 0, 0] - py * tri[:, 0, 1]])
        geometry = (np.ascontiguousarray(tri[:, :, :2]), lo[:, 2].copy(), hi[:, 2].copy(), plane)
        del tri, lo, hi, normal, px, py, plane
        if not len(table):
            geometry = tuple(g[..., :0] if g.ndim == 2 else g[:0] for g in geometry)
        while True:
            self.shape = np.floor(self.extent / [self.cell, self.cell, self.slab]).astype(np.int64) + 1
            entries = list(self._entries(*geometry))
            if len(entries[0]) <= max_entries:
                break
            self.cell *= 1.25
        del geometry
        self._index(entries)

    def _strips(self, xy: np.ndarray, tri: np.ndarray, ix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell rows [iy0, iy1] that triangle tri covers inside the column strip ix (exactly: the
        triangle cut by the strip is convex, so its y extent is that of its edges cut by the strip)."""
        p = xy[tri]  # (m, 3, 2)
        x = p[:, 0, 0], p[:, 1, 0], p[:, 2, 0]
        pad = 1e-9 * float(self.extent[:2].max())  # strips overlap a hair: rounding never drops a touch
        xa = np.maximum(self.origin[0] + ix * self.cell - pad, np.minimum(np.minimum(x[0], x[1]), x[2]))
        xb = np.minimum(self.origin[0] + (ix + 1) * self.cell + pad, np.maximum(np.maximum(x[0], x[1]), x[2]))
        y0 = np.full(len(tri), np.inf)
        y1 = np.full(len(tri), -np.inf)
        for k in range(3):
            a, b = p[:, k], p[:, (k + 1) % 3]
            lo_x, hi_x = np.minimum(a[:, 0], b[:, 0]), np.maximum(a[:, 0], b[:, 0])
            u, v = np.maximum(xa, lo_x), np.minimum(xb, hi_x)  # the edge's x range in the strip
            dx = b[:, 0] - a[:, 0]
            slope = np.divide(b[:, 1] - a[:, 1], dx, out=np.zeros(len(tri)), where=dx != 0)
            ya = np.where(dx != 0, a[:, 1] + (u - a[:, 0]) * slope, a[:, 1])
            yb = np.where(dx != 0, a[:, 1] + (v - a[:, 0]) * slope, b[:, 1])
            ok = u <= v
            y0 = np.where(ok, np.minimum(y0, np.minimum(ya, yb)), y0)
            y1 = np.where(ok, np.maximum(y1, np.maximum(ya, yb)), y1)
        iy0 = np.floor((y0 - pad - self.origin[1]) / self.cell)
        iy1 = np.floor((y1 + pad - self.origin[1]) / self.cell)
        ny = int(self.shape[1])
        return np.clip(iy0, 0, ny - 1).astype(np.int64), np.clip(iy1, -1, ny - 1).astype(np.int64)

    def _entries(self, xy: np.ndarray, zlo: np.ndarray, zhi: np.ndarray, plane: np.ndarray,
                 chunk: int = 1 << 16) -> tuple[np.ndarray, np.ndarray]:
        """(triangle, cell id) pairs: the cells each triangle really overlaps, in the z slabs
        its plane can reach inside that cell (not just its bounding box)."""
        _, ny, ns = (int(v) for v in self.shape)
        x = xy[:, 0, 0], xy[:, 1, 0], xy[:, 2, 0]
        ix0 = np.floor((np.minimum(np.minimum(x[0], x[1]), x[2]) - self.origin[0]) / self.cell).astype(np.int64)
        ix1 = np.floor((np.maximum(np.maximum(x[0], x[1]), x[2]) - self.origin[0]) / self.cell).astype(np.int64)
        count = ix1 - ix0 + 1
        half = 0.5 * self.cell
        reach_all = (np.abs(plane[0]) + np.abs(plane[1])) * half * (1 + 1e-9)
        ends = np.unique(np.searchsorted(np.cumsum(count), np.arange(0, int(count.sum()), chunk), "right"))
        ends = np.r_[ends[ends > 0], len(count)]
        cell_type = np.int32 if int(np.prod(self.shape)) < 2**31 else np.int64  # halves the sort
        out_t, out_c = [np.empty(0, dtype=np.int32)], [np.empty(0, dtype=cell_type)]
        for a, b in zip(np.r_[0, ends[:-1]], ends):  # chunks of ~chunk strips bound memory
            own, rank = _expand(count[a:b])
            tri = own + a
            ix = ix0[tri] + rank
            iy0, iy1 = self._strips(xy, tri, ix)
            own, rank = _expand(np.maximum(iy1 - iy0 + 1, 0))
            tri, ix, iy = tri[own], ix[own], iy0[own] + rank
            cx = self.origin[0] + (ix + 0.5) * self.cell
            cy = self.origin[1] + (iy + 0.5) * self.cell
            zc = plane[0, tri] * cx + plane[1, tri] * cy + plane[2, tri]  # plane at the cell centre
            reach = reach_all[tri]
            # fmax/fmin: a nan height (degenerate sliver) falls back to the triangle's z range
            z0 = np.fmax(zlo[tri], zc - reach) - self._zpad
            z1 = np.fmin(zhi[tri], zc + reach) + self._zpad
            s0 = np.clip(np.floor((z0 - self.origin[2]) / self.slab), 0, ns - 1).astype(np.int64)
            s1 = np.clip(np.floor((z1 - self.origin[2]) / self.slab), 0, ns - 1).astype(np.int64)
            own, rank = _expand(np.maximum(s1 - s0 + 1, 1))
            out_t.append(tri[own].astype(np.int32))
            out_c.append(((ix[own] * ny + iy[own]) * ns + s0[own] + rank).astype(cell_type))
        return np.concatenate(out_t), np.concatenate(out_c)

    def _index(self, entries: list[np.ndarray]) -> None:
        """CSR over columns, dense over each column's own slab range [smin, smax].

        entries = [triangle ids, cell ids]; the list is emptied so that its arrays can be freed."""
        nx, ny, ns = (int(v) for v in self.shape)
        tri, cell_id = entries
        entries.clear()
        order = np.argsort(cell_id)
        self.tri_ids = tri[order]
        cell_id = cell_id[order]
        del order, tri
        col = cell_id // ns
        head = np.flatnonzero(np.r_[True, col[1:] != col[:-1]]) if len(col) else np.zeros(0, np.int64)
        tail = np.r_[head[1:] - 1, len(col) - 1].astype(np.int64) if len(col) else head
        used = col[head]
        del col
        ncol = nx * ny
        self.smin = np.zeros(ncol, dtype=np.int32)
        self.smax = np.full(ncol, -1, dtype=np.int32)  # empty column: smax + 1 - smin == 0
        self.smin[used] = cell_id[head] - used * ns
        self.smax[used] = cell_id[tail] - used * ns
        width = np.zeros(ncol, dtype=np.int64)
        width[used] = self.smax[used] - self.smin[used] + 2
        self.base = np.cumsum(width) - width  # column c's slab starts are slab_start[base[c]:]
        # entry i sits in slab table cell base[col] + slab - smin[col]; entries are sorted by it
        slot = np.repeat(self.base[used] - self.smin[used] - used.astype(np.int64) * ns, tail - head + 1)
        slot += cell_id
        del cell_id
        # one extra end entry: an empty column at the very end still indexes in range
        count = np.bincount(slot, minlength=int(width.sum()) + 1)
        del slot
        self.slab_start = np.zeros(len(count), dtype=np.int32)
        np.cumsum(count[:-1], out=self.slab_start[1:])

    @property
    def nbytes(self) -> int:
        t = self.table
        return sum(a.nbytes for a in (t.edges, t.z, t.nz, t.row_of_face, t.face_ids,
                                      self.tri_ids, self.smin, self.smax, self.base, self.slab_start))

    def nearest(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, dz_lo: np.ndarray,
                dz_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Backend entry: float64 arrays of one length n (already validated by Caster)."""
        n = len(x)
        dz = np.full(n, np.nan)
        nz = np.full(n, np.nan)
        hit = np.zeros(n, dtype=bool)
        nx, ny, _ = (int(v) for v in self.shape)
        ix = np.floor((x - self.origin[0]) / self.cell)
        iy = np.floor((y - self.origin[1]) / self.cell)
        q = np.flatnonzero((ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny))  # nan fails every test
        col = ix[q].astype(np.int64) * ny + iy[q].astype(np.int64)
        lo_c, hi_c = self.smin[col], self.smax[col] + 1
        s0 = np.floor((z[q] + (dz_lo[q] if dz_lo.ndim else dz_lo) - self.origin[2]) / self.slab)
        s1 = np.floor((z[q] + (dz_hi[q] if dz_hi.ndim else dz_hi) - self.origin[2]) / self.slab) + 1
        base = self.base[col]
        # an empty window (lo > hi, nan) or one outside the column gives an empty range
        a = np.fmin(np.fmax(s0, lo_c), hi_c)  # fmax/fmin: a nan bound becomes the column's end
        b = np.fmin(np.fmax(s1, a), hi_c)
        beg = self.slab_start[base + (a - lo_c).astype(np.int64)]
        cnt = self.slab_start[base + (b - lo_c).astype(np.int64)] - beg
        cnt[~(s0 < s1)] = 0
        # candidate j belongs to query q[k] for the k whose range holds it; q stays sorted
        k, rank = _expand(cnt)
        tri = self.tri_ids[np.repeat(beg, cnt) + rank]
        qc = q[k]
        e = self.table.edge_functions(tri, x[qc], y[qc])
        inside = np.flatnonzero((e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0))
        tri, qc = tri[inside], qc[inside]
        off = self.table.height(tri, [v[inside] for v in e]) - z[qc]
        lo = dz_lo[qc] if dz_lo.ndim else dz_lo
        hi = dz_hi[qc] if dz_hi.ndim else dz_hi
        win = np.flatnonzero((off >= lo) & (off <= hi))
        if len(win):
            tri, qc, off = tri[win], qc[win], off[win]
            best = segmented_nearest(qc, np.abs(off))
            hitq = qc[best]
            dz[hitq] = off[best]
            nz[hitq] = self.table.nz[tri[best]]
            hit[hitq] = True
        return dz, nz, hit
