"""core.lift and the fast paths under it (spatial, interference): each faster computation
against the one it replaced, on random input and on the lift's own layers of a fixture."""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sublayer.core import lift, pipeline
from sublayer.core.interference import check_moves, xy_length
from sublayer.core.spatial import SegmentGrid, stable_order

ROOT = Path(__file__).resolve().parent.parent
GCODE = ROOT / "fixtures" / "gcode"
MESHES = ROOT / "fixtures" / "meshes"


@settings(max_examples=80, deadline=None)
@given(st.lists(st.integers(0, 70000), max_size=300), st.sampled_from([2, 300, 1 << 16, 70001, 1 << 20]))
def test_stable_order_is_argsorts_stable_order(xs, n):
    """The radix order (one or two 16-bit passes) is numpy's stable argsort, ties included."""
    key = np.asarray(xs, np.int64) % n
    assert stable_order(key, n).tolist() == np.argsort(key, kind="stable").tolist()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)), max_size=40), st.sampled_from([1.0, 1e-7, 1e3]))
def test_xy_length_is_numpys_norm_to_the_bit(xy, scale):
    d = np.asarray(xy, float).reshape(-1, 2) * scale
    assert xy_length(d).tobytes() == np.linalg.norm(d, axis=1).tobytes()
    # On the columns of wider rows too (the checker's p1[:, :2] - p0[:, :2]).
    d3 = np.concatenate([d, np.ones((len(d), 1))], axis=1)
    assert xy_length(d3[:, :2]).tobytes() == np.linalg.norm(d3[:, :2], axis=1).tobytes()


coord = st.floats(-5, 5, allow_nan=False, width=32)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(coord, coord), min_size=2, max_size=25), st.lists(st.tuples(coord, coord), min_size=1, max_size=25),
       st.floats(0.1, 3), st.data())
def test_closest_below_and_use_are_the_pairs_filtered(verts, pts, r, data):
    """closest(below=b) gives exactly the pairs of closest() whose segment is numbered below
    the query's bound, in the same order, with the same distances and parameters; a grid of
    the segments in `use` gives the pairs of those."""
    v = np.asarray(verts, float)
    a, b = v[:-1], v[1:]
    q = np.asarray(pts, float)
    bound = np.asarray(data.draw(st.lists(st.integers(-2, len(a) + 2), min_size=len(q), max_size=len(q))), np.int64)
    g = SegmentGrid(a, b, r)
    qi, si, d, t = g.closest(q)
    keep = si < bound[qi]
    got = g.closest(q, below=bound)
    for x, y in zip(got, (qi[keep], si[keep], d[keep], t[keep])):
        assert np.array_equal(x, y)
    # Alongside the other filters, and after the grid's keys were made once.
    lv = (np.zeros(len(q)), np.full(len(a), -np.inf), np.arange(len(a)) * 0.1, 0.25)
    qi, si, d, t = g.closest(q, level=lv)
    keep = si < bound[qi]
    got = g.closest(q, level=lv, below=bound)
    for x, y in zip(got, (qi[keep], si[keep], d[keep], t[keep])):
        assert np.array_equal(x, y)
    # A one-sided level (no lowest heights) is the level with every lowest height infinite.
    one = g.closest(q, level=(lv[0], None, lv[2], lv[3]), below=bound)
    for x, y in zip(one, g.closest(q, level=(lv[0], np.full(len(a), np.inf), lv[2], lv[3]), below=bound)):
        assert np.array_equal(x, y)
    # A grid of some segments only: the pairs of those, numbered as among all.
    use = np.asarray(data.draw(st.lists(st.booleans(), min_size=len(a), max_size=len(a))), bool)
    qi, si, d, t = g.closest(q, below=bound)
    keep = use[si]
    got = SegmentGrid(a, b, r, use=use).closest(q, below=bound)
    for x, y in zip(got, (qi[keep], si[keep], d[keep], t[keep])):
        assert np.array_equal(x, y)


@pytest.fixture(scope="module")
def layers(tmp_path_factory):
    """The lift's inputs on every layer of the dome and the roof as the ordering reaches it."""
    got = []
    real = lift.lift_ploughs

    def record(program, items, paths, params, tol, *args, **kwargs):
        got.append((program, list(items), copy.deepcopy(paths), params, tol))
        return real(program, items, paths, params, tol, *args, **kwargs)

    out = tmp_path_factory.mktemp("lift") / "out.gcode"
    lift.lift_ploughs = record
    try:
        for g, m in (("dome_h0.6_prusa_rel.gcode", "dome.stl"), ("roof_h0.6_prusa_rel.gcode", "roof.stl")):
            pipeline.process_file(str(GCODE / g), str(MESHES / m), str(out), reorder=True, check=False)
    finally:
        lift.lift_ploughs = real
    assert len(got) > 5
    return got


