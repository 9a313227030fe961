"""Print-time estimate: a firmware-like motion planner over a Program's moves, vectorised.

Model (what Marlin-style firmware does, in the form slicers' estimators emulate it):
- Each move is a block of length L (XYZ distance; |E| for an E-only move) with a nominal
  speed F clamped so that no axis exceeds its M203 maximum feed rate, and an acceleration
  (M204 P printing, T travel, R E-only) clamped so that no axis exceeds its M201 maximum.
- A junction between two blocks is passed at the highest speed v <= both nominal speeds at
  which no axis changes velocity by more than its M205 jerk ("classic jerk"). With the same v
  on both sides the limit depends only on the two directions, so raising any feed rate can
  only raise caps: the estimate is monotonic in feed rate by construction. An axis that
  reverses counts the larger of its two components, not their sum, as Marlin does.
- Starting from rest and coming to rest is allowed at the block's "safe" speed (the jerk
  from zero).
- Entry speeds are limited by a backward pass (each block can still slow down to the next
  entry) and a forward pass (each can be reached from the previous one); each block then runs
  a trapezoid (or triangle) profile.

Both passes are min-plus recurrences on squared speeds, s_i = min(C_i, s_{i+1} + D_i), which a
reversed cumulative minimum solves in closed form. Prefix sums are taken per chunk of moves so
that rounding never grows with the length of the file.

G4 dwells count; heating waits (M109/M190), homing and firmware retraction do not, like the
slicers' own "normal mode" estimates. Arcs (G2/G3) are cut into 1 mm segments, as firmware does.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, fields, replace

import numpy as np

from .errors import ConfigError
from .arcs import arc_lines, arc_polyline
from .gcode import ARC, MOVE, Program, code_part

_CHUNK = 4096
# commands after which the printer starts again from rest (the planner runs empty)
_STOPS = frozenset({"M109", "M190", "M191", "G28", "G29", "M400", "M0", "M1", "M25", "M600", "M226"})
_WORD = re.compile(r"([A-Z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")
_TIME_PART = re.compile(r"(\d+(?:\.\d+)?)\s*([dhms])")


@dataclass(frozen=True)
class Limits:
    """Machine limits (mm/s, mm/s^2), as M201/M203/M204/M205 set them."""

    feed_x: float = 200.0
    feed_y: float = 200.0
    feed_z: float = 12.0
    feed_e: float = 60.0
    accel_x: float = 1000.0
    accel_y: float = 1000.0
    accel_z: float = 200.0
    accel_e: float = 5000.0
    accel_print: float = 1000.0
    accel_travel: float = 1500.0
    accel_retract: float = 1500.0
    jerk_x: float = 8.0
    jerk_y: float = 8.0
    jerk_z: float = 0.4
    jerk_e: float = 5.0
    min_feed_print: float = 0.0
    min_feed_travel: float = 0.0

    @classmethod
    def from_config(cls, config: dict) -> "Limits":
        """From the `evaluate.limits` section (keys feedrate_xy, accel_xy, ... see config.yaml)."""
        c = dict(config.get("evaluate", {}).get("limits", {}))
        mapping = {
            "feedrate_xy": ("feed_x", "feed_y"), "feedrate_z": ("feed_z",), "feedrate_e": ("feed_e",),
            "accel_xy": ("accel_x", "accel_y"), "accel_z": ("accel_z",), "accel_e": ("accel_e",),
            "accel_print": ("accel_print",), "accel_travel": ("accel_travel",),
            "accel_retract": ("accel_retract",),
            "jerk_xy": ("jerk_x", "jerk_y"), "jerk_z": ("jerk_z",), "jerk_e": ("jerk_e",),
        }
        values = {}
        for key, targets in mapping.items():
            if key not in c:
                continue
            v = c[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ConfigError(f"evaluate.limits.{key}", f"must be a number > 0, got {v!r}")
            for t in targets:
                values[t] = float(v)
        return replace(cls(), **values)


def _apply(lim: Limits, code: str) -> Limits:
    """The limits after one M201/M203/M204/M205 command (other commands leave them)."""
    cmd = code.split(None, 1)[0] if code else ""
    words = {k: float(v) for k, v in _WORD.findall(code[len(cmd):])}
    ch: dict[str, float] = {}
    if cmd == "M201":
        for a in "XYZE":
            if a in words and words[a] > 0:
                ch[f"accel_{a.lower()}"] = words[a]
    elif cmd == "M203":
        for a in "XYZE":
            if a in words and words[a] > 0:
                ch[f"feed_{a.lower()}"] = words[a]
    elif cmd == "M204":
        if "S" in words and words["S"] > 0:  # legacy: S sets printing and travel
            ch["accel_print"] = ch["accel_travel"] = words["S"]
        for k, name in (("P", "accel_print"), ("T", "accel_travel"), ("R", "accel_retract")):
            if k in words and words[k] > 0:
                ch[name] = words[k]
    elif cmd == "M205":
        for a in "XYZE":
            if a in words and words[a] >= 0:
                ch[f"jerk_{a.lower()}"] = words[a]
        if "S" in words:
            ch["min_feed_print"] = max(0.0, words["S"])
        if "T" in words:
            ch["min_feed_travel"] = max(0.0, words["T"])
    return replace(lim, **ch) if ch else lim


def _limit_arrays(program: Program, base: Limits) -> dict[str, np.ndarray | float]:
    """Per-line limit values: scalars when the file never changes them after its first move."""
    names = [f.name for f in fields(Limits)]
    events: list[tuple[int, Limits]] = []
    lim = base
    for i, line in enumerate(program.lines):
        if "M20" not in line and "m20" not in line:
            continue
        code = code_part(line.split(";", 1)[0])
        if code[:4] in ("M201", "M203", "M204", "M205"):
            lim = _apply(lim, code)
            events.append((i, lim))
    moves = np.nonzero((program.kind == MOVE) | (program.kind == ARC))[0]
    first_move = int(moves[0]) if len(moves) else len(program)
    # Settings made before any motion apply to the whole file: one value per key.
    head = base
    late = []
    for i, l in events:
        if i < first_move:
            head = l
        else:
            late.append((i, l))
    if not late:
        return {n: getattr(head, n) for n in names}
    n = len(program)
    out = {}
    for name in names:
        arr = np.full(n, getattr(head, name))
        for i, l in late:
            arr[i:] = getattr(l, name)
        out[name] = arr
    return out


@dataclass
class TimeEstimate:
    total: float             # s, whole file
    per_line: np.ndarray     # (n,) s per line (0 for lines that do not move)
    moves: int               # motion blocks planned
    dwell: float             # s of G4 dwells included in total

    def per_layer(self, starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
        c = np.concatenate([[0.0], np.cumsum(self.per_line)])
        return c[np.asarray(stops)] - c[np.asarray(starts)]


def _scan_other(program: Program) -> tuple[np.ndarray, np.ndarray]:
    """Dwell seconds (G4) and planner stops (heating waits, homing, M400, pauses) per line."""
    n = len(program)
    dwell = np.zeros(n)
    stop = np.zeros(n, bool)
    for i in np.nonzero(program.kind != MOVE)[0].tolist():
        line = program.lines[i]
        c = line.lstrip()[:1]
        if c not in ("G", "g", "M", "m"):
            continue
        code = code_part(line.split(";", 1)[0])
        head = code.split(None, 1)[0] if code else ""
        if head in ("G4", "G04"):
            words = {k: float(v) for k, v in _WORD.findall(code[len(head):])}
            if "S" in words:
                dwell[i] = max(0.0, words["S"])
            elif "P" in words:
                dwell[i] = max(0.0, words["P"]) / 1000.0
            stop[i] = True
        elif head in _STOPS:
            stop[i] = True
    return dwell, stop


def _min_plus_backward(cap: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """s_i = min(cap_i, s_{i+1} + gain_i), s_{n-1} = cap_{n-1}; gain_i >= 0."""
    n = len(cap)
    s = np.empty(n)
    carry = np.inf  # s of the first element after the current chunk
    for hi in range(n, 0, -_CHUNK):
        lo = max(0, hi - _CHUNK)
        c = cap[lo:hi]
        g = gain[lo:hi]
        # P_j = sum_{k<j} g_k within the chunk; s_i = min_{j>=i}(c_j + P_j, carry + P_end) - P_i
        p = np.concatenate([[0.0], np.cumsum(g)])
        cand = np.minimum.accumulate((c + p[:-1])[::-1])[::-1]
        cand = np.minimum(cand, carry + p[-1])
        s[lo:hi] = cand - p[:-1]
        s[lo:hi] = np.minimum(s[lo:hi], c)  # exact at pinned entries despite rounding
        carry = s[lo]
    return s


def _min_plus_forward(cap: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """s_i = min(cap_i, s_{i-1} + gain_{i-1}), s_0 = cap_0."""
    r = _min_plus_backward(cap[::-1], np.concatenate([gain[:-1][::-1], [0.0]]))
    return r[::-1]


def _with_arcs(program: Program, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-segment deltas and their source line: each G2/G3 becomes the short segments
    firmware cuts it into (E shared by length); every other line is one segment."""
    n = len(d)
    arcs = arc_lines(program)
    if len(arcs) == 0:
        return d, np.arange(n)
    start = program.start_xyz
    extra_d, extra_owner = [], []
    d = d.copy()
    for i in arcs.tolist():
        pts = arc_polyline(start[i], program.xyz[i], program.lines[i], step=1.0)
        seg = np.diff(pts, axis=0)
        ln = np.linalg.norm(seg, axis=1)
        share = ln / ln.sum() if ln.sum() > 0 else np.full(len(ln), 1.0 / len(ln))
        extra_d.append(np.column_stack([seg, d[i, 3] * share]))
        extra_owner.append(np.full(len(seg), i))
        d[i] = 0.0
    d_all = np.vstack([d] + extra_d)
    owner = np.concatenate([np.arange(n)] + extra_owner)
    order = np.argsort(owner, kind="stable")      # an arc's segments right after its (emptied) row
    return d_all[order], owner[order]


