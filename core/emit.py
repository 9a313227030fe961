"""Writing a layer back to text.

Source lines that the engine did not change are copied byte-identical. Around them the writer
keeps the printer consistent with what the source expects, with the fewest extra lines:
- Z: a rewritten path leaves the nozzle off the layer's Z. A travel is never made lower than the
  source's Z, and is lifted over raised beads within reach of the nozzle; before a source
  extrusion the nozzle returns to the source's Z.
- E: in absolute mode the rewritten paths change the total, so a `G92 E` puts the printer back
  on the file's count just before the next source line that uses E, and at the end of the layer.
- F: a rewritten path changes the sticky feed rate; it is restored before a source move that
  relies on it.
- XY: a reordered path ("path", p, True) is reached by the writer's own travel, retracted the
  way the file retracts (core.travel) and lifted over raised beads printed before it; a source
  extrusion that does not start where the printer is gets such a travel too. A source travel
  whose end nobody uses (it led to a path printed elsewhere, or another travel follows) is left
  out, unless it follows an extrusion unretracted (the slicer's wipe); the last travel before
  an extrusion goes to that extrusion's Z on the way when the straight line clears everything.
- Retractions: an unretract followed at once by a retraction of the same length is dropped
  with it (relative E), and a retraction next to a Z move the writer added rides on it.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from .antialias import Params, PathSet
from . import travel as travel_mod
from .gcode import ARC, MOVE, SETPOS, MoveText, Program, fmt


@dataclass
class PrinterState:
    """What the printer was last told, where it can differ from the source's own state."""

    z: float | None = None      # None: same as the source
    e: float | None = None      # absolute-E count the printer has, None: same as the source
    f: float | None = None


@dataclass
class Plan:
    """What a layer prints, in order: source spans and rewritten paths.

    Items are ("src", a, b) for source lines [a, b) copied verbatim (with the fix-ups above), and
    ("path", p, travel) for path p of the PathSet, printed from its start; `travel` says the
    writer must first move there itself (a reordered path) rather than follow the source's travel.
    `paths` is the PathSet the path items index (the ordering's subpaths); None: the layer's own.
    Source lines left out of every item (reordered paths) are skipped, and the writer realigns
    the printer with the source after them (E count, feed, Z, and a travel where XY differs).
    """

    items: list
    paths: PathSet | None = None


def layer_marker(z: float, h: float, crlf: bool = False) -> list[str]:
    """The comments PrusaSlicer puts at a layer change (what viewers and `evaluate` read)."""
    lines = [";LAYER_CHANGE", f";Z:{fmt(z, 3)}"] + ([f";HEIGHT:{fmt(h, 3)}"] if np.isfinite(h) and h > 0 else [])
    return [ln + "\r" for ln in lines] if crlf else lines


def in_place_plan(ps: PathSet, a: int, b: int) -> Plan:
    """Every touched path replaces its own source lines, where the slicer put it."""
    items: list = []
    cur = a
    for p in np.nonzero(ps.touched)[0]:
        s, t = int(ps.line_start[p]), int(ps.line_stop[p])
        if s > cur:
            items.append(("src", cur, s))
        items.append(("path", int(p), False))
        cur = t
    if cur < b:
        items.append(("src", cur, b))
    return Plan(items)


_XY_BOTH = re.compile(r"X.*Y|Y.*X")


