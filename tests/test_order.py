"""core.order: splitting, the height-constraint graph, cycles, the seam search and the plans it
hands the writer. Real slicer output (fixtures/) for the shapes; hand-made layers (a height
field instead of a mesh) for the corner cases; hypothesis for the graph properties."""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sublayer.core import antialias, emit, graph, interference, layers as layers_mod, lift, order, pipeline, seams, split
from sublayer.core import mesh as mesh_mod
from sublayer.core.antialias import Params
from sublayer.core.config import defaults
from sublayer.core.gcode import State, parse
from sublayer.core.interference import check_program

from gcode_gen import FieldCaster

ROOT = Path(__file__).resolve().parent.parent
GCODE = ROOT / "fixtures" / "gcode"
MESHES = ROOT / "fixtures" / "meshes"


# ---- helpers --------------------------------------------------------------------------------

def gcode_layer(paths: list[np.ndarray], role: str = "Perimeter", z: float = 1.2) -> str:
    """A two-layer file (layer 2 at z, h 0.6) whose second layer prints `paths` (XY polylines)."""
    out = ["G90", "M83", "G92 E0", "G1 Z0.6 F600", "G1 X0 Y-5 F9000", "G1 X5 Y-5 E0.5 F1200",
           f"G1 Z{z} F600"]
    for p in paths:
        out += ["G1 E-0.8 F2100", f"G1 X{p[0, 0]:.3f} Y{p[0, 1]:.3f} F9000", "G1 E0.8 F2100", f";TYPE:{role}"]
        for q, r in zip(p[:-1], p[1:]):
            out.append(f"G1 X{r[0]:.3f} Y{r[1]:.3f} E{0.05 * np.hypot(*(r - q)):.5f} F1200")
    return "\n".join(out)


def run_layer(text: str, field, cfg: dict | None = None, params: Params = Params(), reorder: bool = True):
    program = parse(text)
    lay = layers_mod.split(program)
    k = len(lay) - 1
    a, b = int(lay.start[k]), int(lay.stop[k])
    ps = antialias.displace(program, a, b, float(lay.z[k]), float(lay.h[k]), FieldCaster(field), params)
    if reorder:
        plan, stats = order.order_layer(program, a, b, ps, params, dict(defaults()["order"], **(cfg or {})))
    else:
        plan, stats = emit.in_place_plan(ps, a, b), {}
    lines, _ = emit.write_layer(program, a, b, ps, plan, params, emit.PrinterState())
    start = State(*program.xyz[a - 1], e=program.e_file[a - 1], f=program.f[a - 1], rel_e=bool(program.rel_e[a - 1]))
    return program, (a, b), ps, plan, stats, parse(lines, start=start)


def ext_segments(program, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    sl = slice(a, b)
    m = program.extruding[sl]
    return program.start_xyz[sl][m, :2], program.xyz[sl][m, :2]


def coverage(src, out) -> np.ndarray:
    """For sample points inside every source extrusion segment: how many output extrusion
    segments run through it (parallel, within 1 um)."""
    sa, sb = src
    oa, ob = out
    fr = np.array([0.173, 0.4137, 0.791])
    pts = (sa[:, None, :] + (sb - sa)[:, None, :] * fr[None, :, None]).reshape(-1, 2)
    dirs = np.repeat((sb - sa) / np.linalg.norm(sb - sa, axis=1)[:, None], len(fr), axis=0)
    ab = ob - oa
    l2 = np.einsum("ij,ij->i", ab, ab)
    t = np.einsum("pij,ij->pi", pts[:, None, :] - oa[None], ab) / l2[None]
    foot = oa[None] + ab[None] * t[..., None]
    dist = np.linalg.norm(pts[:, None, :] - foot, axis=2)
    cross = np.abs(dirs[:, None, 0] * ab[None, :, 1] - dirs[:, None, 1] * ab[None, :, 0]) / np.sqrt(l2)[None]
    on = (dist < 1e-3) & (t > 1e-6) & (t < 1 - 1e-6) & ((cross < 2e-2) | (l2[None] < 0.01))
    return on.sum(axis=1)


# ---- the fixtures: wedge, dome and roof (paths in both directions) ---------------------------

SHAPES = {"wedge10": ("wedge10_h0.6_prusa_rel.gcode", "wedge10.stl"),
          "dome": ("dome_h0.6_prusa_rel.gcode", "dome.stl"),
          "roof": ("roof_h0.6_prusa_rel.gcode", "roof.stl")}


@pytest.fixture(scope="module")
def processed():
    """Each shape processed with and without reordering (in memory), and the checker's counts."""
    cfg = defaults()
    out = {}
    for name, (g, m) in SHAPES.items():
        program = parse((GCODE / g).read_text())
        lay = layers_mod.split(program)
        params = pipeline.params_for(program, cfg)
        mesh, _ = mesh_mod.load_mesh(str(MESHES / m))
        placed = pipeline.place_for(program, lay, mesh, "none", params, g)
        engine = pipeline.make_engine(placed.vertices, placed.faces, params, cfg)
        res = {}
        for reorder in (False, True):
            lines, stats = pipeline.process_program(program, engine, reorder=reorder)
            res[reorder] = (parse(lines), stats)
        out[name] = (program, params, res, engine)
    return out


@pytest.mark.parametrize("name", list(SHAPES))
def test_ordering_removes_ploughs(processed, name):
    program, params, res, _ = processed[name]
    before = check_program(res[False][0], params, 0.02)
    after = check_program(res[True][0], params, 0.02)
    print(name, "ploughs without reordering", before["ploughs"], "with", after["ploughs"])
    assert before["ploughs"] > 100                     # in place, the anti-aliased layers plough
    assert after["ploughs"] == 0 and after["drags"] == 0
    stats = res[True][1]
    assert stats["subpaths"] >= stats["layers_touched"]
    assert stats["seams_after"] >= 0 and stats["seams_before"] >= 0


@pytest.mark.parametrize("name", ["wedge10", "roof"])
def test_every_extrusion_segment_printed_exactly_once(processed, name):
    program, params, _, engine = processed[name]
    lay = layers_mod.split(program)
    state = emit.PrinterState()
    below = None
    for k in range(1, len(lay)):
        a, b = int(lay.start[k]), int(lay.stop[k])
        start = State(*program.xyz[a - 1], e=program.e_file[a - 1], f=program.f[a - 1],
                      rel_e=bool(program.rel_e[a - 1]))
        res, state, below = engine.layer(program, a, b, float(lay.z[k]), float(lay.h[k]), state, below)
        out = parse(res.lines, start=start)
        src = ext_segments(program, a, b)
        got = ext_segments(out, 0, len(out))
        cov = coverage(src, got)
        assert (cov == 1).all(), f"layer {k}: {np.bincount(cov)}"
        ln_in = np.linalg.norm(src[1] - src[0], axis=1).sum()
        ln_out = np.linalg.norm(got[1] - got[0], axis=1).sum()
        assert ln_out == pytest.approx(ln_in, rel=1e-4)


def test_untouched_lines_stay_byte_identical(processed):
    program, _, res, _ = processed["wedge10"]
    out_lines = set(res[True][0].lines)
    lay = layers_mod.split(program)
    # The first layer is never touched; every one of its lines is in the output verbatim.
    for line in program.lines[: int(lay.stop[0])]:
        assert line in out_lines


# ---- a layer built to contain a cycle ------------------------------------------------------

def _pinwheel_field(x, y):
    """Three teeth around the triangle's centre: each edge rises along itself, so at every
    corner the path ending there is higher than the one starting there."""
    th = np.degrees(np.arctan2(y - 2.887, x - 5.0))
    return -0.12 + 0.24 * np.mod((th + 30.0) / 120.0, 1.0)


def _triangle() -> list[np.ndarray]:
    v = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 8.660]])
    out = []
    for i in range(3):
        p, q = v[i], v[(i + 1) % 3]
        d = (q - p) / np.linalg.norm(q - p)
        a, b = p + 0.5 * d, q - 0.5 * d
        out.append(np.array([a + (b - a) * t for t in np.linspace(0, 1, 10)]))
    return out


def test_a_cycle_is_detected_broken_and_nothing_lost():
    program, (a, b), ps, plan, stats, out = run_layer(gcode_layer(_triangle()), _pinwheel_field)
    assert ps.touched.all()
    assert stats["cycles_broken"] >= 1
    cov = coverage(ext_segments(program, a, b), ext_segments(out, 0, len(out)))
    assert (cov == 1).all()
    # The graph functions themselves on the three paths: one cycle through all three.
    runs = split.split_all(ps, np.arange(len(ps)), Params(), 0.02)
    pieces, _ = split._pieces(ps, runs)
    src, dst, _, w = graph.constraint_edges(pieces, Params(), 0.01)
    loops = graph.sccs(len(pieces), src, dst)
    assert loops and max(len(c) for c in loops) >= 3
    h = np.array([pieces.xyz[pieces.path(j), 2].mean() for j in range(len(pieces))])
    s2, d2, released = graph.break_cycles(len(pieces), src, dst, h, w)
    assert released >= 1 and not graph.sccs(len(pieces), s2, d2)


