"""Anti-aliasing properties on programs made in code over an analytic wedge, and on fixtures."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from sublayer.core import antialias, emit, gcode, layers, pipeline
from sublayer.core.antialias import Params
from sublayer.core.config import defaults
from sublayer.core.raycast import Caster

from gcode_gen import layer_program, wedge_mesh, zigzag

ROOT = Path(__file__).resolve().parent.parent
WEDGE = wedge_mesh()
CASTER = Caster(np.asarray(WEDGE.vertices), np.asarray(WEDGE.faces), backend="numpy")


def wedge_top(x):
    return 2.0 + np.asarray(x) * np.tan(np.radians(10.0))


def run(text: str, params: Params, reorder: bool = False):
    prog = gcode.parse(text)
    lay = layers.split(prog)
    eng = pipeline.Engine(CASTER, params, dict(defaults()["order"]))
    out, stats = pipeline.process_program(prog, eng, reorder=reorder)
    return prog, lay, out, stats


def per_layer(prog, lay, params, reorder=False):
    """Run the engine layer by layer and keep each layer's output and path set."""
    eng = pipeline.Engine(CASTER, params, dict(defaults()["order"]))
    state, below, res = emit.PrinterState(), None, []
    for k in range(1, len(lay)):
        a, b = int(lay.start[k]), int(lay.stop[k])
        r, state, below = eng.layer(prog, a, b, float(lay.z[k]), float(lay.h[k]), state, below, reorder)
        res.append((k, a, b, r))
    return res


def layered_job(h: float, rel: bool, spacing: float, angle_x: bool, top: float = 4.2):
    zs = list(np.round(np.arange(h, top + 1e-9, h), 4))
    paths = [[zigzag(0.5, 11.5, 0.5, 8.5, spacing, along_x=(angle_x if k % 2 else not angle_x))]
             for k in range(len(zs))]
    return layer_program(paths, zs, relative_e=rel), zs


def is_subsequence(small, big) -> bool:
    it = iter(big)
    return all(any(x == y for y in it) for x in small)


JOB = st.fixed_dictionaries({
    "h": st.sampled_from([0.2, 0.3, 0.6]), "rel": st.booleans(),
    "spacing": st.floats(0.6, 2.5), "angle_x": st.booleans(), "overlap": st.booleans(),
})


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(job=JOB)
def test_output_z_within_bounds(job):
    text, zs = layered_job(job["h"], job["rel"], job["spacing"], job["angle_x"])
    params = Params(overlap=job["overlap"])
    prog = gcode.parse(text)
    lay = layers.split(prog)
    lo, hi = params.delta_bounds(job["h"])
    state = gcode.State()
    for k, a, b, r in per_layer(prog, lay, params):
        start = gcode.parse(prog.lines[:a]).end
        out = gcode.parse(r.lines, start=start)
        ext = out.extruding
        z = out.xyz[ext, 2]
        assert (z >= lay.z[k] + lo - 1e-6).all() and (z <= lay.z[k] + hi + 1e-6).all()
        assert (z >= lay.z[k] - job["h"] / 2 - 1e-6).all() and (z <= lay.z[k] + job["h"] / 2 + 1e-6).all()
        mv = (out.kind == gcode.MOVE) & ~ext
        travel = mv & (np.linalg.norm(out.xyz[:, :2] - out.start_xyz[:, :2], axis=1) > 1e-9)
        tz = out.xyz[travel, 2]
        # Travels never go below the layer and never higher than a lift over raised beads.
        assert (tz >= lay.z[k] - 1e-6).all()
        # (The layer's last travel goes to the next layer's height.)
        z_next = lay.z[k + 1] if k + 1 < len(lay) else lay.z[k]
        assert (tz <= max(lay.z[k] + hi + params.clearance, z_next) + 1e-6).all()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(job=JOB)
