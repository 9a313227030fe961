"""The seam-minimising order of a layer's subpaths (Song et al., section 4.2).

A gap (the next subpath starting farther than seam_distance * w from where the last ended)
costs 1 + theta / (2 pi), theta the angle opening to the outside of the layer's contour there
(Contour), and nothing where a gap already is. search() finds a topological order of the
height-constraint graph that keeps that cost low: branch and bound from the better of a greedy
start and the slicer's order (the pieces in index order, as far as the graph allows), pruned
on cost + lower bound and finished greedily once no exit/entry pair is left to match, bounded
by a count of expansions so the same input gives the same order offline and live.
"""
from __future__ import annotations

import math
import time
from bisect import bisect_left, insort
from heapq import heapify, heappop, heappush
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, NamedTuple

import numpy as np

from .antialias import PathSet
from .spatial import PointGrid, ranges

_CONTOUR = ("external perimeter", "wall-outer", "outer wall")
# The search's sizes: up to _WHOLE_ROW endpoints its distances are whole rows, kept (see
# search); up to _BRUTE query x point pairs, pairs are found by brute force (see _pairs).
_WHOLE_ROW = 128
_BRUTE = 128 * 128


# ---- seams ---------------------------------------------------------------------------------

class Contour:
    """The layer's contour (external perimeters, else the convex hull), densified every w/2,
    with the exterior angle at each of its points: built once, asked for the angle opening to
    the outside at any points (see contour_theta). With `near` (points), only the loops that
    come within 2w of one of them are built: theta at those points is the same."""

    def __init__(self, ps: PathSet, w: float, near: np.ndarray | None = None) -> None:
        self.grid = None
        loops = [ps.xyz[ps.path(p), :2] for p in range(len(ps)) if _is_contour(ps.role[p] if p < len(ps.role) else "")]
        loops = [l for l in loops if len(l) >= 3]
        if not loops and len(ps.xyz) >= 3:
            hull = _hull(ps.xyz[:, :2])
            if len(hull) >= 3:
                loops = [np.vstack([hull, hull[:1]])]
        every = loops
        if near is not None and loops:
            q = np.asarray(near, float).reshape(-1, 2)
            r = 2 * w * (1 + 1e-9) + 1e-9
            lo = np.array([l.min(axis=0) for l in loops]) - r
            hi = np.array([l.max(axis=0) for l in loops]) + r
            inside = ((q[None, :, :] >= lo[:, None, :]) & (q[None, :, :] <= hi[:, None, :])).all(axis=2).any(axis=1)
            loops = [l for l, k in zip(loops, inside.tolist()) if k]
        if not loops:
            return
        # Which side is the model's is told against every loop, built or not.
        sides = np.asarray(_model_sides([l[:-1] if len(l) > 3 else l for l in loops], every))
        # Every loop at once: densified every w/2 (as _densify does each), the closing point of
        # a closed loop dropped, the turn at every point from its neighbours along its loop.
        size = np.array([len(l) for l in loops])
        pts_in = np.vstack(loops)
        start = np.concatenate([[0], size.cumsum()[:-1]])
        is_last = np.zeros(len(pts_in), bool)
        is_last[start + size - 1] = True
        a = (~is_last).nonzero()[0]
        nseg = np.maximum(1, np.ceil(np.linalg.norm(pts_in[a + 1] - pts_in[a], axis=1) / (w / 2)).astype(np.int64))
        seg = np.arange(len(a)).repeat(nseg)
        t = ranges(0, nseg) / nseg[seg]
        p0 = pts_in[a][seg]
        dense = p0 + (pts_in[a + 1][seg] - p0) * t[:, None]
        loop_of_seg = np.arange(len(loops)).repeat(size - 1)[seg]
        n_dense = np.bincount(loop_of_seg, minlength=len(loops)) + 1
        d_start = np.concatenate([[0], n_dense.cumsum()[:-1]])
        full = np.empty((int(n_dense.sum()), 2))
        last_at = d_start + n_dense - 1
        inner = np.ones(len(full), bool)
        inner[last_at] = False
        full[inner] = dense
        full[last_at] = pts_in[start + size - 1]
        closed = np.linalg.norm(full[d_start] - full[last_at], axis=1) < w
        m = np.where(closed & (n_dense > 3), n_dense - 1, n_dense)
        loop_of = np.arange(len(loops)).repeat(m)
        k = ranges(0, m)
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
        for points away from the contour. Of points as sharp, the smaller angle: the answer
        does not depend on the order the grid finds them in (a straight edge's points turn by
        +-4e-16 as they are rounded)."""
        points = np.asarray(points, float).reshape(-1, 2)
        out = np.full(len(points), 2 * math.pi)
        if self.grid is None or len(points) == 0:
            return out
        qi, pi = self.grid.pairs(points)
        if len(qi):
            ang = self.ang
            dev = np.abs(ang[pi] - math.pi)
            o = np.lexsort((ang[pi], -dev, qi))
            qi, pi = qi[o], pi[o]
            first = np.concatenate([[True], qi[1:] != qi[:-1]])
            out[qi[first]] = ang[pi[first]]
        return np.clip(out, 0.0, 2 * math.pi)


@lru_cache(maxsize=256)
def _is_contour(role: str) -> bool:
    return any(k in role for k in _CONTOUR)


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
    seg = np.arange(len(a)).repeat(n)
    t = ranges(0, n) / n[seg]
    return np.vstack([a[seg] + (b[seg] - a[seg]) * t[:, None], loop[-1:]])


def _model_sides(loops_open: list, loops: list) -> list[float]:
    """Per loop, +1 when the model lies left of its direction, -1 when right: a probe just left
    of its longest edge, tested against every loop at once (even-odd rule)."""
    def rolled(ls: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every loop's points and, for each, the next one (the first after the last), at once."""
        pts = np.vstack(ls)
        size = np.array([len(l) for l in ls])
        nxt = np.arange(len(pts)) + 1
        nxt[size.cumsum() - 1] = size.cumsum() - size
        return pts, pts[nxt], np.arange(len(ls)).repeat(size)

    pts, nxt, loop = rolled(loops_open)
    seg = nxt - pts
    l2 = np.einsum("ij,ij->i", seg, seg)
    # Each loop's longest edge (its first, on ties).
    k = np.lexsort((np.arange(len(pts)), -l2, loop))
    k = k[np.concatenate([[True], loop[k][1:] != loop[k][:-1]])]
    ln = np.maximum(np.sqrt(l2[k]), 1e-12)
    nrm = np.column_stack([-seg[k, 1], seg[k, 0]]) / ln[:, None]
    probes = pts[k] + seg[k] / 2 + nrm * (1e-3 * np.maximum(1.0, ln))[:, None]
    a, b, _ = rolled(loops)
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
    g = (np.hypot(*(starts - prev).T) > D).nonzero()[0]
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