def estimate(program: Program, limits: Limits | None = None) -> TimeEstimate:
    """Seconds to run `program` on a printer with `limits` (the file's own M20x override them)."""
    lim = _limit_arrays(program, limits or Limits())
    n = len(program)
    dwell, stops = _scan_other(program)
    per_line = dwell.copy()
    d = np.zeros((n, 4))
    d[:, :3] = program.xyz - program.start_xyz
    d[:, 3] = program.de
    d, owner = _with_arcs(program, d)
    is_move = ((program.kind == MOVE) | (program.kind == ARC))[owner]
    lxyz = np.sqrt(np.einsum("ij,ij->i", d[:, :3], d[:, :3]))
    e_only = lxyz < 1e-9
    length = np.where(e_only, np.abs(d[:, 3]), lxyz)
    blk = np.nonzero(is_move & (length > 1e-9))[0]
    if len(blk) == 0:
        return TimeEstimate(float(per_line.sum()), per_line, 0, float(dwell.sum()))
    line = owner[blk]                            # the source line of each block

    def at(name: str) -> np.ndarray:
        v = lim[name]
        return np.full(len(blk), v) if np.isscalar(v) else np.asarray(v)[line]

    L = length[blk]
    u = d[blk] / L[:, None]                      # per-axis share of the block's speed
    au = np.abs(u)
    extruding = (d[blk, 3] > 1e-9) & ~e_only[blk]
    travel = ~e_only[blk] & ~extruding
    feed = program.f[line] / 60.0
    feed = np.where(feed > 0, feed, np.where(e_only[blk], at("feed_e"), at("feed_x")))
    feed = np.maximum(feed, np.where(travel, at("min_feed_travel"), at("min_feed_print")))
    axis_feed = np.column_stack([at("feed_x"), at("feed_y"), at("feed_z"), at("feed_e")])
    axis_acc = np.column_stack([at("accel_x"), at("accel_y"), at("accel_z"), at("accel_e")])
    jerk = np.column_stack([at("jerk_x"), at("jerk_y"), at("jerk_z"), at("jerk_e")])
    with np.errstate(divide="ignore", invalid="ignore"):
        v_nom = np.minimum(feed, np.min(np.where(au > 1e-12, axis_feed / au, np.inf), axis=1))
        acc = np.where(e_only[blk], at("accel_retract"),
                       np.where(extruding, at("accel_print"), at("accel_travel")))
        acc = np.minimum(acc, np.min(np.where(au > 1e-12, axis_acc / au, np.inf), axis=1))
        # from or to rest: the velocity jumps by v*|u_a| on every axis
        safe = np.minimum(v_nom, np.min(np.where(au > 1e-12, jerk / au, np.inf), axis=1))
        # junction j between block j-1 and block j, same speed v on both sides
        up, uc = u[:-1], u[1:]
        same = np.sign(up) * np.sign(uc) >= 0
        dv = np.where(same, np.abs(uc - up), np.maximum(np.abs(uc), np.abs(up)))
        jl = np.min(np.where(dv > 1e-12, jerk[1:] / dv, np.inf), axis=1)
    junction = np.minimum(np.minimum(v_nom[:-1], v_nom[1:]), jl)
    # a wait, dwell or homing between two blocks empties the planner: they meet at rest
    cum = np.concatenate([[0], np.cumsum(stops)])
    stopped = (cum[line[1:]] - cum[line[:-1] + 1]) > 0
    junction = np.where(stopped, np.minimum(safe[:-1], safe[1:]), junction)
    # squared entry speeds: cap at junctions, safe start, then backward and forward passes
    m = len(blk)
    cap = np.empty(m + 1)
    cap[0] = safe[0] ** 2
    cap[1:m] = junction ** 2
    cap[m] = safe[-1] ** 2                       # exit of the last block
    gain = np.concatenate([2.0 * acc * L, [0.0]])  # block i links entry i and i+1
    s = _min_plus_backward(cap, gain)
    s = _min_plus_forward(s, gain)
    vi = np.sqrt(np.maximum(s[:-1], 0.0))
    vo = np.sqrt(np.maximum(s[1:], 0.0))
    t = _trapezoid(L, v_nom, acc, vi, vo)
    np.add.at(per_line, line, t)
    return TimeEstimate(float(per_line.sum()), per_line, int(m), float(dwell.sum()))


