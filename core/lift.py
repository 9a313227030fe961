"""Last resort of the ordering: replay an ordered layer with the checker and lift what ploughs.

The order removes every plough it can; what is left (height differences near the tolerance
where two sides disagree, a piece caught between two untouched paths, a cycle broken the wrong
way) would still put the nozzle below an earlier bead. The anti-aliasing target is only a
target: a vertex that would plough is raised to no lower than the bead minus the tolerance, so
the output never ploughs. Heights only go up and are bounded by the highest bead, so the
repeated replay converges; it is bounded all the same and reports what it could not fix.
"""
from __future__ import annotations

import numpy as np

from .antialias import Params, PathSet
from .gcode import ARC, MOVE, Program
from .interference import check_moves, eps, surface_height, xy_length
from .spatial import ranges, stable_order

# The replay is held to the tolerance less this margin (mm), and a lifted vertex ends a little
# below that again: the file's 3-decimal XYZ never tips a pair over the tolerance.
_MARGIN = 0.003
# Layers with at most this many rows are paired whole (see _settle).
_FEW_ROWS = 2000


def layer_moves(program: Program, items: list, paths: PathSet) -> tuple:
    """The layer's moves in print order as the writer will emit them: p0, p1 (n,3), extrusion
    and travel masks, and for each row the vertex of `paths` that ends it (-1: a source line).

    Every item's rows at once: a source item's motion lines, a path's segments (at the writer's
    1 um: the checker's bead-end tests are that sharp), and a travel from where the last item
    ended wherever the next begins elsewhere."""
    n_it = len(items)
    z3 = np.zeros((0, 3))
    if n_it == 0:
        return z3, z3, np.zeros(0, bool), np.zeros(0, bool), np.zeros(0, np.int64)
    is_src = np.fromiter((it[0] == "src" for it in items), bool, n_it)
    first = np.fromiter((it[1] for it in items), np.int64, n_it)
    stop = np.fromiter((it[2] if it[0] == "src" else 0 for it in items), np.int64, n_it)
    # A path item's rows are its segments: vertices off[i] + 1 .. off[i + 1] - 1.
    pi = first[~is_src]
    first[~is_src] = paths.off[pi] + 1
    stop[~is_src] = paths.off[pi + 1]
    cnt = np.maximum(stop - first, 0)
    item = np.arange(n_it).repeat(cnt)
    u = ranges(first, cnt)
    src_row = is_src[item]
    us = u[src_row]
    a, b = program.start_xyz[us], program.xyz[us]
    k = program.kind[us]
    moved = xy_length(b[:, :2] - a[:, :2]) > 1e-9
    keep = np.ones(len(u), bool)
    keep[src_row] = ((k == MOVE) | (k == ARC)) & moved & ~program.unsafe[us]
    p0 = np.empty((len(u), 3))
    p1 = np.empty((len(u), 3))
    ext = np.empty(len(u), bool)
    vtx = np.full(len(u), -1, np.int64)
    p0[src_row], p1[src_row] = a, b
    ext[src_row] = program.de[us] > 1e-9
    up = u[~src_row]
    xr = np.round(paths.xyz, 3)
    p0[~src_row], p1[~src_row] = xr[up - 1], xr[up]
    ext[~src_row] = paths.e[up] > 0
    vtx[~src_row] = up
    keep = keep.nonzero()[0]
    p0, p1, ext, vtx, item = p0[keep], p1[keep], ext[keep], vtx[keep], item[keep]
    if len(p0) == 0:
        return z3, z3, np.zeros(0, bool), np.zeros(0, bool), np.zeros(0, np.int64)
    # A travel where an item begins away from where the last one (with rows) ended.
    head = (item[1:] != item[:-1]).nonzero()[0] + 1
    jump = head[xy_length(p0[head, :2] - p1[head - 1, :2]) > 5e-4]
    if len(jump):
        # np.insert's result, made at once: row i moves down by the jumps at or before it.
        n, m = len(p0), len(jump)
        at = np.arange(n) + jump.searchsorted(np.arange(n), "right")
        ins = jump + np.arange(m)
        q0, q1 = np.empty((n + m, 3)), np.empty((n + m, 3))
        q0[at], q1[at] = p0, p1
        q0[ins], q1[ins] = p1[jump - 1], p0[jump]
        e2 = np.zeros(n + m, bool)
        e2[at] = ext
        v2 = np.full(n + m, -1, np.int64)
        v2[at] = vtx
        p0, p1, ext, vtx = q0, q1, e2, v2
    moved = xy_length(p1[:, :2] - p0[:, :2]) > 1e-9
    return p0, p1, ext & moved, ~ext & moved, vtx