def test_a_downhill_zigzag_is_turned_round_and_printed_uphill():
    # Rectilinear lines along X, 0.8 mm apart, stepping down in Y while the surface falls in Y:
    # in the slicer's order every line ploughs the one before.
    lines = []
    for i in range(8):
        y = 8 - 0.8 * i
        xs = (0.0, 8.0) if i % 2 == 0 else (8.0, 0.0)
        lines += [(xs[0], y), (xs[1], y)]
    zig = [np.array(lines)]
    field = lambda x, y: -0.14 + 0.28 * (y / 8.0)
    text = gcode_layer(zig, role="Top solid infill")
    prog, _, _, _, _, out_in_place = run_layer(text, field, reorder=False)
    prog, _, ps, plan, stats, out = run_layer(text, field)
    p = Params()
    assert check_program(out_in_place, p, 0.02)["ploughs"] > 50
    assert check_program(out, p, 0.02)["ploughs"] == 0
    # One reversal, no cut, nothing lifted: the zigzag prints whole from its low end.
    assert stats["reversed"] == 1 and stats["subpaths"] == 1 and stats["lifted"] == 0
    ext = out.extruding
    assert out.xyz[ext][0, 1] < out.xyz[ext][-1, 1]


# ---- the search ----------------------------------------------------------------------------

@st.composite
def graphs(draw):
    n = draw(st.integers(1, 12))
    pts = draw(st.lists(st.tuples(st.floats(0, 30), st.floats(0, 30), st.floats(0, 30), st.floats(0, 30)),
                        min_size=n, max_size=n))
    pts = np.array(pts)
    edges = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=3 * n))
    edges = [(u, v) for u, v in edges if u != v]
    rev = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    cost = np.array(draw(st.lists(st.floats(1.0, 2.0), min_size=2 * n, max_size=2 * n))).reshape(n, 2)
    return pts[:, :2], pts[:, 2:], rev, cost, edges


@settings(max_examples=60, deadline=None)      # no timed assertion: the machine is shared
@given(graphs())
def test_search_orders_every_node_once_respecting_the_graph(g):
    first, last, rev, cost, edges = g
    n = len(first)
    src = np.array([u for u, _ in edges], np.int64)
    dst = np.array([v for _, v in edges], np.int64)
    height = np.arange(n, dtype=float)[::-1]
    s2, d2, released = graph.break_cycles(n, src, dst, height)
    kept = set(zip(s2.tolist(), d2.tolist()))
    assert kept <= set(zip(src.tolist(), dst.tolist()))
    if not graph.sccs(n, src, dst):
        assert released == 0 and len(kept) == len(set(edges))
    assert not graph.sccs(n, s2, d2)
    res = seams.search(first, last, rev, cost, s2, d2, np.zeros(2), np.zeros((0, 2)), 4.0, 0.05,
                       max_expansions=200)
    nodes = [j for j, _ in res.order]
    assert sorted(nodes) == list(range(n))                       # none lost, none twice
    where = {j: i for i, j in enumerate(nodes)}
    assert all(where[u] < where[v] for u, v in kept)              # topological
    assert all(rev[j] or not r for j, r in res.order)             # reversal only where allowed
    assert res.cost <= res.greedy_cost + 1e-9                      # never worse than greedy


def _search_case(g, on_grid: bool):
    """A drawn graph as the search takes it: acyclic edges, optionally every end on a coarse
    grid (distances tie often), a gap already made near the first node's start."""
    first, last, rev, cost, edges = g
    if on_grid:
        first, last = np.round(first / 10) * 4, np.round(last / 10) * 4
    n = len(first)
    src = np.array([u for u, _ in edges], np.int64)
    dst = np.array([v for _, v in edges], np.int64)
    s2, d2, _ = graph.break_cycles(n, src, dst, np.arange(n, dtype=float))
    return first, last, rev, cost, s2, d2, first[:1] + 0.5


def _reference_greedy(first, last, rev, cost, src, dst, start, made0, D):
    """The greedy start spelled out step by step: among the entries that may come next, the
    first by (cost, distance, node, forward before reversed); a gap (a jump beyond D) costs its
    entry's cost unless a gap already made (either side of it) is within D."""
    n = len(first)
    indeg = np.bincount(dst, minlength=n) if len(dst) else np.zeros(n, np.int64)
    placed = np.zeros(n, bool)
    made = [np.asarray(p, float) for p in made0]
    cur, order_, total = np.asarray(start, float), [], 0.0
    for _ in range(n):
        best = None
        for j in np.nonzero(~placed & (indeg == 0))[0].tolist():
            for ori in (0, 1) if rev[j] else (0,):
                entry = last[j] if ori else first[j]
                d = float(np.hypot(*(entry - cur)))
                free = any(np.hypot(*(entry - m)) <= D for m in made)
                c = 0.0 if d <= D or free else float(cost[j, ori])
                key = (c, d, j, ori)
                if best is None or key < best:
                    best = key
        c, d, j, ori = best
        if d > D:
            made += [cur, last[j] if ori else first[j]]
        total += c
        order_.append((j, bool(ori)))
        placed[j] = True
        for t in dst[src == j].tolist():
            indeg[t] -= 1
        cur = first[j] if ori else last[j]
    return total, order_


@settings(max_examples=80, deadline=None)
@given(graphs(), st.booleans(), st.booleans())
def test_the_searchs_greedy_start_is_the_step_by_step_one(g, on_grid, doubled):
    """The search's incremental bookkeeping (available entries, gaps made, costs per row) picks
    what the plain step-by-step greedy picks, ties included (points on a coarse grid tie often),
    also with an edge given twice."""
    first, last, rev, cost, s2, d2, made0 = _search_case(g, on_grid)
    if doubled and len(s2):
        s2, d2 = np.concatenate([s2, s2[:1]]), np.concatenate([d2, d2[:1]])
    res = seams.search(first, last, rev, cost, s2, d2, np.zeros(2), made0, 4.0, 1e9, max_expansions=50)
    want_cost, want_order = _reference_greedy(first, last, rev, cost, s2, d2, np.zeros(2), made0, 4.0)
    assert res.greedy_order == want_order
    assert res.greedy_cost == pytest.approx(want_cost)


def _reference_search(first, last, rev, cost, src, dst, start, made0, D, max_expansions, branch=3):
    """The branch and bound recomputing its state from the sequence at every step (no
    incremental bookkeeping): what seams.search must find, expansion for expansion."""
    n = len(first)
    entry = lambda j, o: last[j] if o else first[j]
    leave = lambda j, o: first[j] if o else last[j]
    pts = [(e, j) for j in range(n) for e in (first[j], last[j])]
    near = lambda p, q: np.hypot(*(np.asarray(p) - q)) <= D
    gc = np.where(np.column_stack([np.ones(n, bool), rev]), cost, np.inf)
    ok_entry = [[any(near(entry(j, o), e) for e, k in pts if k != j) or any(near(entry(j, o), m) for m in made0)
                 or near(entry(j, o), start) for o in (0, 1)] for j in range(n)]
    lonely = [0.0 if any(ok_entry[j][o] and (o == 0 or rev[j]) for o in (0, 1)) else float(gc[j].min()) for j in range(n)]

    def state(seq):
        made, cur, total = [np.asarray(m, float) for m in made0], np.asarray(start, float), 0.0
        for j, o in seq:
            d = float(np.hypot(*(entry(j, o) - cur)))
            free = any(near(entry(j, o), m) for m in made)
            total += 0.0 if d <= D or free else float(gc[j, o])
            if d > D:
                made += [cur, entry(j, o)]
            cur = leave(j, o)
        return made, cur, total

    def cands(seq, limit):
        made, cur, _ = state(seq)
        done = {j for j, _ in seq}
        out = []
        for j in range(n):
            if j in done or any(v == j and u not in done for u, v in zip(src.tolist(), dst.tolist())):
                continue
            for o in (0, 1) if rev[j] else (0,):
                d = float(np.hypot(*(entry(j, o) - cur)))
                free = any(near(entry(j, o), m) for m in made)
                out.append((0.0 if d <= D or free else float(gc[j, o]), d, j, o))
        return sorted(out)[:limit]

    def greedy(seq):
        seq = list(seq)
        while len(seq) < n:
            c = cands(seq, 1)[0]
            seq.append((c[2], c[3]))
        return state(seq)[2], [(j, bool(o)) for j, o in seq]

    def matches(seq):
        done = {j for j, _ in seq}
        live = [(e, j) for e, j in pts if j not in done]
        return sum(1 for e, j in live for f, k in live if k != j and near(e, f))

    g_cost, g_order = greedy([])
    best_cost, best_order = g_cost, g_order
    if n > 1:
        # and the nodes forward in index order, the lowest ready one each time
        turn: list = []
        while len(turn) < n:
            done = {j for j, _ in turn}
            j = min(j for j in range(n) if j not in done and
                    not any(v == j and u not in done for u, v in zip(src.tolist(), dst.tolist())))
            turn.append((j, 0))
        if state(turn)[2] < best_cost - 1e-9:
            best_cost, best_order = state(turn)[2], [(x, False) for x, _ in turn]
    seq, stack, expansions = [], [[cands([], branch), 0]], 0
    while stack:
        if best_cost <= 1e-12:
            break
        expansions += 1
        if expansions > max_expansions:
            break
        frame = stack[-1]
        if frame[1] >= len(frame[0]):
            stack.pop()
            if stack:
                seq.pop()
            continue
        c, d, j, o = frame[0][frame[1]]
        frame[1] += 1
        done = {x for x, _ in seq}
        lb = sum(lonely[x] for x in range(n) if x not in done)
        if state(seq)[2] + c + lb - lonely[j] >= best_cost - 1e-9:
            continue
        seq.append((j, o))
        if len(seq) == n:
            if state(seq)[2] < best_cost - 1e-9:
                best_cost, best_order = state(seq)[2], [(x, bool(y)) for x, y in seq]
            seq.pop()
            continue
        if matches(seq) <= 0:
            cost_, order_ = greedy(seq)
            if cost_ < best_cost - 1e-9:
                best_cost, best_order = cost_, order_
            seq.pop()
            continue
        stack.append([cands(seq, branch), 0])
    return best_cost, best_order, expansions