def _trapezoid(L: np.ndarray, v: np.ndarray, a: np.ndarray, vi: np.ndarray, vo: np.ndarray) -> np.ndarray:
    """Time of each block: accelerate from vi, cruise at v, decelerate to vo (or a triangle)."""
    vi = np.minimum(vi, v)
    vo = np.minimum(vo, v)
    da = (v * v - vi * vi) / (2 * a)
    dd = (v * v - vo * vo) / (2 * a)
    cruise = L - da - dd
    trap = cruise >= 0
    vp = np.sqrt(np.maximum((2 * a * L + vi * vi + vo * vo) / 2, 0.0))
    vp = np.maximum(vp, np.maximum(vi, vo))
    t_trap = (v - vi) / a + (v - vo) / a + np.maximum(cruise, 0.0) / v
    t_tri = (vp - vi) / a + (vp - vo) / a
    return np.where(trap, t_trap, t_tri)


def parse_duration(text: str) -> float | None:
    """Seconds from a slicer's `1d 2h 3m 4s` (any subset); None when nothing is recognised."""
    parts = _TIME_PART.findall(text.lower())
    if not parts:
        return None
    mult = {"d": 86400.0, "h": 3600.0, "m": 60.0, "s": 1.0}
    return sum(float(v) * mult[u] for v, u in parts)


def slicer_estimate(program: Program) -> float | None:
    """The slicer's own estimate in seconds, if the file carries one: PrusaSlicer's
    `; estimated printing time (normal mode)`, else CuraEngine's last `;TIME_ELAPSED:` (its
    header `;TIME:` is a placeholder when sliced from the command line)."""
    text = program.hints.get("estimated_time")
    if text:
        return parse_duration(text)
    for line in reversed(program.lines[-5000:]):
        if line.startswith(";TIME_ELAPSED:"):
            try:
                return float(line.split(":", 1)[1])
            except ValueError:
                return None
    return None