def near_rows(p0: np.ndarray, p1: np.ndarray, mine: np.ndarray, r: float) -> np.ndarray:
    """Rows whose XY box comes within r of the box of a run of `mine` rows (the pieces: the
    only lines a piece can plough or be ploughed by; or the rows just lifted), and some up to
    r/3 beyond (the boxes are compared on a grid of r/4 cells)."""
    keep = mine.copy()
    if not mine.any() or mine.all():
        return keep
    lo = np.minimum(p0[:, :2], p1[:, :2])
    hi = np.maximum(p0[:, :2], p1[:, :2])
    m_idx = mine.nonzero()[0]
    # One box per row while they are few (a long run's box can cover the layer), else one per
    # run of consecutive rows.
    if len(m_idx) <= 1024:
        blo, bhi = lo[m_idx] - r, hi[m_idx] + r
    else:
        # Runs of mine rows are contiguous: one reduceat over them gives every run's box.
        first = m_idx.searchsorted((mine & np.concatenate([[True], ~mine[:-1]])).nonzero()[0])
        blo = np.minimum.reduceat(lo[m_idx], first, axis=0) - r
        bhi = np.maximum.reduceat(hi[m_idx], first, axis=0) + r
    other = (~mine).nonzero()[0]
    hit = _boxes_meet(lo[other], hi[other], blo, bhi, r / 4)
    keep[other[hit]] = True
    return keep