def test_the_settles_pairs_are_the_chunked_replays(layers):
    """The settle's one batch over the layer (grid bound to earlier beads, level filter on the
    fixed ones) gives the very pairs, parameters and order of the chunk-by-chunk replay."""
    compared = 0
    for program, items, paths, params, tol in layers:
        p0, p1, ext, trav, vtx = lift.layer_moves(program, items, paths)
        if not ext.any() or not (vtx >= 0).any():
            continue
        query = np.arange(len(vtx)) >= int(np.argmax(vtx >= 0))
        got = []
        for batch in (True, False):
            lin: list = []
            check_moves(p0, p1, ext, trav, params.w, params.tau, params.alpha_deg, -1.0, drags=False, linear=lin,
                        query=query, rise=0.3, fixed=vtx < 0, floor=tol - 0.003, batch=batch)
            got.append([np.concatenate(x) for x in zip(*lin)] if lin else [])
        assert len(got[0]) == len(got[1])
        for a, b in zip(*got):
            assert np.array_equal(a, b)
        compared += len(got[0][0]) if got[0] else 0
    assert compared > 100


def test_the_settles_grid_of_some_beads_gives_the_pairs_of_all(layers, monkeypatch):
    """The settle's grid leaves out fixed beads too low over every tip to pair: its pairs are
    those of a grid over every bead (the computation it replaced)."""
    from sublayer.core import interference, spatial

    def settle_pairs():
        out = []
        for program, items, paths, params, tol in layers:
            p0, p1, ext, trav, vtx = lift.layer_moves(program, items, paths)
            if not (vtx >= 0).any():
                continue
            lin: list = []
            check_moves(p0, p1, ext, trav, params.w, params.tau, params.alpha_deg, -1.0, drags=False, linear=lin,
                        query=np.arange(len(vtx)) >= int(np.argmax(vtx >= 0)), rise=0.3, fixed=vtx < 0,
                        floor=tol - 0.003)
            out.append([np.concatenate(x) for x in zip(*lin)] if lin else [])
        return out

    fast = settle_pairs()

    class EveryBead(spatial.SegmentGrid):
        def __init__(self, a, b, radius, cell=None, max_cells=1 << 22, use=None):
            super().__init__(a, b, radius, cell, max_cells)

    monkeypatch.setattr(interference, "SegmentGrid", EveryBead)
    slow = settle_pairs()
    assert len(fast) == len(slow) and sum(len(x[0]) for x in fast if x) > 100
    for f, s in zip(fast, slow):
        assert len(f) == len(s)
        for a, b in zip(f, s):
            assert np.array_equal(a, b)


def test_the_settles_cap_leaves_out_only_pairs_that_never_plough(layers, monkeypatch):
    """Beads the lift may raise never go above the layer's slab (cap): a pair whose tip is
    already within the floor of that is left out. The settle then lifts the same vertices by
    the same heights and counts the same ploughs as with every pair, and leaves pairs out."""
    real = lift.check_moves
    counts = {}

    def run(cap_on):
        def counted(*args, **kwargs):
            if not cap_on:
                kwargs["cap"] = np.inf
            r = real(*args, **kwargs)
            lin = kwargs.get("linear")
            counts[cap_on] = counts.get(cap_on, 0) + (sum(len(x[0]) for x in lin) if lin else 0)
            return r
        monkeypatch.setattr(lift, "check_moves", counted)
        out = []
        for program, items, paths, params, tol in layers:
            ps = copy.deepcopy(paths)
            st_ = lift.lift_ploughs(program, items, ps, params, tol)
            out.append((ps.xyz.copy(), ps.delta.copy(), st_))
        return out

    capped, every = run(True), run(False)
    for (xa, da, sa), (xb, db, sb) in zip(capped, every):
        assert np.array_equal(xa, xb) and np.array_equal(da, db) and sa == sb
    assert counts[True] < counts[False]


box = st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(0, 6), st.floats(0, 6))


@settings(max_examples=80, deadline=None)
@given(st.lists(box, min_size=1, max_size=30), st.lists(box, min_size=1, max_size=12), st.floats(0.05, 2))
def test_boxes_meet_is_the_cell_spans_meeting(boxes, painted, cell):
    """near_rows' summed-area lookup answers, for every box, whether its span of grid cells
    meets the span of one painted box: the pairwise comparison it stands for."""
    a = np.asarray(boxes, float)
    b = np.asarray(painted, float)
    lo, hi, blo, bhi = a[:, :2], a[:, :2] + a[:, 2:], b[:, :2], b[:, :2] + b[:, 2:]
    got = lift._boxes_meet(lo, hi, blo, bhi, cell)
    origin = np.minimum(lo.min(axis=0), blo.min(axis=0))
    top = np.maximum(hi.max(axis=0), bhi.max(axis=0))
    c = max(cell, float(np.sqrt(np.prod(top - origin + 1e-9) / (1 << 20))), 1e-6)

    def span(x):
        return np.floor((x - origin) / c).astype(np.int64)

    j0, j1, i0, i1 = span(lo), span(hi), span(blo), span(bhi)
    want = ((j0[:, None] <= i1[None]) & (i0[None] <= j1[:, None])).all(axis=2).any(axis=1)
    assert got.tolist() == want.tolist()
