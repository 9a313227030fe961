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
from . import plan_travels, tidy, travel as travel_mod
from .gcode import ARC, MOVE, SETPOS, MoveText, Program, code_part, fmt, names_xy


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


def write_layer(program: Program, a: int, b: int, ps: PathSet, plan: Plan, params: Params,
                state: PrinterState, finish: bool = True) -> tuple[list[str], PrinterState]:
    """Text for lines [a, b) of `program` printed as `plan` says. Returns the lines and the
    printer state after them."""
    if not ps.touched.any() and state.z is None and state.e is None and state.f is None:
        return list(program.lines[a:b]), PrinterState()   # nothing to rewrite or resync
    w = _Writer(program, a, ps, plan, params, state)
    for pos, item in enumerate(plan.items):
        if item[0] == "src":
            w.source(pos, item[1], item[2])
        else:
            w.path(pos, item[1], item[2])
    if finish:
        w.finish(a, b)
    out = tidy.overlap_z_and_e(w.out, w.z_moves)
    # Only a plan that moved paths leaves an unretract next to a retraction (the slicer never does).
    moved_any = any(it[0] == "path" and it[2] for it in plan.items)
    if moved_any and len(out) and (b <= a or program.rel_e[a:b].all()) and state.e is None:
        out = tidy.drop_idle_unretracts(out)
    return out, w.st


