"""Interference-free ordering of a layer's anti-aliased paths (Song et al., section 4).

1. Interference and splitting (core/split.py): touched paths closer than eps = (tau + w)/2 +
   h cot(alpha) interfere; a path is cut where its height order against a neighbour flips
   (paper, fig. 14) and where it would plough itself.
2. Height-constraint graph (core/graph.py): A -> B when A and B interfere and A is lower.
   Cycles are broken by the lowest-first rule and counted.
3. Seams (section 4.2, core/seams.py): among the topological orders, minimise the cost of
   gaps: 0 when the next subpath starts within seam_distance*w of where the last ended,
   otherwise 1 + theta/(2 pi), theta the angle opening to the outside of the layer's contour
   there, and nothing for a gap where a gap already is. Branch and bound (prune on cost + lower
   bound >= best, and finish greedily once no remaining exit/entry pair matches), anytime from
   the better of a greedy start and the slicer's order (as far as the graph allows), bounded
   by order.max_expansions. Infill may be reversed; perimeters only with
   order.reverse_perimeters.
4. A last resort (core/lift.py) replays the pieces of the ordered layer with the checker and
   raises what would still plough.

Untouched paths print first, in their source order, as source lines; the touched subpaths follow
as rewritten paths reached by the writer's own travels. Work is done per block: between object
markers (M486 / EXCLUDE_OBJECT / "; printing object"), so a cancelled object stays cancelled,
and between tool changes, filament changes, pauses, flow factors and new frames (T<n>,
ACTIVATE_EXTRUDER, SYNC_EXTRUDER_MOTION, M600, M601, M0, M1, M25, M125, M221, M200, G92 X/Y/Z,
M206, M218, SET_GCODE_OFFSET), so no path moves across one. An untouched path within reach of a
path worked on in an earlier block is worked on too: it prints after that block whatever the
order, and only a rewritten path can be lifted.
"""
from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import emit, interference, lift
from .antialias import Params, PathSet, path_of_vertex
from .gcode import ARC, MOVE, Program
from .graph import _close_early, _early_pieces, break_cycles, constraint_edges
from .seams import Contour, SearchResult, search, seam_count
from .spatial import PointGrid, sample_segments
from .split import _head, _pieces, _turnable, _whole, reversible, split_all

DEFAULTS = {"enabled": True, "time_budget": 100, "seam_distance": 4.0,
            "reverse_perimeters": False, "plough_tolerance": 0.02, "min_piece": 2.0,
            "split_depth": 0.02, "max_expansions": 600}
_OBJECT_MARK = re.compile(r"^\s*(M486\b|EXCLUDE_OBJECT_(START|END)\b|;\s*(printing object|stop printing object))",
                          re.I)
# What a path must never be moved across: a tool change (it would print with the other tool;
# Tx, Tc and T? are Prusa's MMU selects, ACTIVATE_EXTRUDER and SYNC_EXTRUDER_MOTION Klipper's),
# a filament change or pause (M600, M601, M0, M1, M25, M125), a flow factor or filament
# diameter (M221, M200), a new frame (G92 with X, Y or Z; M206, M218, Klipper's
# SET_GCODE_OFFSET). Line numbers and checksums may come with them.
_BARRIER_CODE = (r"[ \t]*(?:n-?\d+[ \t]*)?(?:t(?:\d|[xc?])|m(?:600|601|0|1|25|125|221|200|206|218)(?![\d.])"
                 r"|g92(?![\d.])[^;\n]*[xyz]|(?:activate_extruder|sync_extruder_motion|set_gcode_offset)\b)")
_BARRIER = re.compile("^" + _BARRIER_CODE, re.I)
# The same at any line start of a layer's lower-cased text, "\n" before it: one quick look.
_BARRIER_IN = re.compile("\n" + _BARRIER_CODE)


@dataclass
class Split:
    """Subpaths of the touched paths: vertex ranges [v0, v1] (inclusive) of the PathSet."""

    parent: np.ndarray      # (n,) path of the PathSet
    v0: np.ndarray
    v1: np.ndarray


