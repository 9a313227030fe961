"""What the writer does with travels, decided for a whole layer before it writes a line.

- Which source travels it changes (source_travels): the ones whose end nobody uses are left
  out, and the last one before an extrusion goes to that extrusion's Z on the way.
- How high its travels must lift over raised beads (lifts): every travel of the plan, the
  source's and the writer's own, in one vectorised Beads query.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .antialias import PathSet
from .gcode import ARC, MOVE, SETPOS, Program, names_xy
from .travel import Beads

if TYPE_CHECKING:
    from .emit import Plan


def source_travels(program: Program, plan: Plan, pset: PathSet) -> tuple[dict[int, float], set[int]]:
    """The source travels of the plan's spans that the writer changes, found in one pass:
    - fold: the last XY move before an extrusion, with the Z that extrusion starts at (the
      source's Z, or the first vertex of the path item that follows the span and starts where
      the travel ends);
    - dead: travels whose end nobody uses (the next XY move is another travel, or the span ends
      and the printer goes elsewhere next: a reordered path not starting there, or source lines
      after a gap) that do not follow an extrusion unretracted (a slicer's wipe or move inward
      after a perimeter stays)."""
    items = plan.items
    src = [(k, it[1], it[2]) for k, it in enumerate(items) if it[0] == "src" and it[2] > it[1]]
    if not src:
        return {}, set()
    kind, moved, has_z, de = program.kind, program.moved_xy, program.has_z, program.de
    idx = np.concatenate([np.arange(s, t) for _, s, t in src])
    item = np.concatenate([np.full(t - s, n) for n, (_, s, t) in enumerate(src)])
    kd, mv, hz = kind[idx], moved[idx], has_z[idx]
    # Motion of the head (E-only and F-only moves are none), in span order.
    mot = ((kd == MOVE) & (mv | hz)) | (kd == ARC) | ((kd == SETPOS) & hz)
    m = np.nonzero(mot)[0]
    if len(m) == 0:
        return {}, set()
    li, it_of = idx[m], item[m]
    trav = (kind[li] == MOVE) & moved[li] & (de[li] <= 1e-9) & ~has_z[li] & ~program.unsafe[li]
    ext = program.extruding[li]
    last_in_item = np.ones(len(m), bool)
    last_in_item[:-1] = it_of[1:] != it_of[:-1]
    first_in_item = np.ones(len(m), bool)
    first_in_item[1:] = it_of[1:] != it_of[:-1]
    nxt_trav = np.zeros(len(m), bool)
    nxt_trav[:-1] = trav[1:]
    nxt_ext_flat = np.zeros(len(m), bool)
    nxt_ext_flat[:-1] = ext[1:] & ~has_z[li[1:]]
    # E moves (retractions) seen since the motion line before.
    lo, hi = int(idx[0]), int(idx[-1]) + 1
    e_cum = np.concatenate([[0], np.cumsum((kind[lo:hi] == MOVE) & program.has_e[lo:hi])])

    def e_before(i):                # E moves on the lines before line i (within the spans)
        return e_cum[np.asarray(i) - lo]
    fold: dict[int, float] = {}
    dead: set[int] = set()
    cand = np.nonzero(trav)[0]
    if len(cand) == 0:
        return fold, dead
    # What follows each span, and what comes before it.
    after: list = []
    head_ext: list = []
    for k, s, t in src:
        nx = items[k + 1] if k + 1 < len(items) else None
        nxt_path = None
        elsewhere = None                # None: the span's end is used; True, or the XY it is not
        if nx is not None and nx[0] == "path":
            sl = pset.path(nx[1])
            if sl.stop > sl.start:
                nxt_path = (float(pset.xyz[sl.start, 2]), pset.xyz[sl.start, :2])
                if nx[2]:
                    elsewhere = pset.xyz[sl.start, :2]
        elif nx is not None and nx[0] == "src" and nx[1] > t:
            elsewhere = True
        after.append((nxt_path, elsewhere))
        pv = items[k - 1] if k > 0 else None
        head_ext.append(pv is not None and (
            (pv[0] == "path" and not pv[2] and int(pset.line_stop[pv[1]]) == s)
            or (pv[0] == "src" and pv[2] == s and bool(program.extruding[s - 1]))))
    # Inside a span: vectorised. Whether a travel follows an extrusion, unretracted since.
    prev_ext = np.zeros(len(m), bool)
    prev_ext[1:] = ext[:-1] & (e_before(li[1:]) == e_before(li[:-1] + 1))
    inner = cand[~last_in_item[cand]]
    f_sel = inner[nxt_ext_flat[inner]]
    fold.update(zip(li[f_sel].tolist(), program.start_xyz[li[f_sel + 1], 2].tolist()))
    d_sel = inner[nxt_trav[inner] & ~first_in_item[inner] & ~prev_ext[inner]]
    dead.update(li[d_sel].tolist())
    # The first motion of a span, and its last: what is before and after the span decides.
    for n in cand[first_in_item[cand] | last_in_item[cand]].tolist():
        i = int(li[n])
        nxt_path, elsewhere = after[int(it_of[n])]
        if last_in_item[n]:
            if nxt_path is not None and np.abs(program.xyz[i, :2] - nxt_path[1]).max() < 5e-4:
                fold[i] = nxt_path[0]
            is_dead = elsewhere is True or (elsewhere is not None and
                                            np.abs(program.xyz[i, :2] - elsewhere).max() >= 5e-4)
        else:
            is_dead = bool(nxt_trav[n])
        if not is_dead:
            continue
        if first_in_item[n]:
            s = src[int(it_of[n])][1]
            after_extrusion = head_ext[int(it_of[n])] and e_before(i) == e_before(s)
        else:
            after_extrusion = bool(prev_ext[n])
        if not after_extrusion:
            dead.add(i)
    return fold, dead


def lifts(program: Program, plan: Plan, pset: PathSet, beads: Beads, dead: set, a: int) -> tuple[dict, dict]:
    """Lift heights (Beads.need) for the layer's travels, in one query. Returns
    - source: {line: need} for every source travel of the plan's spans, from its own start
      (where the printer is when it follows the source);
    - planned: {key: (start, need)} for the writer's own travels, to each reordered path and
      back onto the source's track at the first move of a span after one or after a gap, each
      from where the item before it left the printer. key is (item position, end XY) for a
      writer's travel and ("src", line) for a source travel that starts off the source's
      track. The writer uses an entry only if the printer is at its start (any other travel is
      asked for on its own). The layer's lines begin at a."""
    if beads.grid is None:
        return {}, {}
    src_idx = [(np.arange(it[1], it[2]), k) for k, it in enumerate(plan.items) if it[0] == "src"]
    tr, tr_pos = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if src_idx:
        cand = np.concatenate([x for x, _ in src_idx])
        pos = np.concatenate([np.full(len(x), k) for x, k in src_idx])
        sel = (program.kind[cand] == MOVE) & (program.de[cand] <= 1e-9) & program.moved_xy[cand]
        tr, tr_pos = cand[sel], pos[sel]
    keys, starts, ends, before = _writer_travels(program, plan, pset, dead, a)
    n = len(tr)
    if n + len(keys) == 0:
        return {}, {}
    s_xy, e_xy = program.start_xyz[tr, :2], program.xyz[tr, :2]
    if keys:
        s_xy = np.concatenate([s_xy, np.array(starts, float).reshape(-1, 2)])
        e_xy = np.concatenate([e_xy, np.array(ends, float).reshape(-1, 2)])
        tr_pos = np.concatenate([tr_pos, np.array(before, np.int64)])
    need = beads.need(s_xy, e_xy, tr_pos)
    fin = np.isfinite(need[:n])
    source = dict(zip(tr[fin].tolist(), need[:n][fin].tolist()))
    planned = {key: (st_, v) for key, st_, v in zip(keys, starts, need[n:].tolist())}
    return source, planned


