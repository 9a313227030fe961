"""The printed top surface a G-code makes, as a height field on a fine XY grid.

Model: every extruding move lays a bead of width w whose top follows the move's z, linearly
from its start to its end point (the nozzle tip is the top of the bead it lays). Seen from
above, a bead covers the capsule of radius w/2 around its centre line; at a point of the
capsule the bead's top is the z of the centre line at the point's projection onto it. The
printed top surface at an XY is the top of the highest bead covering it (beads printed later
and lower are under an earlier, higher one only where the nozzle ploughed it, which the
interference checker counts separately).

Rasterisation is vectorised: moves are cut into pieces no longer than ~1 mm (so a piece's
bounding box is mostly covered), every grid cell of every piece's box is a candidate, the
capsule test keeps the covered ones and `np.maximum.at` keeps the highest top per cell.
Candidates are processed in chunks so memory stays bounded on large jobs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .arcs import arc_polyline
from .errors import SublayerError
from .gcode import ARC, Program
from .spatial import ranges

_PIECE = 1.0          # mm, longest piece a move is cut into before rasterising
_CHUNK = 4_000_000    # candidate cells processed at once (~200 MB of temporaries)
EMPTY = -np.inf       # height of a cell no bead covers
_BAND = 0.1           # mm, z band processed at once (top down) when culling hidden pieces
_BLOCK = 4            # cells per side of the blocks the culling test works on
_GROUPS = 100         # most z bands the culling uses (wider bands on tall parts)


@dataclass
class Beads:
    a: np.ndarray        # (n,3) start of each bead's centre line, mm
    b: np.ndarray        # (n,3) end
    width: float         # mm
    line: np.ndarray     # (n,) source line of each bead

    def __len__(self) -> int:
        return len(self.a)


def bead_width(program: Program, fallback: float) -> float:
    """Extrusion width from the slicer header (`extrusion_width`), else the nozzle diameter,
    else `fallback` (config nozzle.width). Percentages and zero (\"auto\") are not widths."""
    h = program.hints
    nozzle = float(h.get("nozzle_diameter", 0) or 0) or float(fallback)
    for key in ("perimeter_extrusion_width", "extrusion_width"):
        v = float(h.get(key, 0) or 0)
        if 0 < v <= 3 * nozzle:
            return v
    return nozzle


def beads(program: Program, width: float) -> Beads:
    """The beads of every extruding move (skirt and brim included: they lie off the part);
    an arc (G2/G3) is followed in 0.25 mm chords."""
    if not width > 0:
        raise SublayerError(f"{program.name}: bead width must be > 0 mm, got {width!r}")
    idx = np.nonzero(program.extruding)[0]
    a, b = program.start_xyz[idx], program.xyz[idx].copy()
    is_arc = program.kind[idx] == ARC
    if is_arc.any():
        keep_a, keep_b, keep_i = [a[~is_arc]], [b[~is_arc]], [idx[~is_arc]]
        for k in np.nonzero(is_arc)[0].tolist():
            pts = arc_polyline(a[k], b[k], program.lines[idx[k]], step=0.25)
            keep_a.append(pts[:-1])
            keep_b.append(pts[1:])
            keep_i.append(np.full(len(pts) - 1, idx[k]))
        a, b, idx = np.vstack(keep_a), np.vstack(keep_b), np.concatenate(keep_i)
    return Beads(a, b, float(width), idx)


@dataclass
class HeightField:
    """z of the printed top surface on a grid: cell (i, j) centred at origin + (i+0.5, j+0.5)*cell."""

    origin: np.ndarray   # (2,) mm, lower-left corner of cell (0, 0)
    cell: float          # mm
    z: np.ndarray        # (nx, ny) mm; EMPTY where no bead covers the cell

    def index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ij = np.floor((np.asarray(xy, float) - self.origin) / self.cell).astype(np.int64)
        inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < self.z.shape[0]) & (ij[:, 1] < self.z.shape[1])
        return np.clip(ij[:, 0], 0, self.z.shape[0] - 1), np.clip(ij[:, 1], 0, self.z.shape[1] - 1), inside

    def at(self, xy: np.ndarray) -> np.ndarray:
        """Printed top z at each XY (nearest cell); EMPTY outside the grid or uncovered."""
        i, j, inside = self.index(np.asarray(xy, float).reshape(-1, 2))
        return np.where(inside, self.z[i, j], EMPTY)

    @property
    def covered(self) -> np.ndarray:
        return np.isfinite(self.z)


