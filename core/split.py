"""Splitting a layer's touched paths where the order they print in would plough (Song et al.,
section 4 and fig. 14).

Touched paths closer than eps = (tau + w)/2 + h cot(alpha) interfere. Every vertex and segment
mid-point is paired with every path segment within eps (SegmentGrid); per pair, the sign of the
height difference at the segment's nearest point says which is lower there. A path is cut where
its height order against a neighbour flips, and where it would plough itself (a zigzag going
downhill: an earlier, higher part of the same path within reach of a later, lower part),
preferring cuts at sharp turns; a path that ploughs itself only one way round is turned round
instead. The split's last pass pairs once for the graph too (core/graph.py): a cut moves no
bead. No piece is made shorter than order.min_piece.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from . import interference
from .antialias import Params, PathSet, path_of_vertex
from .spatial import SegmentGrid, ranges, stable_order


_PERIMETER = ("perimeter", "wall", "overhang", "contour")
_REVERSIBLE = ("infill", "skin", "fill", "solid", "ironing")


@lru_cache(maxsize=1024)
def reversible(role: str, reverse_perimeters: bool) -> bool:
    r = (role or "").lower()
    if any(k in r for k in _PERIMETER):
        return reverse_perimeters
    return any(k in r for k in _REVERSIBLE)


def _arc(ps: PathSet) -> np.ndarray:
    """Arc length of every vertex along its path."""
    d = np.zeros(len(ps.xyz))
    if len(ps.xyz) > 1:
        d[1:] = interference.xy_length(np.diff(ps.xyz[:, :2], axis=0))
    d[ps.off[:-1][ps.off[1:] > ps.off[:-1]]] = 0.0
    c = d.cumsum()
    path_of_v = path_of_vertex(ps.off)
    return c - c[ps.off[:-1]][path_of_v]


def _turn(ps: PathSet) -> np.ndarray:
    """Absolute turning angle at every vertex (0 at path ends)."""
    xy = ps.xyz[:, :2]
    out = np.zeros(len(xy))
    if len(xy) < 3:
        return out
    a = xy[1:-1] - xy[:-2]
    b = xy[2:] - xy[1:-1]
    ang = np.abs(np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], np.einsum("ij,ij->i", a, b)))
    out[1:-1] = ang
    ends = np.concatenate([ps.off[:-1], ps.off[1:] - 1])
    out[ends[(ends >= 0) & (ends < len(xy))]] = 0.0
    return out


def interference_pairs(ps: PathSet, paths: np.ndarray, params: Params, e: float, own: float,
                       ident: np.ndarray | None = None, arc: np.ndarray | None = None,
                       keys: tuple[np.ndarray, np.ndarray] | None = None, own_only: bool = False,
                       wanted: float | None = None, stash: dict | None = None):
    """Pairs (position, segment start vertex, dz, distance) of the samples of `paths` (every
    vertex and every segment's mid-point; a position is a vertex index, +0.5 for a mid-point)
    against the segments of `paths` within e, at the segment's nearest point (local minima of
    the polyline only, see interference.local_nearest). dz is the neighbour's height there minus
    the sample's, less the nozzle surface's height at that distance (interference.
    surface_height): |dz| > 0 only where printing in the wrong order would plough. Pairs within
    `own` arc length on the same path are one bead, not neighbours; `ident`/`arc` (per vertex)
    say which original path and where on it a vertex was, when ps holds pieces of paths.
    keys = (as a sample, as a neighbour), one per path of ps: a sample is not paired with a
    path whose neighbour key equals its own sample key (pairs the caller would drop); with
    own_only, a sample is paired with its own path only. A fixed path's (sample key -1: flat at
    the layer's Z, never cut) samples are its vertices only: its segments' mid-points say what
    the touched paths' own samples against those segments say. wanted: the caller looks only at pairs
    with |dz| > wanted (the others may or may not be returned), which bounds the reach by the
    heights the paths span (see _wanted_reach). stash: given, the pairs are also put in
    stash["pairs"] (the split hands its last pass's to the graph)."""
    off = ps.off
    counts = (off[1:] - off[:-1])[paths]
    z = np.zeros(0, np.int64)
    if len(paths) == 0 or counts.sum() == 0:
        return np.zeros(0), z, np.zeros(0), np.zeros(0), np.zeros(0)
    path_of_v = path_of_vertex(off)
    xyz = ps.xyz
    verts, segs, pos, qxyz, q_path = _pair_samples(ps, paths, counts, path_of_v,
                                                   None if keys is None or own_only else keys[0])
    skip = None if keys is None else (np.asarray(keys[0])[q_path], np.asarray(keys[1])[path_of_v[segs]])
    only = (q_path, path_of_v[segs]) if own_only else None
    if wanted is not None:
        zv = xyz[verts, 2]
        e = _wanted_reach(e, float(zv.max() - zv.min()), wanted, params)
        if e <= 0.0:
            return np.zeros(0), z, np.zeros(0), np.zeros(0), np.zeros(0)
    if len(qxyz) == 0 or len(segs) == 0:
        return np.zeros(0), z, np.zeros(0), np.zeros(0), np.zeros(0)
    grid = SegmentGrid(xyz[segs, :2], xyz[segs + 1, :2], e)
    if wanted is not None:
        # A sample whose height differs from every segment its cell holds by no more than
        # `wanted` has no pair the caller looks at (|dz| <= |raw|): it is not paired at all
        # (a sample's pairs never depend on another sample's).
        za, zb = xyz[segs, 2], xyz[segs + 1, 2]
        live = (grid.reach_heights(qxyz[:, :2], qxyz[:, 2], za, zb) > wanted - 1e-9).nonzero()[0]
        sk = None if skip is None else (skip[0][live], skip[1])
        on = None if only is None else (only[0][live], only[1])
        # The same per pair: a segment within `wanted` of the sample everywhere has no pair
        # the caller looks at, and the pairs its distance could decide in local_nearest (its
        # neighbours' at their shared vertex) are within `wanted` too.
        qi, si, d, t = grid.closest(qxyz[live, :2], skip=sk, only=on,
                                    level=(qxyz[live, 2], np.minimum(za, zb), np.maximum(za, zb), wanted - 1e-9))
        qi = live[qi]
    else:
        qi, si, d, t = grid.closest(qxyz[:, :2], skip=skip, only=only)
    # segs is sorted: a segment's successor along its path, if chosen, is the next one.
    follows = segs[1:] == segs[:-1] + 1
    nxt_ok = np.concatenate([follows, [False]])
    prv_ok = np.concatenate([[False], follows])
    si_all = np.arange(len(segs))
    # SegmentGrid's pairs come sorted by (query, segment), and segs is sorted.
    lm = interference.local_nearest(qi, si, d, t, np.where(prv_ok, si_all - 1, -1), np.where(nxt_ok, si_all + 1, -1),
                                    in_order=True)
    lm = lm.nonzero()[0]        # one index for every array: a mask is scanned anew per array
    qi, si, d, t = qi[lm], si[lm], d[lm], t[lm]
    g = segs[si]
    zb = xyz[g, 2] + (xyz[g + 1, 2] - xyz[g, 2]) * t
    # Height difference beyond what the nozzle's surface clears at that distance: positive,
    # the neighbour is higher than the sample's tip can pass; negative, the sample is higher.
    raw = zb - qxyz[qi, 2]
    surf = interference.surface_height(d, params.w, params.tau, params.alpha_deg)
    dz = np.sign(raw) * np.maximum(0.0, np.abs(raw) - surf)
    if wanted is not None:
        # What the caller will not look at goes before the per-pair tests below (most pairs:
        # a sample's own segment, level neighbours).
        m = np.abs(dz) > wanted
        m = m.nonzero()[0]
        qi, si, d, t, g, dz = qi[m], si[m], d[m], t[m], g[m], dz[m]
    # A neighbour's nearest point at its own end, seen from inside this path, measures this
    # path's slope; the end vertex itself, as a sample, sees this path at its true nearest
    # point, so such pairs are left to it (end against end stays).
    n_end = ((t <= 1e-9) & ~prv_ok[si]) | ((t >= 1 - 1e-9) & ~nxt_ok[si])
    ok = ~n_end
    ke = n_end.nonzero()[0]
    if len(ke):
        qpos = pos[qi[ke]]
        qv0 = np.floor(qpos).astype(np.int64)
        ok[ke] = (qpos == np.floor(qpos)) & ((qv0 == off[:-1][path_of_v[qv0]]) | (qv0 == off[1:][path_of_v[qv0]] - 1))
        ok = ok.nonzero()[0]
        qi, si, d, t, g, dz = qi[ok], si[ok], d[ok], t[ok], g[ok], dz[ok]
    q = pos[qi]
    far = _not_one_bead(ps, q, g, t, path_of_v if ident is None else ident, arc, own)
    out = (q, g, dz, d, t) if far.all() else (q[far], g[far], dz[far], d[far], t[far])
    if stash is not None:
        stash["pairs"] = out
    return out


def _pair_samples(ps: PathSet, paths: np.ndarray, counts: np.ndarray, path_of_v: np.ndarray,
                  sample_key: np.ndarray | None) -> tuple:
    """What interference_pairs pairs: the vertices of `paths` and their segments (by start
    vertex), and the samples, every vertex and every segment's mid-point (enough to see where
    an order flips; the checker samples every w/2), as positions (a vertex index, +0.5 for a
    mid-point), points and paths. A fixed path (sample_key -1) has no mid-point samples."""
    nv = len(path_of_v)
    xyz = ps.xyz
    verts = ranges(ps.off[:-1][paths], counts)
    chosen = np.zeros(nv + 1, bool)
    chosen[verts] = True
    segs = verts[chosen[verts + 1] & (path_of_v[np.minimum(verts + 1, nv - 1)] == path_of_v[verts])]
    qs = segs if sample_key is None else segs[(np.asarray(sample_key) != -1)[path_of_v[segs]]]
    pos = np.concatenate([verts.astype(float), qs + 0.5])
    qxyz = np.concatenate([xyz[verts], xyz[qs] + (xyz[qs + 1] - xyz[qs]) * 0.5])
    q_path = path_of_v[np.concatenate([verts, qs])]
    return verts, segs, pos, qxyz, q_path


def _not_one_bead(ps: PathSet, q: np.ndarray, g: np.ndarray, t: np.ndarray, ident: np.ndarray,
                  arc: np.ndarray | None, own: float) -> np.ndarray:
    """Mask of the pairs (sample position q, segment g at t) that are neighbours, not one bead:
    on different original paths (ident per vertex), or `own` or more apart along one (arc:
    where on its original path each vertex is)."""
    nv = len(ident)
    qv = np.floor(q).astype(np.int64)
    same = ident[qv] == ident[g]
    far = ~same
    ks = same.nonzero()[0]
    if len(ks):
        if arc is None:
            arc = _arc(ps)
        qk, qvk, gk = q[ks], qv[ks], g[ks]
        seg_len = np.abs(arc[gk + 1] - arc[gk])
        q_arc = np.where(qk > qvk, arc[qvk] + (qk - qvk) * (arc[np.minimum(qvk + 1, nv - 1)] - arc[qvk]), arc[qvk])
        b_arc = arc[gk] + np.sign(arc[gk + 1] - arc[gk]) * t[ks] * seg_len
        far[ks] = np.abs(q_arc - b_arc) >= own
    return far


def _wanted_reach(e: float, span: float, wanted: float, params: Params) -> float:
    """The reach within which a pair can have |dz| > wanted when no two heights differ by more
    than `span`: |dz| = |raw| - surface(d) <= span - surface(d), and the nozzle's surface rises
    past span - wanted at (tau + w)/2 + (span - wanted) cot(alpha). 0: no pair can. Every pair
    beyond it is unwanted, and leaving it out changes no pair within it: local_nearest drops a
    pair only for an adjoining one at least as close (1e-9), which is within the reach too."""
    if span <= wanted:
        return 0.0
    cot = 1.0 / math.tan(math.radians(params.alpha_deg))
    return min(e, (params.tau + params.w) / 2.0 + (span - wanted) * cot + 1e-6)


def split_paths(ps: PathSet, paths: np.ndarray, params: Params, band: float,
                ident: np.ndarray | None = None, arc: np.ndarray | None = None,
                key: np.ndarray | None = None, n_cut: int | None = None, wanted: float | None = None,
                stash: dict | None = None) -> np.ndarray:
    """Cut positions (fractional vertex indices of ps, strictly inside a path) that remove the
    height-order flips of `paths` against their neighbours and their self-ploughing.

    A flip is looked for against each neighbouring original path (`key`, per vertex of ps),
    not against its pieces: a path lower than one piece of a neighbour and higher than another
    piece of it would otherwise close a cycle through the neighbour's own order.

    Paths from index n_cut on are fixed neighbours (untouched: flat at the layer's Z), never
    cut: a pair of two of them can say nothing and is not computed. wanted (<= band): pair down
    to this |dz| (more pairs, the same cuts); stash: see interference_pairs."""
    e = interference.eps(params.w, params.tau, params.alpha_deg, ps.h)
    own = interference.eps(params.w, params.tau, params.alpha_deg, 0.0)
    pairs = interference_pairs(ps, paths, params, e, own, ident, arc, keys=_fixed_keys(len(ps), n_cut),
                               wanted=band if wanted is None else wanted, stash=stash)
    return _split_cuts(ps, paths, pairs, key, band)


def _split_cuts(ps: PathSet, paths: np.ndarray, pairs: tuple, key: np.ndarray | None, band: float) -> np.ndarray:
    """split_paths' cuts from the pairs interference_pairs made of these paths."""
    v, g, dz, d, t = pairs
    off = ps.off
    path_of_v = path_of_vertex(off)
    vi = np.floor(v).astype(np.int64)
    k_of = key if key is not None else path_of_v
    return _cuts_of_pairs(v, g + t, path_of_v[vi], path_of_v[g], k_of[vi], k_of[g], dz, d,
                          off[:-1][paths].astype(float), off[:-1].astype(float), (off[1:] - 1).astype(float),
                          ps, band)


def _cuts_of_pairs(qpos: np.ndarray, npos: np.ndarray, pc_v: np.ndarray, pc_g: np.ndarray, ko_v: np.ndarray,
                   ko_g: np.ndarray, dz: np.ndarray, d: np.ndarray, starts: np.ndarray, piece_lo: np.ndarray,
                   piece_hi: np.ndarray, on: PathSet, band: float) -> np.ndarray:
    """split_paths' cuts from pairs given by their ends: positions (a sample's, its neighbour
    point's), pieces and original paths (keys), with dz and distance. Positions are fractional
    vertex indices of the PathSet `on`; pieces are the ranges [piece_lo, piece_hi] of it
    (ascending), those that may be cut starting at `starts`."""
    cuts: list[float] = []

    # Self-ploughing: an earlier, higher part of the same path near a later, lower one. Every
    # such interval (earlier position, later position) needs a cut inside it: greedy stabbing,
    # at a sharp turn inside the interval when there is one.
    same = pc_v == pc_g
    v, pb = qpos, npos
    bad = same & (((pb < v) & (dz > band)) | ((pb > v) & (dz < -band)))
    if bad.any():
        turn = _turn(on)
        lo = np.minimum(pb[bad], v[bad])
        hi = np.maximum(pb[bad], v[bad])
        o = hi.argsort(kind="stable")
        last = -np.inf
        for l_start, h_end in zip(lo[o].tolist(), hi[o].tolist()):
            if l_start < last < h_end:
                continue
            k_lo, k_hi = int(math.floor(l_start)) + 1, int(math.ceil(h_end)) - 1
            c = h_end - min(0.25, (h_end - l_start) / 2)
            if k_lo <= k_hi:
                seg = turn[k_lo:k_hi + 1]
                k = int(np.argmax(seg + 1e-6 * np.arange(len(seg))))
                if seg[k] > math.radians(30):
                    c = float(k_lo + k)
            cuts.append(c)
            last = c

    # Height order flips against a neighbouring piece (fig. 14), pieces being the paths cut
    # where the self-ploughing said.
    # Each pair speaks for both of its ends: the sample's position and the neighbour's nearest
    # point (with the opposite sign), so a flip is seen along either path.
    bnd = np.sort(np.concatenate([starts, np.asarray(cuts, float)]))
    bnd = bnd[np.concatenate([[True], bnd[1:] != bnd[:-1]])]       # np.unique's, without its overhead
    # Neighbours are told apart by original path (key), and pieces of one's own original
    # path by piece.
    K = int(max(ko_v.max(), ko_g.max())) + 1 if len(ko_v) else 1
    pos = np.concatenate([qpos, npos])
    same_o = ko_v == ko_g
    kk = np.concatenate([np.where(same_o, K + pc_g, ko_g), np.where(same_o, K + pc_v, ko_v)])
    own_k = np.concatenate([np.where(same_o, K + pc_v, ko_v), np.where(same_o, K + pc_g, ko_g)])
    sg1 = np.where(dz > band, 1, np.where(dz < -band, -1, 0))
    ss = np.concatenate([sg1, -sg1])
    dd = np.concatenate([d, d])
    pp = bnd.searchsorted(pos, "right") - 1
    m = (kk != own_k) & (ss != 0)
    if m.any():
        m = m.nonzero()[0]
        pos, kk, ss, dd, pp = pos[m], kk[m], ss[m], dd[m], pp[m]
        # Along each piece and neighbour, by position; one verdict per (position, neighbour):
        # the nearest point's. (A position says its piece: one sort does both.)
        o = _nearest_along(pos, pp * (int(kk.max()) + 1) + kk, dd)     # (pp, kk) as one key
        pos, kk, ss, pp = pos[o], kk[o], ss[o], pp[o]
        flip = (pp[1:] == pp[:-1]) & (kk[1:] == kk[:-1]) & (ss[1:] != ss[:-1])
        cuts.extend(((pos[:-1][flip] + pos[1:][flip]) / 2).tolist())
    c = np.asarray(sorted(set(cuts)), float)
    if len(c) == 0:
        return c
    p = np.maximum(piece_lo.searchsorted(c, "right") - 1, 0)
    inside = (c > piece_lo[p] + 1e-3) & (c < piece_hi[p] - 1e-3)
    return c[inside]


def _nearest_along(pos: np.ndarray, key: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Indices ordered by (key, pos), one per (key, pos): the least d, the first of those on
    ties. What np.lexsort((d, pos, key)) and keeping each group's first gives, faster: numpy's
    lexsort is slow on float keys, so a stable sort by pos, a radix sort by the integer key
    (non-negative), and the distance looked at only where a group has several."""
    if len(pos) > 256:
        o = pos.argsort(kind="stable")
        o = o[stable_order(key[o], int(key.max()) + 1)]
    else:
        o = np.lexsort((pos, key))
    p, k, d = pos[o], key[o], d[o]
    head = np.concatenate([[True], (p[1:] != p[:-1]) | (k[1:] != k[:-1])]).nonzero()[0]
    if len(head) == len(p):
        return o
    group = np.zeros(len(p), np.int64)
    group[head[1:]] = 1
    group = group.cumsum()
    at = (d == np.minimum.reduceat(d, head)[group]).nonzero()[0]
    return o[at[group[at].searchsorted(np.arange(len(head)))]]


def _fixed_keys(n: int, n_cut: int | None, same: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
    """interference_pairs keys that leave out pairs between two fixed paths (index >= n_cut)
    and, with `same`, a path's pairs with itself."""
    if n_cut is None and not same:
        return None
    idx = np.arange(n)
    fixed = idx >= (n if n_cut is None else n_cut)
    q = np.where(fixed, -1, idx)
    return q, (q if same else np.where(fixed, -1, -2 - idx))


def self_plough(ps: PathSet, paths: np.ndarray, params: Params, band: float) -> tuple[np.ndarray, np.ndarray]:
    """Per path of ps, how much each of `paths` ploughs itself printed forward and reversed
    (pairs of its own samples beyond the tolerance); 0 for the others."""
    fwd, bwd = np.zeros(len(ps)), np.zeros(len(ps))
    if len(paths) == 0:
        return fwd, bwd
    e = interference.eps(params.w, params.tau, params.alpha_deg, ps.h)
    own = interference.eps(params.w, params.tau, params.alpha_deg, 0.0)
    # Only a path's pairs with itself count here.
    v, g, dz, _, t = interference_pairs(ps, paths, params, e, own, own_only=True,
                                        wanted=2 * band)
    path_of_v = path_of_vertex(ps.off)
    return _self_sums(len(ps), path_of_v[np.floor(v).astype(np.int64)], path_of_v[g], v, g + t, dz, band)


def _self_sums(n: int, pv: np.ndarray, pg: np.ndarray, qpos: np.ndarray, npos: np.ndarray, dz: np.ndarray,
               band: float) -> tuple[np.ndarray, np.ndarray]:
    """self_plough's sums over pairs: the sample's path and position, the neighbour point's
    path and position (positions comparable along a path), dz. Pairs between two paths are
    ignored."""
    same = pv == pg
    # Forward, a sample ploughs an earlier (npos < qpos), higher (dz > 0) part of its own path;
    # reversed, the later parts come first.
    excess = np.maximum(0.0, np.abs(dz) - 2 * band)
    fwd = np.bincount(pv[same], (excess * (((npos < qpos) & (dz > 0)) | ((npos > qpos) & (dz < 0))))[same], n)
    bwd = np.bincount(pv[same], (excess * (((npos > qpos) & (dz > 0)) | ((npos < qpos) & (dz < 0))))[same], n)
    return fwd, bwd


def orient(ps: PathSet, paths: np.ndarray, params: Params, band: float,
           reverse_perimeters: bool) -> tuple[PathSet, int]:
    """ps with the reversible `paths` that plough themselves less the other way round reversed
    (a copy; the same paths and source lines), and how many were."""
    cand = paths[_turnable(ps, paths, reverse_perimeters)]
    if len(cand) == 0:
        return ps, 0
    fwd, bwd = self_plough(ps, cand, params, band)
    flip = cand[bwd[cand] < fwd[cand] - 1e-9]
    return (_turned(ps, flip), int(len(flip))) if len(flip) else (ps, 0)


def _turnable(ps: PathSet, paths: np.ndarray, reverse_perimeters: bool) -> np.ndarray:
    return np.array([reversible(ps.role[p] if p < len(ps.role) else "", reverse_perimeters)
                     for p in paths.tolist()], bool)


def _turned(ps: PathSet, flip: np.ndarray) -> PathSet:
    """ps with the paths `flip` reversed (a copy)."""
    xyz, delta, e_, f = ps.xyz.copy(), ps.delta.copy(), ps.e.copy(), ps.f.copy()
    for p in flip.tolist():
        a, b = int(ps.off[p]), int(ps.off[p + 1])
        xyz[a:b], delta[a:b] = ps.xyz[a:b][::-1], ps.delta[a:b][::-1]
        # The segment ending at vertex k, reversed, ends at its mirror: e and f move by one.
        e_[a + 1:b] = ps.e[a + 1:b][::-1]
        f[a + 1:b] = ps.f[a + 1:b][::-1]
        f[a] = ps.f[b - 1]
    return PathSet(ps.z, ps.h, ps.line_start, ps.line_stop, ps.off, xyz, delta, e_, f, ps.touched,
                   ps.role, ps.stats)


def split_all(ps: PathSet, paths: np.ndarray, params: Params, band: float, rounds: int = 2,
              fixed: np.ndarray | None = None, min_len: float = 0.0, graph_band: float | None = None,
              stash: dict | None = None, orient_as: tuple[np.ndarray, float] | None = None) -> list:
    """Split until no height order flips (or `rounds` passes). The first pass pairs the paths;
    each later one judges those pairs again on the pieces made so far, because pieces of one
    path are neighbours of each other and can flip (a cut moves no bead: the pairs hold). A cut
    inside a segment adds a vertex there. `fixed` paths (the untouched ones) are
    neighbours that are never cut. Returns the runs (path, a, b): pieces of path between
    fractional vertex positions a < b of ps. With a stash, the last pass's pairs (paired down
    to graph_band) are put in it for the graph: when it cut nothing, with its pieces (runs +
    fixed: what constraint_edges is given); when it cut, mapped onto the runs it made.
    orient_as = (which of `paths` may be reversed, orient's band): first, those that plough
    themselves less the other way round are reversed, as orient does, judged on the first
    pass's own pairs; when any is, the runs are of stash["ps"], the turned copy of ps, and
    stash["reversed"] says how many were."""
    runs = [(int(p), float(ps.off[p]), float(ps.off[p + 1] - 1)) for p in paths.tolist()
            if ps.off[p + 1] - ps.off[p] >= 2]
    path_of_v = path_of_vertex(ps.off)
    fixed_runs = _whole(ps, fixed)
    cur, pmap = _pieces(ps, runs + fixed_runs)
    orig = path_of_v[np.minimum(np.maximum(np.floor(pmap).astype(np.int64), 0), len(path_of_v) - 1)]
    st: dict = {}
    wanted = None if graph_band is None else min(band, graph_band)
    cuts = split_paths(cur, np.arange(len(cur)), params, band, key=orig, n_cut=len(runs),
                       wanted=wanted, stash=st)
    if orient_as is not None and len(runs):
        turned, flip = _orient_from(ps, paths, params, runs, cur, st, wanted, *orient_as)
        if turned is not ps:
            if stash is not None:
                stash["ps"], stash["reversed"] = turned, int(len(flip)) if flip is not None else 0
            if flip is None or "pairs" not in st:
                return split_all(turned, paths, params, band, rounds, fixed, min_len, graph_band, stash)
            # The turned paths' pairs are the same pairs, seen from the other end.
            st["pairs"] = _mirrored(st["pairs"], cur, flip)
            ps = turned
            cur = _pieces(ps, runs + fixed_runs)[0]
            cuts = _split_cuts(cur, np.arange(len(cur)), st["pairs"], orig, band)
    # (Arc lengths only where there are cuts to space.)
    arc = _arc(ps) if len(cuts) else None
    new_runs = cut_runs(runs, pmap, cur.off, cuts, arc, min_len)
    # cut_runs hands back runs it did not cut as they were: the same count, the same runs.
    if len(new_runs) == len(runs) or "pairs" not in st:
        if stash is not None:
            stash.update(st, pieces=cur)
        return new_runs
    # Later passes look at the first pass's pairs on the pieces it made: a cut moves no bead,
    # and pieces of one original path are now neighbours of each other.
    nv = len(path_of_v)
    runs = new_runs
    mapped = None
    for _ in range(rounds - 1):
        index = _RunIndex(runs + fixed_runs)
        sv, sg, dz, qpos, npos = mapped = _map_pairs(st["pairs"], pmap, index)
        at = lambda x: path_of_v[np.minimum(np.floor(x + 1e-9).astype(np.int64), nv - 1)]
        cuts = _cuts_of_pairs(qpos, npos, sv, sg, at(qpos), at(npos), dz, st["pairs"][3], index.a[:len(runs)],
                              index.lo, index.hi, ps, band)
        if len(cuts):
            new_runs = _cut_runs_at(runs, cuts, index.holding(cuts), arc, min_len)
        if len(cuts) == 0 or len(new_runs) == len(runs):
            break
        runs, mapped = new_runs, None
    if stash is not None:
        stash["mapped"] = mapped if mapped is not None else _map_pairs(st["pairs"], pmap, _RunIndex(runs + fixed_runs))
    return runs


def _orient_from(ps: PathSet, paths: np.ndarray, params: Params, runs: list, cur: PathSet, st: dict,
                 wanted: float | None, can: np.ndarray, band: float) -> tuple[PathSet, np.ndarray | None]:
    """orient(ps, paths[can], ...) judged on the split's first pass (pieces `cur`, the runs'
    paths whole, and its pairs in st, paired down to `wanted`): orient's own pairing, of the
    same samples, keeps a path's pairs with itself beyond 2 band, all of them here. Returns
    the (maybe turned) PathSet and the pieces (runs) turned (None: orient was asked, it does
    not say)."""
    if wanted is None or wanted > 2 * band:
        return orient(ps, paths[np.asarray(can, bool)], params, band, True)[0], None
    if "pairs" not in st:
        return ps, np.zeros(0, np.int64)
    v, g, dz, _, t = st["pairs"]
    big = np.abs(dz) > 2 * band
    pv = path_of_vertex(cur.off)
    fwd, bwd = _self_sums(len(cur), pv[np.floor(v[big]).astype(np.int64)], pv[g[big]], v[big], (g + t)[big],
                          dz[big], band)
    run_of = {r[0]: j for j, r in enumerate(runs)}
    j = np.asarray([run_of[p] for p in paths[np.asarray(can, bool)].tolist() if p in run_of], np.int64)
    flip = j[bwd[j] < fwd[j] - 1e-9]
    if len(flip) == 0:
        return ps, flip
    return _turned(ps, np.asarray([runs[k][0] for k in flip.tolist()], np.int64)), flip


def _mirrored(pairs: tuple, cur: PathSet, flip: np.ndarray) -> tuple:
    """interference_pairs' pairs of `cur` as they are once the paths `flip` are reversed: a
    position x on a reversed path [a, b] is at a + b - x, a segment's start g and parameter t
    at a + b - 1 - g and 1 - t; in the order the pairing gives (vertex samples by vertex, then
    mid-points by segment; by segment within a sample)."""
    v, g, dz, d, t = pairs
    off = cur.off
    path_of_v = path_of_vertex(off)
    turn = np.zeros(len(cur), bool)
    turn[flip] = True
    ends = off[:-1] + off[1:] - 1
    pv, pg = path_of_v[np.floor(v).astype(np.int64)], path_of_v[g]
    v = np.where(turn[pv], ends[pv] - v, v)
    tg = turn[pg]
    g, t = np.where(tg, ends[pg] - 1 - g, g), np.where(tg, 1.0 - t, t)
    vi = np.floor(v).astype(np.int64)
    nv = len(path_of_v)
    segs = (np.concatenate([path_of_v[1:] == path_of_v[:-1], [False]])).nonzero()[0]
    rank = np.where(v == vi, vi, nv + segs.searchsorted(vi))
    o = np.lexsort((g, rank))
    return v[o], g[o], dz[o], d[o], t[o]


class _RunIndex:
    """Runs (path, a, b) that partition some paths of a PathSet, looked up by position: paths
    occupy disjoint ranges of its vertices, so a position alone says which run holds it."""

    def __init__(self, runs: list) -> None:
        self.a = np.asarray([r[1] for r in runs], float)
        self.order = self.a.argsort(kind="stable")
        self.lo = self.a[self.order]
        self.hi = np.asarray([r[2] for r in runs], float)[self.order]

    def holding(self, x: np.ndarray) -> np.ndarray:
        """The run holding each position (at a cut, the run that starts there)."""
        return self.order[np.maximum(self.lo.searchsorted(x + 1e-9, "right") - 1, 0)]


def _map_pairs(pairs: tuple, pmap: np.ndarray, runs: _RunIndex) -> tuple:
    """interference_pairs' (v, g, dz, d, t) on pieces whose vertices sit at pmap in ps, as
    (sample's run, neighbour point's run, dz, the two positions in ps) for runs that partition
    those pieces' paths."""
    v, g, dz, _, t = pairs
    qpos, npos = _in_ps(pmap, v), _in_ps(pmap, g + t)
    return runs.holding(qpos), runs.holding(npos), dz, qpos, npos


def _in_ps(pmap: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Positions x on pieces (fractional vertex indices) as positions in the PathSet they were
    cut from, their vertices being at pmap there."""
    k = np.floor(x).astype(np.int64)
    return pmap[k] + (pmap[np.minimum(k + 1, len(pmap) - 1)] - pmap[k]) * (x - k)


def _head(ps: PathSet, n: int) -> PathSet:
    """The first n paths of a PathSet made by _pieces: what _pieces makes of the first n runs
    (each run's rows depend on that run alone)."""
    k = int(ps.off[n])
    return PathSet(ps.z, ps.h, ps.line_start[:n], ps.line_stop[:n], ps.off[:n + 1], ps.xyz[:k], ps.delta[:k],
                   ps.e[:k], ps.f[:k], ps.touched[:n], ps.role[:n], {})


def _whole(ps: PathSet, paths: np.ndarray | None) -> list:
    if paths is None:
        return []
    return [(int(p), float(ps.off[p]), float(ps.off[p + 1] - 1)) for p in np.asarray(paths).tolist()
            if ps.off[p + 1] - ps.off[p] >= 2]


def cut_runs(runs: list, pmap: np.ndarray, off: np.ndarray, cuts: np.ndarray,
             arc: np.ndarray | None = None, min_len: float = 0.0) -> list:
    """Runs cut at positions given in piece vertex units (fractional indices into pmap). With
    `arc` (arc length of every vertex of the runs' PathSet along its path), no piece is made
    shorter than min_len: a sliver costs a travel and saves a plough the lift fixes in place."""
    if len(cuts) == 0:
        return runs
    return _cut_runs_at(runs, _in_ps(pmap, cuts), path_of_vertex(off)[np.floor(cuts).astype(np.int64)], arc, min_len)


def _cut_runs_at(runs: list, gpos: np.ndarray, piece_of: np.ndarray, arc: np.ndarray | None,
                 min_len: float) -> list:
    """cut_runs with the cuts given as positions in the runs' PathSet and the run each is on
    (cuts on a run index >= len(runs), a fixed neighbour's, are ignored)."""
    if len(gpos) == 0:
        return runs
    # The cuts grouped by piece, each group sorted: one sort, not a mask per run.
    o = np.lexsort((gpos, piece_of))
    g_sorted = gpos[o]
    bounds = piece_of[o].searchsorted(np.arange(len(runs) + 1)).tolist()
    out = []
    for j, (p, a, b) in enumerate(runs):
        if bounds[j] == bounds[j + 1]:
            out.append((p, a, b))
            continue
        cs = g_sorted[bounds[j]:bounds[j + 1]]
        cs = cs[(cs > a + 1e-3) & (cs < b - 1e-3)]
        if len(cs) > 1:
            cs = cs[np.concatenate([[True], np.diff(cs) > 1e-3])]
        if arc is not None and min_len > 0 and len(cs):
            cs = _spaced(cs, a, b, arc, min_len)
        edges = [a] + cs.tolist() + [b]
        out.extend((p, edges[i], edges[i + 1]) for i in range(len(edges) - 1))
    return out


def _spaced(cs: np.ndarray, a: float, b: float, arc: np.ndarray, min_len: float) -> np.ndarray:
    """The cuts cs (sorted, inside (a, b)) kept greedily so that every piece is at least
    min_len long; of a cluster of cuts closer than that, one in its middle stays."""
    # Plain floats (the same double arithmetic as numpy's, without a call per value).
    last_v = len(arc) - 1

    def at(x: float) -> float:
        k = math.floor(x)
        a0 = float(arc[k])
        return a0 + (float(arc[min(k + 1, last_v)]) - a0) * (x - k)
    la, lb = at(float(a)), at(float(b))
    cl = cs.tolist()
    ls = [at(x) for x in cl]
    keep: list[float] = []
    last = la
    i = 0
    while i < len(cl):
        # The cluster of cuts within min_len of its first one stands for one cut.
        j = i
        while j + 1 < len(cl) and ls[j + 1] - ls[i] < min_len:
            j += 1
        m = (i + j) // 2
        if ls[m] - last >= min_len and lb - ls[m] >= min_len:
            keep.append(cl[m])
            last = ls[m]
        i = j + 1
    return np.asarray(keep, float)


def _pieces(ps: PathSet, runs: list) -> tuple[PathSet, np.ndarray]:
    """A PathSet whose paths are the runs (path, a, b) of ps between fractional vertex
    positions a < b, with a vertex added where a run ends inside a segment; extrusion is shared
    out by length. Also returns each piece vertex's position in ps."""
    if not runs:
        z = np.zeros(0, np.int64)
        return PathSet(ps.z, ps.h, z, z, np.zeros(1, np.int64), np.zeros((0, 3)), np.zeros(0),
                       np.zeros(0), np.zeros(0), np.zeros(0, bool), [], {}), np.zeros(0)
    rr = np.asarray(runs, float)
    parent, a, b = rr[:, 0].astype(np.int64), rr[:, 1], rr[:, 2]
    # Each run: its start, every whole vertex strictly inside, its end.
    inner0 = np.floor(a) + 1
    size = np.maximum(0, np.ceil(b) - inner0).astype(np.int64) + 2
    off = np.concatenate([[0], size.cumsum()]).astype(np.int64)
    run_of = np.arange(len(runs)).repeat(size)
    pos = inner0[run_of] + (np.arange(int(off[-1])) - off[:-1][run_of] - 1)
    pos[off[:-1]] = a
    pos[off[1:] - 1] = b
    n = len(ps.xyz)
    k0 = np.minimum(np.maximum(np.floor(pos).astype(np.int64), 0), n - 1)
    last_of_path = (ps.off[1:] - 1)[parent.repeat(off[1:] - off[:-1])]
    k0 = np.minimum(k0, np.maximum(last_of_path - 1, 0))
    k1 = np.minimum(k0 + 1, n - 1)
    fr = (pos - k0)[:, None]
    xyz = ps.xyz[k0] + (ps.xyz[k1] - ps.xyz[k0]) * fr
    delta = ps.delta[k0] + (ps.delta[k1] - ps.delta[k0]) * fr[:, 0]
    prev = np.concatenate([[0.0], pos[:-1]])
    seg = np.minimum(np.maximum(np.floor(prev + 1e-9).astype(np.int64), 0), n - 2)
    e = ps.e[seg + 1] * (pos - prev)
    f = ps.f[seg + 1].copy()
    e[off[:-1]] = 0.0
    f[off[:-1]] = ps.f[np.minimum(k1[off[:-1]], n - 1)]
    roles = [ps.role[p] if p < len(ps.role) else "" for p in parent.tolist()]
    return PathSet(ps.z, ps.h, ps.line_start[parent], ps.line_stop[parent], off, xyz, delta, e, f,
                   np.ones(len(runs), bool), roles, {}), pos