@settings(max_examples=60, deadline=None)
@given(graphs(), st.booleans(), st.integers(1, 40))
def test_the_search_is_the_plain_branch_and_bound(g, on_grid, max_exp):
    """The search's incremental state (available entries, gap costs, the undo log) gives the
    same result, expansion for expansion, as a branch and bound recomputing everything at
    every step."""
    first, last, rev, cost, s2, d2, made0 = _search_case(g, on_grid)
    res = seams.search(first, last, rev, cost, s2, d2, np.zeros(2), made0, 4.0, 1e9, max_expansions=max_exp)
    want_cost, want_order, want_exp = _reference_search(first, last, rev, cost, s2, d2, np.zeros(2), made0, 4.0,
                                                        max_exp)
    assert res.order == want_order and res.expansions == want_exp
    assert res.cost == pytest.approx(want_cost)


def test_search_stops_on_its_budget_with_a_fake_clock():
    rng = np.random.default_rng(3)
    n = 60
    first, last = rng.uniform(0, 100, (n, 2)), rng.uniform(0, 100, (n, 2))
    cost = rng.uniform(1, 2, (n, 2))
    ticks = iter(range(10 ** 6))
    clock = lambda: float(next(ticks))            # one "second" per reading
    res = seams.search(first, last, np.ones(n, bool), cost, np.zeros(0, np.int64), np.zeros(0, np.int64),
                       np.zeros(2), np.zeros((0, 2)), 3.2, 0.5, clock=clock)
    assert not res.complete and res.expansions <= 32
    res2 = seams.search(first, last, np.ones(n, bool), cost, np.zeros(0, np.int64), np.zeros(0, np.int64),
                        np.zeros(2), np.zeros((0, 2)), 3.2, 1e9, max_expansions=500)
    assert res2.expansions <= 501 and res2.cost <= res2.greedy_cost


def test_search_finds_the_zero_seam_chain():
    # Four paths that chain end to start when taken in the order 2, 0, 3, 1.
    first = np.array([[10.0, 0], [30, 0], [0, 0], [20, 0]])
    last = np.array([[19.0, 0], [40, 0], [9, 0], [29, 0]])
    res = seams.search(first, last, np.zeros(4, bool), np.ones((4, 2)), np.zeros(0, np.int64),
                       np.zeros(0, np.int64), np.array([0.0, 0.0]), np.zeros((0, 2)), 3.2, 1.0)
    assert [j for j, _ in res.order] == [2, 0, 3, 1] and res.cost == 0.0


def test_contour_angle_is_small_in_concave_corners():
    # An L-shaped external perimeter, counter-clockwise: the inner corner opens least outward.
    loop = np.array([[0, 0], [10, 0], [10, 5], [5, 5], [5, 10], [0, 10], [0, 0]], float)
    xyz = np.column_stack([loop, np.zeros(len(loop))])
    ps = antialias.PathSet(0.0, 0.6, np.zeros(1, np.int64), np.ones(1, np.int64), np.array([0, len(loop)]),
                           xyz, np.zeros(len(loop)), np.zeros(len(loop)), np.zeros(len(loop)),
                           np.ones(1, bool), ["external perimeter"])
    th = seams.contour_theta(ps, np.array([[5, 5], [10, 0], [5, 0], [3, 3]], float), 0.8)
    assert th[0] == pytest.approx(math.pi / 2, abs=0.05)     # concave
    assert th[1] == pytest.approx(3 * math.pi / 2, abs=0.05)  # convex
    assert th[2] == pytest.approx(math.pi, abs=0.05)          # straight edge
    assert th[3] == pytest.approx(2 * math.pi)                # inside, away from the contour


def test_reversal_follows_the_role():
    assert split.reversible("top solid infill", False)
    assert split.reversible("skin", False)
    assert not split.reversible("external perimeter", False)
    assert split.reversible("external perimeter", True)
    assert not split.reversible("", False)


def test_the_lift_raises_a_piece_that_would_plough_and_nothing_else():
    # Two parallel lines 0.8 mm apart: the first printed high, the second low beside it. Kept
    # in this order (no reordering), the second ploughs; the lift raises it to the first's
    # height less the tolerance, and leaves the first alone.
    text = gcode_layer([np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[10.0, 0.8], [0.0, 0.8]])])
    field = lambda x, y: np.where(y < 0.4, 0.25, -0.1)
    program, (a, b), ps, plan, _, _ = run_layer(text, field, reorder=False)
    paths = antialias.PathSet(ps.z, ps.h, ps.line_start, ps.line_stop, ps.off, ps.xyz.copy(), ps.delta.copy(),
                              ps.e, ps.f, ps.touched, ps.role, {})
    items = list(plan.items)
    params = Params()
    before = interference.check_moves(*lift.layer_moves(program, items, paths)[:4], params.w, params.tau,
                                      params.alpha_deg, 0.02)
    assert before["ploughs"] > 0
    z_first = paths.xyz[paths.path(0), 2].copy()
    got = lift.lift_ploughs(program, items, paths, params, 0.02)
    after = interference.check_moves(*lift.layer_moves(program, items, paths)[:4], params.w, params.tau,
                                     params.alpha_deg, 0.02)
    assert after["ploughs"] == 0 and got["ploughs_left"] == 0 and got["lifted"] > 0
    assert np.array_equal(paths.xyz[paths.path(0), 2], z_first)
    second = paths.xyz[paths.path(1), 2]
    assert second.min() >= z_first.max() - 0.02 - 1e-9 and second.max() <= z_first.max()


@pytest.mark.parametrize("below_top, lifts", [(0.025, True), (0.01, False)])
def test_the_lift_replays_a_piece_just_under_the_slabs_top(below_top, lifts):
    # A line at the slab's top, then one beside it a little lower. A move that runs within the
    # tolerance of the highest bead can never plough and is not replayed; one just beyond it
    # is, and is lifted (the boundary is the tolerance less the lift's margin, plus the
    # writer's 1 um rounding).
    text = gcode_layer([np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[10.0, 0.8], [0.0, 0.8]])])
    params = Params()
    top = 0.28                      # the slab's top over the layer's Z (h 0.6)
    field = lambda x, y: np.where(y < 0.4, 0.5, top - below_top)
    program, (a, b), ps, plan, _, _ = run_layer(text, field, reorder=False)
    assert ps.xyz[ps.path(0), 2].min() == pytest.approx(ps.z + top)
    assert ps.xyz[ps.path(1), 2].max() == pytest.approx(ps.z + top - below_top)
    paths = antialias.PathSet(ps.z, ps.h, ps.line_start, ps.line_stop, ps.off, ps.xyz.copy(), ps.delta.copy(),
                              ps.e, ps.f, ps.touched, ps.role, {})
    got = lift.lift_ploughs(program, list(plan.items), paths, params, 0.02)
    assert (got["lifted"] > 0) == lifts
    res = interference.check_moves(*lift.layer_moves(program, list(plan.items), paths)[:4], params.w, params.tau,
                                   params.alpha_deg, 0.02)
    assert res["ploughs"] == 0