def test_extrusion_follows_thickness(job):
    text, zs = layered_job(job["h"], job["rel"], job["spacing"], job["angle_x"])
    params = Params(overlap=False)
    prog = gcode.parse(text)
    lay = layers.split(prog)
    h = job["h"]
    for k, a, b, r in per_layer(prog, lay, params):
        ps = r.pathset
        for p in range(len(ps)):
            sl = ps.path(p)
            xyz, e, d = ps.xyz[sl], ps.e[sl][1:], ps.delta[sl]
            seg = np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1)
            ok = seg > 1e-6
            rate = e[ok] / seg[ok]
            expect = 0.05 * (2 * h + d[:-1][ok] + d[1:][ok]) / (2 * h)   # gcode_gen's 0.05 mm/mm
            # Merged pieces agree in thickness to the merge tolerance, so that bounds the error.
            assert np.allclose(rate, expect, rtol=params.merge_tol / h + 2e-4, atol=2e-6)
        # At the text level too: the output's total equals the path sets' total.
        start = gcode.parse(prog.lines[:a]).end
        out = gcode.parse(r.lines, start=start)
        src_ext = prog.de[a:b][prog.extruding[a:b]].sum()
        moved = sum(ps.e[ps.path(p)].sum() - prog.de[ps.line_start[p]:ps.line_stop[p]].sum()
                    for p in range(len(ps)) if ps.touched[p])
        assert out.de[out.extruding].sum() == pytest.approx(src_ext + moved, rel=1e-4, abs=1e-4)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(job=JOB)
def test_untouched_lines_verbatim_and_e_consistent(job):
    text, zs = layered_job(job["h"], job["rel"], job["spacing"], job["angle_x"])
    prog, lay, out, stats = run(text, Params(overlap=job["overlap"]))
    assert stats["vertices_displaced"] > 0
    outp = gcode.parse(out)
    # Lines of paths that were rewritten are gone; every other source line is there, in order.
    res = per_layer(prog, lay, Params(overlap=job["overlap"]))
    replaced = np.zeros(len(prog), bool)
    for k, a, b, r in res:
        ps = r.pathset
        for p in np.nonzero(ps.touched)[0]:
            replaced[ps.line_start[p]:ps.line_stop[p]] = True
    kept = [l for l, rep in zip(prog.lines, replaced) if not rep]
    assert is_subsequence(kept, out)
    # The printer's extruder count ends where the file's does (G92 resync in absolute mode).
    if not job["rel"]:
        assert outp.e_file[-1] == pytest.approx(prog.e_file[-1], abs=1e-4)
    # Retractions and unretractions are untouched: same count, same amounts.
    retr_in = prog.de[(prog.de < 0)]
    retr_out = outp.de[(outp.de < 0) & (outp.kind == gcode.MOVE)]
    assert sorted(np.round(retr_in, 4)) == sorted(np.round(retr_out, 4))


@pytest.mark.parametrize("newline", ["\n", "\r\n"], ids=["lf", "crlf"])
def test_no_engine_is_byte_identical(newline):
    text = (ROOT / "fixtures/gcode/wedge10_h0.6_prusa_rel.gcode").read_text().replace("\n", newline)
    prog = gcode.parse(text)
    out, _ = pipeline.process_program(prog, None)
    assert gcode.join(out, prog.crlf) == text


def test_vertices_land_on_the_surface():
    text, zs = layered_job(0.6, True, 1.0, True)
    prog = gcode.parse(text)
    lay = layers.split(prog)
    params = Params()
    lo, hi = params.delta_bounds(0.6)
    for k, a, b, r in per_layer(prog, lay, params):
        ps = r.pathset
        moved = np.abs(ps.delta) > 1e-6
        inside = (ps.delta > lo + 1e-6) & (ps.delta < hi - 1e-6)
        sel = moved & inside
        # Unclamped displaced vertices sit on the analytic wedge top within 1 um.
        assert np.allclose(ps.xyz[sel, 2], wedge_top(ps.xyz[sel, 0]), atol=2e-3)


def test_line_count_stays_near_input():
    text, zs = layered_job(0.6, True, 1.0, False)   # lines across the slope
    prog, lay, out, stats = run(text, Params())
    # Resampling every w would make ~6x; merging back leaves the vertices where the height or
    # the thickness bends: the slab's edges, where a raised run of the layer below starts and
    # ends, and, held, where the covered run ends.
    assert stats["lines_out"] < 2.2 * stats["lines_in"]
    _, _, _, paper = run(text, Params(hold=False))
    assert paper["lines_out"] < 2.2 * paper["lines_in"]