def _pairs(q: np.ndarray, p: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (query, point) pairs within r, sorted by query, with |q - p|^2 of each: the pairs
    PointGrid(p, _, r).pairs(q) finds, in the same arithmetic. For a few points by brute
    force, without the grid's two dozen numpy calls."""
    if len(q) * len(p) > _BRUTE:
        qi, pi = PointGrid(p, np.zeros(len(p)), r).pairs(q)
        o = qi.argsort(kind="stable")
        qi, pi = qi[o], pi[o]
        d = q[qi] - p[pi]
        return qi, pi, np.einsum("ij,ij->i", d, d)
    dx = q[:, 0, None] - p[None, :, 0]
    dy = q[:, 1, None] - p[None, :, 1]
    sq = dx * dx + dy * dy
    qi, pi = (sq <= r * r).nonzero()
    return qi, pi, sq[qi, pi]


class _Layer(NamedTuple):
    """What the search reads of a layer, made once per call: Python lists (see search)."""
    whole_rows: bool            # distances as whole rows (a small layer) or listed within D
    ex: np.ndarray | None       # endpoints' x and y, where rows or ties are measured
    ey: np.ndarray | None
    d_start: list               # distance from the start to each entry
    start_close: list           # entries within D of the start (nearest first if listed)
    close_at: list              # a large layer's entries within D of each endpoint, nearest
    close_e: list               # first: close_e[close_at[k]:close_at[k + 1]]
    nbrs: list                  # per endpoint, the endpoints within D (PointGrid's test)
    start_nb: list              # the same of the start
    matches: int                # pairs within D between different nodes
    mates: list                 # per node, (other node, twice its pairs with it)
    lonely: list                # per node, the gap it must cost (no entry ever free), else 0
    lb: float                   # their sum
    base: list                  # per entry, a gap's cost there (0 where a gap already is)
    ent: list                   # per node, its allowed entries: (2j,) or (2j, 2j + 1)
    succ: list                  # per node, its successors in the graph
    indeg: list                 # per node, its predecessors' count


def _layer(first: np.ndarray, last: np.ndarray, can_rev: np.ndarray, gap_cost: np.ndarray,
           src: np.ndarray, dst: np.ndarray, start_xy: np.ndarray, made0: np.ndarray,
           D: float) -> _Layer:
    """The search's view of n >= 1 paths: distances, pairs within D, bound, costs, graph."""
    n = len(first)
    ends = np.empty((2 * n, 2))          # endpoint 2i: first vertex of i, 2i+1: its last
    ends[0::2], ends[1::2] = first, last
    d_start = np.hypot(*(ends - start_xy).T)
    d_start_l = d_start.tolist()
    free = np.zeros(2 * n, bool)
    if len(made0):
        free[_pairs(ends, np.asarray(made0, float).reshape(-1, 2), D)[0]] = True
    # A small layer's distances are whole rows (from where the search stands to every entry,
    # made the first time it stands there: see candidates); a large layer's search walks the
    # entries within D of where it stands, nearest first, listed here (by np.hypot, as a row
    # gives it; the pairs are taken a hair wider than D so that none is missed), and measures
    # others only where costs tie.
    whole_rows = 2 * n <= _WHOLE_ROW
    close_at, close_e = [0] * (2 * n + 1), []
    ex = ey = None
    if n == 1:
        # One path: no pairs with others, its own never used (placing it ends the search).
        # The bound and the costs in plain Python: the values the arrays below would give.
        rev = bool(can_rev[0])
        free_l = free.tolist()
        gc_l = [float(gap_cost[0][0]), float(gap_cost[0][1]) if rev else math.inf]
        lonely_l = [0.0 if any((free_l[e] or d_start_l[e] <= D) and (rev or e == 0) for e in (0, 1))
                    else min(gc_l)]
        lb = lonely_l[0]
        base = [0.0 if free_l[e] else gc_l[e] for e in (0, 1)]
        start_nb = start_close = [e for e in (0, 1) if d_start_l[e] <= D]
        nbrs, matches, mates = [[], []], 0, [[]]
        ent = [(0, 1) if rev else (0,)]
    else:
        ex, ey = ends[:, 0].copy(), ends[:, 1].copy()
        allowed = np.ones((n, 2), bool)
        allowed[:, 1] = can_rev
        gc = np.where(allowed, gap_cost, np.inf)
        close_start = d_start <= D
        entry_ok = free | close_start
        start_nb = close_start.nonzero()[0]
        start_close = start_nb.tolist()
        qi, pi, sq = _pairs(ends, ends, D if whole_rows else D * (1 + 1e-9))
        if not whole_rows:
            o = np.lexsort((start_nb, d_start[start_nb]))
            start_close = start_nb[o].tolist()
            dist = np.hypot(ex[pi] - ex[qi], ey[pi] - ey[qi])
            c = (dist <= D).nonzero()[0]
            c = c[np.lexsort((pi[c], dist[c], qi[c]))]
            close_at = qi[c].searchsorted(np.arange(2 * n + 1)).tolist()
            close_e = pi[c].tolist()
        # The pairs within D as PointGrid finds them: a gap frees its ends' neighbourhoods;
        # pairs between different nodes are the matches left to make.
        nb = sq <= D * D
        qi, pi = qi[nb], pi[nb]
        nb_start = qi.searchsorted(np.arange(2 * n + 1)).tolist()
        pi_l = pi.tolist()
        nbrs = [pi_l[nb_start[k]:nb_start[k + 1]] for k in range(2 * n)]
        other = (qi >> 1) != (pi >> 1)
        entry_ok[qi[other]] = True
        matches = int(other.sum())
        # Per node, the other nodes it has pairs with and twice how many (what placing it
        # takes from the matches while they are unplaced).
        pair_key, pair_count = np.unique((qi[other] >> 1) * n + (pi[other] >> 1), return_counts=True)
        mates = [[] for _ in range(n)]
        for j, x, m in zip((pair_key // n).tolist(), (pair_key % n).tolist(), (2 * pair_count).tolist()):
            mates[j].append((x, m))
        # Static lower bound: nodes none of whose entries can ever be reached for free.
        lonely = ~(entry_ok.reshape(n, 2) & allowed).any(axis=1)
        lonely_cost = np.where(lonely, np.min(gc, axis=1), 0.0)
        lb = float(lonely_cost.sum())
        lonely_l = lonely_cost.tolist()
        start_nb = start_nb.tolist()
        base = np.where(free, 0.0, gc.reshape(-1)).tolist()
        ent = [(2 * j, 2 * j + 1) if r else (2 * j,) for j, r in enumerate(np.asarray(can_rev, bool).tolist())]
    if len(src):
        succ_order = src.argsort(kind="stable")
        s_start = src[succ_order].searchsorted(np.arange(n + 1)).tolist()
        d_sorted = dst[succ_order].tolist()
        succ = [d_sorted[s_start[i]:s_start[i + 1]] for i in range(n)]
        indeg = np.bincount(dst, minlength=n).tolist()
    else:
        succ, indeg = [[]] * n, [0] * n
    return _Layer(whole_rows, ex, ey, d_start_l, start_close, close_at, close_e, nbrs, start_nb,
                  matches, mates, lonely_l, lb, base, ent, succ, indeg)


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
    (whole_rows, ex, ey, d_start_l, start_close, close_at, close_e, nbrs, start_nb,
     matches, mates, lonely_l, lb, base, ent, succ, indeg) = _layer(
        first, last, can_rev, gap_cost, src, dst, start_xy, made0, D)

    # The search's state is Python ints and lists: a step touches a few entries, which plain
    # Python updates faster than a numpy call would. Entry e is node e >> 1 in orientation
    # e & 1. base: a gap's cost at each entry (0 where a gap already is near). is_av[e]: it
    # may come next (node unplaced and free of predecessors, orientation allowed); av holds
    # those as key[e], sorted, an int: on a large layer the rank of its gap cost among the
    # layer's, times 2n, plus e (by gap cost, then entry: see candidates); on a small one e
    # alone, its candidates reading base themselves (a gap made moves nothing).
    n2 = 2 * n
    rank = {v: i for i, v in enumerate(sorted(set(base) | {0.0}))}
    key = list(range(n2)) if whole_rows else [rank[b] * n2 + x for x, b in enumerate(base)]
    free_key = rank[0.0] * n2                   # + e: the key of an entry a gap has freed
    is_av = [False] * (2 * n)
    for j in range(n):
        if indeg[j] == 0:
            for x in ent[j]:
                is_av[x] = True
    av = sorted(key[x] for x in range(2 * n) if is_av[x])
    placed = [False] * n
    seq: list = []
    undo_log: list = []
    cur, cost = -1, 0.0
    rows: dict = {-1: d_start_l}
    step = [(e >> 1, bool(e & 1)) for e in range(2 * n)]       # what the order says of entry e

    def row(at: int) -> list:
        """A small layer's distances from exit `at` (-1: the start) to every entry, kept."""
        r = rows.get(at)
        if r is None:
            r = rows[at] = np.hypot(ex - ex[at], ey - ey[at]).tolist()
        return r

    def close(at: int) -> list:
        """A large layer's entries within D of exit `at` (-1: the start), nearest first."""
        return start_close if at < 0 else close_e[close_at[at]:close_at[at + 1]]

    def candidates(limit: int) -> list:
        """The first `limit` available entries by (cost, distance, node, orientation), as
        (cost, gap, entry): those within D of where the last path ended (no gap, no cost)
        nearest first, then the others by the cost of a gap there, distance and entry."""
        if not av:
            return []
        if whole_rows:
            r = row(cur)
            if len(av) == 1:
                e = av[0]
                return [(base[e], True, e) if r[e] > D else (0.0, False, e)]
            keys = [(base[e], r[e], e) if r[e] > D else (0.0, r[e], e) for e in av]
            if limit == 1:
                c, d, e = min(keys)
                return [(c, d > D, e)]
            keys.sort()
            return [(c, d > D, e) for c, d, e in keys[:limit]]
        out = []
        for e in close(cur):
            if is_av[e]:
                out.append((0.0, False, e))
                if len(out) == limit:
                    return out
        skip = {e for _, _, e in out}
        i, n_av = 0, len(av)
        while i < n_av:
            k = av[i] // n2 + 1                  # the next gap cost's rank
            j = bisect_left(av, k * n2, i)
            grp = [x % n2 for x in av[i:j]]
            b = base[grp[0]]
            if skip:
                grp = [e for e in grp if e not in skip]
            if len(grp) > 1:
                # Tied on cost: the nearest first (distances only where they decide).
                if cur < 0:
                    ds = [d_start_l[e] for e in grp]
                else:
                    g = np.array(grp)
                    ds = np.hypot(ex[g] - ex[cur], ey[g] - ey[cur]).tolist()
                grp = [e for _, e in sorted(zip(ds, grp))]
            for e in grp:
                out.append((b, True, e))
                if len(out) == limit:
                    return out
            i = j
        return out

    def apply(c: float, gap: bool, e: int) -> None:
        nonlocal cur, cost, lb, matches
        j = e >> 1
        placed[j] = True
        for x in ent[j]:
            is_av[x] = False
            del av[bisect_left(av, key[x])]
        for t in succ[j]:
            indeg[t] -= 1
            if indeg[t] == 0:
                for x in ent[t]:
                    is_av[x] = True
                    insort(av, key[x])
        bumped = None
        if gap:
            # A gap made: its ends' neighbourhoods are free from now on (what changed is kept
            # for the undo: no count of gaps needed).
            bumped = []
            for b in (nbrs[e], nbrs[cur] if cur >= 0 else start_nb):
                for x in b:
                    v = base[x]
                    if v:
                        bumped.append((x, v))
                        base[x] = 0.0
                        if not whole_rows:
                            if is_av[x]:
                                del av[bisect_left(av, key[x])]
                                insort(av, free_key + x)
                            key[x] = free_key + x
        lost = 0
        if matches > 0:             # else no unplaced pair is left to lose
            for x, m in mates[j]:
                if not placed[x]:
                    lost += m
        undo_log.append((j, cur, c, bumped, lost))
        matches -= lost
        lb -= lonely_l[j]
        cost += c
        cur = e ^ 1
        seq.append(step[e])

    def undo() -> None:
        # apply's steps undone in reverse order.
        nonlocal cur, cost, lb, matches
        j, cur_was, c, bumped, lost = undo_log.pop()
        if bumped:
            for x, v in bumped:
                base[x] = v
                if not whole_rows:
                    key[x] = rank[v] * n2 + x
                    if is_av[x]:
                        del av[bisect_left(av, free_key + x)]
                        insort(av, key[x])
        for t in succ[j]:
            if indeg[t] == 0:
                for x in ent[t]:
                    is_av[x] = False
                    del av[bisect_left(av, key[x])]
            indeg[t] += 1
        placed[j] = False
        for x in ent[j]:
            is_av[x] = True
            insort(av, key[x])
        matches += lost
        lb += lonely_l[j]
        cost -= c
        cur = cur_was
        seq.pop()

    def greedy_finish() -> tuple[float, list]:
        depth = 0
        while True:
            cands = candidates(1)
            if not cands:
                break
            apply(*cands[0])
            depth += 1
        if len(seq) < n:      # cannot happen with an acyclic graph; never hang or drop
            raise RuntimeError("order: constraint graph has a cycle after breaking")
        result = (cost, list(seq))
        for _ in range(depth):
            undo()
        return result

    def in_turn() -> tuple[float, list]:
        """The nodes forward in index order (the slicer's, for pieces numbered along their
        paths) as far as the graph allows, the lowest ready node each time, priced as apply
        would price them (without apply's bookkeeping: nothing here is searched from)."""
        deg = list(indeg)
        ready = [j for j in range(n) if deg[j] == 0]
        heapify(ready)
        freed: set = set()              # entries a gap made on the way has made free
        at, total, order = -1, cost, []     # (from the root's cost: the sums apply makes)
        for _ in range(n):
            j = heappop(ready)
            e = 2 * j
            # A gap exactly where the search's candidates would see one.
            gap = row(at)[e] > D if whole_rows else e not in close(at)
            if gap:
                total += 0.0 if e in freed else base[e]
                freed.update(nbrs[e])
                freed.update(nbrs[at] if at >= 0 else start_nb)
            at = e ^ 1
            order.append(step[e])
            for t in succ[j]:
                deg[t] -= 1
                if deg[t] == 0:
                    heappush(ready, t)
        return total, order

    g_cost, g_order = greedy_finish()
    best_cost, best_order = g_cost, g_order
    if n > 1 and best_cost > lb + 1e-9:
        # The slicer's order, kept where the graph allows, is often better than the greedy
        # start: the search then begins with the better bound.
        s_cost, s_order = in_turn()
        if s_cost < best_cost - 1e-9:
            best_cost, best_order = s_cost, s_order
    t0 = clock()
    expansions = 0
    complete = True
    most = max_expansions if max_expansions is not None else math.inf
    stack = [iter(candidates(branch))]          # per depth, the candidates not yet tried
    while stack:
        if best_cost <= 1e-12:
            break
        expansions += 1
        if expansions > most or \
                (expansions % 16 == 0 and clock() - t0 > budget_s):
            complete = False
            break
        nxt = next(stack[-1], None)
        if nxt is None:
            stack.pop()
            if stack:
                undo()
            continue
        c, gap, e = nxt
        if cost + c + lb - lonely_l[e >> 1] >= best_cost - 1e-9:
            continue
        apply(c, gap, e)
        if len(seq) == n:
            if cost < best_cost - 1e-9:
                best_cost, best_order = cost, list(seq)
            undo()
            continue
        if matches <= 0:
            # No exit/entry pair left to match: every further step is a gap; finish greedily.
            g, s = greedy_finish()
            if g < best_cost - 1e-9:
                best_cost, best_order = g, s
            undo()
            continue
        stack.append(iter(candidates(branch)))
    while undo_log:
        undo()
    return SearchResult(best_order, best_cost, g_cost, g_order, expansions, complete)