def test_the_lift_leaves_what_a_source_line_ploughs_to_the_checker():
    # A raised line printed first, then a flat source line beside it: the source line's tip
    # ploughs the raised bead. Only a rewritten path can be lifted, so nothing moves, and the
    # lift neither replays nor counts source tips (ploughs_left is the pieces' own); the
    # checker's replay of the output still finds the plough.
    text = gcode_layer([np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[10.0, 0.8], [0.0, 0.8]])])
    field = lambda x, y: np.where(y < 0.4, 0.25, 0.0)
    program, (a, b), ps, plan, _, _ = run_layer(text, field, reorder=False)
    assert ps.touched.tolist() == [True, False]
    assert plan.items == [("path", 0, False), ("src", 12, 17)]
    items = [("path", 0, True), ("src", 12, 17)]
    paths = antialias.PathSet(ps.z, ps.h, ps.line_start, ps.line_stop, ps.off, ps.xyz.copy(), ps.delta.copy(),
                              ps.e, ps.f, ps.touched, ps.role, {})
    params = Params()
    got = lift.lift_ploughs(program, items, paths, params, 0.02)
    assert got["lifted"] == 0 and got["ploughs_left"] == 0 and np.array_equal(paths.xyz, ps.xyz)
    res = interference.check_moves(*lift.layer_moves(program, items, paths)[:4], params.w, params.tau,
                                   params.alpha_deg, 0.02)
    assert res["ploughs"] > 0


def test_the_order_does_not_depend_on_the_clock(processed):
    # The search is bounded by expansions: a frozen clock and the real one give the same plan
    # (the live daemon and `sublayer process` must write the same lines).
    program, params, _, engine = processed["roof"]
    lay = layers_mod.split(program)
    k = len(lay) - 3
    a, b = int(lay.start[k]), int(lay.stop[k])
    ps = antialias.displace(program, a, b, float(lay.z[k]), float(lay.h[k]), engine.caster, params, None)
    assert ps.touched.any()
    plans = [order.order_layer(program, a, b, ps, params, engine.order, clock=c)
             for c in (lambda: 0.0, __import__("time").perf_counter)]
    (p1, s1), (p2, s2) = plans
    assert p1.items == p2.items and s1["expansions"] == s2["expansions"] > 0
    assert np.array_equal(p1.paths.xyz, p2.paths.xyz)


@pytest.mark.parametrize("name", ["wedge10", "roof"])
def test_the_checker_does_not_depend_on_its_chunking(processed, name):
    # The replay is chunked for speed; a strand's neighbours are always seen, so the counts
    # (and the lift built on them) are the same however the samples are cut up.
    from sublayer.core.interference import _moves, check_moves
    _, params, res, _ = processed[name]
    for out in (res[False][0], res[True][0]):
        p0, p1, ext, trav = _moves(out)
        got = [check_moves(p0, p1, ext, trav, params.w, params.tau, params.alpha_deg, 0.02, chunk=c)
               for c in (37, 256, 1000)]
        assert len({(g["ploughs"], g["drags"]) for g in got}) == 1


_c = st.floats(-30, 30, allow_nan=False, width=32)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(_c, _c, st.floats(0, 40), st.floats(0, 40)), min_size=0, max_size=25),
       st.lists(st.tuples(_c, _c, st.floats(0, 8), st.floats(0, 8)), min_size=0, max_size=25),
       st.floats(0.1, 5.0))
def test_the_lifts_box_test_is_the_brute_force_one(rows, boxes, cell):
    """lift._boxes_meet (boxes painted on a grid) finds every box that overlaps one, and none
    farther than a cell's diagonal."""
    def arr(bs):
        a = np.asarray(bs, float).reshape(-1, 4)
        return a[:, :2], a[:, :2] + a[:, 2:]

    def meet(lo, hi, blo, bhi):
        return ((lo[:, None] <= bhi[None]) & (hi[:, None] >= blo[None])).all(axis=2).any(axis=1) \
            if len(lo) and len(blo) else np.zeros(len(lo), bool)
    lo, hi = arr(rows)
    blo, bhi = arr(boxes)
    got = lift._boxes_meet(lo, hi, blo, bhi, cell)
    assert not (meet(lo, hi, blo, bhi) & ~got).any()
    slop = cell * 1.01
    assert not (got & ~meet(lo, hi, blo - slop, bhi + slop)).any()


def _seams_by_loop(starts, ends, cost_at, start_xy, D):
    made, cur, n, cost = [], np.asarray(start_xy, float), 0, 0.0
    for i in range(len(starts)):
        s = starts[i]
        if np.hypot(*(s - cur)) > D:
            if not made or min(np.hypot(*(m - s)) for m in made) > D:
                n += 1
                cost += float(cost_at[i])
            made += [cur, s]
        cur = ends[i]
    return n, cost


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(_c, _c, _c, _c, st.floats(1, 2)), max_size=30), st.floats(0.5, 20))
def test_seam_count_is_the_step_by_step_count(paths, D):
    """The vectorised seam count equals walking the order one path at a time."""
    a = np.asarray(paths, float).reshape(-1, 5)
    got = seams.seam_count(a[:, :2], a[:, 2:4], a[:, 4], np.zeros(2), D)
    want = _seams_by_loop(a[:, :2], a[:, 2:4], a[:, 4], np.zeros(2), D)
    assert got[0] == want[0] and got[1] == pytest.approx(want[1])


@pytest.mark.parametrize("name", list(SHAPES))
def test_the_settles_batch_pairs_are_the_chunked_ones(processed, name):
    """With the rise fixed, the checker pairs a layer's samples in one batch (the lift's
    settle); the pairs, their parameters and order are those of the chunk-by-chunk replay."""
    from sublayer.core.interference import _moves, check_moves
    _, params, res, _ = processed[name]
    p0, p1, ext, trav = _moves(res[True][0])
    zs = np.unique(np.round(p1[ext, 2], 1))
    compared = 0
    for z in zs[len(zs) // 3:len(zs) // 3 + 3]:
        m = (np.abs(p0[:, 2] - z) < 0.35) & (np.abs(p1[:, 2] - z) < 0.35)
        got = []
        for batch in (True, False):
            lin: list = []
            check_moves(p0[m], p1[m], ext[m], trav[m], params.w, params.tau, params.alpha_deg, -1.0,
                        drags=False, linear=lin, rise=0.6, batch=batch)
            got.append([np.concatenate(x) for x in zip(*lin)] if lin else [])
        assert len(got[0]) == len(got[1])
        for a, b in zip(*got):
            assert np.array_equal(a, b)
        compared += len(got[0][0]) if got[0] else 0
    assert compared > 0


@pytest.mark.parametrize("mark", ["M486 S1", "  m486 s-1", "EXCLUDE_OBJECT_START NAME=a", "; printing object a.stl",
                                  ";Stop printing object a", "; printing object é.stl"])
def test_object_blocks_are_cut_at_every_mark(mark):
    """The layer is worked on per object block; the quick look over the layer's text must never
    miss a mark (upper or lower case, non-ASCII text), and a layer without one is one block."""
    lines = ["G1 X0 Y0 E1", "G1 X1 Y0 E1", mark, "G1 X2 Y0 E1", "; facade", "G1 X3 Y0 E1"]
    program = parse("\n".join(lines))
    assert order._blocks(program, 0, len(lines)) == [(0, 2), (2, len(lines))]
    assert order._blocks(program, 3, len(lines)) == [(3, len(lines))]
    assert order._blocks(program, 3, 3) == []


@pytest.mark.parametrize("name", ["dome", "roof"])
def test_the_lifts_layer_moves_are_the_items_one_by_one(processed, name):
    """lift.layer_moves builds every item's rows at once; item by item they are: a source
    item's motion lines, a path's segments at 1 um, and a travel wherever the next item begins
    away from where the last one with rows ended."""
    from sublayer.core.gcode import ARC, MOVE
    program, params, _, engine = processed[name]
    lay = layers_mod.split(program)
    checked = 0
    for k in range(1, len(lay)):
        a, b = int(lay.start[k]), int(lay.stop[k])
        ps = antialias.displace(program, a, b, float(lay.z[k]), float(lay.h[k]), engine.caster, params, None)
        if not ps.touched.any():
            continue
        plan, _ = order.order_layer(program, a, b, ps, params, engine.order)
        rows, here = [], None           # (p0, p1, extruding, vertex)
        for it in plan.items:
            if it[0] == "src":
                mine = [(program.start_xyz[i], program.xyz[i], program.de[i] > 1e-9, -1) for i in range(it[1], it[2])
                        if program.kind[i] in (MOVE, ARC) and not program.unsafe[i]
                        and np.linalg.norm(program.xyz[i, :2] - program.start_xyz[i, :2]) > 1e-9]
            else:
                sl = plan.paths.path(it[1])
                xyz = np.round(plan.paths.xyz[sl], 3)
                mine = [(xyz[v - 1], xyz[v], plan.paths.e[sl.start + v] > 0, sl.start + v) for v in range(1, len(xyz))]
            if mine and here is not None and np.linalg.norm(mine[0][0][:2] - here[:2]) > 5e-4:
                rows.append((here, mine[0][0], False, -1))
            rows += mine
            here = mine[-1][1] if mine else here
        p0, p1, ext, trav, vtx = lift.layer_moves(program, plan.items, plan.paths)
        assert np.array_equal(p0, np.array([r[0] for r in rows])) and np.array_equal(p1, np.array([r[1] for r in rows]))
        moved = np.linalg.norm(p1[:, :2] - p0[:, :2], axis=1) > 1e-9
        assert ext.tolist() == [bool(r[2]) and m for r, m in zip(rows, moved)]
        assert trav.tolist() == [not r[2] and m for r, m in zip(rows, moved)]
        assert vtx.tolist() == [r[3] for r in rows]
        checked += 1
        if checked == 3:
            break
    assert checked == 3


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2), st.integers(2, 6), st.booleans()), min_size=1, max_size=8))
def test_a_subset_keeps_each_segments_extrusion_and_feed_either_way_round(picks):
    """order._subset cuts subpaths out of a PathSet and turns some round: every segment keeps
    its extrusion and feed, whichever way it is printed, and each subpath starts with E 0."""
    rng = np.random.default_rng(len(picks))
    n = 24
    xyz = np.column_stack([rng.uniform(0, 10, (n, 2)), rng.uniform(1, 1.2, n)])
    e, f = rng.uniform(0.01, 1, n), rng.uniform(600, 3000, n)
    ps = antialias.PathSet(1.0, 0.2, np.zeros(1, np.int64), np.ones(1, np.int64), np.array([0, n]), xyz,
                           np.zeros(n), e, f, np.ones(1, bool), ["infill"], {})
    v0 = np.array([3 * k for k in range(8)])
    sp = order.Split(np.zeros(8, np.int64), v0, v0 + 2)
    chosen = [(int(a + 3 * (k % 3)) % 8, rev) for k, (a, _, rev) in enumerate(picks)]
    out = order._subset(ps, sp, chosen)
    assert out.off.tolist() == [3 * k for k in range(len(chosen) + 1)]
    for k, (j, rev) in enumerate(chosen):
        sl = out.path(k)
        src = list(range(int(v0[j]), int(v0[j]) + 3))
        got = out.xyz[sl]
        assert np.array_equal(got, xyz[src][::-1] if rev else xyz[src])
        assert out.e[sl][0] == 0.0
        for i in range(1, 3):
            # The segment printed into local vertex i is the source segment between the same
            # two points: its E and feed come along.
            s_end = src[i] if not rev else src[3 - i]
            assert out.e[sl][i] == e[s_end] and out.f[sl][i] == f[s_end]
        assert out.f[sl][0] == (f[src[-1]] if rev else f[src[0]])