def _pieces(a: np.ndarray, b: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut segments a->b into pieces no longer (in XY) than step; also each piece's segment."""
    lxy = np.hypot(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1])
    k = np.maximum(1, np.ceil(lxy / step).astype(np.int64))
    seg = np.repeat(np.arange(len(a)), k)
    t0 = ranges(0, k) / np.repeat(k, k)
    t1 = t0 + 1.0 / np.repeat(k, k)
    d = b - a
    return a[seg] + d[seg] * t0[:, None], a[seg] + d[seg] * t1[:, None], seg


def rasterise(bd: Beads, lo: np.ndarray, hi: np.ndarray, cell: float = 0.05) -> HeightField:
    """The printed top surface over the XY box [lo, hi] (mm) at `cell` mm resolution."""
    if not cell > 0:
        raise SublayerError(f"evaluate.grid: must be > 0 mm, got {cell!r}")
    lo = np.asarray(lo, float)[:2]
    hi = np.asarray(hi, float)[:2]
    nx, ny = (np.maximum(1, np.ceil((hi - lo) / cell)).astype(np.int64))
    if nx * ny > 100_000_000:
        raise SublayerError(f"evaluate.grid: {cell} mm over {hi[0] - lo[0]:.0f} x {hi[1] - lo[1]:.0f} mm "
                            f"is {nx * ny:,} cells; use a coarser grid")
    nx_out, ny_out = int(nx), int(ny)
    nx, ny = -(-nx // _BLOCK) * _BLOCK, -(-ny // _BLOCK) * _BLOCK
    zf = np.full(nx * ny, EMPTY)
    r = bd.width / 2.0
    if len(bd):
        # pieces only bound the candidate boxes; heights come from the whole segment, so the
        # cells around a cut get the same value from both pieces
        pa, pb, seg = _pieces(bd.a, bd.b, _PIECE)
        pmin = np.minimum(pa[:, :2], pb[:, :2]) - r
        pmax = np.maximum(pa[:, :2], pb[:, :2]) + r
        keep = np.all(pmax >= lo, axis=1) & np.all(pmin <= hi, axis=1)
        pa, pb, seg, pmin, pmax = pa[keep], pb[keep], seg[keep], pmin[keep], pmax[keep]
        a, b = bd.a[seg], bd.b[seg]
        # cell index ranges (inclusive) whose centres may fall inside the capsule
        i0 = np.clip(np.ceil((pmin - lo) / cell - 0.5).astype(np.int64), 0, None)
        i1 = np.minimum(np.floor((pmax - lo) / cell - 0.5).astype(np.int64), [nx - 1, ny - 1])
        cnt = np.clip(i1 - i0 + 1, 0, None)
        use = (cnt[:, 0] > 0) & (cnt[:, 1] > 0)
        a, b, i0, cnt = a[use], b[use], i0[use], cnt[use]
        # Top down in z bands: a piece whose whole box is already at least as high as the
        # band's top cannot show, so the layers under a part's top skin cost almost nothing.
        zmax = np.maximum(pa[:, 2], pb[:, 2])
        order = np.argsort(-zmax, kind="stable")
        a, b, i0, cnt, zmax = a[order], b[order], i0[order], cnt[order], zmax[order]
        # at most ~_GROUPS bands: each costs one pass over the grid
        bw = max(_BAND, float(zmax[0] - zmax[-1]) / _GROUPS)
        band = np.floor(zmax / bw).astype(np.int64)
        cuts = np.concatenate([[0], np.nonzero(np.diff(band))[0] + 1, [len(a)]])
        z2 = zf.reshape(nx, ny)
        for g0, g1 in zip(cuts[:-1], cuts[1:]):
            ztop = (band[g0] + 1) * bw
            sel = np.arange(g0, g1)
            if g0 > 0:
                sel = sel[~_hidden(z2, ztop, i0[sel], cnt[sel])]
            if len(sel):
                _stamp_chunked(zf, a[sel], b[sel], i0[sel], cnt[sel], lo, cell, r, ny)
    return HeightField(lo.copy(), float(cell), zf.reshape(nx, ny)[:nx_out, :ny_out].copy())


def _hidden(z2: np.ndarray, ztop: float, i0: np.ndarray, cnt: np.ndarray) -> np.ndarray:
    """Pieces whose cell box lies wholly in blocks already at least ztop high everywhere."""
    B = _BLOCK
    nx, ny = z2.shape          # multiples of B (rasterise pads the grid)
    bx, by = nx // B, ny // B
    m = np.minimum.reduce(z2.reshape(bx, B, ny), axis=1)       # two 1-D reductions: much
    high = np.minimum.reduce(m.reshape(bx, by, B), axis=2) >= ztop  # faster than one 2-D one
    sat = np.zeros((bx + 1, by + 1), np.int64)
    sat[1:, 1:] = np.cumsum(np.cumsum(high, axis=0), axis=1)
    j0 = i0 // B
    j1 = (i0 + cnt - 1) // B + 1
    inside = (sat[j1[:, 0], j1[:, 1]] - sat[j0[:, 0], j1[:, 1]] - sat[j1[:, 0], j0[:, 1]]
              + sat[j0[:, 0], j0[:, 1]])
    return inside == (j1[:, 0] - j0[:, 0]) * (j1[:, 1] - j0[:, 1])


def _stamp_chunked(zf: np.ndarray, a: np.ndarray, b: np.ndarray, i0: np.ndarray, cnt: np.ndarray,
                   lo: np.ndarray, cell: float, r: float, ny: int) -> None:
    ncell = cnt[:, 0] * cnt[:, 1]
    csum = np.cumsum(ncell)
    start = 0
    while start < len(a):
        base = csum[start - 1] if start else 0
        stop = max(int(np.searchsorted(csum, base + _CHUNK, side="right")), start + 1)
        _stamp(zf, a[start:stop], b[start:stop], i0[start:stop], cnt[start:stop],
               ncell[start:stop], lo, cell, r, ny)
        start = stop


def _stamp(zf: np.ndarray, a: np.ndarray, b: np.ndarray, i0: np.ndarray, cnt: np.ndarray,
           ncell: np.ndarray, lo: np.ndarray, cell: float, r: float, ny: int) -> None:
    total = int(ncell.sum())
    if total == 0:
        return
    piece = np.repeat(np.arange(len(a)), ncell)
    k = ranges(0, ncell)
    ci = i0[piece, 0] + k // cnt[piece, 1]
    cj = i0[piece, 1] + k % cnt[piece, 1]
    px = lo[0] + (ci + 0.5) * cell
    py = lo[1] + (cj + 0.5) * cell
    ax, ay, az = a[piece, 0], a[piece, 1], a[piece, 2]
    dx, dy, dz = b[piece, 0] - ax, b[piece, 1] - ay, b[piece, 2] - az
    l2 = dx * dx + dy * dy
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(l2 > 0, ((px - ax) * dx + (py - ay) * dy) / l2, 0.0)
    t = np.clip(t, 0.0, 1.0)
    ex = px - (ax + t * dx)
    ey = py - (ay + t * dy)
    inside = ex * ex + ey * ey <= r * r
    np.maximum.at(zf, (ci * ny + cj)[inside], (az + t * dz)[inside])


def printed_surface(program: Program, lo: np.ndarray, hi: np.ndarray, width: float,
                    cell: float = 0.05) -> HeightField:
    """Height field of `program`'s printed top over the box [lo, hi]."""
    return rasterise(beads(program, width), lo, hi, cell)