def write_layer(program: Program, a: int, b: int, ps: PathSet, plan: Plan, params: Params,
                state: PrinterState, finish: bool = True) -> tuple[list[str], PrinterState]:
    """Text for lines [a, b) of `program` printed as `plan` says. Returns the lines and the
    printer state after them."""
    if not ps.touched.any() and state.z is None and state.e is None and state.f is None:
        return list(program.lines[a:b]), PrinterState()   # nothing to rewrite or resync
    out: list[str] = []
    st = PrinterState(state.z, state.e, state.f)
    lines = program.lines
    moved_xy = program.moved_xy
    crlf = program.crlf
    layer_z = ps.z
    pset = plan.paths if plan.paths is not None else ps

    # Raised beads, each tagged with the plan position of its path: a travel clears only what
    # is printed before it.
    pos_of_path = np.full(len(pset), len(plan.items) + 1, np.int64)
    for k, it in enumerate(plan.items):
        if it[0] == "path":
            pos_of_path[it[1]] = min(pos_of_path[it[1]], k)
    beads = travel_mod.Beads.from_paths(pset, pos_of_path, params)

    # Lift heights for every source travel of the layer, in one vectorised query.
    travel_need: dict[int, float] = {}
    if beads.grid is not None:
        src_idx = [(np.arange(it[1], it[2]), k) for k, it in enumerate(plan.items) if it[0] == "src"]
        if src_idx:
            cand = np.concatenate([x for x, _ in src_idx])
            pos = np.concatenate([np.full(len(x), k) for x, k in src_idx])
            moved = program.moved_xy[cand]
            sel = (program.kind[cand] == MOVE) & (program.de[cand] <= 1e-9) & moved
            tr = cand[sel]
            if len(tr):
                need = beads.need(program.start_xyz[tr, :2], program.xyz[tr, :2], pos[sel])
                travel_need = {int(i): float(v) for i, v in zip(tr, need) if np.isfinite(v)}

    z_moves: list[int] = []         # the writer's own Z-only moves (a retraction may ride on one)

    def emit(text: str) -> None:
        if text.startswith("G1 Z") and text.count(" ") == 1:
            z_moves.append(len(out))
        out.append(text + "\r" if crlf else text)

    def src_z(i: int) -> float:
        return float(program.xyz[i, 2]) if i >= 0 else program.start.z

    def src_e(i: int) -> float:
        return float(program.e_file[i]) if i >= 0 else program.start.e

    def src_f(i: int) -> float:
        return float(program.f[i]) if i >= 0 else program.start.f

    def src_xy(i: int) -> tuple[float, float]:
        return (float(program.xyz[i, 0]), float(program.xyz[i, 1])) if i >= 0 else (program.start.x, program.start.y)

    def rel_at(i: int) -> bool:
        return bool(program.rel_e[i]) if i >= 0 else program.start.rel_e

    # The printer follows the source's state after line `cursor`, except where st (and xy)
    # say otherwise.
    cur = {"line": a - 1, "xy": None}

    def printer() -> tuple[float, float, float, tuple]:
        c = cur["line"]
        return (src_z(c) if st.z is None else st.z, src_e(c) if st.e is None else st.e,
                src_f(c) if st.f is None else st.f, src_xy(c) if cur["xy"] is None else cur["xy"])

    def settle(j: int, z: float, e: float, f: float, xy: tuple) -> None:
        """Express the printer's state relative to the source after line j."""
        cur["line"] = j
        st.z = None if abs(z - src_z(j)) < 5e-4 else z
        st.e = None if rel_at(j) or abs(e - src_e(j)) < 5e-6 else e
        st.f = None if abs(f - src_f(j)) < 0.05 else f
        sxy = src_xy(j)
        cur["xy"] = None if abs(xy[0] - sxy[0]) < 5e-4 and abs(xy[1] - sxy[1]) < 5e-4 else xy

    def realign(t: int) -> None:
        """Lines (cursor, t) were left out: the printer did not follow them."""
        if t != cur["line"] + 1:
            settle(t - 1, *printer())

    fold, dead = _source_travels(program, plan, pset)
    planned = _planned_travels(program, plan, pset, beads, dead)

    def need_of(key: tuple, xy: tuple, to, pos: int) -> float:
        """Beads.need of the travel xy -> to at plan position pos: the planned one when it
        starts where the printer is, else asked alone."""
        hit = planned.get(key)
        if hit is not None and abs(hit[0][0] - xy[0]) < 1e-9 and abs(hit[0][1] - xy[1]) < 1e-9:
            return hit[1]
        return beads.need(np.array([xy]), np.array([to]), pos)[0]

    def go_to(xyz_to: tuple, pos: int) -> None:
        """The writer's own travel from where the printer is to xyz_to."""
        z, e, f, xy = printer()
        need = need_of((pos, tuple(xyz_to[:2])), xy, xyz_to[:2], pos)
        text, f_after = travel_mod.travel_lines((xy[0], xy[1], z), xyz_to, need, rel_at(cur["line"]),
                                                e, travel_mod.infer(program), f, layer_z, params.clearance)
        for t in text:
            emit(t)
        settle(cur["line"], xyz_to[2], e, f_after, (xyz_to[0], xyz_to[1]))

    def restore_e(src_e_before: float) -> None:
        if st.e is not None and abs(st.e - src_e_before) > 5e-6:
            emit(f"G92 E{fmt(src_e_before, 5)}")
        st.e = None

    # Every path the plan prints, formatted at once.
    text_of = MoveText(pset.xyz, pset.e, pset.f, pset.off, _distinct_paths(plan.items))
    for pos, item in enumerate(plan.items):
        if item[0] == "src":
            realign(item[1])
            for i in range(item[1], item[2]):
                if i in dead:
                    # A travel to a path printed elsewhere: the printer stays where it is, and
                    # the next travel starts from there.
                    settle(i, *printer())
                    continue
                k = program.kind[i]
                moved = bool(moved_xy[i])
                if (k == MOVE or k == ARC) and cur["xy"] is not None:
                    # The printer is off the source's track (a path was moved away): get back
                    # before anything that moves relative to where the source thinks it is.
                    if k == ARC or (moved and (program.de[i] > 1e-9 or not _XY_BOTH.search(_code_upper(lines[i])))):
                        go_to(tuple(program.start_xyz[i]), pos)
                if k == MOVE:
                    z_before = program.start_xyz[i, 2]
                    z_after = program.xyz[i, 2]
                    extruding = program.de[i] > 1e-9
                    need = travel_need.get(i)
                    if moved and not extruding and cur["xy"] is not None and beads.grid is not None:
                        # The printer is not where the source thinks (a path was moved away):
                        # this travel starts from where the printer is.
                        got = need_of(("src", i), cur["xy"], program.xyz[i, :2], pos)
                        need = float(got) if np.isfinite(got) else None
                    if not moved and not program.has_z[i]:
                        pass                # E or F only: at whatever Z the printer is
                    elif extruding:
                        if not program.has_z[i] and st.z is not None and abs(st.z - z_before) > 5e-4:
                            emit(f"G1 Z{fmt(z_before, 3)}")
                        st.z = None
                    else:
                        # Never lower than the source's Z; from a raised path's end only
                        # higher where something in reach is higher still.
                        cz = z_before if st.z is None else st.z
                        target = max(z_before, cz)
                        if need is not None:
                            target = travel_mod.lift_to(target, need, params.clearance)
                        if target > cz + 5e-4:
                            emit(f"G1 Z{fmt(target, 3)}")
                            st.z = target
                        if program.has_z[i]:
                            # The source's own Z change (a hop or the layer change) wins, unless
                            # it would take the nozzle below the lift: then go there after the travel.
                            if st.z is not None and z_after < st.z - 5e-4 and need is not None:
                                emit(_without_z(lines[i]))
                                emit(f"G1 Z{fmt(z_after, 3)}")
                                st.z = None
                                st.f = None
                                cur["line"], cur["xy"] = i, None
                                continue
                            st.z = None
                        elif st.z is not None and abs(st.z - z_after) < 5e-4:
                            st.z = None
                    text = lines[i]
                    z_to = fold.get(i)
                    if z_to is not None and not extruding and not program.has_z[i]:
                        # The last travel before an extrusion that starts off this Z goes
                        # there on the way, when the straight line clears everything in reach:
                        # a Z-only move before (or after) a raised path is the slowest a
                        # printer makes. Never below the layer's flat beads.
                        cz = z_before if st.z is None else st.z
                        z_to = max(z_to, layer_z)
                        if abs(z_to - cz) > 5e-4 and (need is None or need <= min(cz, z_to) + travel_mod.SKIM):
                            text = _with_z(text, z_to)
                            st.z = None if abs(z_to - z_after) < 5e-4 else z_to
                    if program.has_e[i] and not program.rel_e[i]:
                        restore_e(program.e_file[i] - program.de[i])
                    if st.f is not None and "F" not in _code_upper(lines[i]):
                        emit(f"G1 F{fmt(program.f[i], 1)}")
                    st.f = None
                    if moved:
                        cur["xy"] = None
                    out.append(text)
                    cur["line"] = i
                    continue
                elif k == ARC:
                    cur["xy"] = None
                elif k == SETPOS:
                    if program.has_e[i]:
                        st.e = None
                    if program.has_z[i]:
                        st.z = None
                    cur["xy"] = None
                elif program.has_e[i] and not program.rel_e[i]:
                    restore_e(program.e_file[i - 1] if i > 0 else program.start.e)
                out.append(lines[i])
                cur["line"] = i
        else:
            _, p, reordered = item
            sl = pset.path(p)
            xyz = pset.xyz[sl]
            if len(xyz) == 0:
                continue
            line0 = int(pset.line_start[p])
            lineN = int(pset.line_stop[p]) - 1
            if not reordered:
                realign(line0)
            z0, e0, f0, xy0 = printer()
            if abs(xy0[0] - xyz[0, 0]) > 5e-4 or abs(xy0[1] - xyz[0, 1]) > 5e-4:
                go_to(tuple(xyz[0]), pos)
                z0, e0, f0, xy0 = printer()
            elif abs(xyz[0, 2] - z0) > 5e-4:
                emit(f"G1 Z{fmt(xyz[0, 2], 3)}")
            rel = rel_at(cur["line"])
            e_words = None if rel else e0 + np.cumsum(pset.e[sl][1:])
            # (A move with E is never one of the writer's Z-only moves: no need for emit's test.)
            moves = text_of.lines(p, f0, e_words)
            out.extend([t + "\r" for t in moves] if crlf else moves)
            e_end = e0 if rel or not len(e_words) else float(e_words[-1])
            f_end = float(pset.f[sl][-1]) if len(xyz) > 1 else f0
            settle(cur["line"] if reordered else lineN, float(xyz[-1, 2]), e_end, f_end,
                   (float(xyz[-1, 0]), float(xyz[-1, 1])))

    if finish:
        realign(b)
        if cur["xy"] is not None and b > a and not _next_is_full_travel(program, b):
            # Never leave the printer off the source's track for a next line that moves from
            # where the source left it.
            go_to(tuple(program.xyz[b - 1]), len(plan.items))
        # Leave the printer where the source expects it, upward only: never push a nozzle that
        # sits on a raised bead end down into it.
        if st.z is not None and st.z < layer_z - 5e-4:
            emit(f"G1 Z{fmt(program.xyz[b - 1, 2] if b > a else layer_z, 3)}")
            st.z = None
        if st.e is not None:
            end_e = program.e_file[b - 1] if b > a else program.start.e
            restore_e(end_e)
        if st.f is not None:
            emit(f"G1 F{fmt(program.f[b - 1], 1)}")
            st.f = None
    out = _overlap_z_and_e(out, z_moves)
    # Only a plan that moved paths leaves an unretract next to a retraction (the slicer never does).
    moved_any = any(it[0] == "path" and it[2] for it in plan.items)
    if moved_any and len(out) and (b <= a or program.rel_e[a:b].all()) and state.e is None:
        out = _drop_idle_unretracts(out)
    return out, st


