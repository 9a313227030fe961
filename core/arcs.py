"""G2/G3 arcs as polylines, for the printed-surface model and the print-time estimate.

The Program keeps an arc's end point only; its centre (I J offsets, or radius R) is read back
from the source line. Z (a helix) is interpolated linearly along the arc. A line whose centre
cannot be read (no I/J/R, or a radius too short for the chord) stays a chord.
"""
from __future__ import annotations

import math
import re

import numpy as np

from .gcode import ARC, Program, code_part

_WORD = re.compile(r"([A-Z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")


def _centre(p0: np.ndarray, p1: np.ndarray, words: dict, cw: bool, scale: float) -> np.ndarray | None:
    if "I" in words or "J" in words:
        return p0[:2] + np.array([float(words.get("I", 0)), float(words.get("J", 0))]) * scale
    if "R" not in words:
        return None
    r = float(words["R"]) * scale
    d = p1[:2] - p0[:2]
    chord = math.hypot(*d)
    if chord < 1e-9 or abs(r) < chord / 2 - 1e-9:
        return None
    mid = (p0[:2] + p1[:2]) / 2
    off = math.sqrt(max(r * r - chord * chord / 4, 0.0))
    perp = np.array([-d[1], d[0]]) / chord
    # R > 0: the short way round; clockwise puts the centre to the right of the chord
    side = -1.0 if cw else 1.0
    if r < 0:
        side = -side
    return mid + side * off * perp


def arc_polyline(p0: np.ndarray, p1: np.ndarray, line: str, step: float = 0.5,
                 inch: bool = False) -> np.ndarray:
    """Points from p0 to p1 (both included) along the arc of `line`, at most `step` mm apart."""
    code = code_part(line.split(";", 1)[0])
    words = dict(_WORD.findall(code))
    cw = float(words.get("G", 2)) == 2.0
    p0 = np.asarray(p0, float)
    p1 = np.asarray(p1, float)
    c = _centre(p0, p1, words, cw, 25.4 if inch else 1.0)
    if c is None:
        return np.vstack([p0, p1])
    a0 = math.atan2(p0[1] - c[1], p0[0] - c[0])
    a1 = math.atan2(p1[1] - c[1], p1[0] - c[0])
    r = math.hypot(p0[0] - c[0], p0[1] - c[1])
    sweep = a1 - a0
    if cw:
        sweep = sweep if sweep < 0 else sweep - 2 * math.pi
    else:
        sweep = sweep if sweep > 0 else sweep + 2 * math.pi
    if abs(sweep) < 1e-12:           # same start and end: a full circle
        sweep = -2 * math.pi if cw else 2 * math.pi
    k = max(2, int(math.ceil(abs(sweep) * r / step)) + 1)
    t = np.linspace(0.0, 1.0, k)
    ang = a0 + sweep * t
    pts = np.column_stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang), p0[2] + (p1[2] - p0[2]) * t])
    pts[-1] = p1
    return pts


def arc_lines(program: Program) -> np.ndarray:
    """Indices of the program's G2/G3 lines."""
    return np.nonzero(program.kind == ARC)[0]


def arc_lengths(program: Program) -> dict[int, float]:
    """Path length of each arc line (line index -> mm)."""
    out = {}
    start = program.start_xyz
    for i in arc_lines(program).tolist():
        pts = arc_polyline(start[i], program.xyz[i], program.lines[i], step=0.2)
        out[i] = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    return out