def random_pathset(seed: int, n_paths: int, span: float, h: float = 0.4, roles=("infill",)) -> antialias.PathSet:
    """Zigzags and walks of short segments, close together, with heights within span of z."""
    rng = np.random.default_rng(seed)
    xyz, off = [], [0]
    for k in range(n_paths):
        m = int(rng.integers(2, 14))
        start = rng.uniform(0, 4, 2)
        steps = rng.normal(0, 0.5, (m - 1, 2)) + np.array([0.3, 0.0])
        pts = np.vstack([start, start + np.cumsum(steps, axis=0)])
        if rng.random() < 0.3 and m > 3:
            pts[2] = pts[1]             # a zero-length segment
        z = 1.0 + rng.uniform(0, span, m) * (rng.random() < 0.8)
        xyz.append(np.column_stack([pts, z]))
        off.append(off[-1] + m)
    xyz = np.vstack(xyz)
    n = len(xyz)
    return antialias.PathSet(1.0, h, np.arange(n_paths), np.arange(n_paths) + 1, np.array(off), xyz, np.zeros(n),
                             np.full(n, 0.05), np.full(n, 1200.0), np.ones(n_paths, bool),
                             [roles[k % len(roles)] for k in range(n_paths)], {})


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 7), st.floats(0.0, 0.45), st.sampled_from([0.0, 0.01, 0.02, 0.05]))
def test_interference_pairs_reach_bound_keeps_every_wanted_pair(seed, n_paths, span, wanted):
    """With `wanted`, interference_pairs pairs within the reach the heights allow: every pair
    with |dz| > wanted is still there, with the same dz, distance and parameter, in the same
    order, as when pairing within the full eps."""
    params = Params()
    ps = random_pathset(seed, n_paths, span)
    e = interference.eps(params.w, params.tau, params.alpha_deg, ps.h)
    own = interference.eps(params.w, params.tau, params.alpha_deg, 0.0)
    paths = np.arange(len(ps))
    full = split.interference_pairs(ps, paths, params, e, own)
    got = split.interference_pairs(ps, paths, params, e, own, wanted=wanted)
    keep_f = np.abs(full[2]) > wanted
    keep_g = np.abs(got[2]) > wanted
    for a, b in zip(full, got):
        assert np.array_equal(a[keep_f], b[keep_g])


def _with_fixed(seed: int, n_paths: int, n_fixed: int, span: float):
    """A random layer whose last n_fixed paths are untouched (flat at its Z): ps, the touched
    paths, the fixed ones."""
    ps = random_pathset(seed, n_paths, span)
    fixed = np.arange(max(0, n_paths - n_fixed), n_paths)
    ps.xyz[np.repeat(np.arange(n_paths), np.diff(ps.off)) >= n_paths - len(fixed), 2] = ps.z
    return ps, np.arange(n_paths - len(fixed)), fixed


def _same_edges(got: tuple, want: tuple) -> None:
    """constraint_edges' results alike: edges, conflicts and weights."""
    assert got[2] == want[2]
    for a, b in zip((got[0], got[1], got[3]), (want[0], want[1], want[3])):
        assert np.array_equal(a, b)


def _same_pathset(a: antialias.PathSet, b: antialias.PathSet) -> None:
    for name in ("line_start", "line_stop", "off", "xyz", "delta", "e", "f", "touched"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert list(a.role) == list(b.role)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 8), st.integers(0, 3), st.floats(0.0, 0.45))
def test_the_graph_from_the_splits_stash_is_the_graph_from_scratch(seed, n_paths, n_fixed, span):
    """When the split's last pass cut nothing, the graph takes its pieces, grid and vertex
    pairs: the pieces are those _pieces makes, the touched ones what _pieces makes of the runs,
    and the edges, conflicts and weights are those of pairing every sample from scratch."""
    params, band = Params(), 0.01
    ps, touched, fixed = _with_fixed(seed, n_paths, n_fixed, span)
    for min_len in (0.0, 1.2):
        stash: dict = {}
        runs = split.split_all(ps, touched, params, 2 * band, fixed=fixed, min_len=min_len, graph_band=band,
                               stash=stash)
        assert runs == split.split_all(ps, touched, params, 2 * band, fixed=fixed, min_len=min_len)
        nT = len(runs)
        allp, _ = split._pieces(ps, runs + split._whole(ps, fixed))
        if "pieces" in stash:
            _same_pathset(stash["pieces"], allp)
            got = graph.constraint_edges(stash["pieces"], params, band, nT, pre=stash)
            want = graph.constraint_edges(allp, params, band, nT)
            _same_edges(got, want)
        _same_pathset(split._head(allp, nT), split._pieces(ps, runs)[0])


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 8), st.integers(0, 3), st.floats(0.0, 0.45))
def test_the_graphs_own_pairs_give_what_self_plough_gives(seed, n_paths, n_fixed, span):
    """The graph, asked for the pieces' pairs with themselves, sums them as self_plough does
    from its own pairing: the same numbers for every touched piece, with the split's stash or
    without, and the edges are those made without asking."""
    params, band = Params(), 0.01
    ps, touched, fixed = _with_fixed(seed, n_paths, n_fixed, span)
    stash: dict = {}
    runs = split.split_all(ps, touched, params, 2 * band, fixed=fixed, graph_band=band, stash=stash)
    nT = len(runs)
    allp, _ = split._pieces(ps, runs + split._whole(ps, fixed))
    want_f, want_b = split.self_plough(allp, np.arange(nT), params, band)
    for pre in ([stash] if "pieces" in stash else []) + [None]:
        own: dict = {}
        got = graph.constraint_edges(stash["pieces"] if pre else allp, params, band, nT, pre=pre, own_out=own)
        plain = graph.constraint_edges(allp, params, band, nT)
        _same_edges(got, plain)
        f, b = own["self"]
        assert np.array_equal(f[:nT], want_f[:nT]) and np.array_equal(b[:nT], want_b[:nT])


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 7), st.floats(0.0, 0.45), st.integers(0, 6))
def test_pairs_mapped_onto_cut_runs_land_on_the_run_holding_them(seed, n_paths, span, n_cuts):
    """A pass's pairs, mapped onto runs that cut its pieces, name for each end the run whose
    range holds its position in ps, on its own path; with runs that cut nothing, the mapping is
    the pieces' own (each end on the piece its vertex belongs to)."""
    params = Params()
    ps = random_pathset(seed, n_paths, span)
    runs = split._whole(ps, np.arange(len(ps)))
    cur, pmap = split._pieces(ps, runs)
    e = interference.eps(params.w, params.tau, params.alpha_deg, ps.h)
    own = interference.eps(params.w, params.tau, params.alpha_deg, 0.0)
    pairs = split.interference_pairs(cur, np.arange(len(cur)), params, e, own)
    v, g = pairs[0], pairs[1]
    sv, sg, dz, qpos, npos = split._map_pairs(pairs, pmap, split._RunIndex(runs))
    path_of_v = np.repeat(np.arange(len(cur)), np.diff(cur.off))
    assert np.array_equal(sv, path_of_v[np.floor(v).astype(np.int64)])
    assert np.array_equal(sg, path_of_v[g])
    assert np.array_equal(dz, pairs[2])
    rng = np.random.default_rng(seed)
    cuts = np.sort(rng.uniform(0, max(1e-9, len(cur.xyz) - 1), n_cuts))
    cut = split.cut_runs(runs, pmap, cur.off, cuts)
    sv, sg, _, qpos, npos = split._map_pairs(pairs, pmap, split._RunIndex(cut))
    ra = np.array([r[1] for r in cut])
    rb = np.array([r[2] for r in cut])
    rp = np.array([r[0] for r in cut])
    path_of_ps = np.repeat(np.arange(len(ps)), np.diff(ps.off))
    for run, x in ((sv, qpos), (sg, npos)):
        assert np.all(ra[run] <= x + 1e-9) and np.all(x <= rb[run] + 1e-9)
        assert np.array_equal(rp[run], path_of_ps[np.minimum(np.floor(x + 1e-9).astype(np.int64), len(path_of_ps) - 1)])