_Z_ONLY = re.compile(r"^G1 Z([-+]?(?:\d+\.?\d*|\.\d+))$")
_E_BARE = re.compile(r"^G1 (E[-+]?(?:\d+\.?\d*|\.\d+)(?: F(?:\d+\.?\d*|\.\d+))?)$")


def _overlap_z_and_e(out: list[str], z_moves: list[int]) -> list[str]:
    """A retraction next to a Z move the writer added (the lift of a travel, or the return to
    the layer's Z before an unretract): one move for both. The Z move is the slow one and the
    filament's takes no longer, so the pair costs what the Z move alone does."""
    merged: dict[int, str] = {}
    gone: set[int] = set()
    for k in z_moves:
        z = _Z_ONLY.match(out[k].rstrip("\r"))
        if z is None or k in gone:
            continue
        for j in (k - 1, k + 1):     # the retraction before the lift, or the unretract after
            if 0 <= j < len(out) and j not in gone and j not in merged:
                e = _E_BARE.match(out[j].rstrip("\r"))
                if e is not None:
                    cr = "\r" if out[k].endswith("\r") else ""
                    merged[min(j, k)] = f"{out[k].rstrip(chr(13))} {e.group(1)}{cr}"
                    gone.add(max(j, k))
                    break
    if not merged:
        return out
    return [merged.get(k, line) for k, line in enumerate(out) if k not in gone]


