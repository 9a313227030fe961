"""The height-constraint graph between a layer's pieces (Song et al., section 4).

A -> B when A and B interfere and A is lower: print A first. A pair whose two sides disagree
is decided by the larger height difference, and counted when the losing side would still
plough. Cycles (three mutually close pieces) are broken when no piece is free: the one whose
waiting costs least is released (the lowest on ties: the paper's lowest-first rule), and each
release is counted. A piece that must print before an untouched neighbour more than after one
goes before the untouched paths (early), with everything it waits on.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from . import interference
from .antialias import Params, PathSet, path_of_vertex
from .spatial import stable_order
from .split import _fixed_keys, _self_sums, interference_pairs


def constraint_edges(pieces: PathSet, params: Params, band: float, n_touched: int | None = None,
                     pre: dict | None = None, own_out: dict | None = None):
    """Edges A -> B (A lower: print A first) between the pieces, the number of piece pairs
    whose two sides disagree (2-cycles, decided by the larger height difference) and each
    edge's weight (how deep the plough would be if it were violated, mm). Pieces from index
    n_touched on are untouched (flat at the layer's Z): no edge joins two of them. pre: what
    split_all stashed (paired down to band): the pairs of these very pieces ("pairs"), or its
    last pass's pairs mapped onto them ("mapped", see _map_pairs); without either the pieces
    are paired here. own_out: given, own_out["self"] is what self_plough(pieces, ..., band)
    gives for the touched pieces, from the same pairs."""
    n = len(pieces)
    if pre is not None and "mapped" in pre:
        sv, sg, dz, qpos, npos = pre["mapped"]
    else:
        if pre is not None and "pairs" in pre:
            v, g, dz, _, t = pre["pairs"]
        else:
            e = interference.eps(params.w, params.tau, params.alpha_deg, pieces.h)
            own = interference.eps(params.w, params.tau, params.alpha_deg, 0.0)
            v, g, dz, _, t = interference_pairs(pieces, np.arange(n), params, e, own,
                                                keys=_fixed_keys(n, n_touched, same=own_out is None), wanted=band)
        path_of_v = path_of_vertex(pieces.off)
        sv, sg, qpos, npos = path_of_v[np.floor(v).astype(np.int64)], path_of_v[g], v, g + t
    if own_out is not None:
        own_out["self"] = _self_sums(n, sv, sg, qpos, npos, dz, band)
    if n == 0 or len(sv) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0, np.zeros(0)
    ok = (sv != sg) & (np.abs(dz) > band)
    sv, sg, dz = sv[ok], sg[ok], dz[ok]
    lo = np.where(dz > 0, sv, sg)
    hi = np.where(dz > 0, sg, sv)
    wgt = np.abs(dz)
    key = lo * n + hi
    if len(key) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0, np.zeros(0)
    o = stable_order(key, n * n)
    ks = key[o]
    head = np.concatenate([[True], ks[1:] != ks[:-1]])
    uk = ks[head]
    wmax = np.maximum.reduceat(wgt[o], head.nonzero()[0])
    a, b = uk // n, uk % n
    rev = b * n + a
    j = np.minimum(uk.searchsorted(rev), len(uk) - 1)
    has_rev = uk[j] == rev
    w_rev = np.where(has_rev, wmax[j], 0.0)
    win = (wmax > w_rev) | ((wmax == w_rev) & (a < b))
    # A pair whose two sides disagree is a 2-cycle; it matters only when the losing side would
    # still plough by more than the tolerance (2 x band).
    conflicts = int((has_rev & (a < b) & (np.minimum(wmax, w_rev) > 2 * band)).sum())
    return a[win], b[win], conflicts, wmax[win]


def break_cycles(n: int, src: np.ndarray, dst: np.ndarray, height: np.ndarray | Callable[[], np.ndarray],
                 weight: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Kahn's algorithm; when every remaining subpath waits on another (a cycle), release one:
    the one whose waiting costs least (the smallest deepest plough among its remaining
    incoming edges), the lowest on ties (the paper's lowest-first rule). Its remaining incoming
    edges are dropped. Returns the acyclic edges and the number of releases. Deterministic,
    O(n log n + m) per release, never loops forever. height may be a function making the
    heights, called at the first release (most layers have none)."""
    if len(src) == 0:
        return src, dst, 0
    w = np.ones(len(src)) if weight is None else np.asarray(weight, float)
    indeg = np.bincount(dst, minlength=n).astype(np.int64)
    order = stable_order(src, n)
    d_sorted = dst[order]
    start = src[order].searchsorted(np.arange(n + 1))
    alive = np.ones(len(src), bool)
    done = np.zeros(n, bool)
    ready = [int(i) for i in (indeg == 0).nonzero()[0]]
    released = 0
    left = n
    while left:
        if not ready:
            live = alive & ~done[src]
            wmax = np.zeros(n)
            np.maximum.at(wmax, dst[live], w[live])
            cand = (~done).nonzero()[0]
            if callable(height):
                height = height()
            j = int(cand[np.lexsort((cand, height[cand], wmax[cand]))[0]])
            alive[live & (dst == j)] = False
            indeg[j] = 0
            released += 1
            ready.append(j)
        j = ready.pop()
        if done[j]:
            continue
        done[j] = True
        left -= 1
        for k in range(start[j], start[j + 1]):
            e = order[k]
            if alive[e]:
                t = int(d_sorted[k])
                indeg[t] -= 1
                if indeg[t] == 0 and not done[t]:
                    ready.append(t)
    return src[alive], dst[alive], released


def sccs(n: int, src: np.ndarray, dst: np.ndarray) -> list[list[int]]:
    """Strongly connected components with more than one node (iterative Tarjan)."""
    adj: list[list[int]] = [[] for _ in range(n)]
    for a, b in zip(src.tolist(), dst.tolist()):
        adj[a].append(b)
    index = [-1] * n
    low = [0] * n
    on = [False] * n
    stack: list[int] = []
    out: list[list[int]] = []
    counter = 0
    for root in range(n):
        if index[root] >= 0:
            continue
        work = [(root, 0)]
        while work:
            v, i = work.pop()
            if i == 0:
                index[v] = low[v] = counter
                counter += 1
                stack.append(v)
                on[v] = True
            if i < len(adj[v]):
                work.append((v, i + 1))
                w = adj[v][i]
                if index[w] < 0:
                    work.append((w, 0))
                elif on[w]:
                    low[v] = min(low[v], index[w])
                continue
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on[w] = False
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
            if work:
                u = work[-1][0]
                low[u] = min(low[u], low[v])
    return out


def _early_pieces(nT: int, src: np.ndarray, dst: np.ndarray, w: np.ndarray, tol: float) -> tuple[np.ndarray, int]:
    """Touched pieces (index < nT) that must print before an untouched path (edge piece ->
    untouched), unless being late matters more (a heavier edge untouched -> piece). Also the
    number of pieces caught both ways beyond the tolerance."""
    before = np.zeros(nT)
    after = np.zeros(nT)
    m = (src < nT) & (dst >= nT)
    np.maximum.at(before, src[m], w[m])
    m = (src >= nT) & (dst < nT)
    np.maximum.at(after, dst[m], w[m])
    early = before > after
    clash = int(((before > tol) & (after > tol)).sum())
    return early, clash


def _close_early(early: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Everything an early piece waits on is early too."""
    early = early.copy()
    while True:
        need = np.zeros(len(early), bool)
        m = early[dst] & ~early[src]
        if not m.any():
            return early
        need[src[m]] = True
        early |= need
