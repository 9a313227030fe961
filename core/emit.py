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
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .antialias import Params, PathSet
from .gcode import MOVE, SETPOS, Program, fmt, move_lines
from .spatial import PointGrid, sample_segments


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
    """

    items: list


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


def lift_heights(ps: PathSet, starts: np.ndarray, ends: np.ndarray, params: Params) -> np.ndarray:
    """For travels starts[i] -> ends[i] (XY), the lowest safe nozzle Z over the layer's raised
    beads (-inf where none is within reach of the nozzle's flat face)."""
    xy, top = ps.raised_points()
    out = np.full(len(starts), -np.inf)
    if len(xy) == 0 or len(starts) == 0:
        return out
    reach = params.tau / 2 + params.w / 2
    grid = PointGrid(xy, top, reach)
    pts, seg = sample_segments(starts, ends, params.w / 2)
    need = grid.max_within(pts, reach)
    np.maximum.at(out, seg, need)
    return out + params.clearance


def write_layer(program: Program, a: int, b: int, ps: PathSet, plan: Plan, params: Params,
                state: PrinterState, finish: bool = True) -> tuple[list[str], PrinterState]:
    """Text for lines [a, b) of `program` printed as `plan` says. Returns the lines and the
    printer state after them."""
    out: list[str] = []
    st = PrinterState(state.z, state.e, state.f)
    lines = program.lines
    crlf = program.crlf
    layer_z = ps.z

    # Lift heights for every source travel of the layer, in one vectorised query.
    travel_need: dict[int, float] = {}
    if ps.touched.any():
        src_idx = [np.arange(it[1], it[2]) for it in plan.items if it[0] == "src"]
        if src_idx:
            cand = np.concatenate(src_idx)
            sx = program.start_xyz[cand]
            ex = program.xyz[cand]
            moved = np.linalg.norm(ex[:, :2] - sx[:, :2], axis=1) > 1e-9
            tr = cand[(program.kind[cand] == MOVE) & (program.de[cand] <= 1e-9) & moved]
            if len(tr):
                need = lift_heights(ps, program.start_xyz[tr, :2], program.xyz[tr, :2], params)
                travel_need = {int(i): float(v) for i, v in zip(tr, need) if np.isfinite(v)}

    def emit(text: str) -> None:
        out.append(text + "\r" if crlf else text)

    def restore_e(src_e_before: float) -> None:
        if st.e is not None and abs(st.e - src_e_before) > 5e-6:
            emit(f"G92 E{fmt(src_e_before, 5)}")
        st.e = None

    for item in plan.items:
        if item[0] == "src":
            for i in range(item[1], item[2]):
                k = program.kind[i]
                if k == MOVE:
                    z_before = program.start_xyz[i, 2]
                    z_after = program.xyz[i, 2]
                    extruding = program.de[i] > 1e-9
                    need = travel_need.get(i)
                    if extruding:
                        if not program.has_z[i] and st.z is not None and abs(st.z - z_before) > 5e-4:
                            emit(f"G1 Z{fmt(z_before, 3)}")
                        st.z = None
                    else:
                        target = z_before
                        if need is not None:
                            target = max(target, need)
                        if st.z is not None:
                            target = max(target, z_before)
                        cur = z_before if st.z is None else st.z
                        if target > cur + 5e-4:
                            emit(f"G1 Z{fmt(target, 3)}")
                            st.z = target
                        if program.has_z[i]:
                            # The source's own Z change (a hop or the layer change) wins, unless
                            # it would take the nozzle below the lift: then go there after the travel.
                            if st.z is not None and z_after < st.z - 5e-4 and need is not None:
                                emit(_without_z(lines[i]))
                                emit(f"G1 Z{fmt(z_after, 3)}")
                                st.z = None
                                _track_f(program, i, st)
                                continue
                            st.z = None
                        elif st.z is not None and abs(st.z - z_after) < 5e-4:
                            st.z = None
                    if program.has_e[i] and not program.rel_e[i]:
                        restore_e(program.e_file[i] - program.de[i])
                    if st.f is not None and "F" not in _code_upper(lines[i]):
                        emit(f"G1 F{fmt(program.f[i], 1)}")
                    st.f = None
                elif k == SETPOS:
                    if program.has_e[i]:
                        st.e = None
                    if program.has_z[i]:
                        st.z = None
                elif program.has_e[i] and not program.rel_e[i]:
                    restore_e(program.e_file[i - 1] if i > 0 else program.start.e)
                out.append(lines[i])
        else:
            _, p, travel = item
            sl = ps.path(p)
            xyz = ps.xyz[sl]
            line0 = int(ps.line_start[p])
            lineN = int(ps.line_stop[p]) - 1
            z_src = program.start_xyz[line0, 2]
            cur_z = z_src if st.z is None else st.z
            if abs(xyz[0, 2] - cur_z) > 5e-4:
                emit(f"G1 Z{fmt(xyz[0, 2], 3)}")
            cur_f = program.f[line0 - 1] if line0 > 0 else program.start.f
            if st.f is not None:
                cur_f = st.f
            rel = bool(program.rel_e[line0])
            if rel:
                e_words = ps.e[sl][1:]
            else:
                e0 = program.e_file[line0] - program.de[line0] if st.e is None else st.e
                e_words = e0 + np.cumsum(ps.e[sl][1:])
            prev = (xyz[0, 0], xyz[0, 1], xyz[0, 2])
            for text in move_lines(xyz[1:], e_words, ps.f[sl][1:], prev, cur_f):
                emit(text)
            end_z = xyz[-1, 2]
            st.z = None if abs(end_z - program.xyz[lineN, 2]) < 5e-4 else float(end_z)
            if not rel:
                st.e = float(e_words[-1]) if len(e_words) else st.e
                if st.e is not None and abs(st.e - program.e_file[lineN]) < 5e-6:
                    st.e = None
            last_f = float(ps.f[sl][-1])
            st.f = None if abs(last_f - program.f[lineN]) < 0.05 else last_f

    if finish:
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
    return out, st


def _code_upper(line: str) -> str:
    return line.split(";", 1)[0].upper()


def _without_z(line: str) -> str:
    import re
    code, sep, comment = line.partition(";")
    return re.sub(r"\s*[Zz]\s*[-+]?(?:\d+\.?\d*|\.\d+)", "", code).rstrip() + (" ;" + comment if sep else "")


def _track_f(program: Program, i: int, st: PrinterState) -> None:
    st.f = None