_E_ONLY = re.compile(r"^G1\s+E\s*([-+]?(?:\d+\.?\d*|\.\d+))(?:\s+F\s*(\d+\.?\d*|\.\d+))?\s*(?:;.*)?$", re.I)
_IDLE = re.compile(r"^\s*(?:;.*)?$|^G1\s+F\s*[\d.]+\s*(?:;.*)?$|^M(?:73|117)\b", re.I)


# Only lines that begin "G1 E" or "G11" (any case) can be an unretract.
_E_HEADS = ("G1 E", "G11")


def _lines_starting(out: list[str], heads: tuple[str, ...]) -> list[int]:
    """Indices of the lines whose upper-cased start is one of `heads`, in order: str.find on
    the joined, upper-cased text (in C) instead of a Python test per line; the few matches
    are counted back to their lines."""
    text = "\n" + "\n".join(out).upper()
    found = []
    for head in heads:
        key, line, at = "\n" + head, 0, 0
        k = text.find(key)
        while k >= 0:
            line += text.count("\n", at, k)
            at = k
            found.append(line)
            k = text.find(key, k + 1)
    return sorted(found) if len(heads) > 1 else found


def _drop_idle_unretracts(out: list[str]) -> list[str]:
    """An unretract followed, with nothing moving in between, by a retraction of the same
    length (a source span's end, then the writer's travel to a reordered path) is no motion at
    all: both go, the filament stays retracted. Relative E only (the caller checks)."""
    drop: dict[int, str | None] = {}
    n = len(out)
    for i in _lines_starting(out, _E_HEADS):
        line = out[i].rstrip("\r")
        m = _E_ONLY.match(line)
        fw = line.strip().upper() == "G11"
        if not fw and (m is None or float(m.group(1)) <= 0):
            continue
        j = i + 1
        while j < n and _IDLE.match(out[j].rstrip("\r")):
            j += 1
        if j >= n:
            continue
        nxt = out[j].rstrip("\r")
        if fw:
            if nxt.strip().upper() == "G10":
                drop[i], drop[j] = None, None
            continue
        r = _E_ONLY.match(nxt)
        if r is not None and abs(float(r.group(1)) + float(m.group(1))) < 1e-6:
            drop[i] = None
            # the retraction's feed stays in force for what follows
            drop[j] = f"G1 F{r.group(2)}" + ("\r" if out[j].endswith("\r") else "") if r.group(2) else None
    if not drop:
        return out
    # Rebuilt around the few lines that change.
    res: list[str] = []
    at = 0
    for k in sorted(drop):
        res.extend(out[at:k])
        if drop[k] is not None:
            res.append(drop[k])
        at = k + 1
    res.extend(out[at:])
    return res


