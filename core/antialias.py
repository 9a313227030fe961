"""Anti-aliasing of one layer (Song et al., section 2.1 and 3): resample, cast, displace, scale.

Input is the layer's extruding paths as the slicer wrote them; output is a PathSet: every
candidate path of the layer resampled, displaced onto the top surface where it is within reach,
with extrusion and feed per segment. Paths whose vertices did not move keep a `touched` flag of
False and the writer copies their source lines verbatim.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .arcs import arc_polyline
from .gcode import ARC, MOVE, Program
from .spatial import PointGrid, ranges, sample_segments


@dataclass(frozen=True)
class Params:
    w: float = 0.8                 # mm, nozzle / path width
    tau: float = 1.25              # mm, outer nozzle diameter
    alpha_deg: float = 45.0        # nozzle side inclination
    s: float = 0.5                 # slicing plane, fraction of h
    t_min_h: float = 0.5           # thickness bounds, fractions of h
    t_max_h: float = 1.5
    t_min_w: float = 0.05          # thickness bounds, fractions of w
    t_max_w: float = 1.1
    resample: float = 1.0          # max segment length, fraction of w
    merge_tol: float = 0.005       # mm
    f_min: float = 13.0 * 60       # mm/min
    overlap: bool = True
    exclude_roles: tuple = ("skirt", "brim", "support", "bridge", "custom", "wipe")
    clearance: float = 0.2         # mm, travel lift clearance over raised beads
    top_nz: float = 0.05           # a hit counts as top-facing above this normal z
    hold: bool = True              # covered run of a top-surface path held at the slab's top

    @classmethod
    def from_config(cls, cfg: dict) -> "Params":
        n, a = cfg["nozzle"], cfg["antialias"]
        return cls(w=n["width"], tau=n["outer_diameter"], alpha_deg=n["side_angle"],
                   s=a["slicing_plane"], t_min_h=a["min_thickness"], t_max_h=a["max_thickness"],
                   t_min_w=a["min_thickness_w"], t_max_w=a["max_thickness_w"],
                   resample=a["resample"], merge_tol=a["merge_tolerance"],
                   f_min=a["min_feedrate"] * 60.0, overlap=a["overlap_reduction"],
                   exclude_roles=tuple(r.lower() for r in a["roles"]["exclude"]),
                   clearance=a["travel_clearance"], hold=a["hold_covered"])

    def delta_bounds(self, h: float) -> tuple[float, float]:
        """Allowed vertical displacement: within the slab [s-h, s] and the thickness bounds."""
        t_lo = max(self.t_min_h * h, self.t_min_w * self.w)
        t_hi = min(self.t_max_h * h, self.t_max_w * self.w)
        return max(self.s * h - h, t_lo - h), min(self.s * h, t_hi - h)


def path_of_vertex(off: np.ndarray) -> np.ndarray:
    """The path of every vertex of a PathSet with these offsets (one repeat of the offsets'
    differences: np.repeat's and np.diff's wrappers cost more than a layer's few hundred)."""
    return np.arange(len(off) - 1).repeat(off[1:] - off[:-1])


@dataclass
class PathSet:
    """The candidate paths of one layer, flattened. Vertex v of path p is at off[p] + k."""

    z: float
    h: float
    line_start: np.ndarray   # (P,) source line of each path's first move
    line_stop: np.ndarray    # (P,) one past its last move
    off: np.ndarray          # (P+1,) vertex offsets
    xyz: np.ndarray          # (V,3) output vertices (the first of a path is its start point)
    delta: np.ndarray        # (V,) vertical displacement applied
    e: np.ndarray            # (V,) extrusion of the segment that ends at v (0 at a path start)
    f: np.ndarray            # (V,) feed of the segment that ends at v, mm/min
    touched: np.ndarray      # (P,) bool: output differs from the source
    role: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.line_start)

    def path(self, p: int) -> slice:
        return slice(int(self.off[p]), int(self.off[p + 1]))

    def raised_samples(self, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points every <= step along the segments that touch a raised vertex: XY, top Z and
        path of each. Along the segments, not only at vertices: a raised run merged back into
        one long segment still covers all of its length."""
        nv = len(self.xyz)
        none = np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64)
        if nv == 0:
            return none
        path_of_v = path_of_vertex(self.off)
        first = np.zeros(nv, bool)
        first[self.off[:-1][np.diff(self.off) > 0]] = True
        raised = self.delta > 1e-6
        end = np.nonzero(~first & (raised | np.roll(raised, 1)))[0]
        if len(end) == 0:
            return none
        a, b = self.xyz[end - 1], self.xyz[end]
        pts, seg = sample_segments(a[:, :2], b[:, :2], step)
        ln = np.linalg.norm(b[:, :2] - a[:, :2], axis=1)
        t = np.clip(np.linalg.norm(pts - a[seg, :2], axis=1) / np.maximum(ln[seg], 1e-12), 0.0, 1.0)
        top = a[seg, 2] + (b[seg, 2] - a[seg, 2]) * t
        return pts, top, path_of_v[end[seg]]

    def raised_points(self, step: float) -> tuple[np.ndarray, np.ndarray]:
        """XY and top Z of points every <= step along the touched paths where they sit above
        the layer's Z: what makes the layer above thinner."""
        pts, top, path = self.raised_samples(step)
        up = (top > self.z + 1e-6) & self.touched[path]
        return pts[up], top[up]


def empty(z: float, h: float) -> PathSet:
    zi = np.zeros(0, np.int64)
    return PathSet(z, h, zi, zi, np.zeros(1, np.int64), np.zeros((0, 3)), np.zeros(0),
                   np.zeros(0), np.zeros(0), np.zeros(0, bool), [], {"vertices": 0, "displaced": 0,
                                                                      "max_delta": 0.0, "paths": 0,
                                                                      "touched": 0})


def _hold_covered(xyz: np.ndarray, path_of_v: np.ndarray, top: np.ndarray, delta: np.ndarray, caster,
                  z: float, hi: float, h: float, top_nz: float) -> np.ndarray:
    """Where a path leaves the surface upward (the surface rises above the slab, within the
    next layer's reach), the run of vertices from there on is held at the slab's top instead of
    dropping back to the layer's Z (the paper leaves them). The next layer covers that run and
    is thinner over it (overlap reduction), so the material is the same; but a path that rises
    to the slab's top and stays there has heights that never fall across the crest, and
    neighbouring lines of a top skin can then be printed in order without cutting each of them
    where the drop was. Only runs that continue the surface along the path are held: an island
    under the next layer would make two drops instead of none."""
    nv = len(xyz)
    on_top = np.zeros(int(path_of_v[-1]) + 1 if nv else 0, bool)
    on_top[path_of_v[top]] = True
    cand = np.nonzero(on_top[path_of_v] & ~top)[0]
    if len(cand) == 0:
        return delta
    dz, nz, hit = caster.nearest(xyz[cand, :2], np.full(len(cand), z), hi, hi + h)
    cov = np.zeros(nv, bool)
    cov[cand[hit & (nz > top_nz)]] = True
    # Runs of covered vertices along a path, and whether a surface vertex borders each.
    same_prev = np.zeros(nv, bool)
    same_prev[1:] = path_of_v[1:] == path_of_v[:-1]
    start = cov & ~(same_prev & np.roll(cov, 1))
    run = np.cumsum(start) - 1
    idx = np.nonzero(cov)[0]
    if len(idx) == 0:
        return delta
    n_runs = int(run[idx].max()) + 1
    left = idx - 1
    right = idx + 1
    by_left = (left >= 0) & same_prev[idx] & top[np.maximum(left, 0)]
    by_right = (right < nv) & np.concatenate([same_prev[1:], [False]])[idx] & top[np.minimum(right, nv - 1)]
    bordered = np.zeros(n_runs, bool)
    np.logical_or.at(bordered, run[idx], by_left | by_right)
    out = delta.copy()
    out[idx[bordered[run[idx]]]] = hi
    return out


def candidate_moves(program: Program, a: int, b: int, exclude_roles: tuple) -> np.ndarray:
    """Lines in [a, b) that anti-aliasing may rewrite: G0/G1 and G2/G3 extrusions in a safe
    state whose role is not excluded (relative-XYZ and inch blocks pass through)."""
    sl = slice(a, b)
    kind = program.kind[sl]
    ok = program.extruding[sl] & ((kind == MOVE) | (kind == ARC)) & ~program.unsafe[sl]
    if exclude_roles and len(program.roles) > 1:
        bad_role = np.array([any(x in r for x in exclude_roles) for r in program.roles], bool)
        ok &= ~bad_role[program.role[sl]]
    return ok


def _resample(program: Program, idx: np.ndarray, brk: np.ndarray, p_of: np.ndarray, n_paths: int,
              step: float) -> tuple:
    """The vertices of the paths made of lines idx (a path starts where brk is set; p_of: the
    path of each line), every line cut in pieces no longer than step. Returns xyz (Z not set),
    off (path p's vertices are off[p] .. off[p + 1] - 1), is_first (a path's start vertex),
    seg_of_v (each vertex's line, as an index into idx; -1 at a path's start), pieces (per line)
    and original (a vertex that ends its line or starts a path: never merged away)."""
    start = program.start_xyz[idx]
    end = program.xyz[idx]
    seg_len = np.linalg.norm(end[:, :2] - start[:, :2], axis=1)
    pieces = np.maximum(1, np.ceil(seg_len / step - 1e-9).astype(np.int64))
    # An arc is followed along its curve, in pieces no longer than a straight line's; once
    # rewritten it is a polyline (G1), like every anti-aliased path.
    arcs = {int(j): arc_polyline(start[j], end[j], program.lines[idx[j]], step=step)[1:]
            for j in np.nonzero(program.kind[idx] == ARC)[0]}
    for j, p in arcs.items():
        pieces[j] = len(p)

    # Vertex layout per path: its start point, then every piece's end point.
    piece_seg = np.repeat(np.arange(len(idx)), pieces)
    k_in_seg = ranges(0, pieces)
    t = (k_in_seg + 1) / pieces[piece_seg]
    pts = start[piece_seg] + (end[piece_seg] - start[piece_seg]) * t[:, None]
    if arcs:
        first_piece = np.cumsum(pieces) - pieces
        for j, p in arcs.items():
            pts[first_piece[j]:first_piece[j] + pieces[j]] = p
    piece_path = p_of[piece_seg]
    pieces_per_path = np.bincount(piece_path, minlength=n_paths)
    off = np.concatenate([[0], np.cumsum(pieces_per_path + 1)])
    nv = int(off[-1])
    xyz = np.empty((nv, 3))
    first_v = off[:-1]
    is_first = np.zeros(nv, bool)
    is_first[first_v] = True
    xyz[first_v] = start[brk]
    xyz[~is_first] = pts
    seg_of_v = np.full(nv, -1, np.int64)
    seg_of_v[~is_first] = piece_seg
    original = is_first.copy()
    original[~is_first] = k_in_seg == pieces[piece_seg] - 1
    if arcs:
        # An arc's points are not on a line: merging them back would cut its curve to chords.
        on_arc = np.zeros(len(idx), bool)
        on_arc[list(arcs)] = True
        original[~is_first] |= on_arc[piece_seg]
    return xyz, off, is_first, seg_of_v, pieces, original


def _merge(delta: np.ndarray, thick: np.ndarray, f_out: np.ndarray, e_out: np.ndarray, original: np.ndarray,
           off: np.ndarray, q: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pieces merged back where nothing varies: flat runs at one height and thickness (to q),
    same feed. Returns the vertices kept, the paths' new offsets and each kept vertex's
    extrusion (its segment absorbs that of the pieces merged into it)."""
    qd = np.round(delta / q)
    qt = np.round(thick / q)
    keep = np.ones(len(delta), bool)
    inner = np.nonzero(~original)[0]      # never a path start nor a segment end
    same_left = (qd[inner] == qd[inner - 1]) & (qt[inner] == qt[inner - 1])
    same_right = (qd[inner] == qd[inner + 1]) & (qt[inner] == qt[inner + 1])
    same_f = np.abs(f_out[inner] - f_out[inner + 1]) < 0.05
    keep[inner[same_left & same_right & same_f]] = False
    e_cum = np.cumsum(e_out)
    kept = np.nonzero(keep)[0]
    new_e = np.diff(np.concatenate([[0.0], e_cum[kept]]))
    new_off = np.searchsorted(kept, off)
    new_e[new_off[:-1]] = 0.0
    return kept, new_off, new_e


def displace(program: Program, a: int, b: int, z: float, h: float, caster, params: Params,
             below: PointGrid | None = None) -> PathSet:
    """Anti-alias the extruding paths of lines [a, b) of a layer at height z, thickness h.

    `below` holds the previous layer's raised vertices (XY, delta): where a bead below was raised,
    this layer's bead there is thinner and gets less material (paper, section 3.3).
    """
    ok = candidate_moves(program, a, b, params.exclude_roles)
    if not ok.any() or not np.isfinite(h):
        return empty(z, h)
    idx = np.nonzero(ok)[0] + a
    # Paths: runs of consecutive candidate lines.
    brk = np.concatenate([[True], np.diff(idx) > 1])
    p_of = np.cumsum(brk) - 1
    n_paths = int(p_of[-1]) + 1
    line_start = idx[brk]
    line_stop = idx[np.concatenate([brk[1:], [True]])] + 1

    xyz, off, is_first, seg_of_v, pieces, original = _resample(program, idx, brk, p_of, n_paths,
                                                                params.resample * params.w)
    nv = len(xyz)
    xyz[:, 2] = z

    # Cast, keep top-facing hits in the window, clamp to the thickness bounds.
    lo, hi = params.delta_bounds(h)
    dz, nz, hit = caster.nearest(xyz[:, :2], xyz[:, 2], params.s * h - h, params.s * h)
    top = hit & (nz > params.top_nz)
    delta = np.where(top, np.nan_to_num(dz), 0.0)
    delta = np.clip(delta, lo, hi)
    delta[np.abs(delta) < 1e-6] = 0.0
    path_of_v = path_of_vertex(off)
    if params.hold:
        delta = _hold_covered(xyz, path_of_v, top, delta, caster, z, hi, h, params.top_nz)

    # Thickness below: a raised bead of the previous layer makes this one thinner.
    raised_below = np.zeros(nv)
    if params.overlap and below is not None and len(below):
        raised_below = np.maximum(0.0, below.max_within(xyz[:, :2], params.w / 2, default=0.0))
    # The layer's own bounds hold h + delta to [h/2, 3h/2] already; what a raised bead below
    # takes away is taken away (paper, 3.3: the flow drops by the overlap), down to the
    # physical minimum: flooring it at h/2 would push material into a gap that is not there.
    thick = np.maximum(h + delta - raised_below, params.t_min_w * params.w)

    # Per piece (vertex v > path start): extrusion and feed from its two ends.
    e_out = np.zeros(nv)
    f_out = np.zeros(nv)
    pv = np.nonzero(~is_first)[0]
    seg = seg_of_v[pv]
    frac = 1.0 / pieces[seg]
    scale = (thick[pv] + thick[pv - 1]) / (2.0 * h)
    e_out[pv] = program.de[idx[seg]] * frac * scale
    f_ini = program.f[idx[seg]]
    ddelta = np.abs(delta[pv] - delta[pv - 1]) / h
    ddelta[ddelta < 1e-6] = 0.0       # ray-cast noise along a level line is no height change
    f_mod = f_ini + np.minimum(ddelta, 1.0) * (params.f_min - f_ini)
    f_out[pv] = np.where(params.f_min < f_ini, f_mod, f_ini)
    xyz[:, 2] = z + delta

    # Which paths changed at all.
    changed_v = (np.abs(delta) > 1e-6) | (raised_below > 1e-6)
    touched = np.zeros(n_paths, bool)
    np.logical_or.at(touched, path_of_v, changed_v)

    kept, new_off, e_final = _merge(delta, thick, f_out, e_out, original, off, params.merge_tol)
    xyz, delta, f_out = xyz[kept], delta[kept], f_out[kept]

    roles = [program.roles[r] for r in program.role[line_start]]
    n_touched = int(touched.sum())
    stats = {
        "paths": n_paths,
        "touched": n_touched,
        "vertices": nv,
        "vertices_out": int(len(kept)),
        "displaced": int((np.abs(delta) > 1e-6).sum()),
        "max_delta": float(np.abs(delta).max()) if len(delta) else 0.0,
    }
    return PathSet(z, h, line_start, line_stop, new_off, xyz, delta, e_final, f_out, touched,
                   roles, stats)