def test_feed_slows_where_height_changes():
    text, zs = layered_job(0.6, True, 1.0, True)
    prog = gcode.parse(text)
    lay = layers.split(prog)
    params = Params(f_min=780.0)
    for k, a, b, r in per_layer(prog, lay, params):
        ps = r.pathset
        if not ps.touched.any():
            continue
        pv = np.nonzero(np.concatenate([[False], np.diff(np.repeat(np.arange(len(ps)), np.diff(ps.off))) == 0]))[0]
        dd = np.abs(ps.delta[pv] - ps.delta[pv - 1])
        f = ps.f[pv]
        assert (f[dd > 1e-3] < 1800).all() and (f[dd < 1e-9] == 1800).all()
        assert (f >= 780 - 1e-6).all()


# ---- the covered run of a top-surface path, and the overlap with the layer below ----------

def _one_path_layer(path: np.ndarray, z: float = 2.6, h: float = 0.6):
    """A two-layer program whose second layer (at z) prints `path`; its lines and layer."""
    prog = gcode.parse(layer_program([[np.array([[0.5, 0.5], [1.5, 0.5]])], [path]], [z - h, z]))
    lay = layers.split(prog)
    return prog, int(lay.start[1]), int(lay.stop[1]), float(lay.z[1]), float(lay.h[1])


def test_a_top_surface_path_holds_the_slab_top_where_the_surface_rises_above_it():
    # Layer at z 2.6, h 0.6 on the 10 degree wedge (top 2 + x tan 10): the surface is inside the
    # slab [2.3, 2.9] for x in [1.7, 5.1], above it but within the next layer for x in (5.1, 8.5].
    path = np.array([[0.5, 5.0], [11.5, 5.0]])
    prog, a, b, z, h = _one_path_layer(path)
    lo, hi = Params().delta_bounds(h)
    held = antialias.displace(prog, a, b, z, h, CASTER, Params(hold=True))
    paper = antialias.displace(prog, a, b, z, h, CASTER, Params(hold=False))
    for ps in (held, paper):
        x, d = ps.xyz[:, 0], ps.delta
        on = (x > 1.8) & (x < 5.0)
        assert np.allclose(ps.xyz[on, 2], wedge_top(x[on]), atol=2e-3)
    xh, dh = held.xyz[:, 0], held.delta
    xp, dp = paper.xyz[:, 0], paper.delta
    covered_h = (xh > 5.2) & (xh < 8.4)
    covered_p = (xp > 5.2) & (xp < 8.4)
    assert covered_h.any() and np.allclose(dh[covered_h], hi)
    assert covered_p.any() and np.allclose(dp[covered_p], 0.0)
    # Held, the heights never fall from the slab's low edge to the end of the covered run.
    run = (xh >= 1.8) & (xh <= 8.4)
    assert (np.diff(dh[run]) >= -1e-9).all()
    # Beyond the next layer's reach the path is interior: back at the layer's Z in both.
    assert np.allclose(dh[xh > 8.7], 0.0)


def test_only_the_run_that_leaves_the_surface_is_held_not_an_island_beyond():
    # Up the slope from the surface (x 4) to deep under the next layer (x 10), then back to x 7:
    # the way up is held where covered; the way back is covered too for x < 8.5, but cut off
    # from the surface by the deep part, so it stays at the layer's Z.
    path = np.array([[4.0, 3.0], [10.0, 3.0], [10.0, 6.0], [7.0, 6.0]])
    prog, a, b, z, h = _one_path_layer(path)
    lo, hi = Params().delta_bounds(h)
    ps = antialias.displace(prog, a, b, z, h, CASTER, Params(hold=True))
    x, y, d = ps.xyz[:, 0], ps.xyz[:, 1], ps.delta

    def along(y0, xs):                       # the path's displacement over x on the line y = y0
        on = np.abs(y - y0) < 1e-6
        o = np.argsort(x[on])
        return np.interp(xs, x[on][o], d[on][o])

    assert np.allclose(along(3.0, np.linspace(5.6, 7.6, 11)), hi)   # between the ramps in and out
    assert np.allclose(along(6.0, np.linspace(7.05, 8.4, 9)), 0.0)


def test_a_path_that_never_meets_the_surface_is_not_held():
    path = np.array([[5.6, 3.0], [8.0, 3.0], [8.0, 6.0], [5.6, 6.0]])   # covered everywhere
    prog, a, b, z, h = _one_path_layer(path)
    ps = antialias.displace(prog, a, b, z, h, CASTER, Params(hold=True))
    assert not ps.touched.any() and np.allclose(ps.delta, 0.0)