def _boxes_meet(lo: np.ndarray, hi: np.ndarray, blo: np.ndarray, bhi: np.ndarray, cell: float) -> np.ndarray:
    """For each box [lo, hi], whether it overlaps a grid cell (size `cell`) that one of the
    boxes [blo, bhi] overlaps: every box that truly overlaps one is found, and none farther
    than a cell's diagonal. The boxes are painted into the grid and every box looked up in
    it through summed-area tables (O(1) per box, however large)."""
    n = len(lo)
    if n == 0 or len(blo) == 0:
        return np.zeros(n, bool)
    origin = np.minimum(lo.min(axis=0), blo.min(axis=0))
    top = np.maximum(hi.max(axis=0), bhi.max(axis=0))
    c = max(cell, float(np.sqrt(np.prod(top - origin + 1e-9) / (1 << 20))), 1e-6)
    nx, ny = (np.floor((top - origin) / c).astype(np.int64) + 1).tolist()

    def span(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.floor((a - origin) / c).astype(np.int64), np.floor((b - origin) / c).astype(np.int64)

    # On flat indices (row x of (nx + 1) x w cells at x * w): a few whole-array calls each.
    w = ny + 1
    i0, i1 = span(blo, bhi)
    a0, b0, a1, b1 = i0[:, 0] * w, i0[:, 1], (i1[:, 0] + 1) * w, i1[:, 1] + 1
    size = (nx + 1) * w
    paint = (np.bincount(np.concatenate([a0 + b0, a1 + b1]), minlength=size) -
             np.bincount(np.concatenate([a1 + b0, a0 + b1]), minlength=size)).reshape(nx + 1, w)
    area = np.zeros((nx + 1, w), np.int64)
    area[1:, 1:] = (paint.cumsum(axis=0).cumsum(axis=1)[:nx, :ny] > 0).cumsum(axis=0).cumsum(axis=1)
    area = area.ravel()
    j0, j1 = span(lo, hi)
    x0, y0, x1, y1 = j0[:, 0] * w, j0[:, 1], (j1[:, 0] + 1) * w, j1[:, 1] + 1
    return area[x1 + y1] - area[x0 + y1] - area[x1 + y0] + area[x0 + y0] > 0


def _distinct(x: np.ndarray) -> np.ndarray:
    """np.unique(x) for an integer array (sorted, each once), without np.unique's overhead."""
    x = np.sort(x)
    return x[np.concatenate([[True], x[1:] != x[:-1]])] if len(x) else x


def _settle(program: Program, items: list, paths: PathSet, params: Params, tol: float, top: float,
            reach: float, lifted: np.ndarray, iterations: int = 400) -> int | None:
    """The cascade of lifts in one replay: every pair the checker compares is kept with how
    its depth depends on the heights (linear in the Z of its two segments' ends), and the lift
    iterates on those alone until nothing ploughs. A lifted bead makes its later neighbours
    plough in turn, so a replay per step would take one per line of a zigzag.

    The pairs are taken with the reach of the largest rise any lift could make (beads never go
    above `top`, tips never below where they are), so they are every pair that can ever plough
    and the result needs no replay to verify: returns the pieces' samples still ploughing (a
    vertex already at the top: source lines' tips are not replayed), or None when the
    iterations ran out."""
    p0, p1, ext, trav, vtx = layer_moves(program, items, paths)
    mine = vtx >= 0
    # Far source lines are left out of the pairing only on big layers: on a small one most rows
    # are near a piece, and finding the few that are not costs more than pairing them.
    far = ~near_rows(p0, p1, mine, reach) if len(vtx) > _FEW_ROWS else np.zeros(len(vtx), bool)
    ext = ext & ~far
    if not (ext & mine).any():
        return 0
    # Only the pieces' tips are replayed: a source line's tip never moves, so its pairs lift
    # nothing (what it ploughs is the checker's to count), and they were a third of the
    # samples. (Tips printed before the first piece never plough anyway.) Nor a piece's move
    # that runs at the highest any bead can reach, less the tolerance (a top skin held at the
    # slab's top): tips only rise, beads never pass that, so it can never plough. (The rows
    # are the writer's 1 um; the lift works on the heights themselves: 1 um of slack.)
    z_low = np.minimum(p0[:, 2], p1[:, 2])
    highest = max(top, float(np.maximum(p0[ext, 2], p1[ext, 2]).max()))
    query = mine & (z_low < highest - (tol - _MARGIN) + 1e-3)
    if not (ext & query).any():
        return 0
    zq = z_low[ext & query]
    rise = max(0.0, min(highest - float(zq.min()), 2.0))
    lin: list = []
    # Source lines never move: a pair of a source bead (among source beads) no higher than
    # tol - margin above the tip's move can never plough, and is not paired.
    check_moves(p0, p1, ext, trav | (far & ext), params.w, params.tau, params.alpha_deg, -1.0,
                drags=False, linear=lin, query=query, rise=rise, fixed=vtx < 0, floor=tol - _MARGIN,
                cap=top)
    if not lin:
        return 0
    qr, br, ts, uq, d, sample = (np.concatenate(x) for x in zip(*lin))
    if len(qr) == 0:
        return 0
    vq, vb = vtx[qr], vtx[br]
    fix = vq >= 0
    surf = surface_height(d, params.w, params.tau, params.alpha_deg)
    src_b, src_q = vb < 0, vq < 0
    zb_src = p0[br, 2] + (p1[br, 2] - p0[br, 2]) * ts
    zq_src = p0[qr, 2] + (p1[qr, 2] - p0[qr, 2]) * uq
    vb0, vb1 = np.maximum(vb - 1, 0), np.maximum(vb, 0)
    vq0, vq1 = np.maximum(vq - 1, 0), np.maximum(vq, 0)
    z = paths.xyz[:, 2]

    def depth_of(k: np.ndarray | None = None) -> np.ndarray:
        """Depth of pairs k at the current heights (None: every pair, without gathering every
        array by the identity)."""
        pick = (lambda x: x) if k is None else (lambda x: x[k])
        b0, b1, q0, q1 = pick(vb0), pick(vb1), pick(vq0), pick(vq1)
        zb = np.where(pick(src_b), pick(zb_src), z[b0] + (z[b1] - z[b0]) * pick(ts))
        zt = np.where(pick(src_q), pick(zq_src), z[q0] + (z[q1] - z[q0]) * pick(uq))
        return zb - zt - pick(surf)

    def ploughing() -> np.ndarray:
        return depth_of() > tol - _MARGIN

    over = ploughing()
    if not over[fix].any():
        # Nothing to mend (most layers): nothing moves, and what ploughs now is what is left.
        return int(len(_distinct(sample[over])))
    # Pairs by the vertices their bead depends on, for the worklist below.
    pair_of_v = np.concatenate([(~src_b).nonzero()[0]] * 2)
    v_of = np.concatenate([vb0[~src_b], vb1[~src_b]])
    o = stable_order(v_of, len(z))
    pair_of_v, v_start = pair_of_v[o], v_of[o].searchsorted(np.arange(len(z) + 1))
    active = fix.nonzero()[0]
    for _ in range(iterations):
        # Only a lifted bead deepens a pair (a lifted tip makes it shallower): after the first
        # pass, only the pairs on the beads just lifted can plough anew.
        if len(active) == 0:
            break
        depth = depth_of(active)
        mend = active[depth > tol - _MARGIN]
        up = np.zeros(len(z))
        if len(mend) == 0:
            break
        need = depth[depth > tol - _MARGIN] - tol + 2 * _MARGIN
        np.maximum.at(up, vq[mend], need)
        np.maximum.at(up, vq[mend] - 1, need)
        up = np.minimum(up, np.maximum(0.0, top - z))
        moved = (up > 1e-9).nonzero()[0]
        if len(moved) == 0:
            break
        z += up
        paths.delta += up
        lifted[moved] = True
        lo, hi = v_start[moved], v_start[moved + 1]
        n = hi - lo
        # The pairs just mended stay in the list: where a tip's vertex is held at the top, the
        # other keeps rising until the pair is mended.
        # (Marked over all pairs, not sorted: the same ascending list, each once.)
        mark = np.zeros(len(qr), bool)
        mark[pair_of_v[ranges(lo, n)]] = True
        mark[mend] = True
        active = (mark & fix).nonzero()[0]
    else:
        return None
    return int(len(_distinct(sample[ploughing()])))


def lift_ploughs(program: Program, items: list, paths: PathSet, params: Params, tol: float,
                 rounds: int = 24) -> dict:
    """Raise, in place, the vertices of `paths` whose segments would plough an earlier bead by
    more than `tol` when the layer prints as `items` say. Returns lifted (vertices raised),
    lift_max (mm), lift_rounds and ploughs_left (the pieces' samples the lift could not fix:
    held at the slab's top; a source line that ploughs a reordered piece cannot be lifted, and
    is left to the checker's count of the output)."""
    out = {"lifted": 0, "lift_max": 0.0, "lift_rounds": 0, "ploughs_left": 0}
    if len(paths.xyz) == 0:
        return out
    z0 = paths.xyz[:, 2].copy()
    top = paths.z + params.delta_bounds(paths.h)[1]
    # Beyond this a bead cannot reach a tip (a rise of 2 h at most), plus a margin so the
    # strand ends made by dropping far lines never matter.
    reach = eps(params.w, params.tau, params.alpha_deg, 2 * paths.h) + 2 * params.w
    lifted = np.zeros(len(paths.xyz), bool)
    left = _settle(program, items, paths, params, tol, top, reach, lifted)
    if left is not None:
        rounds = 0
        out["ploughs_left"] = left
    changed = None
    for r in range(rounds):
        p0, p1, ext, trav, vtx = layer_moves(program, items, paths)
        # Source lines far from every piece are flat at the layer's Z: they neither plough
        # nor are ploughed. Dropped, they become strand breaks, beyond reach of any piece.
        # After the first round only what was just lifted can plough or be ploughed anew.
        mine = vtx >= 0 if changed is None else (vtx >= 0) & (changed[np.maximum(vtx, 0)] |
                                                               changed[np.maximum(vtx - 1, 0)])
        far = ~near_rows(p0, p1, mine, reach)
        ext, trav = ext & ~far, trav | (far & ext)
        res = check_moves(p0, p1, ext, trav, params.w, params.tau, params.alpha_deg, tol - _MARGIN, detail=True,
                          drags=False, query=vtx >= 0)
        pairs = res.get("ploughs_pairs", [])
        out["lift_rounds"] = r + 1
        if not pairs:
            out["ploughs_left"] = 0
            break
        q = np.fromiter((p[0] for p in pairs), np.int64, len(pairs))
        depth = np.fromiter((p[2] for p in pairs), float, len(pairs))
        v = vtx[q]
        fixable = v >= 0
        out["ploughs_left"] = int(res["ploughs"])
        if not fixable.any():
            break
        v, need = v[fixable], depth[fixable] - tol + 2 * _MARGIN
        up = np.zeros(len(paths.xyz))
        # Both ends of the ploughing segment go up, so every sample on it does.
        np.maximum.at(up, v, need)
        np.maximum.at(up, v - 1, need)
        # Never above the layer's own slab: the next layer's beads sit there.
        up = np.minimum(up, np.maximum(0.0, top - paths.xyz[:, 2]))
        if not (up > 1e-9).any():
            break
        paths.xyz[:, 2] += up
        paths.delta += up
        changed = up > 1e-9
        lifted |= changed
    out["lifted"] = int(lifted.sum())
    out["lift_max"] = float((paths.xyz[:, 2] - z0).max())
    return out