def _writer_travels(program: Program, plan: Plan, pset: PathSet, dead: set, a: int) -> tuple[list, list, list, list]:
    """The writer's own travels (see lifts): key, start XY, end XY and plan position of each."""
    kind, lines = program.kind, program.lines
    # The writer starts where the source is before the layer.
    here = tuple(program.xyz[a - 1, :2].tolist()) if a > 0 else (program.start.x, program.start.y)
    keys, starts, ends, before = [], [], [], []
    items = plan.items
    # The spans' XY moves (E and F moves leave XY where it is), found once for the layer, and
    # each path's two ends: per item, a slice of lists.
    spans = [(it[1], it[2]) for it in items if it[0] == "src"]
    mv: list = []
    cut: list = []
    if spans:
        lo, hi = min(s for s, _ in spans), max(t for _, t in spans)
        kd = kind[lo:hi]
        mv_a = (((kd == MOVE) | (kd == ARC)) & program.moved_xy[lo:hi]).nonzero()[0] + lo
        mv = mv_a.tolist()
        cut = mv_a.searchsorted(np.asarray(spans, np.int64).reshape(-1)).tolist()
    off = pset.off
    heads = pset.xyz[np.minimum(off[:-1], max(len(pset.xyz) - 1, 0)), :2].tolist() if len(pset.xyz) else []
    tails = pset.xyz[np.maximum(off[1:] - 1, 0), :2].tolist() if len(pset.xyz) else []
    nonempty = (off[1:] > off[:-1]).tolist()
    n_span = 0
    for k, it in enumerate(items):
        if it[0] == "src":
            span = mv[cut[2 * n_span]:cut[2 * n_span + 1]]
            n_span += 1
            prev = items[k - 1] if k else None
            # After a reordered path, or lines left out, the printer may be off the source's track.
            off_track = it[1] != a if prev is None else \
                ((prev[0] == "path" and prev[2]) or (prev[0] == "src" and prev[2] != it[1]))
            if off_track:
                # (A dead travel leaves the printer where it is.)
                first = _first_live(span, dead)
                if first is not None:
                    if kind[first] == MOVE and program.de[first] <= 1e-9 and names_xy(lines[first]):
                        keys.append(("src", first))
                        ends.append(tuple(program.xyz[first, :2].tolist()))
                    else:
                        keys.append((k, tuple(program.start_xyz[first, :2].tolist())))
                        ends.append(keys[-1][1])
                    starts.append(here)
                    before.append(k)
            last = _first_live(span[::-1], dead)
            if last is not None:
                here = tuple(program.xyz[last, :2].tolist())
        else:
            p = it[1]
            if nonempty[p]:
                if it[2]:
                    to = tuple(heads[p])
                    keys.append((k, to))
                    starts.append(here)
                    ends.append(to)
                    before.append(k)
                here = tuple(tails[p])
    return keys, starts, ends, before


def _first_live(lines: list, dead: set) -> int | None:
    """The first of these line numbers that is not a dead travel."""
    for i in lines:
        if i not in dead:
            return i
    return None