class _Flat:
    """A surface at a constant offset from every vertex: each vertex moves by exactly dz."""

    def __init__(self, dz: float):
        self.dz = dz

    def nearest(self, xy, z, lo, hi):
        ok = np.full(len(xy), lo <= self.dz <= hi)
        return np.where(ok, self.dz, np.nan), np.where(ok, 1.0, np.nan), ok


@pytest.mark.parametrize("raised, delta", [(0.28, -0.23), (0.28, 0.0), (0.1, -0.2), (0.0, -0.25)])
def test_a_raised_bead_below_takes_its_overlap_off_the_flow(raised, delta):
    from sublayer.core.spatial import PointGrid
    path = np.array([[2.0, 2.0], [6.0, 2.0]])
    prog, a, b, z, h = _one_path_layer(path)
    params = Params(hold=False, resample=0.5)
    below = PointGrid(np.array([[x, 2.0] for x in np.arange(1.0, 7.01, 0.2)]),
                      np.full(31, raised), params.w / 2)
    ps = antialias.displace(prog, a, b, z, h, _Flat(delta), params, below)
    flat = antialias.displace(prog, a, b, z, h, _Flat(0.0), params, None)
    thick = max(h + delta - raised, params.t_min_w * params.w)
    # The same path laid flat on a flat layer gets h's worth: the ratio is the thickness's.
    assert ps.e.sum() == pytest.approx(flat.e.sum() * thick / h, rel=1e-6)


# ---- arcs -----------------------------------------------------------------------------------

def _arc_program(cx: float, cy: float, r: float, z: float = 2.6, h: float = 0.6) -> str:
    """Two layers; the second prints a counter-clockwise half circle (G3, I J) of radius r
    around (cx, cy) from its right to its left end, then a straight line back."""
    return "\n".join([
        "G21", "G90", "M83", "G92 E0", f"G1 Z{z - h:.3f} F600", "G1 X0.5 Y0.5 F9000",
        "G1 X1.5 Y0.5 E0.05 F1800", f"G1 Z{z:.3f} F600", f"G1 X{cx + r:.3f} Y{cy:.3f} F9000",
        "G1 E0.8 F2100", ";TYPE:Top solid infill", "G1 F1800",
        f"G3 X{cx - r:.3f} Y{cy:.3f} I{-r:.3f} J0 E{0.05 * math.pi * r:.5f}",
        f"G1 X{cx + r:.3f} Y{cy:.3f} E{0.1 * r:.5f}", "G1 E-0.8 F2100", "M104 S0", ""])


@pytest.mark.parametrize("cx, r", [(3.4, 2.0), (6.0, 3.0)])
def test_an_arc_is_anti_aliased_along_its_curve(cx, r):
    # The slab holds the surface for x 1.7..5.1: the first half circle spans it, the second
    # has a long run beyond it that stays at the layer's Z (and must stay a curve).
    cy = 10.0
    prog = gcode.parse(_arc_program(cx, cy, r))
    lay = layers.split(prog)
    a, b, z, h = int(lay.start[1]), int(lay.stop[1]), float(lay.z[1]), float(lay.h[1])
    params = Params(hold=False)
    ps = antialias.displace(prog, a, b, z, h, CASTER, params)
    assert ps.touched.all()
    arc_line = next(i for i in range(a, b) if prog.lines[i].startswith("G3"))
    p = int(np.nonzero(ps.line_start <= arc_line)[0][-1])
    xyz = ps.xyz[ps.path(p)]
    on_arc = xyz[:, 1] > cy + 1e-6            # the half circle lies at y > cy, the chord at cy
    assert on_arc.sum() >= 6
    rad = np.hypot(xyz[on_arc, 0] - cx, xyz[on_arc, 1] - cy)
    assert np.allclose(rad, r, atol=1e-6)    # on the curve, not on its chord
    # No piece of the arc longer than the resampling step (a merged run would be a chord), and
    # the vertices follow the surface.
    k_end = int(np.argmin(np.hypot(xyz[:, 0] - (cx - r), xyz[:, 1] - cy)))   # the arc's end vertex
    seg = np.linalg.norm(np.diff(xyz[:k_end + 1, :2], axis=0), axis=1)
    assert seg.max() <= params.resample * params.w + 1e-6
    lo, hi = params.delta_bounds(h)
    inside = on_arc & (np.abs(ps.delta) > 1e-6) & (ps.delta > lo + 1e-6) & (ps.delta < hi - 1e-6)
    assert inside.sum() >= 3
    assert np.allclose(xyz[inside, 2], wedge_top(xyz[inside, 0]), atol=2e-3)
    # The written layer: the arc became G1 moves whose points are on the circle.
    eng = pipeline.Engine(CASTER, params, dict(defaults()["order"]))
    res, _, _ = eng.layer(prog, a, b, z, h, emit.PrinterState(), None, False)
    assert not any(l.startswith(("G2", "G3")) for l in res.lines)
    out = gcode.parse(prog.lines[:a] + res.lines)
    ext = np.nonzero(out.extruding)[0]
    ext = ext[ext >= a]
    pts = out.xyz[ext]
    up = pts[:, 1] > cy + 1e-6
    assert np.allclose(np.hypot(pts[up, 0] - cx, pts[up, 1] - cy), r, atol=2e-3)
    # Extrusion follows thickness: what the arc laid, scaled by its mean thickness.
    e_src = float(prog.de[arc_line])
    sl = ps.path(p)
    e_arc = ps.e[sl][1:k_end + 1].sum()
    d = ps.delta[sl][:k_end + 1]
    mid = (2 * h + d[:-1] + d[1:]) / (2 * h)          # equal pieces: the plain mean is the arc's
    assert e_arc == pytest.approx(e_src * mid.mean(), rel=0.02)


