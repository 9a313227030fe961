"""Vertical ray caster: analytic meshes, edge cases, and numpy/embree/brute-force agreement."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sublayer.core.errors import SublayerError
from sublayer.core.raycast import Caster, embree_available

HAS_EMBREE = embree_available()
needs_embree = pytest.mark.skipif(not HAS_EMBREE, reason="embreex not importable here (no wheel for this platform)")
BACKENDS = ["numpy", pytest.param("embree", marks=needs_embree)]

SLOPE = (0.12, -0.05)  # tilted top: z = 3 + 0.12 x - 0.05 y


def plane(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 3.0 + SLOPE[0] * x + SLOPE[1] * y


# ---------------------------------------------------------------- meshes made in code
@functools.cache
def tilted_box() -> trimesh.Trimesh:
    """Box [0,8]x[0,8]x[0,1], subdivided (many shared edges), top moved onto the tilted plane."""
    m = trimesh.creation.box(bounds=[[0, 0, 0], [8, 8, 1]])
    for _ in range(3):
        m = m.subdivide()
    v = m.vertices.copy()
    top = v[:, 2] == 1
    v[top, 2] = plane(v[top, 0], v[top, 1])
    return trimesh.Trimesh(v, m.faces, process=False)


@functools.cache
def sphere() -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    m.apply_translation([50.0, 40.0, 10.0])  # bed coordinates, like a placed model
    return m


@functools.cache
def lumpy() -> trimesh.Trimesh:
    """An icosphere with jittered vertices: general-position triangles of all slopes."""
    m = trimesh.creation.icosphere(subdivisions=2, radius=6.0)
    rng = np.random.default_rng(7)
    return trimesh.Trimesh(m.vertices * rng.uniform(0.8, 1.2, (len(m.vertices), 1)), m.faces, process=False)


@functools.cache
def shelf() -> trimesh.Trimesh:
    """Overhang: a slab [0,6]^2 x [0,1] and a floating roof [0,6]^2 x [1.2,2]."""
    a = trimesh.creation.box(bounds=[[0, 0, 0], [6, 6, 1]])
    b = trimesh.creation.box(bounds=[[0, 0, 1.2], [6, 6, 2]])
    return trimesh.util.concatenate([a, b])


@functools.cache
def fan() -> trimesh.Trimesh:
    """A cylinder tipped by 5 degrees: caps of long thin slivers across many grid cells, and
    steep (not vertical) walls."""
    m = trimesh.creation.cylinder(radius=20.0, height=5.0, sections=256)
    m.apply_transform(trimesh.transformations.rotation_matrix(np.radians(5), [1, 0, 0]))
    m.apply_translation([110.0, 90.0, 10.0])
    return m


MESHES = {"tilted_box": tilted_box, "sphere": sphere, "lumpy": lumpy, "shelf": shelf, "fan": fan}


@functools.cache
def caster(mesh: str, backend: str) -> Caster:
    m = MESHES[mesh]()
    return Caster(m.vertices, m.faces, backend=backend)


# ---------------------------------------------------------------- brute-force oracle
def brute(m: trimesh.Trimesh, xy: np.ndarray, z: np.ndarray, lo, hi) -> tuple[np.ndarray, ...]:
    """Every triangle against every point, by solving for barycentric coordinates.

    Returns (dz, nz, hit, gap): gap is the |dz| margin to the second-nearest hit (inf if none),
    so that exact ties (either answer is right) can be left out of comparisons."""
    tri = m.vertices[m.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nz = n[:, 2] / np.linalg.norm(n, axis=1)
    tri, nz = tri[np.abs(nz) > 1e-9], nz[np.abs(nz) > 1e-9]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    px = xy[:, None, 0] - tri[None, :, 0, 0]
    py = xy[:, None, 1] - tri[None, :, 0, 1]
    u = (px * e2[:, 1] - py * e2[:, 0]) / det
    v = (e1[:, 0] * py - e1[:, 1] * px) / det
    zh = tri[None, :, 0, 2] + u * e1[:, 2] + v * e2[:, 2]
    dz = zh - z[:, None]
    lo = np.broadcast_to(lo, z.shape)[:, None]
    hi = np.broadcast_to(hi, z.shape)[:, None]
    ok = (u >= 0) & (v >= 0) & (u + v <= 1) & (dz >= lo) & (dz <= hi)
    absdz = np.where(ok, np.abs(dz), np.inf)
    k = absdz.argmin(axis=1)
    hit = ok.any(axis=1)
    rows = np.arange(len(z))
    two = np.sort(absdz, axis=1)[:, :2] if absdz.shape[1] > 1 else np.full((len(z), 2), np.inf)
    with np.errstate(invalid="ignore"):
        gap = np.where(hit, two[:, 1] - two[:, 0], np.inf)
    return np.where(hit, dz[rows, k], np.nan), np.where(hit, nz[k], np.nan), hit, gap


def near_edge(m: trimesh.Trimesh, xy: np.ndarray, tol: float) -> np.ndarray:
    """Points within tol (XY) of any mesh edge: where the answer may flip between triangles."""
    seg = m.vertices[m.edges_unique][:, :, :2]
    a, d = seg[:, 0], seg[:, 1] - seg[:, 0]
    t = ((xy[:, None] - a[None]) * d[None]).sum(-1) / np.maximum((d * d).sum(-1), 1e-300)
    closest = a[None] + np.clip(t, 0, 1)[..., None] * d[None]
    return (np.linalg.norm(xy[:, None] - closest, axis=-1) < tol).any(axis=1)


def near_window_end(dz: np.ndarray, lo, hi, tol: float) -> np.ndarray:
    lo, hi = np.broadcast_to(lo, dz.shape), np.broadcast_to(hi, dz.shape)
    return (np.abs(dz - lo) < tol) | (np.abs(dz - hi) < tol)


# ---------------------------------------------------------------- analytic cases
@pytest.mark.parametrize("backend", BACKENDS)
def test_tilted_plane_height_and_normal(backend):
    c = caster("tilted_box", backend)
    rng = np.random.default_rng(1)
    xy = rng.uniform(0.01, 7.99, (500, 2))
    z = plane(xy[:, 0], xy[:, 1]) + rng.uniform(-0.25, 0.25, 500)
    dz, nz, hit = c.nearest(xy, z, -0.3, 0.3)
    assert hit.all()
    np.testing.assert_allclose(dz, plane(xy[:, 0], xy[:, 1]) - z, atol=1e-9)
    np.testing.assert_allclose(nz, 1 / np.sqrt(1 + SLOPE[0] ** 2 + SLOPE[1] ** 2), rtol=1e-12)
    # from just above the floor the nearest surface is the floor, facing down
    dz, nz, hit = c.nearest(xy, np.full(500, 0.1), -0.3, 0.3)
    assert hit.all()
    np.testing.assert_allclose(dz, -0.1, atol=1e-12)
    np.testing.assert_allclose(nz, -1.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_shared_edges_and_vertices_are_not_lost(backend):
    """Subdivided box: vertices on a 1 mm grid, edges through them; query exactly there."""
    c = caster("tilted_box", backend)
    g = np.arange(0.5, 8.0, 0.5)  # vertices (integers) and edge midpoints (halves)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    pts = np.column_stack([np.r_[x, x + 0.25], np.r_[y, y + 0.25]])  # + points on diagonals
    pts = pts[(pts < 8).all(axis=1)]
    z = plane(pts[:, 0], pts[:, 1]) - 0.1
    dz, nz, hit = c.nearest(pts, z, -0.3, 0.3)
    assert hit.all(), pts[~hit][:5]
    np.testing.assert_allclose(dz, 0.1, atol=1e-9)
    assert (nz > 0).all()


def heightfield(n: int = 24, seed: int = 5) -> trimesh.Trimesh:
    """A bumpy open surface over a jittered grid: edges at arbitrary angles, no nice numbers."""
    rng = np.random.default_rng(seed)
    g = np.arange(n, dtype=float)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    x = x + rng.uniform(-0.3, 0.3, x.shape) + 100.123
    y = y + rng.uniform(-0.3, 0.3, y.shape) + 73.456
    z = 2 + 0.2 * np.sin(x) * np.cos(1.3 * y)
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    faces = np.r_[np.column_stack([i, i + 1, i + n + 1]), np.column_stack([i, i + n + 1, i + n])]
    return trimesh.Trimesh(np.column_stack([x, y, z]), faces, process=False)


def test_points_on_shared_edges_always_hit_numpy():
    """Points rounded onto interior edges: the watertight edge rule must catch every one."""
    m = heightfield()
    edges = m.face_adjacency_edges  # shared by two faces
    rng = np.random.default_rng(6)
    t = rng.uniform(0, 1, (len(edges), 8))
    a, b = m.vertices[edges[:, 0], :2], m.vertices[edges[:, 1], :2]
    xy = (a[:, None] + t[..., None] * (b - a)[:, None]).reshape(-1, 2)
    dz, nz, hit = Caster(m.vertices, m.faces, backend="numpy").nearest(xy, np.full(len(xy), 2.0), -1, 1)
    assert hit.all(), f"{(~hit).sum()} of {len(hit)} edge points fell through"


@pytest.mark.parametrize("backend", BACKENDS)
def test_sphere_top_and_bottom(backend):
    m, c = sphere(), caster("sphere", backend)
    rng = np.random.default_rng(2)
    r = 8.0 * np.sqrt(rng.uniform(0, 1, 300))
    a = rng.uniform(0, 2 * np.pi, 300)
    xy = np.column_stack([50 + r * np.cos(a), 40 + r * np.sin(a)])
    exact = 10 + np.sqrt(100 - r**2)  # true sphere; the icosphere lies inside it
    dz, nz, hit = c.nearest(xy, exact, -1.0, 0.0)
    assert hit.all()
    assert (dz <= 1e-12).all() and (dz > -0.35).all()  # facets sag at most ~0.3 mm at r=10
    assert (nz > 0).all()
    ref = brute(m, xy, exact, -1.0, 0.0)
    assert (ref[2] == hit).all()
    np.testing.assert_allclose(dz, ref[0], atol=1e-9)
    dz, nz, hit = c.nearest(xy, 20 - exact, 0.0, 1.0)  # from below the south pole cap: upward
    assert hit.all() and (nz < 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_down_facing_surface_closer_wins(backend):
    c = caster("shelf", backend)
    xy = np.array([[3.0, 3.1], [3.0, 3.1], [1.3, 4.7]])
    z = np.array([1.12, 1.08, 1.12])
    dz, nz, hit = c.nearest(xy, z, -0.3, 0.3)
    assert hit.all()
    np.testing.assert_allclose(dz, [0.08, -0.08, 0.08], atol=1e-12)
    np.testing.assert_array_equal(nz, [-1.0, 1.0, -1.0])
    # a window reaching only downwards sees the slab top although the roof is nearer
    dz, nz, hit = c.nearest(xy[:1], z[:1], -0.3, 0.0)
    np.testing.assert_allclose(dz, [-0.12], atol=1e-12)
    assert nz[0] == 1.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_outside_footprint_and_empty_windows(backend):
    c = caster("shelf", backend)
    xy = np.array([[-0.5, 3.0], [3.0, 6.5], [100.0, 100.0], [3.0, 3.0], [3.0, 3.0], [np.nan, 3.0]])
    z = np.array([1.0, 1.0, 1.0, 5.0, 1.1, 1.1])
    dz, nz, hit = c.nearest(xy, z, -0.3, 0.3)
    np.testing.assert_array_equal(hit, [False, False, False, False, True, False])
    assert np.isnan(dz[~hit]).all() and np.isnan(nz[~hit]).all()
    # lo > hi is an empty window
    assert not c.nearest(xy[4:5], z[4:5], 0.2, -0.2)[2].any()
    empty = c.nearest(np.empty((0, 2)), np.empty(0), -0.3, 0.3)
    assert [len(a) for a in empty] == [0, 0, 0]


@pytest.mark.parametrize("backend", BACKENDS)
def test_per_point_windows(backend):
    c = caster("shelf", backend)
    xy = np.full((4, 2), 3.0)
    z = np.full(4, 1.11)
    lo = np.array([-0.3, -0.3, 0.05, -0.05])
    hi = np.array([0.3, -0.05, 0.3, 0.05])
    dz, nz, hit = c.nearest(xy, z, lo, hi)
    np.testing.assert_array_equal(hit, [True, True, True, False])
    np.testing.assert_allclose(dz[:3], [0.09, -0.11, 0.09], atol=1e-12)
    np.testing.assert_array_equal(nz[:3], [-1.0, 1.0, -1.0])
    # windows that exclude zero entirely, above and below
    dz, _, hit = c.nearest(np.full((2, 2), 3.0), np.array([0.5, 2.5]), np.array([0.4, -0.6]),
                           np.array([0.6, -0.4]))
    assert hit.all()
    np.testing.assert_allclose(dz, [0.5, -0.5], atol=1e-12)


def test_vertical_faces_are_never_hit():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1.0]])  # a wall in the y=0 plane
    c = Caster(v, np.array([[0, 1, 2]]), backend="numpy")
    assert not c.nearest(np.array([[0.2, 0.0]]), np.array([0.2]), -1, 1)[2].any()


def test_bad_input_raises_one_line_errors():
    m = shelf()
    with pytest.raises(SublayerError, match="backend"):
        Caster(m.vertices, m.faces, backend="cuda")
    with pytest.raises(SublayerError, match="vertices"):
        Caster(m.vertices[:, :2], m.faces)
    with pytest.raises(SublayerError, match="no triangles"):
        Caster(np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    with pytest.raises(SublayerError, match="out of range"):
        Caster(m.vertices, m.faces + len(m.vertices))
    c = caster("shelf", "numpy")
    with pytest.raises(SublayerError, match="xy"):
        c.nearest(np.zeros((3, 3)), np.zeros(3), -1, 1)
    with pytest.raises(SublayerError, match="dz_lo"):
        c.nearest(np.zeros((3, 2)), np.zeros(3), np.zeros(2), 1)


def test_auto_backend_choice():
    m = shelf()
    assert Caster(m.vertices, m.faces).backend == ("embree" if HAS_EMBREE else "numpy")
    assert Caster(m.vertices, m.faces, backend="numpy").backend == "numpy"


@pytest.mark.parametrize("mesh", ["lumpy", "fan"])
def test_grid_parameters_do_not_change_answers(mesh):
    """Fine to coarse grids, thin to thick slabs: same answers (the grid only prunes). The
    coarsest grid holds every triangle in one cell, i.e. it is a brute-force search."""
    from sublayer.core.raycast_numpy import NumpyCaster

    m = MESHES[mesh]()
    lo, hi = m.bounds
    rng = np.random.default_rng(3)
    xy = rng.uniform(lo[:2] - 1, hi[:2] + 1, (3000, 2))
    z = rng.uniform(lo[2] - 1, hi[2] + 1, 3000)
    ref = None
    for cell, slab in [(0.1, 0.2), (0.5, 1.0), (3.0, 20.0), (None, 2.0), (500.0, 1000.0)]:
        got = NumpyCaster(m.vertices, m.faces, cell=cell, slab=slab).nearest(
            xy[:, 0], xy[:, 1], z, np.float64(-0.8), np.float64(0.5))
        if ref is None:
            ref = got
            assert got[2].sum() > 200
        np.testing.assert_array_equal(got[2], ref[2])
        np.testing.assert_array_equal(got[0], ref[0])


# ---------------------------------------------------------------- property tests
def queries(mesh: str):
    lo, hi = MESHES[mesh]().bounds
    pad = 0.1 * (hi - lo)
    coord = [st.floats(float(lo[i] - pad[i]), float(hi[i] + pad[i]), allow_nan=False) for i in range(3)]
    point = st.tuples(*coord)
    window = st.tuples(st.floats(-2.0, 0.5), st.floats(-0.5, 2.0))
    return st.tuples(st.lists(point, min_size=1, max_size=40), st.lists(window, min_size=1, max_size=40))


def unpack(data):
    pts, wins = data
    p = np.array(pts, dtype=float)
    w = np.array([wins[i % len(wins)] for i in range(len(p))], dtype=float)
    return p[:, :2], p[:, 2], w[:, 0], w[:, 1]


PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.parametrize("mesh", list(MESHES))
def test_numpy_matches_brute_force(mesh):
    m = MESHES[mesh]()

    @PROPERTY
    @given(queries(mesh))
    def check(data):
        xy, z, lo, hi = unpack(data)
        dz, nz, hit = caster(mesh, "numpy").nearest(xy, z, lo, hi)
        rdz, rnz, rhit, gap = brute(m, xy, z, lo, hi)
        # measure-zero cases: on an edge (either triangle), at a window end (in or out), a tie
        clear = ~near_edge(m, xy, 1e-9) & ~near_window_end(np.where(rhit, rdz, 0), lo, hi, 1e-9)
        clear &= ~(gap < 1e-9)
        np.testing.assert_array_equal(hit[clear], rhit[clear])
        both = clear & hit
        np.testing.assert_allclose(dz[both], rdz[both], atol=1e-9)
        np.testing.assert_allclose(nz[both], rnz[both], atol=1e-9)

    check()


@needs_embree
@pytest.mark.parametrize("mesh", list(MESHES))
def test_embree_matches_numpy(mesh):
    m = MESHES[mesh]()
    # Embree intersects in float32: near an edge or a window end (within a few float32 ulps of
    # the coordinates) it may pick the neighbour or miss, so that band is excluded here
    tol = 1e-6 * float(np.abs(m.bounds).max())

    @PROPERTY
    @given(queries(mesh))
    def check(data):
        xy, z, lo, hi = unpack(data)
        a = caster(mesh, "numpy").nearest(xy, z, lo, hi)
        b = caster(mesh, "embree").nearest(xy, z, lo, hi)
        ends = near_window_end(np.where(a[2], a[0], 0), lo, hi, tol) | near_window_end(
            np.where(b[2], b[0], 0), lo, hi, tol)
        clear = ~near_edge(m, xy, tol) & ~ends & ~(brute(m, xy, z, lo, hi)[3] < tol)
        np.testing.assert_array_equal(a[2][clear], b[2][clear])
        both = clear & a[2]
        np.testing.assert_allclose(a[0][both], b[0][both], atol=1e-6)
        np.testing.assert_allclose(a[1][both], b[1][both], atol=1e-9)

    check()


@pytest.mark.parametrize("backend", BACKENDS)
@PROPERTY
@given(st.lists(st.tuples(st.floats(0, 8), st.floats(0, 8), st.floats(-0.3, 0.3)), min_size=1, max_size=50))
def test_tilted_plane_property(backend, pts):
    """Anywhere over the footprint, edges and borders included, the top is the analytic plane."""
    p = np.array(pts)
    z = plane(p[:, 0], p[:, 1]) + p[:, 2]
    dz, nz, hit = caster("tilted_box", backend).nearest(p[:, :2], z, -0.35, 0.35)
    inner = ((p[:, :2] > 1e-6) & (p[:, :2] < 8 - 1e-6)).all(axis=1) if backend == "embree" else slice(None)
    assert hit[inner].all()
    np.testing.assert_allclose(dz[inner], -p[inner, 2], atol=1e-9)