def _blocks(program: Program, a: int, b: int) -> list[tuple[int, int]]:
    """Lines [a, b) in the blocks the ordering works on one by one: cut at every object mark (so
    a cancelled object stays cancelled) and every barrier (_BARRIER)."""
    # Every object mark has one of these words (ASCII text: as the pattern's case-folding
    # sees it), and a barrier is found by one multi-line search: one look over the layer's text
    # rules most layers out before the line-by-line match.
    text = "\n".join(program.lines[a:b])
    if text.isascii():
        low = text.lower()
        if "m486" not in low and "exclude_object_" not in low and "printing object" not in low \
                and _BARRIER_IN.search("\n" + low) is None:
            return [(a, b)] if b > a else []
    marks = [i for i in range(a, b) if _OBJECT_MARK.match(program.lines[i]) or _BARRIER.match(program.lines[i])]
    cuts = [a] + [m for m in marks if m > a] + [b]
    return [(cuts[i], cuts[i + 1]) for i in range(len(cuts) - 1) if cuts[i + 1] > cuts[i]]


def _subset(ps: PathSet, sp: Split, order: list) -> PathSet:
    """A PathSet of the ordered subpaths, reversed where the order says so."""
    par = np.asarray([int(sp.parent[j]) for j, _ in order], np.int64)
    if not order:
        return PathSet(ps.z, ps.h, par, par, np.zeros(1, np.int64), np.zeros((0, 3)), np.zeros(0),
                       np.zeros(0), np.zeros(0), np.zeros(0, bool), [], {})
    # Every subpath's vertex indices at once: forward v0 + i, reversed v1 - i; reversed, the
    # segment ending at local vertex i >= 1 is the one that ended at v1 + 1 - i (its e and f),
    # and the first vertex takes the feed of the last segment.
    jj = np.asarray([j for j, _ in order], np.int64)
    rv = np.asarray([bool(r) for _, r in order], bool)
    v0, v1 = np.asarray(sp.v0, np.int64)[jj], np.asarray(sp.v1, np.int64)[jj]
    size = v1 - v0 + 1
    off = np.concatenate([[0], size.cumsum()]).astype(np.int64)
    k = np.arange(len(order)).repeat(size)
    i = np.arange(int(off[-1])) - off[:-1][k]
    r = rv[k]
    idx = np.where(r, v1[k] - i, v0[k] + i)
    seg = np.where(r, np.where(i == 0, v1[k], v1[k] + 1 - i), idx)
    e = ps.e[seg]
    e[off[:-1]] = 0.0
    return PathSet(ps.z, ps.h, ps.line_start[par], ps.line_stop[par], off, ps.xyz[idx], ps.delta[idx], e,
                   ps.f[seg], np.ones(len(order), bool), [ps.role[p] for p in par.tolist()], {})


def _cfg(order_cfg: dict | None) -> dict:
    c = dict(DEFAULTS)
    c.update(order_cfg or {})
    return c


