"""core.seams.search against the implementation it replaced (copied below, verbatim but for
its names and the start from the slicer's order added since: our own code, commit 6137357):
the same input gives the same SearchResult in every
field (order, cost and greedy cost bit for bit, greedy order, expansions, complete), on drawn
layers small (whole distance rows, brute-force pairs) and large (the grid, the lists of
entries within D), with distances that tie and land exactly on D."""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
from hypothesis import given, settings, strategies as st

from sublayer.core import seams
from sublayer.core.seams import SearchResult
from sublayer.core.spatial import PointGrid


# ---- the search as it was (core/seams.py at 6137357) -----------------------------------------

def _ref_first_by(c: np.ndarray, d: np.ndarray, nodes: np.ndarray, limit: int) -> np.ndarray:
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


def _search_before(first: np.ndarray, last: np.ndarray, can_rev: np.ndarray, gap_cost: np.ndarray,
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
        take = _ref_first_by(ck, dk, k >> 1, limit)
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
    if n > 1:
        # (Added with the search's start from the slicer's order: the nodes forward in index
        # order, the lowest ready one each time, when that beats the greedy start.)
        cost0, lb0 = st["cost"], st["lb"]
        deg = list(indeg)
        for _ in range(n):
            j = min(x for x in range(n) if deg[x] == 0 and not placed[x])
            cur = st["cur"]
            d, close = (d_start, close_start) if cur < 0 else row(cur)
            apply(0.0 if close[2 * j] else float(base_g[2 * j]), float(d[2 * j]), j, 0)
            for t in succ[j]:
                deg[t] -= 1
        s_cost, s_order = st["cost"], list(st["seq"])
        for _ in range(n):
            undo()
        st["cost"], st["lb"] = cost0, lb0
        if s_cost < best_cost - 1e-9:
            best_cost, best_order = s_cost, s_order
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


# ---- drawn layers ----------------------------------------------------------------------------

@st.composite
def layers(draw, n_max: int = 14, n_min: int = 1):
    """A layer as the search takes it: n paths, acyclic edges, reversible ones, gap costs (from
    a few values, so that costs tie), gaps already made, a start; ends either anywhere or on a
    grid of D / 2 (distances tie and fall on D itself)."""
    n = draw(st.integers(n_min, n_max))
    D = draw(st.sampled_from([1.6, 2.0, 0.8]))
    seed = draw(st.integers(0, 2 ** 32 - 1))
    rng = np.random.default_rng(seed)
    on_grid = draw(st.booleans())
    span = draw(st.sampled_from([2.0, 6.0, 20.0])) * math.sqrt(n)
    if on_grid:
        pts = rng.integers(0, max(2, int(span / (D / 2))), (n, 4)) * (D / 2)
    else:
        pts = rng.uniform(0, span, (n, 4))
    first, last = pts[:, :2].copy(), pts[:, 2:].copy()
    can_rev = rng.random(n) < draw(st.sampled_from([0.0, 0.5, 1.0]))
    if draw(st.booleans()):
        gap_cost = rng.choice([1.25, 1.5, 2.0], (n, 2))
    else:
        gap_cost = 1 + rng.random((n, 2))
    # Edges from a random order of the nodes to later ones: acyclic; some given twice.
    perm = rng.permutation(n)
    m = draw(st.integers(0, 3 * n))
    u, v = rng.integers(0, n, m), rng.integers(0, n, m)
    keep = u != v
    u, v = u[keep], v[keep]
    a, b = np.minimum(u, v), np.maximum(u, v)
    src, dst = perm[a].astype(np.int64), perm[b].astype(np.int64)
    if len(src) and draw(st.booleans()):
        src, dst = np.concatenate([src, src[:2]]), np.concatenate([dst, dst[:2]])
    k = draw(st.integers(0, 6))
    made0 = np.vstack([pts[rng.integers(0, n, k), :2], rng.uniform(0, span, (k, 2))]) if k else np.zeros((0, 2))
    start = first[0] + (D if on_grid else 0.3) if draw(st.booleans()) else rng.uniform(0, span, 2)
    max_exp = draw(st.sampled_from([None, 1, 2, 5, 40, 300]))
    branch = draw(st.sampled_from([3, 3, 1, 2, 5]))
    return first, last, can_rev, gap_cost, src, dst, start, made0, D, max_exp, branch


def _both(case, budget_s: float = 1e9) -> tuple[SearchResult, SearchResult]:
    first, last, can_rev, gap_cost, src, dst, start, made0, D, max_exp, branch = case
    args = (first, last, can_rev, gap_cost, src, dst, start, made0, D, budget_s)
    if max_exp is None and budget_s >= 1e9:
        max_exp = 2000              # a bound: the reference is slow on a tree left whole
    new = seams.search(*args, max_expansions=max_exp, branch=branch)
    old = _search_before(*args, max_expansions=max_exp, branch=branch)
    return new, old


def _same(new: SearchResult, old: SearchResult) -> None:
    assert new.order == old.order
    assert new.greedy_order == old.greedy_order
    assert new.expansions == old.expansions
    assert new.complete == old.complete
    # Bit for bit: the costs are sums taken in the same order.
    assert new.cost == old.cost and new.greedy_cost == old.greedy_cost
    assert type(new.cost) is float and type(new.greedy_cost) is float
    assert all(type(j) is int and type(r) is bool for j, r in new.order + new.greedy_order)


@settings(max_examples=250, deadline=None)
@given(layers())
def test_search_is_the_search_it_replaced_on_small_layers(case):
    _same(*_both(case))


@settings(max_examples=150, deadline=None)
@given(layers(n_max=1))
def test_search_is_the_search_it_replaced_on_single_paths(case):
    """One path (most layers' only touched piece): its one or two ways in, without pairs."""
    _same(*_both(case))


@settings(max_examples=25, deadline=None)
@given(layers(n_min=70, n_max=110))
def test_search_is_the_search_it_replaced_on_large_layers(case):
    """Past whole rows and brute-force pairs: the grid, the entries within D listed per
    endpoint, distances measured only where costs tie."""
    assert 2 * 70 > seams._WHOLE_ROW and (2 * 70) ** 2 > seams._BRUTE
    _same(*_both(case))


@settings(max_examples=40, deadline=None)
@given(layers(n_max=30), st.integers(1, 40))
def test_search_reads_the_clock_as_it_did(case, budget_ticks):
    """The clock is a safety net read every 16 expansions: with a clock that ticks once a
    reading, the search stops where the old one did."""
    def ticking():
        t = iter(range(10 ** 6))
        return lambda: float(next(t))
    first, last, can_rev, gap_cost, src, dst, start, made0, D, _, branch = case
    args = (first, last, can_rev, gap_cost, src, dst, start, made0, D, float(budget_ticks))
    _same(seams.search(*args, clock=ticking(), branch=branch),
          _search_before(*args, clock=ticking(), branch=branch))


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 90), st.integers(0, 40), st.sampled_from([1.6, 2.0, 0.8]), st.integers(0, 2 ** 32 - 1),
       st.booleans())