def _source_travels(program: Program, plan: Plan, pset: PathSet) -> tuple[dict[int, float], set[int]]:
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


def _planned_travels(program: Program, plan: Plan, pset: PathSet, beads: travel_mod.Beads,
                     dead: set) -> dict:
    """Lifts for the travels the writer will make, in one query: to each reordered path, and
    back onto the source's track at the first move of a span after one or after a gap. Each
    starts where the item before it left the printer. Returns {key: (start, need)} with key
    (item position, end XY) for a writer's travel and ("src", line) for a source travel; the
    writer uses an entry only if the printer is at its start (any other travel is asked for on
    its own)."""
    if beads.grid is None:
        return {}
    kind, moved_xy, lines = program.kind, program.moved_xy, program.lines
    here = None
    keys, starts, ends, before = [], [], [], []
    for k, it in enumerate(plan.items):
        if it[0] == "src":
            kd = kind[it[1]:it[2]]
            mv = ((kd == MOVE) | (kd == ARC)).nonzero()[0] + it[1]
            prev = plan.items[k - 1] if k else None
            # After a reordered path, or lines left out, the printer may be off the source's track.
            off_track = prev is not None and ((prev[0] == "path" and prev[2]) or (prev[0] == "src" and prev[2] != it[1]))
            if off_track and here is not None:
                # (A dead travel leaves the printer where it is.)
                first = _first_live(mv[moved_xy[mv]], dead)
                if first is not None:
                    if kind[first] == MOVE and program.de[first] <= 1e-9 and _XY_BOTH.search(_code_upper(lines[first])):
                        keys.append(("src", first))
                        ends.append(tuple(program.xyz[first, :2]))
                    else:
                        keys.append((k, tuple(program.start_xyz[first, :2])))
                        ends.append(keys[-1][1])
                    starts.append(here)
                    before.append(k)
            last = _first_live(mv[::-1], dead)
            if last is not None:
                here = tuple(program.xyz[last, :2])
        else:
            sl = pset.path(it[1])
            if sl.stop > sl.start:
                if it[2] and here is not None:
                    to = tuple(pset.xyz[sl.start, :2])
                    keys.append((k, to))
                    starts.append(here)
                    ends.append(to)
                    before.append(k)
                here = tuple(pset.xyz[sl.stop - 1, :2])
    if not keys:
        return {}
    got = beads.need(np.array(starts), np.array(ends), np.array(before))
    return {key: (st_, float(v)) for key, st_, v in zip(keys, starts, got)}