def test_the_graph_after_a_cutting_last_pass_uses_its_pairs_mapped():
    """When the split's last pass still cut, the graph is made from that pass's pairs mapped
    onto the final pieces: no pairing of its own. A downhill zigzag cut twice over: the stash
    holds mapped pairs, and the graph's edges join only pieces that are within reach, lower
    first."""
    params = Params()
    zig = []
    for k in range(8):
        y = k * 0.45
        zig += [(0.0, y), (6.0, y)] if k % 2 == 0 else [(6.0, y), (0.0, y)]
    xy = np.array(zig)
    z = 1.0 + 0.15 * (1 - xy[:, 1] / xy[:, 1].max()) + 0.05 * (xy[:, 0] / 6.0)
    xyz = np.column_stack([xy, z])
    n = len(xyz)
    ps = antialias.PathSet(1.0, 0.4, np.array([0]), np.array([n]), np.array([0, n]), xyz, z - 1.0,
                           np.full(n, 0.05), np.full(n, 1200.0), np.ones(1, bool), ["infill"], {})
    band = 0.01
    for rounds in (1, 2):
        stash: dict = {}
        runs = split.split_all(ps, np.arange(1), params, 2 * band, rounds=rounds, graph_band=band, stash=stash)
        if "mapped" not in stash:
            continue
        pieces, _ = split._pieces(ps, runs)
        calls = []
        inner = split.interference_pairs
        split.interference_pairs = lambda *a, **k: calls.append(1) or inner(*a, **k)
        try:
            src, dst, _, w = graph.constraint_edges(pieces, params, band, len(runs), pre=stash)
        finally:
            split.interference_pairs = inner
        assert not calls
        assert len(src) and np.all(w > band)
        h = np.add.reduceat(pieces.xyz[:, 2], pieces.off[:-1]) / np.diff(pieces.off)
        assert np.mean(h[src] < h[dst]) > 0.5
        break
    else:
        pytest.fail("the split's last pass never cut")


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 8), st.floats(0.05, 0.45))
def test_later_split_passes_refine_the_first_from_its_pairs(seed, n_paths, span):
    """However many passes, the split pairs once: the later passes cut the first pass's pieces
    further from its pairs. Every boundary of one pass is a boundary of the next, and the runs
    still cover each path end to end."""
    params = Params()
    ps = random_pathset(seed, n_paths, span)
    paths = np.arange(len(ps))
    calls = []
    inner = split.interference_pairs
    split.interference_pairs = lambda *a, **k: calls.append(1) or inner(*a, **k)
    try:
        by_rounds = [split.split_all(ps, paths, params, 0.02, rounds=r) for r in (1, 2, 3)]
    finally:
        split.interference_pairs = inner
    assert len(calls) == 3
    for fewer, more in zip(by_rounds, by_rounds[1:]):
        ends = {(p, round(b, 9)) for p, _, b in more}
        assert all((p, round(b, 9)) in ends for p, _, b in fewer)
    for p in paths.tolist():
        mine = sorted((a, b) for q, a, b in by_rounds[-1] if q == p)
        assert mine[0][0] == ps.off[p] and mine[-1][1] == ps.off[p + 1] - 1
        assert all(x[1] == y[0] for x, y in zip(mine, mine[1:]))


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 7), st.floats(0.0, 0.45), st.integers(0, 2**7 - 1))
def test_the_split_orients_as_orient_does_from_its_own_pairs(seed, n_paths, span, mask):
    """Orientation judged on the split's first pass turns the same paths as orient (which
    pairs for itself), and the split of the turned paths, from the first pass's pairs seen
    from the other end, is the one pairing the turned paths gives (to 1e-9 of a vertex: a
    mirrored parameter 1 - t rounds differently)."""
    params = Params()
    ps = random_pathset(seed, n_paths, span)
    paths = np.arange(len(ps))
    can = np.array([(mask >> k) & 1 for k in range(len(ps))], bool)
    band = 0.01
    turned, n = split.orient(ps, paths[can], params, band, True)
    want = split.split_all(turned, paths, params, 2 * band, graph_band=band)
    stash: dict = {}
    got = split.split_all(ps, paths, params, 2 * band, graph_band=band, stash=stash, orient_as=(can, band))
    assert stash.get("reversed", 0) == n
    _same_pathset(stash.get("ps", ps), turned)
    assert [r[0] for r in got] == [r[0] for r in want]
    assert np.allclose(np.array([r[1:] for r in got]), np.array([r[1:] for r in want]), rtol=0, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 7), st.integers(1, 12))