def test_an_arc_out_of_reach_stays_verbatim():
    cx, cy, r = 6.8, 10.0, 1.0                 # x 5.8..7.8: above the slab, nothing in reach
    text = _arc_program(cx, cy, r)
    prog = gcode.parse(text)
    lay = layers.split(prog)
    a, b, z, h = int(lay.start[1]), int(lay.stop[1]), float(lay.z[1]), float(lay.h[1])
    eng = pipeline.Engine(CASTER, Params(hold=False), dict(defaults()["order"]))
    res, _, _ = eng.layer(prog, a, b, z, h, emit.PrinterState(), None, False)
    assert res.lines == prog.lines[a:b]


def test_raised_points_cover_a_merged_raised_run_along_its_length():
    from sublayer.core.antialias import PathSet
    xyz = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.2], [6.0, 0.0, 1.2], [7.0, 0.0, 1.0], [9.0, 0.0, 1.0]])
    ps = PathSet(1.0, 0.6, np.array([0]), np.array([4]), np.array([0, 5]), xyz, xyz[:, 2] - 1.0,
                 np.zeros(5), np.zeros(5), np.array([True]), ["Top solid infill"], {})
    pts, top = ps.raised_points(0.4)
    on_run = (pts[:, 0] > 1.0) & (pts[:, 0] < 6.0)
    assert on_run.sum() >= 12 and np.allclose(top[on_run], 1.2)
    assert np.diff(np.sort(pts[:, 0])).max() <= 0.4 + 1e-9
    assert (pts[:, 0] < 7.0 + 1e-9).all()            # nothing where the path is back at the layer's Z
    ps.touched[:] = False
    assert len(ps.raised_points(0.4)[0]) == 0


@pytest.mark.parametrize("name", ["wedge10", "roof", "dome"])
def test_material_is_conserved_where_layers_overlap(name, tmp_path):
    # A raised bead makes the bead above it thinner by as much: the file's filament stays
    # within 1 % of the slicer's (held top skins raise whole runs by h/2).
    st = pipeline.process_file(str(ROOT / f"fixtures/gcode/{name}_h0.6_prusa_rel.gcode"),
                               str(ROOT / f"fixtures/meshes/{name}.stl"), str(tmp_path / "out.gcode"),
                               check=False)
    prog = gcode.parse((ROOT / f"fixtures/gcode/{name}_h0.6_prusa_rel.gcode").read_text())
    out = gcode.parse((tmp_path / "out.gcode").read_text())
    e_in = prog.de[prog.extruding].sum()
    e_out = out.de[out.extruding].sum()
    assert st["vertices_displaced"] > 0
    assert e_out == pytest.approx(e_in, rel=0.01)