def test_pairs_are_the_grids(n_q, n_p, r, seed, on_grid):
    """_pairs finds what PointGrid.pairs finds, with |q - p|^2 as it computes it, by brute
    force and by the grid: also at distances exactly r (points on a grid of r / 2)."""
    rng = np.random.default_rng(seed)
    if on_grid:
        q = rng.integers(0, 12, (n_q, 2)) * (r / 2)
        p = rng.integers(0, 12, (n_p, 2)) * (r / 2)
    else:
        q, p = rng.uniform(0, 10, (n_q, 2)), rng.uniform(0, 10, (n_p, 2))
    qi, pi = PointGrid(p, np.zeros(n_p), r).pairs(q)
    want = sorted(zip(qi.tolist(), pi.tolist()))
    old = seams._BRUTE
    try:
        for brute in (10 ** 9, 0):
            seams._BRUTE = brute
            gi, gp, sq = seams._pairs(q, p, r)
            assert sorted(zip(gi.tolist(), gp.tolist())) == want
            assert gi.tolist() == sorted(gi.tolist())
            d = q[gi] - p[gp]
            assert np.array_equal(sq, np.einsum("ij,ij->i", d, d))
    finally:
        seams._BRUTE = old


def test_a_single_path_takes_its_cheaper_way_in():
    # Reversible, its last vertex by the start: entered reversed, no gap, nothing to search.
    res = seams.search(np.array([[10.0, 0]]), np.array([[0.5, 0]]), np.array([True]), np.ones((1, 2)),
                       np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(2), np.zeros((0, 2)), 1.6, 1.0)
    assert res.order == [(0, True)] and res.cost == 0.0 and res.expansions == 0 and res.complete
    # Not reversible: a gap at its first vertex, costing its forward cost.
    res = seams.search(np.array([[10.0, 0]]), np.array([[0.5, 0]]), np.array([False]), np.array([[1.5, 1.2]]),
                       np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(2), np.zeros((0, 2)), 1.6, 1.0)
    assert res.order == [(0, False)] and res.cost == 1.5 and res.greedy_cost == 1.5
    assert (res.expansions, res.complete) == (2, True)