def test_a_contour_built_near_the_points_gives_their_angles(seed, n_paths, n_points):
    """A contour built only where the asked points are (the loops within 2w of one) gives the
    same angle at each of them as the whole layer's contour."""
    ps = random_pathset(seed, n_paths, 0.2, roles=("external perimeter", "infill"))
    rng = np.random.default_rng(seed + 1)
    q = rng.uniform(-1, 7, (n_points, 2))
    w = Params().w
    whole = seams.Contour(ps, w).theta(q)
    assert np.array_equal(seams.Contour(ps, w, near=q).theta(q), whole)
    if (whole < 2 * math.pi).any():
        assert (seams.Contour(ps, w, near=q[:0] + 100.0).theta(q) == 2 * math.pi).all()


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 7), st.floats(0.0, 0.45), st.integers(0, 2**7 - 1))
def test_mirrored_pairs_are_the_pairs_of_the_turned_paths(seed, n_paths, span, mask):
    """Pairs mirrored for reversed paths are the pairs a pairing of the reversed paths makes:
    the same samples, neighbour points, height differences and distances (to rounding), each
    sample's in the pairing's order. (At a corner both adjoining segments hold the nearest point:
    which one names it may differ, the point does not.)"""
    params = Params()
    ps = random_pathset(seed, n_paths, span)
    flip = np.array([k for k in range(len(ps)) if (mask >> k) & 1], np.int64)
    e = interference.eps(params.w, params.tau, params.alpha_deg, ps.h)
    own = interference.eps(params.w, params.tau, params.alpha_deg, 0.0)
    pairs = split.interference_pairs(ps, np.arange(len(ps)), params, e, own, wanted=0.005)
    fresh = split.interference_pairs(split._turned(ps, flip), np.arange(len(ps)), params, e, own, wanted=0.005)
    got = split._mirrored(pairs, ps, flip)

    def rows(p):
        v, g, dz, d, t = p
        return np.column_stack([v, np.round(g + t, 7), np.round(dz, 7), np.round(d, 7)])

    def distinct(r):
        # A foot a hair inside a segment next to its clamped twin at the joint (the same point,
        # distance equal within local_nearest's 1e-9) is kept or not by the rounding of the side
        # the segments are walked from: one point, so one pair (its height difference may be
        # a few micrometres off its twin's).
        keep = np.ones(len(r), bool)
        for i in range(1, len(r)):
            same = ((r[:i, 0] == r[i, 0]) & (np.abs(r[:i, 1] - r[i, 1]) < 1e-3) &
                    (np.abs(r[:i, 2:] - r[i, 2:]) < 1e-4).all(axis=1) & keep[:i])
            keep[i] = not same.any()
        return r[keep]

    a, b = distinct(rows(got)), distinct(rows(fresh))
    assert len(a) == len(b)
    assert np.array_equal(a[:, 0], b[:, 0])          # the samples, in the pairing's order
    a, b = a[np.lexsort(a.T[::-1])], b[np.lexsort(b.T[::-1])]
    # The same point named from either side of a joint may sit a hair inside one segment (4e-5
    # of a segment in hypothesis's examples 2435 and 846), its height difference then a few
    # micrometres off: twins, kept once above, and equal to that here.
    assert np.allclose(a[:, 1], b[:, 1], rtol=0, atol=1e-4)
    assert np.allclose(a[:, 2:], b[:, 2:], rtol=0, atol=2e-5)


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 4), st.booleans(), st.integers(0, 3))
def test_gap_costs_left_unmade_never_change_the_search(seed, n, rev, n_made):
    """The entries whose gap costs order_layer does not make (_gap_costs_needed) are never
    looked at: the search gives the same order and expansions whatever they cost."""
    rng = np.random.default_rng(seed)
    D = 1.6
    first, last = rng.uniform(0, 6, (n, 2)), rng.uniform(0, 6, (n, 2))
    start = rng.uniform(0, 6, 2)
    made = rng.uniform(0, 6, (n_made, 2))
    if rng.random() < 0.4:
        start = first[0] + rng.uniform(-1, 1, 2)            # often within D of an entry
    can_rev = np.full(n, rev) & (rng.random(n) < 0.8)
    gap = 1 + rng.uniform(0, 1, (n, 2))
    early = np.zeros(n, bool)
    need = order._gap_costs_needed(np.vstack([first, last]), can_rev, early,
                                   ((start, np.zeros((0, 2))), (start, made)), D)
    other = np.where(need.reshape(2, n).T, gap, 1 + rng.uniform(0, 1, (n, 2)))
    none = np.zeros(0, np.int64)
    a = seams.search(first, last, can_rev, gap, none, none, start, made, D, 1.0, max_expansions=600)
    b = seams.search(first, last, can_rev, other, none, none, start, made, D, 1.0, max_expansions=600)
    assert a.order == b.order and a.expansions == b.expansions and a.greedy_order == b.greedy_order


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 8), st.floats(0.3, 3.0))
def test_near_paths_are_those_with_a_vertex_within_r(seed, n_paths, r):
    """_near_paths (a shared small cell decides most, the grid the rest) finds exactly the
    paths with a vertex within r of a touched path's vertex."""
    ps = random_pathset(seed, n_paths, 0.2)
    rng = np.random.default_rng(seed)
    touched = np.sort(rng.choice(n_paths, int(rng.integers(1, n_paths)), replace=False))
    others = np.setdiff1d(np.arange(n_paths), touched)
    t = np.vstack([ps.xyz[ps.path(p), :2] for p in touched])
    want = [p for p in others.tolist()
            if (np.hypot(*(ps.xyz[ps.path(p), None, :2] - t[None, :, :]).transpose(2, 0, 1)) <= r).any()]
    assert order._near_paths(ps, touched, others, r).tolist() == want


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([1, 5, 40, 256, 257, 900]), st.integers(1, 30), st.integers(1, 40))
def test_nearest_along_is_lexsorts_first_of_each_group(seed, n, n_keys, n_pos):
    """_nearest_along = np.lexsort((d, pos, key)) keeping each (key, pos) group's first, on
    both of its paths (small: lexsort; large: stable sort and radix), ties and all."""
    rng = np.random.default_rng(seed)
    pos = rng.integers(0, n_pos, n) / 2.0
    key = rng.integers(0, n_keys, n)
    d = rng.integers(0, 4, n) / 4.0
    o = np.lexsort((d, pos, key))
    first = np.concatenate([[True], (pos[o][1:] != pos[o][:-1]) | (key[o][1:] != key[o][:-1])])
    assert split._nearest_along(pos, key, d).tolist() == o[first].tolist()


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 8), st.integers(1, 3), st.floats(0.0, 0.45))
def test_fixed_paths_are_sampled_at_their_vertices_only(seed, n_paths, n_fixed, span):
    """With fixed paths in the keys, their segments' mid-points are not samples; every other
    sample's pairs are what pairing them all gives (a sample's pairs never depend on another's)."""
    params = Params()
    ps = random_pathset(seed, n_paths, span)
    n_cut = max(1, n_paths - n_fixed)
    e = interference.eps(params.w, params.tau, params.alpha_deg, ps.h)
    own = interference.eps(params.w, params.tau, params.alpha_deg, 0.0)
    keys = split._fixed_keys(len(ps), n_cut)
    got = split.interference_pairs(ps, np.arange(len(ps)), params, e, own, keys=keys, wanted=0.005)
    # The same skips with the fixed key renamed: nothing is taken for fixed, every mid-point stays.
    renamed = tuple(np.where(k == -1, -10**9, k) for k in keys)
    full = split.interference_pairs(ps, np.arange(len(ps)), params, e, own, keys=renamed, wanted=0.005)
    path_of_v = antialias.path_of_vertex(ps.off)
    v = full[0]
    fixed_mid = (v != np.floor(v)) & (path_of_v[np.floor(v).astype(np.int64)] >= n_cut)
    assert not ((got[0] != np.floor(got[0])) & (path_of_v[np.floor(got[0]).astype(np.int64)] >= n_cut)).any()
    for a, b in zip(got, full):
        assert np.array_equal(a, b[~fixed_mid])


def _spaced_numpy(cs, a, b, arc, min_len):
    """split._spaced as it was, with numpy arithmetic per value (the reference): clusters of
    cuts within min_len of their first, the middle one of each kept if both sides stay long."""
    def at(x):
        x = np.asarray(x, float)
        k = np.floor(x).astype(np.int64)
        return arc[k] + (arc[np.minimum(k + 1, len(arc) - 1)] - arc[k]) * (x - k)
    ls = at(cs)
    clusters: list = []
    for i in range(len(cs)):
        if clusters and ls[i] - ls[clusters[-1][0]] < min_len:
            clusters[-1].append(i)
        else:
            clusters.append([i])
    out, last, end = [], float(at(a)), float(at(b))
    for members in clusters:
        m = members[(len(members) - 1) // 2]
        if ls[m] - last >= min_len and end - ls[m] >= min_len:
            out.append(float(cs[m]))
            last = float(ls[m])
    return np.asarray(out, float)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0.01, 3.0), min_size=2, max_size=30), st.lists(st.floats(0, 1), max_size=20),
       st.floats(0.0, 4.0))
def test_spaced_cuts_are_the_numpy_ones(seg, fracs, min_len):
    """_spaced in plain floats keeps the very cuts (bit for bit) the numpy version kept."""
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    a, b = 0.0, float(len(arc) - 1)
    cs = np.unique(np.clip(np.asarray(fracs) * b, 1e-3, b - 1e-3)) if fracs else np.zeros(0)
    assert np.array_equal(split._spaced(cs, a, b, arc, min_len), _spaced_numpy(cs, a, b, arc, min_len))


@settings(max_examples=60, deadline=None)
@given(graphs(), st.integers(0, 1000))
def test_break_cycles_takes_its_heights_lazily(g, seed):
    """Heights given as a function (called at the first release only) break the same cycles."""
    _, _, _, _, edges = g
    n = len(g[0])
    src = np.array([u for u, _ in edges], np.int64)
    dst = np.array([v for _, v in edges], np.int64)
    rng = np.random.default_rng(seed)
    height = np.round(rng.uniform(0, 1, n), 1)
    w = np.round(rng.uniform(0, 1, len(src)), 1)
    calls = []

    def lazy():
        calls.append(1)
        return height
    got = graph.break_cycles(n, src, dst, lazy, w)
    want = graph.break_cycles(n, src, dst, height, w)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]) and got[2] == want[2]
    assert len(calls) == (1 if want[2] else 0)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(_c, _c, _c, _c, st.floats(1, 2)), max_size=30), st.floats(0.5, 20))
def test_seam_count_does_not_depend_on_the_gap_costs(paths, D):
    """order_layer keeps only the count of seams (before, greedy, after) and gives no costs."""
    a = np.asarray(paths, float).reshape(-1, 5)
    n_cost, _ = seams.seam_count(a[:, :2], a[:, 2:4], a[:, 4], np.zeros(2), D)
    n_zero, _ = seams.seam_count(a[:, :2], a[:, 2:4], np.zeros(len(a)), np.zeros(2), D)
    assert n_cost == n_zero