def order_layer(program: Program, a: int, b: int, ps: PathSet, params: Params,
                order_cfg: dict | None = None, clock: Callable[[], float] = time.perf_counter
                ) -> tuple[emit.Plan, dict]:
    """Plan for lines [a, b): untouched paths in place, then the touched ones split and ordered.

    Stats: subpaths, cycles_broken, seams_before, seams_after (ints), plus seams_greedy,
    edges and expansions for the benchmarks.
    """
    t_start = clock()
    cfg = _cfg(order_cfg)
    D = float(cfg["seam_distance"]) * params.w
    band = float(cfg["plough_tolerance"]) / 2.0
    budget = float(cfg["time_budget"]) / 1000.0
    deadline_share = 3 * budget      # safety net only: the expansion count decides
    touched = ps.touched.nonzero()[0]
    stats = {"subpaths": 0, "cycles_broken": 0, "seams_before": 0, "seams_after": 0,
             "seams_greedy": 0, "edges": 0, "expansions": 0}
    if len(touched) == 0:
        return emit.in_place_plan(ps, a, b), stats
    first_v = ps.xyz[ps.off[:-1], :2]
    last_v = ps.xyz[np.maximum(ps.off[1:] - 1, 0), :2]
    ps0 = ps          # the contour is the layer's as the slicer made it, paths unturned
    stats["reversed"] = 0
    items: list = []
    blocks = _blocks(program, a, b)
    paths_in = [((ps.line_start >= s) & (ps.line_start < t)).nonzero()[0] for s, t in blocks]
    reach = interference.eps(params.w, params.tau, params.alpha_deg, ps.h) + params.w
    touch = _with_later_neighbours(ps, paths_in, reach)
    n_blocks_with = sum(1 for pin in paths_in if touch[pin].any())
    sub_ps_parts: list = []
    for (s, t), pin in zip(blocks, paths_in):
        tin = pin[touch[pin]]
        start_xy = program.start_xyz[s, :2]
        if len(tin) == 0:
            items.append(("src", s, t))
            continue
        # Seams of the slicer's own order.
        # (Only the count is kept: the gap costs do not change it.)
        nb, _ = seam_count(first_v[pin], last_v[pin], np.zeros(len(pin)), start_xy, D)
        stats["seams_before"] += nb
        ext = program.extruding[s:t].nonzero()[0]
        ins = s + int(ext[-1]) + 1 if len(ext) else t
        src_items, here = _kept_spans(program, ps, tin, s, ins)
        # Split only where either order would plough by more than the tolerance (against
        # touched and untouched neighbours); order by anything beyond half of it.
        un = pin[~touch[pin]]
        near = _near_paths(ps, tin, un, reach)
        stash: dict = {}
        # A path that ploughs itself only one way round (a zigzag going downhill) is turned round
        # before any splitting: one reversal instead of a cut per line.
        runs = split_all(ps, tin, params, max(2 * band, float(cfg["split_depth"])), fixed=near,
                         min_len=float(cfg["min_piece"]) * params.w, graph_band=band, stash=stash,
                         orient_as=(_turnable(ps, tin, bool(cfg["reverse_perimeters"])), band))
        ps = stash.pop("ps", ps)
        stats["reversed"] += stash.pop("reversed", 0)
        nT = len(runs)
        own_sp: dict = {}
        allp = stash["pieces"] if "pieces" in stash else _pieces(ps, runs + _whole(ps, near))[0]
        src_e, dst_e, conflicts, wts = constraint_edges(allp, params, band, nT, pre=stash, own_out=own_sp)
        pieces = _head(allp, nT)
        # Untouched paths print as the slicer put them; a touched piece lower than one of them
        # goes before them all (with everything it waits on), the rest after.
        early, clash = _early_pieces(nT, src_e, dst_e, wts, 2 * band)
        inner = (src_e < nT) & (dst_e < nT)
        src_e, dst_e, wts = src_e[inner], dst_e[inner], wts[inner]
        parent = np.asarray([r[0] for r in runs], np.int64)
        def height(pieces=pieces):
            cnt = pieces.off[1:] - pieces.off[:-1]
            return np.add.reduceat(pieces.xyz[:, 2], pieces.off[:-1]) / np.maximum(cnt, 1)
        src_e, dst_e, released = break_cycles(len(pieces), src_e, dst_e, height, wts)
        early = _close_early(early, src_e, dst_e)
        sp = Split(parent, pieces.off[:-1], pieces.off[1:] - 1)
        stats["cycles_broken"] += conflicts + released + clash
        stats["edges"] += int(len(src_e))
        stats["subpaths"] += int(len(sp.v0))
        first = pieces.xyz[sp.v0, :2]
        last = pieces.xyz[sp.v1, :2]
        can_rev = np.array([reversible(ps.role[p] if p < len(ps.role) else "", bool(cfg["reverse_perimeters"]))
                            for p in sp.parent.tolist()], bool)
        # The search may turn a piece round only where that does not make it plough itself.
        if can_rev.any():
            f_sp, b_sp = (x[:nT] for x in own_sp["self"])
            can_rev &= b_sp <= f_sp + 1e-9
        made0 = np.concatenate([first_v[un], last_v[un]]) if len(un) else np.zeros((0, 2))
        # The early group starts where the block's first extrusion would.
        fe = s + int(ext[0]) if len(ext) else s
        early_here = program.start_xyz[fe, :2]
        ends = np.concatenate([first, last])        # each piece's entry forward, then reversed
        need = _gap_costs_needed(ends, can_rev, early, ((early_here, np.zeros((0, 2))), (here, made0)), D)
        theta = np.full(len(ends), 2 * math.pi)
        if need.any():
            theta[need] = Contour(ps0, params.w, near=ends[need]).theta(ends[need])
        gap_cost = np.column_stack([1 + theta[:len(first)] / (2 * math.pi), 1 + theta[len(first):] / (2 * math.pi)])
        # The search is bounded by a count of expansions, so the same input gives the same
        # order offline and live; the clock (what the budget has left) is only a safety net.
        share = max(0.0, deadline_share - (clock() - t_start)) / max(1, n_blocks_with)
        n_exp = int(cfg["max_expansions"]) // max(1, n_blocks_with)
        g_early, g_late = (
            _search_group(members, first, last, can_rev, gap_cost, src_e, dst_e, start_pt, made, D,
                          share * len(members) / len(pieces), max(1, n_exp * len(members) // len(pieces)), clock)
            for members, start_pt, made in ((early.nonzero()[0], early_here, np.zeros((0, 2))),
                                            ((~early).nonzero()[0], here, made0)))
        res = SearchResult(g_early.order + g_late.order, g_early.cost + g_late.cost,
                           g_early.greedy_cost + g_late.greedy_cost,
                           g_early.greedy_order + g_late.greedy_order,
                           g_early.expansions + g_late.expansions, g_early.complete and g_late.complete)
        stats["expansions"] += res.expansions
        stats["early"] = stats.get("early", 0) + len(g_early.order)
        # Seams of the whole block: untouched in order, then the subpaths.
        seam_ends = (first_v[un], last_v[un], first, last, start_xy, D)
        after = _seams_of(res.order, *seam_ends)
        stats["seams_after"] += after
        stats["seams_greedy"] += after if res.greedy_order == res.order else _seams_of(res.greedy_order, *seam_ends)
        base = sum(len(x) for x in sub_ps_parts)
        part = _subset(pieces, Split(np.arange(len(pieces)), sp.v0, sp.v1), res.order)
        sub_ps_parts.append(part)
        items.extend(_interleave(src_items, fe, base, len(g_early.order), len(part)))
        if t > ins:
            items.append(("src", ins, t))
    paths = _concat(ps, sub_ps_parts)
    # What the order could not settle is lifted: the output never ploughs.
    stats.update(lift.lift_ploughs(program, items, paths, params, float(cfg["plough_tolerance"])))
    return emit.Plan(items, paths), stats


def _kept_spans(program: Program, ps: PathSet, tin: np.ndarray, s: int, ins: int) -> tuple[list, np.ndarray]:
    """The source spans of lines [s, ins) without the touched paths tin, and where the printer
    is after them (after their last move). The touched paths go after the block's last
    extrusion (ins), where the source is never retracted."""
    src_items: list = []
    cur = s
    kept = np.ones(ins - s, bool)
    for p in tin.tolist():
        ls, lt = int(ps.line_start[p]), int(ps.line_stop[p])
        if ls > cur:
            src_items.append(("src", cur, ls))
        cur = lt
        kept[ls - s:lt - s] = False
    if ins > cur:
        src_items.append(("src", cur, ins))
    kind = program.kind[s:ins]
    moves = (kept & ((kind == MOVE) | (kind == ARC))).nonzero()[0]
    here = program.xyz[s + int(moves[-1]), :2] if len(moves) else program.start_xyz[s, :2]
    return src_items, here


def _search_group(members: np.ndarray, first: np.ndarray, last: np.ndarray, can_rev: np.ndarray,
                  gap_cost: np.ndarray, src_e: np.ndarray, dst_e: np.ndarray, start_pt: np.ndarray,
                  made: np.ndarray, D: float, budget_s: float, max_expansions: int,
                  clock: Callable[[], float]) -> SearchResult:
    """The seam search over pieces `members` (and the edges among them), numbered as among all."""
    if len(members) == 0:
        return SearchResult([], 0.0, 0.0, [], 0, True)
    local = -np.ones(len(first), np.int64)
    local[members] = np.arange(len(members))
    m = (local[src_e] >= 0) & (local[dst_e] >= 0)
    r = search(first[members], last[members], can_rev[members], gap_cost[members],
               local[src_e[m]], local[dst_e[m]], start_pt, made, D, budget_s, clock=clock,
               max_expansions=max_expansions)

    def glob(order: list) -> list:
        return [(int(members[j]), rv) for j, rv in order]
    return SearchResult(glob(r.order), r.cost, r.greedy_cost, glob(r.greedy_order), r.expansions, r.complete)


def _seams_of(order: list, first_un: np.ndarray, last_un: np.ndarray, first: np.ndarray, last: np.ndarray,
              start_xy: np.ndarray, D: float) -> int:
    """Seams of a block printed as its untouched paths in order, then the pieces in `order`."""
    jj = np.fromiter((j for j, _ in order), np.int64, len(order))
    rr = np.fromiter((bool(r) for _, r in order), bool, len(order))[:, None]
    fs = np.concatenate([first_un, np.where(rr, last[jj], first[jj])])
    ls = np.concatenate([last_un, np.where(rr, first[jj], last[jj])])
    return seam_count(fs, ls, np.zeros(len(fs)), start_xy, D)[0]


def _interleave(src_items: list, fe: int, base: int, n_early: int, n_part: int) -> list:
    """A block's items: its source spans, the early pieces (base .. base + n_early - 1) just
    before its first extrusion, line fe (the source is at the layer's Z and unretracted there),
    and the rest of its n_part pieces after its last."""
    items: list = []
    left = n_early                  # early pieces not yet placed
    for it in src_items:
        if left and it[1] <= fe < it[2]:
            if fe > it[1]:
                items.append(("src", it[1], fe))
            items.extend(("path", base + k, True) for k in range(left))
            left = 0
            if it[2] > fe:
                items.append(("src", fe, it[2]))
        else:
            if left and it[1] > fe:
                items.extend(("path", base + k, True) for k in range(left))
                left = 0
            items.append(it)
    items.extend(("path", base + k, True) for k in range(left))
    items.extend(("path", base + k, True) for k in range(n_early, n_part))
    return items


def _with_later_neighbours(ps: PathSet, paths_in: list, r: float) -> np.ndarray:
    """ps.touched, and every untouched path of a block within r of a path worked on in an
    earlier block. No order can put such a path before the other (a block is a tool, an object),
    and only a rewritten path can be lifted over what it would plough: it is worked on too (its
    heights stay the layer's unless the lift raises them).

    Paths are compared along their segments, not at their vertices (a flat run is one long
    segment): samples every r/4, paired within r + r/4, which finds every pair of paths within
    r (and a few a little farther)."""
    touch = ps.touched.copy()
    if len(paths_in) < 2:
        return touch
    step = r / 4
    path_of_v = path_of_vertex(ps.off)
    v = np.arange(len(path_of_v))
    seg = v[:-1][path_of_v[1:] == path_of_v[:-1]]
    pts, k = sample_segments(ps.xyz[seg, :2], ps.xyz[seg + 1, :2], step)
    lone = (ps.off[1:] - ps.off[:-1]) == 1                  # a path of one vertex
    pts = np.concatenate([pts, ps.xyz[ps.off[:-1][lone], :2]])
    path = np.concatenate([path_of_v[seg][k], lone.nonzero()[0]])
    done = np.zeros(0, np.int64)
    for pin in paths_in:
        touch[_near_points(pts, path, len(ps), done, pin[~touch[pin]], r + step)] = True
        done = np.concatenate([done, pin[touch[pin]]])
    return touch


def _near_paths(ps: PathSet, touched: np.ndarray, others: np.ndarray, r: float) -> np.ndarray:
    """The paths among `others` with a vertex within r of a vertex of `touched`: the only
    untouched neighbours the graph needs."""
    return _near_points(ps.xyz[:, :2], path_of_vertex(ps.off), len(ps), touched, others, r)


def _near_points(xy: np.ndarray, path: np.ndarray, n_paths: int, touched: np.ndarray, others: np.ndarray,
                 r: float) -> np.ndarray:
    """The paths among `others` with a point within r of a point of `touched` (xy: points, path:
    the path of each)."""
    if len(others) == 0 or len(touched) == 0:
        return np.zeros(0, np.int64)
    is_t = np.zeros(n_paths, bool)
    is_t[touched] = True
    is_o = np.zeros(n_paths, bool)
    is_o[others] = True
    tv = is_t[path]
    ov = is_o[path].nonzero()[0]
    if not tv.any() or len(ov) == 0:
        return np.zeros(0, np.int64)
    txy, oxy = xy[tv], xy[ov]
    hit = np.zeros(n_paths, bool)
    # A point sharing a cell r/sqrt(2) wide with a touched one is within r of it: most near
    # paths are told so, and only the others' points are paired.
    c = r / math.sqrt(2) * (1 - 1e-9)
    lo = txy.min(axis=0)
    tc = np.floor((txy - lo) / c).astype(np.int64)
    oc = np.floor((oxy - lo) / c).astype(np.int64)
    w = int(max(tc[:, 1].max(), oc[:, 1].max())) + 2
    tk, ok = (tc[:, 0] + 1) * w + tc[:, 1] + 1, (oc[:, 0] + 1) * w + oc[:, 1] + 1
    tk = np.sort(tk)
    j = np.minimum(tk.searchsorted(ok), len(tk) - 1)
    hit[path[ov[(tk[j] == ok) & (oc >= -1).all(axis=1)]]] = True
    rest = ov[~hit[path[ov]]]
    if len(rest):
        qi, _ = PointGrid(txy, np.ones(len(txy)), r).pairs(xy[rest], r)
        hit[path[rest[qi]]] = True
    return hit.nonzero()[0]


def _gap_costs_needed(ends: np.ndarray, can_rev: np.ndarray, early: np.ndarray, groups: tuple,
                      D: float) -> np.ndarray:
    """Which entries' gap costs the search can look at (ends: n forward entries, then n
    reversed; groups: (start, points where gaps are) of the early pieces, then the rest). In a
    group of several pieces, every allowed entry's. A piece alone: none when it may not be
    turned (its one entry is taken whatever it costs); else both, unless one is clearly free
    (within D of the start or of a gap already made: a cost of 0 beats any gap's)."""
    n = len(can_rev)
    need = np.concatenate([np.ones(n, bool), can_rev])
    for members, (start, made) in zip((early.nonzero()[0], (~early).nonzero()[0]), groups):
        if len(members) != 1:
            continue
        j = int(members[0])
        pts = ends[[j, n + j]]
        near = np.hypot(*(pts - start).T) < D - 1e-6
        if len(made):
            near |= (np.hypot(pts[:, None, 0] - made[None, :, 0], pts[:, None, 1] - made[None, :, 1]) < D - 1e-6).any(axis=1)
        if not can_rev[j] or near.any():
            need[[j, n + j]] = False
    return need


def _concat(ps: PathSet, parts: list) -> PathSet:
    parts = [p for p in parts if len(p)]
    if not parts:
        return _subset(ps, Split(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)), [])
    if len(parts) == 1:
        return parts[0]
    off = [np.zeros(1, np.int64)]
    base = 0
    for p in parts:
        off.append(p.off[1:] + base)
        base += int(p.off[-1])
    return PathSet(ps.z, ps.h, np.concatenate([p.line_start for p in parts]),
                   np.concatenate([p.line_stop for p in parts]), np.concatenate(off),
                   np.vstack([p.xyz for p in parts]), np.concatenate([p.delta for p in parts]),
                   np.concatenate([p.e for p in parts]), np.concatenate([p.f for p in parts]),
                   np.concatenate([p.touched for p in parts]), sum((p.role for p in parts), []), {})