def _first_live(lines: np.ndarray, dead: set) -> int | None:
    """The first of these line numbers that is not a dead travel."""
    for i in lines:
        if int(i) not in dead:
            return int(i)
    return None


def _distinct_paths(items: list) -> np.ndarray:
    return np.unique(np.fromiter((it[1] for it in items if it[0] == "path"), np.int64))


def _with_z(line: str, z: float) -> str:
    code, sep, comment = line.partition(";")
    return code.rstrip() + f" Z{fmt(z, 3)}" + (" ;" + comment if sep else "")


def _next_is_full_travel(program: Program, b: int) -> bool:
    """The first move after line b is a travel naming both X and Y (it fixes XY by itself)."""
    for i in range(b, min(len(program), b + 200)):
        k = program.kind[i]
        if k == MOVE or k == ARC:
            if not program.moved_xy[i]:
                continue
            return k == MOVE and program.de[i] <= 1e-9 and bool(_XY_BOTH.search(_code_upper(program.lines[i])))
    return False


def _code_upper(line: str) -> str:
    return line.split(";", 1)[0].upper()


def _without_z(line: str) -> str:
    code, sep, comment = line.partition(";")
    return re.sub(r"\s*[Zz]\s*[-+]?(?:\d+\.?\d*|\.\d+)", "", code).rstrip() + (" ;" + comment if sep else "")