class _Writer:
    """One layer's lines as a plan prints them. The printer follows the source's state after
    source line `line`, except where `st` (Z, E count, feed) and `xy` say otherwise: that is
    all the state the writer keeps between items."""

    def __init__(self, program: Program, a: int, ps: PathSet, plan: Plan, params: Params,
                 state: PrinterState) -> None:
        self.program, self.params, self.crlf = program, params, program.crlf
        self.layer_z = ps.z
        self.pset = pset = plan.paths if plan.paths is not None else ps
        self.n_items = len(plan.items)
        self.out: list[str] = []
        self.z_moves: list[int] = []      # the writer's own Z-only moves (a retraction may ride on one)
        self.st = PrinterState(state.z, state.e, state.f)
        self.line = a - 1
        self.xy: tuple | None = None
        self._rows: dict = {}

        # Raised beads, each tagged with the plan position of its path: a travel clears only what
        # is printed before it.
        pos_of_path = np.full(len(pset), len(plan.items) + 1, np.int64)
        for k, it in enumerate(plan.items):
            if it[0] == "path":
                pos_of_path[it[1]] = min(pos_of_path[it[1]], k)
        self.beads = travel_mod.Beads.from_paths(pset, pos_of_path, params)
        self.fold, self.dead = plan_travels.source_travels(program, plan, pset)
        self.travel_need, self.planned = plan_travels.lifts(program, plan, pset, self.beads, self.dead, a)
        # Every path the plan prints, formatted at once.
        self.text_of = MoveText(pset.xyz, pset.e, pset.f, pset.off, _distinct_paths(plan.items))

    # -- the source's state, and the printer's against it --

    def _src(self, i: int) -> tuple:
        """(x, y, z, e, f, rel_e) of the source after line i, as Python values (asked for a few
        times per item: a numpy scalar per field costs more than the rest of the item)."""
        if i < 0:
            st = self.program.start
            return st.x, st.y, st.z, st.e, st.f, st.rel_e
        row = self._rows.get(i)
        if row is None:
            p = self.program
            x, y, z = p.xyz[i].tolist()
            row = self._rows[i] = (x, y, z, float(p.e_file[i]), float(p.f[i]), bool(p.rel_e[i]))
        return row

    def rel_at(self, i: int) -> bool:
        return self._src(i)[5]

    def printer(self) -> tuple[float, float, float, tuple]:
        st = self.st
        x, y, z, e, f, _ = self._src(self.line)
        return (z if st.z is None else st.z, e if st.e is None else st.e,
                f if st.f is None else st.f, (x, y) if self.xy is None else self.xy)

    def settle(self, j: int, z: float, e: float, f: float, xy: tuple) -> None:
        """Express the printer's state relative to the source after line j."""
        st = self.st
        self.line = j
        sx, sy, sz, se, sf, rel = self._src(j)
        st.z = None if abs(z - sz) < 5e-4 else z
        st.e = None if rel or abs(e - se) < 5e-6 else e
        st.f = None if abs(f - sf) < 0.05 else f
        self.xy = None if abs(xy[0] - sx) < 5e-4 and abs(xy[1] - sy) < 5e-4 else xy

    def realign(self, t: int) -> None:
        """Lines (line, t) were left out: the printer did not follow them."""
        if t != self.line + 1:
            self.settle(t - 1, *self.printer())

    # -- what the writer adds --

    def emit(self, text: str) -> None:
        if text.startswith("G1 Z") and text.count(" ") == 1:
            self.z_moves.append(len(self.out))
        self.out.append(text + "\r" if self.crlf else text)

    def need_of(self, key: tuple, xy: tuple, to, pos: int) -> float:
        """Beads.need of the travel xy -> to at plan position pos: the planned one when it
        starts where the printer is, else asked alone."""
        hit = self.planned.get(key)
        if hit is not None and abs(hit[0][0] - xy[0]) < 1e-9 and abs(hit[0][1] - xy[1]) < 1e-9:
            return hit[1]
        return float(self.beads.need(np.array([xy]), np.array([to]), pos)[0])

    def go_to(self, xyz_to: tuple, pos: int) -> None:
        """The writer's own travel from where the printer is to xyz_to."""
        z, e, f, xy = self.printer()
        need = self.need_of((pos, tuple(xyz_to[:2])), xy, xyz_to[:2], pos)
        text, f_after = travel_mod.travel_lines((xy[0], xy[1], z), xyz_to, need, self.rel_at(self.line),
                                                e, travel_mod.infer(self.program), f, self.layer_z,
                                                self.params.clearance)
        for t in text:
            self.emit(t)
        self.settle(self.line, xyz_to[2], e, f_after, (xyz_to[0], xyz_to[1]))

    def restore_e(self, src_e_before: float) -> None:
        st = self.st
        if st.e is not None and abs(st.e - src_e_before) > 5e-6:
            self.emit(f"G92 E{fmt(src_e_before, 5)}")
        st.e = None

    # -- the plan's items --

    def source(self, pos: int, s: int, t: int) -> None:
        """Source lines [s, t) verbatim, with the fix-ups the printer's state needs."""
        program, st, out = self.program, self.st, self.out
        kind, lines, dead = program.kind, program.lines, self.dead
        self.realign(s)
        for i in range(s, t):
            if i in dead:
                # A travel to a path printed elsewhere: the printer stays where it is, and the
                # next travel starts from there.
                self.settle(i, *self.printer())
                continue
            k = kind[i]
            if k == MOVE:
                self._move(pos, i)
                continue
            if k == ARC:
                if self.xy is not None:
                    # Off the source's track: an arc is relative to where the source thinks
                    # the head is.
                    self.go_to(tuple(program.start_xyz[i].tolist()), pos)
                self.xy = None
            elif k == SETPOS:
                if program.has_e[i]:
                    st.e = None
                if program.has_z[i]:
                    st.z = None
                self.xy = None
            elif program.has_e[i] and not program.rel_e[i]:
                self.restore_e(program.e_file[i - 1] if i > 0 else program.start.e)
            out.append(lines[i])
            self.line = i

    def _move(self, pos: int, i: int) -> None:
        """Source line i, a G0/G1 move."""
        program, st, params = self.program, self.st, self.params
        line = program.lines[i]
        moved = bool(program.moved_xy[i])
        extruding = program.de[i] > 1e-9
        if self.xy is not None and moved and (extruding or not names_xy(line)):
            # The printer is off the source's track (a path was moved away): get back before
            # anything that moves relative to where the source thinks it is.
            self.go_to(tuple(program.start_xyz[i].tolist()), pos)
        z_before = program.start_xyz[i, 2]
        z_after = program.xyz[i, 2]
        need = self.travel_need.get(i)
        if moved and not extruding and self.xy is not None and self.beads.grid is not None:
            # The printer is not where the source thinks (a path was moved away): this travel
            # starts from where the printer is.
            got = self.need_of(("src", i), self.xy, program.xyz[i, :2], pos)
            need = float(got) if np.isfinite(got) else None
        if not moved and not program.has_z[i]:
            pass                # E or F only: at whatever Z the printer is
        elif extruding:
            if not program.has_z[i] and st.z is not None and abs(st.z - z_before) > 5e-4:
                self.emit(f"G1 Z{fmt(z_before, 3)}")
            st.z = None
        else:
            # Never lower than the source's Z; from a raised path's end only higher where
            # something in reach is higher still.
            cz = z_before if st.z is None else st.z
            target = max(z_before, cz)
            if need is not None:
                target = travel_mod.lift_to(target, need, params.clearance)
            if target > cz + 5e-4:
                self.emit(f"G1 Z{fmt(target, 3)}")
                st.z = target
            if program.has_z[i]:
                # The source's own Z change (a hop or the layer change) wins, unless it would
                # take the nozzle below the lift: then go there after the travel.
                if st.z is not None and z_after < st.z - 5e-4 and need is not None:
                    self.emit(_without_z(line))
                    self.emit(f"G1 Z{fmt(z_after, 3)}")
                    st.z = None
                    st.f = None
                    self.line, self.xy = i, None
                    return
                st.z = None
            elif st.z is not None and abs(st.z - z_after) < 5e-4:
                st.z = None
        text = line
        z_to = self.fold.get(i)
        if z_to is not None and not extruding and not program.has_z[i]:
            # The last travel before an extrusion that starts off this Z goes there on the
            # way, when the straight line clears everything in reach: a Z-only move before (or
            # after) a raised path is the slowest a printer makes. Never below the layer's flat
            # beads.
            cz = z_before if st.z is None else st.z
            z_to = max(z_to, self.layer_z)
            if abs(z_to - cz) > 5e-4 and (need is None or need <= min(cz, z_to) + travel_mod.SKIM):
                text = _with_z(text, z_to)
                st.z = None if abs(z_to - z_after) < 5e-4 else z_to
        if program.has_e[i] and not program.rel_e[i]:
            self.restore_e(program.e_file[i] - program.de[i])
        if st.f is not None and "F" not in code_part(line):
            self.emit(f"G1 F{fmt(program.f[i], 1)}")
        st.f = None
        if moved:
            self.xy = None
        self.out.append(text)
        self.line = i

    def path(self, pos: int, p: int, reordered: bool) -> None:
        """Path p of the PathSet, from its first vertex on; reordered: the writer travels there."""
        pset = self.pset
        sl = pset.path(p)
        if sl.stop <= sl.start:
            return
        if not reordered:
            self.realign(int(pset.line_start[p]))
        z0, e0, f0, xy0 = self.printer()
        head = pset.xyz[sl.start].tolist()
        if abs(xy0[0] - head[0]) > 5e-4 or abs(xy0[1] - head[1]) > 5e-4:
            self.go_to(tuple(head), pos)
            z0, e0, f0, xy0 = self.printer()
        elif abs(head[2] - z0) > 5e-4:
            self.emit(f"G1 Z{fmt(head[2], 3)}")
        rel = self.rel_at(self.line)
        e_words = None if rel else e0 + np.cumsum(pset.e[sl][1:])
        # (A move with E is never one of the writer's Z-only moves: no need for emit's test.)
        moves = self.text_of.lines(p, f0, e_words)
        self.out.extend([t + "\r" for t in moves] if self.crlf else moves)
        e_end = e0 if rel or not len(e_words) else float(e_words[-1])
        f_end = float(pset.f[sl.stop - 1]) if sl.stop - sl.start > 1 else f0
        tx, ty, tz = pset.xyz[sl.stop - 1].tolist()
        self.settle(self.line if reordered else int(pset.line_stop[p]) - 1, tz, e_end, f_end, (tx, ty))

    def finish(self, a: int, b: int) -> None:
        """Leave the printer as the source expects it after line b - 1."""
        program, st = self.program, self.st
        self.realign(b)
        if self.xy is not None and b > a and not _next_is_full_travel(program, b):
            # Never leave the printer off the source's track for a next line that moves from
            # where the source left it.
            self.go_to(tuple(program.xyz[b - 1].tolist()), self.n_items)
        # Upward only: never push a nozzle that sits on a raised bead end down into it.
        if st.z is not None and st.z < self.layer_z - 5e-4:
            self.emit(f"G1 Z{fmt(program.xyz[b - 1, 2] if b > a else self.layer_z, 3)}")
            st.z = None
        if st.e is not None:
            self.restore_e(program.e_file[b - 1] if b > a else program.start.e)
        if st.f is not None:
            self.emit(f"G1 F{fmt(program.f[b - 1], 1)}")
            st.f = None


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
            return k == MOVE and program.de[i] <= 1e-9 and names_xy(program.lines[i])
    return False


def _without_z(line: str) -> str:
    code, sep, comment = line.partition(";")
    return re.sub(r"\s*[Zz]\s*[-+]?(?:\d+\.?\d*|\.\d+)", "", code).rstrip() + (" ;" + comment if sep else "")
