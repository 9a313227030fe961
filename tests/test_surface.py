"""core.surface (printed height field) and core.surface_error (samples, visibility, errors).

The staircase checks run on real PrusaSlicer output (fixtures/gcode) and on a synthetic
flat-layer raster of the wedge made in code, against the analytic mean |error|.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcode_gen import layer_program
from sublayer.core import surface, surface_error
from sublayer.core.config import defaults
from sublayer.core.evaluate import evaluate_programs, load_program
from sublayer.core.gcode import parse
from sublayer.core.mesh import Mesh, load_mesh
from sublayer.core.raycast import Caster

FIX = "fixtures/gcode/"
WEDGE = "fixtures/meshes/wedge10.stl"


def _cfg(samples: int = 20000) -> dict:
    cfg = defaults()
    cfg["evaluate"]["samples"] = samples
    return cfg


# ---- the height field ----------------------------------------------------------------------

def _beads(segs, w=0.8):
    a = np.array([s[0] for s in segs], float)
    b = np.array([s[1] for s in segs], float)
    return surface.Beads(a, b, w, np.arange(len(a)))


def test_single_bead_covers_its_capsule_at_its_height():
    bd = _beads([((0, 0, 1.0), (4, 0, 1.0))])
    hf = surface.rasterise(bd, np.array([-2, -2]), np.array([6, 2]), 0.05)
    xy = np.array([[2, 0], [2, 0.38], [2, 0.43], [-0.38, 0], [-0.43, 0], [4.2, 0.2], [2, -1]])
    z = hf.at(xy)
    assert np.allclose(z[[0, 1, 3, 5]], 1.0)
    assert np.all(np.isneginf(z[[2, 4, 6]]))


def test_highest_bead_wins_and_sloped_bead_follows_its_z():
    bd = _beads([((0, 0, 1.0), (4, 0, 1.0)), ((2, -2, 1.5), (2, 2, 1.5)), ((0, 1, 1.0), (4, 1, 2.0))])
    hf = surface.rasterise(bd, np.array([-1, -3]), np.array([5, 3]), 0.05)
    assert hf.at(np.array([[2.0, 0.0]]))[0] == pytest.approx(1.5)       # crossing: the higher one
    assert hf.at(np.array([[1.0, 0.0]]))[0] == pytest.approx(1.0)
    # the sloped bead: z = 1 + x/4 along it (cell centres are within half a cell of the query)
    for x in (0.5, 1.0, 3.0, 3.5):
        assert hf.at(np.array([[x, 1.0]]))[0] == pytest.approx(1 + x / 4, abs=0.05 / 4 + 1e-9)


@settings(max_examples=25)
@given(st.lists(st.tuples(*[st.floats(-3, 3)] * 2, st.floats(0, 2), *[st.floats(-3, 3)] * 2,
                          st.floats(0, 2)), min_size=1, max_size=12),
       st.floats(0.2, 1.0))
def test_rasterise_matches_brute_force(segs, w):
    """Culling and chunking never change the result: every cell equals the direct maximum."""
    a = np.array([s[:3] for s in segs])
    b = np.array([s[3:] for s in segs])
    bd = surface.Beads(a, b, w, np.arange(len(a)))
    lo, hi, cell = np.array([-4.0, -4.0]), np.array([4.0, 4.0]), 0.1
    hf = surface.rasterise(bd, lo, hi, cell)
    nx, ny = hf.z.shape
    cx = lo[0] + (np.arange(nx) + 0.5) * cell
    cy = lo[1] + (np.arange(ny) + 0.5) * cell
    P = np.stack(np.meshgrid(cx, cy, indexing="ij"), -1).reshape(-1, 2)
    best = np.full(len(P), -np.inf)
    for s0, s1 in zip(a, b):
        d = s1[:2] - s0[:2]
        l2 = d @ d
        t = np.clip(((P - s0[:2]) @ d) / l2, 0, 1) if l2 > 0 else np.zeros(len(P))
        e = P - (s0[:2] + t[:, None] * d)
        inside = np.einsum("ij,ij->i", e, e) <= (w / 2) ** 2
        best = np.where(inside, np.maximum(best, s0[2] + t * (s1[2] - s0[2])), best)
    got = hf.z.reshape(-1)
    both = np.isfinite(best)
    assert np.array_equal(np.isfinite(got), both)
    assert np.allclose(got[both], best[both])


# ---- samples and visibility ------------------------------------------------------------------

def test_samples_are_area_uniform_and_seeded():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [13, 0, 0], [10, 2, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])            # areas 0.5 and 3: 1/7 and 6/7
    s1 = surface_error.sample_surface(v, f, 20000, seed=3)
    s2 = surface_error.sample_surface(v, f, 20000, seed=3)
    assert np.array_equal(s1.points, s2.points)
    share = np.mean(s1.points[:, 0] < 5)
    assert share == pytest.approx(1 / 7, abs=0.01)
    assert s1.area == pytest.approx(3.5)
    # inside the triangles
    small = s1.points[s1.points[:, 0] < 5]
    assert np.all(small[:, 0] + small[:, 1] <= 1 + 1e-9) and np.all(small >= -1e-12)


def _two_boxes():
    """A 10 mm cube and, floating above its +X half, a slab: the cube's top under the slab is
    hidden; the slab's top and the cube's uncovered top are visible."""
    import trimesh
    a = trimesh.creation.box(extents=(10, 10, 10))
    a.apply_translation([5, 5, 5])
    b = trimesh.creation.box(extents=(5, 10, 1))
    b.apply_translation([7.5, 5, 15.5])
    m = trimesh.util.concatenate([a, b])
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def test_visibility_excludes_undersides_and_hidden_tops():
    v, f = _two_boxes()
    s = surface_error.sample_surface(v, f, 20000, seed=1, caster=Caster(v, f))
    p, nz = s.points, s.normals[:, 2]
    cube_top = (np.abs(p[:, 2] - 10) < 1e-9) & (nz > 0.5)
    hidden = cube_top & (p[:, 0] > 5 + 1e-6)
    open_top = cube_top & (p[:, 0] < 5 - 1e-6)
    assert hidden.sum() > 100 and open_top.sum() > 100
    assert not s.visible[hidden].any()
    assert s.visible[open_top].all()
    assert not s.visible[nz < -0.5].any()                         # every underside
    slab_top = (np.abs(p[:, 2] - 16) < 1e-9) & (nz > 0.5)
    assert s.visible[slab_top].all()
    walls = np.abs(nz) < 1e-9
    cube_wall_out = walls & (p[:, 0] < 1e-9)                      # x = 0 face, open above
    assert s.visible[cube_wall_out].all()


def test_normal_and_vertical_error_on_a_tilted_plane():
    """A 10 degree plane printed 0.1 mm too high everywhere: vertical +0.1, normal 0.1 cos 10."""
    ang = math.radians(10)
    v = np.array([[0, 0, 0], [10, 0, 10 * math.tan(ang)], [10, 10, 10 * math.tan(ang)], [0, 10, 0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    s = surface_error.sample_surface(v, f, 3000, seed=2)
    cell = 0.02
    lo, hi = np.array([-1.0, -1.0]), np.array([11.0, 11.0])
    nx, ny = np.ceil((hi - lo) / cell).astype(int)
    cx = lo[0] + (np.arange(nx) + 0.5) * cell
    z = np.repeat((cx * math.tan(ang) + 0.1)[:, None], ny, axis=1)
    hf = surface.HeightField(lo, cell, z)
    inner = (s.points[:, 0] > 1) & (s.points[:, 0] < 9)
    e = surface_error.surface_error(s, hf)
    assert np.allclose(e.vertical[inner], 0.1, atol=cell * math.tan(ang) + 1e-9)
    assert np.allclose(e.normal[inner], 0.1 * math.cos(ang), atol=0.004)
    assert e.bands["5-15"]["samples"] == len(s) and e.bands["0-5"]["samples"] == 0


# ---- the staircase ---------------------------------------------------------------------------

@pytest.mark.parametrize("s", [0.5, 0.25, 0.0])
def test_staircase_formula(s):
    h = 0.6
    z = np.linspace(12, 12 + 130 * h, 2_000_000, endpoint=False)  # whole periods of a uniform slope
    tops = np.arange(1, 200) * h                  # layer k has its top at k h, cut at k h - h + s h
    cuts = tops - h + s * h
    # the topmost layer covering z is the last one whose cut is below the surface
    top = tops[np.searchsorted(cuts, z, side="left") - 1]
    assert np.mean(np.abs(top - z)) == pytest.approx(surface_error.staircase_mean_abs(h, s), rel=1e-3)


def _prism(profile_xz, y0: float, y1: float) -> Mesh:
    """Closed prism: a convex XZ profile swept from y0 to y1, faces wound outward."""
    p = np.asarray(profile_xz, float)
    n = len(p)
    v = np.vstack([np.column_stack([p[:, 0], np.full(n, y), p[:, 1]]) for y in (y0, y1)])
    f = [[0, i, i + 1] for i in range(1, n - 1)] + [[n, n + i + 1, n + i] for i in range(1, n - 1)]
    for i in range(n):
        j = (i + 1) % n
        f += [[i, n + i, n + j], [i, n + j, j]]
    f = np.array(f, np.int64)
    a, b, c = (v[f[:, k]] for k in range(3))
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        f = f[:, ::-1].copy()
    return Mesh(v, f, "prism", True)


def _wedge_raster(h: float, w: float = 0.8) -> tuple[str, object]:
    """Flat layers of thickness h filling a 10 degree slope (x 100..120) that ends in a plateau
    (x 120..126), the way a slicer would: each layer covers x where the top surface is above the
    layer's mid-plane, raster lines along Y. The plateau keeps the slope's top layers whole."""
    tan = math.tan(math.radians(10))
    ztop = 2 + 20 * tan
    mesh = _prism([(100, 0), (126, 0), (126, ztop), (120, ztop), (100, 2)], 100, 120)
    layers, zs = [], []
    for k in range(1, 100):
        zk = k * h
        mid = zk - h / 2
        if mid > ztop:
            break
        x_lo = 100 + min(20.0, max(0.0, (mid - 2) / tan))
        xs = np.arange(x_lo + w / 2, 126 - w / 2 + 1e-9, w)
        # a perimeter closes the raster's round line ends, as a slicer's would
        perim = np.array([[x_lo + w / 2, 100 + w / 2], [126 - w / 2, 100 + w / 2],
                          [126 - w / 2, 120 - w / 2], [x_lo + w / 2, 120 - w / 2], [x_lo + w / 2, 100 + w / 2]])
        layers.append([perim] + [np.array([[x, 100 + w], [x, 120 - w]]) for x in xs])
        zs.append(round(zk, 4))
    return layer_program(layers, zs), mesh


@pytest.mark.parametrize("h", [0.6, 0.3])
def test_synthetic_flat_wedge_error_is_the_staircase(h):
    text, mesh = _wedge_raster(h)
    prog = parse(text, name=f"raster_h{h}")
    ev = evaluate_programs(mesh, [prog], _cfg(8000), transform="none")
    band = ev.files[0].bands["5-15"]["vertical"]
    # the beads' square ends at the region's low edge and the 0.05 mm grid: a few percent
    assert band["mean"] == pytest.approx(surface_error.staircase_mean_abs(h), rel=0.05)
    assert band["coverage"] > 0.97


@pytest.mark.parametrize("name,h", [("wedge10_h0.6_prusa_rel.gcode", 0.6), ("wedge10_h0.2_prusa_rel.gcode", 0.2)])
def test_prusaslicer_flat_wedge_error_is_about_h_over_4(name, h):
    mesh, _ = load_mesh(WEDGE)
    ev = evaluate_programs(mesh, [load_program(FIX + name)], _cfg(), transform="none")
    band = ev.files[0].bands["5-15"]
    assert band["samples"] > 5000
    # within 15 %: the slicer's bead spacing and perimeters bend the ideal staircase a little
    assert band["vertical"]["mean"] == pytest.approx(h / 4, rel=0.15)
    assert band["vertical"]["coverage"] > 0.99
    assert abs(band["vertical"]["bias"]) < 0.1 * h
    assert ev.files[0].bands["0-5"]["samples"] == 0


def _shifted(prog, dx: float):
    """The same program printed dx mm further along +X."""
    return dataclasses.replace(prog, name="shifted", xyz=prog.xyz + [dx, 0.0, 0.0],
                               start=dataclasses.replace(prog.start, x=prog.start.x + dx))


def test_shifted_file_shows_larger_error():
    mesh, _ = load_mesh(WEDGE)
    prog = load_program(FIX + "wedge10_h0.6_prusa_rel.gcode")
    moved = _shifted(prog, 1.0)
    ev = evaluate_programs(mesh, [prog, moved], _cfg(8000), transform="none")
    base, shifted = (f.bands["5-15"] for f in ev.files)
    assert shifted["vertical"]["mean"] > 1.2 * base["vertical"]["mean"]
    assert shifted["normal"]["mean"] > 1.2 * base["normal"]["mean"]
    # printed 1 mm further up the slope (+x), the print under each point is the one made for
    # 1 mm lower down: on average tan(10 deg) * 1 mm too low
    assert shifted["vertical"]["bias"] - base["vertical"]["bias"] == pytest.approx(-math.tan(math.radians(10)), abs=0.04)


def test_auto_placement_comes_from_the_first_file_only():
    """With auto placement a shifted second file is not re-centred onto the mesh."""
    mesh, _ = load_mesh(WEDGE)
    prog = load_program(FIX + "wedge10_h0.6_prusa_rel.gcode")
    moved = _shifted(prog, 1.0)
    ev = evaluate_programs(mesh, [prog, moved], _cfg(4000), transform="auto")
    assert ev.files[1].bands["5-15"]["vertical"]["mean"] > 1.2 * ev.files[0].bands["5-15"]["vertical"]["mean"]


# ---- arcs ------------------------------------------------------------------------------------

@pytest.mark.parametrize("cmd,through,not_through", [
    ("G3 X90 Y100 I-10 J0 E1", (100, 110), (100, 90)),     # counter-clockwise: over the top
    ("G2 X90 Y100 I-10 J0 E1", (100, 90), (100, 110)),     # clockwise: under
    ("G2 X90 Y100 R10 E1", (100, 90), (100, 110)),         # R across a diameter: centre mid-chord
    # a quarter chord with R10: the short clockwise arc has its centre at (110, 110)
    ("G2 X100 Y110 R10 E1", (110 - 10 / 2 ** 0.5, 110 - 10 / 2 ** 0.5), (100 + 10 / 2 ** 0.5, 100 + 10 / 2 ** 0.5)),
])
def test_arc_beads_follow_the_arc(cmd, through, not_through):
    prog = parse(f"G90\nM83\nG1 X110 Y100 Z0.3 F1200\n{cmd}\n")
    hf = surface.printed_surface(prog, np.array([80.0, 80.0]), np.array([120.0, 120.0]), 0.8)
    z = hf.at(np.array([through, not_through, (105, 105)], float))
    assert z[0] == pytest.approx(0.3) and np.isneginf(z[1]) and np.isneginf(z[2])   # not the chord