@pytest.mark.parametrize("name", list(SHAPES))
def test_the_settle_leaves_out_only_level_pairs_of_fixed_beads(processed, name):
    """With fixed rows (the lift's source lines), check_moves leaves out of `linear` only
    pairs whose bead is fixed and no more than floor above the query's move (they can never
    plough); a pair it lets in instead (a fixed bead's end next to a dropped one, no longer
    behind it) can never plough either; every pair on a bead that can move is there as it was."""
    from sublayer.core.interference import _moves, check_moves
    _, params, res, _ = processed[name]
    p0, p1, ext, trav = _moves(res[True][0])
    zs = np.unique(np.round(p1[ext, 2], 1))
    rng = np.random.default_rng(3)
    dropped = 0
    for z in zs[len(zs) // 3:len(zs) // 3 + 3]:
        m = (np.abs(p0[:, 2] - z) < 0.35) & (np.abs(p1[:, 2] - z) < 0.35)
        a, b, e, t = p0[m], p1[m], ext[m], trav[m]
        fixed = rng.random(len(a)) < 0.7
        got = []
        for fx in (None, fixed):
            lin: list = []
            check_moves(a, b, e, t, params.w, params.tau, params.alpha_deg, -1.0, drags=False, linear=lin,
                        rise=0.6, fixed=fx, floor=0.017)
            cols = [np.concatenate(x) for x in zip(*lin)] if lin else [np.zeros(0)] * 6
            got.append(set(zip(*(c.tolist() for c in cols))))
        full, part = got
        for qr, br, *_ in full - part:
            assert fixed[br] and max(a[br, 2], b[br, 2]) - min(a[qr, 2], b[qr, 2]) <= 0.017
            dropped += 1
        for qr, br, ts, *_ in part - full:
            zb = a[br, 2] + (b[br, 2] - a[br, 2]) * ts
            assert fixed[br] and zb - min(a[qr, 2], b[qr, 2]) <= 0.017
        assert {p for p in full if not fixed[p[1]]} == {p for p in part if not fixed[p[1]]}
    assert dropped > 0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-5, 40), max_size=60))
def test_the_lifts_distinct_is_np_unique(xs):
    """lift._distinct (the settle's worklist and its count of samples left) is np.unique."""
    x = np.asarray(xs, np.int64)
    assert np.array_equal(lift._distinct(x), np.unique(x))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(3, 9), min_size=1, max_size=5), st.integers(0, 1000))
def test_model_sides_is_the_rolled_even_odd_rule(sizes, seed):
    """_model_sides (next points by index, not np.roll) gives each loop's side as a probe left
    of its longest edge counted against every edge of every loop, one by one."""
    rng = np.random.default_rng(seed)
    loops = [rng.uniform(-5, 5, (n, 2)) for n in sizes]
    got = seams._model_sides(loops, loops)
    edges = [(l[i], np.roll(l, -1, axis=0)[i]) for l in loops for i in range(len(l))]
    for pts, side in zip(loops, got):
        seg = np.roll(pts, -1, axis=0) - pts
        k = int(np.argmax(np.einsum("ij,ij->i", seg, seg)))
        ln = max(float(np.linalg.norm(seg[k])), 1e-12)
        probe = pts[k] + seg[k] / 2 + np.array([-seg[k, 1], seg[k, 0]]) / ln * 1e-3 * max(1.0, ln)
        inside = 0
        for p, q in edges:
            if (p[1] > probe[1]) != (q[1] > probe[1]):
                with np.errstate(divide="ignore", invalid="ignore"):
                    x = p[0] + (probe[1] - p[1]) * (q[0] - p[0]) / (q[1] - p[1])
                inside += bool(x > probe[0])
        assert side == (1.0 if inside % 2 else -1.0)


@pytest.mark.parametrize("change", ["T1", "Tc", "M600", "M221 S90", "N12 T1*33"])
def test_no_path_is_moved_across_a_tool_change(change):
    """A touched path printed by T0 must not be reordered after the T1 that follows it (nor
    across a filament change or a flow change): it would print with the other tool."""
    a_path = np.array([[0.0, 0.0], [10.0, 0.0]])              # raised by the field: touched
    b_path = np.array([[0.0, 5.0], [10.0, 5.0]])              # flat: untouched
    c_path = np.array([[0.0, 10.0], [10.0, 10.0]])            # flat, after the change
    text = gcode_layer([a_path, b_path])
    text += "\n" + change + "\n" + gcode_layer([c_path]).split("\n", 7)[7]
    field = lambda x, y: np.where(np.abs(y) < 0.5, 0.2, 0.0)
    program, (a, b), ps, plan, stats, out = run_layer(text, field)
    assert ps.touched.any()
    cut = next(i for i, ln in enumerate(out.lines) if ln.strip() == change)
    before = out.extruding[:cut]
    ys = np.round(out.xyz[:, 1], 3)
    # A and B are printed before the change, C after it, whatever the order within each side.
    assert set(ys[:cut][before]) == {0.0, 5.0}
    assert set(ys[cut:][out.extruding[cut:]]) == {10.0}
    assert (coverage(ext_segments(program, a, b), ext_segments(out, 0, len(out))) == 1).all()


def _segments_by_tool(program, tool: int) -> dict:
    """Extrusion segments of a program by the tool that prints them (`tool` at its start)."""
    tools = np.zeros(len(program), np.int64)
    for i, ln in enumerate(program.lines):
        m = re.match(r"^\s*T(\d+)\s*$", ln)
        if m:
            tool = int(m.group(1))
        tools[i] = tool
    ext = program.extruding
    return {t: (program.start_xyz[ext & (tools == t), :2], program.xyz[ext & (tools == t), :2])
            for t in np.unique(tools[ext]).tolist()}


def test_a_two_tool_file_keeps_every_extrusion_on_its_tool():
    """PrusaSlicer's two-extruder wedge (perimeters T0, infill T1, a tool change in every
    layer): ordered, every source extrusion of a layer is printed once, by the tool that
    printed it, and nothing ploughs."""
    cfg = defaults()
    program = parse((GCODE / "wedge10_h0.6_prusa_2tools.gcode").read_text())
    lay = layers_mod.split(program)
    params = pipeline.params_for(program, cfg)
    mesh, _ = mesh_mod.load_mesh(str(MESHES / "wedge10.stl"))
    placed = pipeline.place_for(program, lay, mesh, "none", params, "2tools")
    engine = pipeline.make_engine(placed.vertices, placed.faces, params, cfg)
    state, below, tool, moved, changes = emit.PrinterState(), None, 0, 0, 0
    for k in range(1, len(lay)):
        a, b = int(lay.start[k]), int(lay.stop[k])
        tool = next((int(ln.strip()[1:]) for ln in reversed(program.lines[:a]) if re.match(r"^T\d+\s*$", ln)), 0)
        start = State(*program.xyz[a - 1], e=program.e_file[a - 1], f=program.f[a - 1],
                      rel_e=bool(program.rel_e[a - 1]))
        res, state, below = engine.layer(program, a, b, float(lay.z[k]), float(lay.h[k]), state, below)
        out = parse(res.lines, start=start)
        src, got = _segments_by_tool(parse(program.lines[a:b], start=start), tool), _segments_by_tool(out, tool)
        assert set(src) == set(got), f"layer {k}"
        for t in src:
            assert (coverage(src[t], got[t]) == 1).all(), f"layer {k}, tool {t}"
        moved += res.stats.get("subpaths", 0) > res.stats.get("touched", 0)
        changes += len(src) > 1
    assert moved > 0 and changes > 0          # paths were split and moved, in layers with two tools
    # A tool's paths print after the other tool's whatever the order: those next to raised beads
    # of the tool before are worked on and lifted, so nothing ploughs (in place, much does).
    lines, _ = pipeline.process_program(program, engine, reorder=True)
    flat, _ = pipeline.process_program(program, engine, reorder=False)
    assert check_program(parse(lines), params, 0.02)["ploughs"] == 0
    assert check_program(parse(flat), params, 0.02)["ploughs"] > 100


@pytest.mark.parametrize("line,cuts", [("T1", True), ("  t0", True), ("Tc", True), ("N5 M600*12", True), ("M1", True),
                                       ("M0 ; wait", True), ("M221 S95", True), ("M25", True), ("M125", True),
                                       ("M104 S200", False), ("M106 S255", False), ("M117 T1", False),
                                       ("M250", False), ("; T1", False), ("G1 X1 Y1 E1", False),
                                       ("G92 X0 Y0", True), ("G92 Z1.2", True), ("M218 T1 X25", True),
                                       ("G92 E0", False), ("G92 E0 ; X", False), ("G920 X1", False),
                                       ("ACTIVATE_EXTRUDER EXTRUDER=extruder1", True), ("M200 D1.75", True),
                                       ("SET_GCODE_OFFSET Z=0.05", True), ("SET_FAN_SPEED FAN=aux", False)])
def test_blocks_are_cut_at_barriers_and_only_there(line, cuts):
    """The quick look over the layer's text and the line-by-line match agree: a barrier cuts the
    layer there, a lookalike (M104, M117 T1, a comment) does not."""
    lines = ["G1 X0 Y0 E1", "G1 X1 Y0 E1", line, "G1 X2 Y0 E1", "G1 X3 Y0 E1"]
    program = parse("\n".join(lines))
    want = [(0, 2), (2, len(lines))] if cuts else [(0, len(lines))]
    assert order._blocks(program, 0, len(lines)) == want
