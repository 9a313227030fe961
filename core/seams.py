"""The seam-minimising order of a layer's subpaths (Song et al., section 4.2).

A gap (the next subpath starting farther than seam_distance * w from where the last ended)
costs 1 + theta / (2 pi), theta the angle opening to the outside of the layer's contour there
(Contour), and nothing where a gap already is. search() finds a topological order of the
height-constraint graph that keeps that cost low: branch and bound from a greedy start, pruned
on cost + lower bound and finished greedily once no exit/entry pair is left to match, bounded
by a count of expansions so the same input gives the same order offline and live.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .antialias import PathSet
from .spatial import PointGrid

_CONTOUR = ("external perimeter", "wall-outer", "outer wall")


# ---- seams ---------------------------------------------------------------------------------

class Contour:
    """The layer's contour (external perimeters, else the convex hull), densified every w/2,
    with the exterior angle at each of its points: built once per layer, asked for the angle
    opening to the outside at any points (see contour_theta)."""

    def __init__(self, ps: PathSet, w: float) -> None:
        self.grid = None
        loops = [ps.xyz[ps.path(p), :2] for p in range(len(ps))
                 if any(k in (ps.role[p] if p < len(ps.role) else "") for k in _CONTOUR)]
        loops = [l for l in loops if len(l) >= 3]
        if not loops and len(ps.xyz) >= 3:
            hull = _hull(ps.xyz[:, :2])
            if len(hull) >= 3:
                loops = [np.vstack([hull, hull[:1]])]
        if not loops:
            return
        sides = np.asarray(_model_sides([l[:-1] if len(l) > 3 else l for l in loops], loops))
        # Every loop at once: densified every w/2 (as _densify does each), the closing point of
        # a closed loop dropped, the turn at every point from its neighbours along its loop.
        size = np.array([len(l) for l in loops])
        pts_in = np.vstack(loops)
        start = np.concatenate([[0], np.cumsum(size)[:-1]])
        is_last = np.zeros(len(pts_in), bool)
        is_last[start + size - 1] = True
        a = np.nonzero(~is_last)[0]
        nseg = np.maximum(1, np.ceil(np.linalg.norm(pts_in[a + 1] - pts_in[a], axis=1) / (w / 2)).astype(np.int64))
        seg = np.repeat(np.arange(len(a)), nseg)
        t = (np.arange(nseg.sum()) - np.repeat(np.cumsum(nseg) - nseg, nseg)) / nseg[seg]
        p0 = pts_in[a][seg]
        dense = p0 + (pts_in[a + 1][seg] - p0) * t[:, None]
        loop_of_seg = np.repeat(np.arange(len(loops)), size - 1)[seg]
        n_dense = np.bincount(loop_of_seg, minlength=len(loops)) + 1
        d_start = np.concatenate([[0], np.cumsum(n_dense)[:-1]])
        full = np.empty((int(n_dense.sum()), 2))
        last_at = d_start + n_dense - 1
        inner = np.ones(len(full), bool)
        inner[last_at] = False
        full[inner] = dense
        full[last_at] = pts_in[start + size - 1]
        closed = np.linalg.norm(full[d_start] - full[last_at], axis=1) < w
        m = np.where(closed & (n_dense > 3), n_dense - 1, n_dense)
        loop_of = np.repeat(np.arange(len(loops)), m)
        k = np.arange(int(m.sum())) - np.repeat(np.cumsum(m) - m, m)
        base = d_start[loop_of]
        mm = m[loop_of]
        pts = full[base + k]
        prev = full[base + (k - 1) % mm]
        nxt = full[base + (k + 1) % mm]
        va, vb = pts - prev, nxt - pts
        phi = np.arctan2(va[:, 0] * vb[:, 1] - va[:, 1] * vb[:, 0], np.einsum("ij,ij->i", va, vb))
        open_end = ~closed[loop_of] & ((k == 0) | (k == mm - 1))
        phi[open_end] = 0.0
        self.ang = math.pi + sides[loop_of] * phi
        self.grid = PointGrid(pts, self.ang, 2 * w)

    def theta(self, points: np.ndarray) -> np.ndarray:
        """The exterior angle at the sharpest contour point within 2w of each point, or 2 pi
        for points away from the contour."""
        points = np.asarray(points, float).reshape(-1, 2)
        out = np.full(len(points), 2 * math.pi)
        if self.grid is None or len(points) == 0:
            return out
        qi, pi = self.grid.pairs(points)
        if len(qi):
            ang = self.ang
            dev = np.abs(ang[pi] - math.pi)
            o = np.lexsort((-dev, qi))
            qi, pi = qi[o], pi[o]
            first = np.concatenate([[True], qi[1:] != qi[:-1]])
            out[qi[first]] = ang[pi[first]]
        return np.clip(out, 0.0, 2 * math.pi)


def contour_theta(ps: PathSet, points: np.ndarray, w: float) -> np.ndarray:
    """Angle opening to the outside of the layer at each point: the exterior angle of the
    layer's contour (external perimeters, else the convex hull) at the sharpest contour vertex
    within 2w, or 2 pi for points away from the contour."""
    return Contour(ps, w).theta(points)


def _densify(loop: np.ndarray, step: float) -> np.ndarray:
    """The loop with points added every <= step (corners kept)."""
    if len(loop) < 2:
        return loop
    a, b = loop[:-1], loop[1:]
    n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / step).astype(np.int64))
    seg = np.repeat(np.arange(len(a)), n)
    t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / n[seg]
    return np.vstack([a[seg] + (b[seg] - a[seg]) * t[:, None], loop[-1:]])


def _model_sides(loops_open: list, loops: list) -> list[float]:
    """Per loop, +1 when the model lies left of its direction, -1 when right: a probe just left
    of its longest edge, tested against every loop at once (even-odd rule)."""
    probes = []
    for pts in loops_open:
        seg = np.concatenate([pts[1:], pts[:1]]) - pts       # np.roll(pts, -1, 0), without its overhead
        k = int(np.argmax(np.einsum("ij,ij->i", seg, seg)))
        ln = max(float(np.linalg.norm(seg[k])), 1e-12)
        nrm = np.array([-seg[k, 1], seg[k, 0]]) / ln
        probes.append(pts[k] + seg[k] / 2 + nrm * 1e-3 * max(1.0, ln))
    probes = np.asarray(probes)
    a = np.vstack([l for l in loops])
    # Each loop's points rolled by one (the next point, the first after the last), at once.
    size = np.array([len(l) for l in loops])
    nxt = np.arange(len(a)) + 1
    nxt[np.cumsum(size) - 1] = np.cumsum(size) - size
    b = a[nxt]
    crossings = np.zeros(len(probes), np.int64)
    for c0 in range(0, len(a), 4096):
        aa, bb = a[c0:c0 + 4096], b[c0:c0 + 4096]
        py = probes[:, 1:2]
        cross = (aa[None, :, 1] > py) != (bb[None, :, 1] > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = aa[None, :, 0] + (py - aa[None, :, 1]) * (bb[None, :, 0] - aa[None, :, 0]) / (bb[None, :, 1] - aa[None, :, 1])
        crossings += (cross & (x > probes[:, 0:1])).sum(axis=1)
    return [1.0 if c % 2 else -1.0 for c in crossings.tolist()]


def _hull(xy: np.ndarray) -> np.ndarray:
    pts = np.unique(np.round(xy, 4), axis=0)
    if len(pts) < 3:
        return pts
    def half(seq):
        h: list = []
        for p in seq:
            while len(h) >= 2 and (h[-1][0] - h[-2][0]) * (p[1] - h[-2][1]) - (h[-1][1] - h[-2][1]) * (p[0] - h[-2][0]) <= 0:
                h.pop()
            h.append(p)
        return h
    lst = pts.tolist()
    lower, upper = half(lst), half(lst[::-1])
    return np.asarray(lower[:-1] + upper[:-1])


def seam_count(starts: np.ndarray, ends: np.ndarray, cost_at: np.ndarray, start_xy: np.ndarray,
               D: float) -> tuple[int, float]:
    """Gaps made by printing paths (starts[i] -> ends[i]) in this order from start_xy: a gap is a
    next start farther than D from the last end; it is new (counted, costing cost_at[i]) unless
    a gap already made is within D."""
    starts = np.asarray(starts, float).reshape(-1, 2)
    ends = np.asarray(ends, float).reshape(-1, 2)
    if len(starts) == 0:
        return 0, 0.0
    prev = np.vstack([np.asarray(start_xy, float).reshape(1, 2), ends[:-1]])
    g = np.nonzero(np.hypot(*(starts - prev).T) > D)[0]
    if len(g) <= 1500:
        # Gap k is new unless a point of an earlier gap (its two sides) is within D of it.
        made = np.empty((2 * len(g), 2))
        made[0::2], made[1::2] = prev[g], starts[g]
        near = np.hypot(made[None, :, 0] - starts[g][:, None, 0], made[None, :, 1] - starts[g][:, None, 1]) <= D
        near &= np.arange(2 * len(g))[None, :] < 2 * np.arange(len(g))[:, None]
        new = g[~near.any(axis=1)]
        cost = 0.0
        for i in new.tolist():
            cost += float(cost_at[i])
        return int(len(new)), cost
    made = np.zeros((0, 2))
    cur = np.asarray(start_xy, float)
    n_gaps, cost = 0, 0.0
    for i in range(len(starts)):
        s = starts[i]
        if np.hypot(*(s - cur)) > D:
            if not len(made) or np.min(np.hypot(*(made - s).T)) > D:
                n_gaps += 1
                cost += float(cost_at[i])
            made = np.vstack([made, cur[None], s[None]])
        cur = ends[i]
    return n_gaps, cost


# ---- the search ----------------------------------------------------------------------------

@dataclass
class SearchResult:
    order: list            # [(node, reversed)]
    cost: float
    greedy_cost: float
    greedy_order: list
    expansions: int
    complete: bool         # the whole tree was searched (or pruned): the order is optimal


def _first_by(c: np.ndarray, d: np.ndarray, nodes: np.ndarray, limit: int) -> np.ndarray:
    """np.lexsort((nodes, d, c))[:limit] (by c, then d, then node, then position) without
    sorting everything: only what can be among the first `limit` is sorted."""
    if len(c) <= max(limit, 16):
        return np.lexsort((nodes, d, c))[:limit]
    # The first `limit` have c no larger than the limit-th smallest c; of those tied at that
    # value, d no larger than the limit-th smallest of their d.
    c_cut = np.partition(c, limit - 1)[limit - 1]
    idx = np.nonzero(c <= c_cut)[0]
    if len(idx) > limit:
        tie = c[idx] == c_cut
        dt = d[idx[tie]]
        if len(dt) > limit:
            d_cut = np.partition(dt, limit - 1)[limit - 1]
            idx = idx[~tie | (d[idx] <= d_cut)]
    return idx[np.lexsort((nodes[idx], d[idx], c[idx]))[:limit]]


def search(first: np.ndarray, last: np.ndarray, can_rev: np.ndarray, gap_cost: np.ndarray,
           src: np.ndarray, dst: np.ndarray, start_xy: np.ndarray, made0: np.ndarray, D: float,
           budget_s: float, clock: Callable[[], float] = time.perf_counter,
           max_expansions: int | None = None, branch: int = 3) -> SearchResult:
    """Seam-minimising topological order of n nodes (paths first[i] -> last[i]).

    gap_cost (n,2): cost of a new gap at the entry of node i forward (0) or reversed (1).
    Edges src -> dst must be acyclic. made0: points where gaps already are.
    """
    n = len(first)
    if n == 0:
        return SearchResult([], 0.0, 0.0, [], 0, True)
    ends = np.empty((2 * n, 2))          # endpoint 2i: first vertex of i, 2i+1: its last
    ends[0::2], ends[1::2] = first, last
    allowed = np.ones((n, 2), bool)
    allowed[:, 1] = can_rev
    gc = np.where(allowed, gap_cost, np.inf)
    grid = PointGrid(ends, np.zeros(2 * n), D)
    qi, pi = grid.pairs(ends)
    o = np.argsort(qi, kind="stable")
    qi, pi = qi[o], pi[o]
    nb_start = np.searchsorted(qi, np.arange(2 * n + 1))
    nbrs = [pi[nb_start[k]:nb_start[k + 1]] for k in range(2 * n)]
    d_start = np.hypot(*(ends - start_xy).T)
    free = np.zeros(2 * n, np.int64)
    if len(made0):
        free += (PointGrid(made0, np.zeros(len(made0)), D).max_within(ends, D, default=-1.0) > -0.5)
    start_nb = np.nonzero(d_start <= D)[0]
    # Static lower bound: nodes none of whose entries can ever be reached for free.
    node_of = np.arange(2 * n) // 2
    other_nb = np.zeros(2 * n, bool)
    other_nb[qi[node_of[qi] != node_of[pi]]] = True
    entry_ok = np.column_stack([other_nb[0::2] | (free[0::2] > 0) | (d_start[0::2] <= D),
                                other_nb[1::2] | (free[1::2] > 0) | (d_start[1::2] <= D)])
    lonely = ~(entry_ok & allowed).any(axis=1)
    lonely_cost = np.where(lonely, np.min(gc, axis=1), 0.0)
    # Matches between different nodes, for the second pruning: a node's endpoints' neighbours
    # are one run of the pairs (sorted by endpoint), its own endpoints left out.
    nb_node = node_of[pi]
    other_pair = nb_node != node_of[qi]
    nbr_nodes = [[x for x in nb_node[nb_start[2 * i]:nb_start[2 * i + 2]].tolist() if x != i] for i in range(n)]
    succ_order = np.argsort(src, kind="stable")
    s_start = np.searchsorted(src[succ_order], np.arange(n + 1)).tolist()
    d_sorted = dst[succ_order].tolist()
    succ = [d_sorted[s_start[i]:s_start[i + 1]] for i in range(n)]

    # A node's successors and neighbours are a handful of ints: plain Python updates them
    # faster than a numpy call each.
    placed = [False] * n
    indeg = np.bincount(dst, minlength=n).tolist() if len(dst) else [0] * n
    # Entry k is node k // 2 in orientation k % 2. Kept up to date by apply/undo, so that a
    # candidate's cost is one np.where over a row: zok, 0 where the entry may come next (node
    # available, orientation allowed) else inf; base_g, a gap's cost there (0 where a gap
    # already is near); bz = base_g + zok.
    rev_z = np.where(can_rev, 0.0, np.inf).tolist()
    avail0 = np.asarray(indeg) == 0
    zok = np.full(2 * n, np.inf)
    zok[0::2] = np.where(avail0, 0.0, np.inf)
    zok[1::2] = np.where(avail0, np.asarray(rev_z), np.inf)
    g_flat = gc.reshape(-1)
    base_g = np.where(free > 0, 0.0, g_flat)
    bz = base_g + zok
    st = {"cur": -1, "cost": 0.0, "seq": [],
          "lb": float(lonely_cost.sum()), "matches": int(other_pair.sum())}
    undo_log: list = []
    lonely_l = lonely_cost.tolist()
    inf = np.inf

    # Distances from an exit to every entry, made the first time the search stands there and
    # kept (while the layer is small), with which are within D.
    rows: dict | None = {} if n <= 512 else None
    close_start = d_start <= D

    def row(cur: int) -> tuple[np.ndarray, np.ndarray]:
        r = rows.get(cur) if rows is not None else None
        if r is None:
            d = np.hypot(ends[:, 0] - ends[cur, 0], ends[:, 1] - ends[cur, 1])
            r = (d, d <= D)
            if rows is not None:
                rows[cur] = r
        return r

    def candidates(limit: int):
        """The first `limit` entries by (cost, distance, node, orientation): what a lexsort of
        the available entries would put first."""
        cur = st["cur"]
        d, close = (d_start, close_start) if cur < 0 else row(cur)
        if limit == 1:
            c = np.where(close, zok, bz)
            i = int(c.argmin())
            m = c[i]
            if m < inf:
                tie = np.nonzero(c == m)[0]
                if len(tie) > 1:
                    # argmin: the first of equal distances, the lowest node, forward first.
                    i = int(tie[np.argmin(d[tie])])
                return [(float(m), float(d[i]), i >> 1, i & 1)]
        k = np.nonzero(zok == 0.0)[0]
        if len(k) == 0:
            return []
        ck = np.where(close[k], 0.0, base_g[k])
        dk = d[k]
        take = _first_by(ck, dk, k >> 1, limit)
        return [(c_, d_, e_ >> 1, e_ & 1) for c_, d_, e_ in zip(ck[take].tolist(), dk[take].tolist(), k[take].tolist())]

    def set_zok(e: int, v: float) -> None:
        zok[e] = v
        bz[e] = base_g[e] + v

    def apply(c: float, d: float, j: int, ori: int) -> None:
        placed[j] = True
        set_zok(2 * j, inf)
        set_zok(2 * j + 1, inf)
        for t in succ[j]:
            indeg[t] -= 1
            if indeg[t] == 0:
                set_zok(2 * t, 0.0)
                set_zok(2 * t + 1, rev_z[t])
        bumped = []
        cur = st["cur"]
        if d > D:
            # A gap made: its ends' neighbourhoods are free from now on (what they were is
            # kept for the undo, in the order it changed: no count of gaps needed).
            for b in (nbrs[2 * j + ori], nbrs[cur] if cur >= 0 else start_nb):
                bumped.append((b, base_g[b], bz[b]))
                base_g[b] = 0.0
                bz[b] = zok[b]
        lost = 0
        for x in nbr_nodes[j]:
            if not placed[x]:
                lost += 2
        undo_log.append((j, cur, c, bumped, lost))
        st["matches"] -= lost
        st["lb"] -= lonely_l[j]
        st["cost"] += c
        st["cur"] = 2 * j + (1 - ori)
        st["seq"].append((j, bool(ori)))

    def undo() -> None:
        # apply's steps undone in reverse order.
        j, cur, c, bumped, lost = undo_log.pop()
        for b, old_base, old_bz in bumped[::-1]:
            base_g[b] = old_base
            bz[b] = old_bz
        for t in succ[j]:
            if indeg[t] == 0:
                set_zok(2 * t, inf)
                set_zok(2 * t + 1, inf)
            indeg[t] += 1
        placed[j] = False
        set_zok(2 * j, 0.0)
        set_zok(2 * j + 1, rev_z[j])
        st["matches"] += lost
        st["lb"] += lonely_l[j]
        st["cost"] -= c
        st["cur"] = cur
        st["seq"].pop()

    def greedy_finish() -> tuple[float, list]:
        depth = 0
        while True:
            cands = candidates(1)
            if not cands:
                break
            apply(*cands[0])
            depth += 1
        if len(st["seq"]) < n:      # cannot happen with an acyclic graph; never hang or drop
            raise RuntimeError("order: constraint graph has a cycle after breaking")
        result = (st["cost"], list(st["seq"]))
        for _ in range(depth):
            undo()
        return result

    g_cost, g_order = greedy_finish()
    best_cost, best_order = g_cost, g_order
    t0 = clock()
    expansions = 0
    complete = True
    stack = [[candidates(branch), 0]]
    while stack:
        if best_cost <= 1e-12:
            break
        expansions += 1
        if (max_expansions is not None and expansions > max_expansions) or \
                (expansions % 16 == 0 and clock() - t0 > budget_s):
            complete = False
            break
        frame = stack[-1]
        if frame[1] >= len(frame[0]):
            stack.pop()
            if stack:
                undo()
            continue
        c, d, j, ori = frame[0][frame[1]]
        frame[1] += 1
        if st["cost"] + c + st["lb"] - lonely_l[j] >= best_cost - 1e-9:
            continue
        apply(c, d, j, ori)
        if len(st["seq"]) == n:
            if st["cost"] < best_cost - 1e-9:
                best_cost, best_order = st["cost"], list(st["seq"])
            undo()
            continue
        if st["matches"] <= 0:
            # No exit/entry pair left to match: every further step is a gap; finish greedily.
            cost, seq = greedy_finish()
            if cost < best_cost - 1e-9:
                best_cost, best_order = cost, seq
            undo()
            continue
        stack.append([candidates(branch), 0])
    while undo_log:
        undo()
    return SearchResult(best_order, best_cost, g_cost, g_order, expansions, complete)
