"""core.interference: the nozzle checker on hand-made G-code, the slicer's own files, and the
`sublayer check` command."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sublayer.core.antialias import Params
from sublayer.core.gcode import parse
from sublayer.core.interference import check_program, closest_pairs, eps, local_nearest, surface_height
from sublayer.core.spatial import SegmentGrid
from sublayer.daemon.cli import main

ROOT = Path(__file__).resolve().parent.parent
GCODE = ROOT / "fixtures" / "gcode"
P = Params()          # w 0.8, tau 1.25, alpha 45


def _layer(lines: list[str]) -> str:
    return "\n".join(["G90", "M83", "G1 Z0.6 F600", *lines])


def test_eps_is_the_papers_formula():
    assert eps(0.8, 1.25, 45, 0.6) == pytest.approx((1.25 + 0.8) / 2 + 0.6 / math.tan(math.radians(45)))
    # The nozzle's surface: flat out to tau/2 beyond the bead's near edge, then the cone.
    assert surface_height(0.4 + 0.625, 0.8, 1.25, 45) == pytest.approx(0.0)
    assert surface_height(0.4 + 0.625 + 0.3, 0.8, 1.25, 45) == pytest.approx(0.3)


def test_lower_bead_after_higher_neighbour_is_a_plough_and_the_other_order_is_not():
    high = ["G1 X0 Y0.8 F9000", "G1 Z0.75", "G1 X10 Y0.8 E1 F1200"]
    low = ["G1 Z0.6", "G1 X0 Y0 F9000", "G1 X10 Y0 E1 F1200"]
    bad = check_program(parse(_layer(high + low)), P, 0.02)
    good = check_program(parse(_layer(["G1 X0 Y0 F9000", "G1 X10 Y0 E1 F1200"] +
                                      ["G1 X0 Y0.8 F9000", "G1 Z0.75", "G1 X10 Y0.8 E1 F1200"])), P, 0.02)
    assert bad["ploughs"] > 0.8 * 10 / (P.w / 2)       # nearly every sample of the low bead
    assert bad["plough_max"] == pytest.approx(0.15, abs=1e-6)
    assert good["ploughs"] == 0
    # Below the tolerance nothing counts.
    assert check_program(parse(_layer(high + low)), P, 0.2)["ploughs"] == 0


def test_the_cone_clears_a_bead_that_is_far_enough():
    # 0.1 mm higher bead 1.6 mm away: its near edge is 1.2 mm out, the cone is 0.575 mm up there.
    lines = ["G1 X0 Y1.6 F9000", "G1 Z0.7", "G1 X10 Y1.6 E1 F1200", "G1 Z0.6", "G1 X0 Y0 F9000",
             "G1 X10 Y0 E1 F1200"]
    assert check_program(parse(_layer(lines)), P, 0.02)["ploughs"] == 0
    near = [l.replace("Y1.6", "Y0.9") for l in lines]
    assert check_program(parse(_layer(near)), P, 0.02)["ploughs"] > 0


def test_travel_through_a_raised_bead_is_a_drag_and_a_lifted_one_is_not():
    bead = ["G1 X5 Y-5 F9000", "G1 Z0.9", "G1 X5 Y5 E1 F1200", "G1 Z1.2", "G1 X0 Y6 F9000",
            "G1 X0 Y0"]
    low = check_program(parse(_layer(bead + ["G1 Z0.6", "G1 X10 Y0 F9000"])), P, 0.02)
    lifted = check_program(parse(_layer(bead + ["G1 X10 Y0 F9000", "G1 Z0.6"])), P, 0.02)
    assert low["drags"] > 0 and low["drag_max"] == pytest.approx(0.3, abs=1e-6)
    assert lifted["drags"] == 0


def test_a_path_going_downhill_does_not_plough_itself():
    # One strand falling 0.2 mm over 2 mm: the nozzle passes over what it just laid.
    lines = ["G1 Z0.8", "G1 X0 Y0 F9000", "G1 X1 Y0 Z0.7 E0.1 F1200", "G1 X2 Y0 Z0.6 E0.1"]
    assert check_program(parse(_layer(lines)), P, 0.02)["ploughs"] == 0


@pytest.mark.parametrize("name", ["wedge10_h0.6_prusa_rel.gcode", "dome_h0.6_prusa_rel.gcode",
                                  "wedge10_h0.6_cura_abs.gcode"])
def test_flat_slicer_output_has_no_ploughs_or_drags(name):
    r = check_program(parse((GCODE / name).read_text()), P, 0.02)
    assert r["ext_samples"] > 1000 and r["travel_samples"] > 100
    assert r["ploughs"] == 0 and r["drags"] == 0


def test_sublayer_check_reports_and_fails_on_request(tmp_path, capsys):
    f = tmp_path / "bad.gcode"
    f.write_text(_layer(["G1 X0 Y0.8 F9000", "G1 Z0.75", "G1 X10 Y0.8 E1 F1200", "G1 Z0.6",
                         "G1 X0 Y0 F9000", "G1 X10 Y0 E1 F1200"]))
    assert main(["check", str(f)]) == 0
    out = capsys.readouterr().out
    assert "ploughs" in out and "drags" in out
    assert main(["check", str(f), "--fail-on-plough"]) == 1
    capsys.readouterr()
    assert main(["check", str(f), "--json", "--tolerance", "0.5"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["ploughs"] == 0 and r["tolerance"] == 0.5
    assert main(["check", str(tmp_path / "missing.gcode")]) == 2


def _brute_pairs(q, a, b, r):
    """Every (query, segment) pair within r, by testing them all."""
    import numpy as np
    ab = b - a
    out = []
    for i, p in enumerate(q):
        l2 = (ab ** 2).sum(axis=1)
        t = np.clip(np.where(l2 > 1e-18, ((p - a) * ab).sum(axis=1) / np.maximum(l2, 1e-18), 0.0), 0, 1)
        d = np.linalg.norm(p - (a + ab * t[:, None]), axis=1)
        out.extend((i, j, d[j], t[j]) for j in np.nonzero(d <= r)[0])
    return out


_coord = st.floats(-20, 20, allow_nan=False, width=32)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(_coord, _coord, _coord, _coord), min_size=1, max_size=30),
       st.lists(st.tuples(_coord, _coord), min_size=1, max_size=40),
       st.floats(0.05, 6.0), st.sampled_from([None, 0.1, 0.7, 3.0]), st.booleans())
def test_segment_grid_finds_exactly_the_pairs_within_reach(segs, pts, r, cell, zero):
    """The grid's pairs are the brute-force ones (each once, sorted by query then segment),
    whatever its cell size; long, short, degenerate and axis-parallel segments alike (with
    and without a zero-length one: the grid takes a shorter path when there is none)."""
    import numpy as np
    s = np.asarray(segs, float)
    a, b, q = s[:, :2], s[:, 2:], np.asarray(pts, float)
    if zero:
        b[::4] = a[::4]                      # some zero-length segments
    else:
        b[(b == a).all(axis=1)] += 0.5
    b[1::5, 0] = a[1::5, 0]                  # some vertical ones
    qi, si, d, t = SegmentGrid(a, b, r, cell=cell).closest(q)
    want = _brute_pairs(q, a, b, r)
    assert list(zip(qi.tolist(), si.tolist())) == [(i, j) for i, j, _, _ in want]
    if want:
        assert np.allclose(d, [x[2] for x in want]) and np.allclose(t, [x[3] for x in want])
    # The checker's entry point gives the same.
    q2, s2, _, _ = closest_pairs(q, a, b, r)
    assert np.array_equal(q2, qi) and np.array_equal(s2, si)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(_coord, _coord), min_size=0, max_size=40),
       st.lists(st.tuples(_coord, _coord), min_size=0, max_size=40), st.floats(0.05, 8.0))
def test_point_grid_pairs_are_every_point_within_the_radius_once(pts, qs, r):
    import numpy as np
    from sublayer.core.spatial import PointGrid
    p = np.asarray(pts, float).reshape(-1, 2)
    q = np.asarray(qs, float).reshape(-1, 2)
    qi, pi = PointGrid(p, np.zeros(len(p)), r).pairs(q)
    got = sorted(zip(qi.tolist(), pi.tolist()))
    d2 = ((q[:, None, :] - p[None, :, :]) ** 2).sum(axis=2) if len(p) and len(q) else np.zeros((len(q), len(p)))
    want = sorted(zip(*[x.tolist() for x in np.nonzero(d2 <= r * r)]))
    assert got == want


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(_coord, _coord, st.integers(0, 6)), min_size=0, max_size=40),
       st.lists(st.tuples(_coord, _coord, st.integers(-1, 8)), min_size=0, max_size=40), st.floats(0.05, 8.0))
def test_point_grid_within_below_is_the_pairs_ranked_below_their_bound(pts, qs, r):
    """within(q, r, below) on a grid with ranks: every point within r whose rank is below its
    query's bound, each once, with its distance (the travel lift's beads printed before)."""
    import numpy as np
    from sublayer.core.spatial import PointGrid
    p = np.asarray([x[:2] for x in pts], float).reshape(-1, 2)
    rank = np.asarray([x[2] for x in pts], np.int64)
    q = np.asarray([x[:2] for x in qs], float).reshape(-1, 2)
    below = np.asarray([x[2] for x in qs], np.int64)
    qi, pi, d = PointGrid(p, np.zeros(len(p)), r, rank=rank).within(q, r, below=below)
    got = sorted(zip(qi.tolist(), pi.tolist(), np.round(d, 9).tolist()))
    want = sorted((i, j, round(float(np.hypot(*(q[i] - p[j]))), 9)) for i in range(len(q)) for j in range(len(p))
                  if ((q[i] - p[j]) ** 2).sum() <= r * r and rank[j] < below[i])
    assert [g[:2] for g in got] == [w[:2] for w in want]
    assert np.allclose([g[2] for g in got], [w[2] for w in want], rtol=0, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(_coord, _coord), min_size=2, max_size=30),
       st.lists(st.tuples(_coord, _coord), min_size=1, max_size=20), st.floats(0.5, 10.0),
       st.lists(st.integers(1, 29), max_size=4), st.randoms(use_true_random=False))
def test_local_nearest_is_the_same_for_sorted_and_shuffled_pairs(verts, pts, r, breaks, rnd):
    """The fast path (pairs sorted by query and segment, polylines numbered along) and the
    general one (any order) keep the same pairs."""
    import numpy as np
    v = np.asarray(verts, float)
    a, b = v[:-1], v[1:]
    S = len(a)
    joined = np.ones(S, bool)
    joined[[k for k in breaks if k < S]] = False      # strand breaks: segment k starts a new polyline
    idx = np.arange(S)
    prev_seg = np.where(joined & (idx > 0), idx - 1, -1)
    next_seg = np.where(np.concatenate([joined[1:], [False]]), idx + 1, -1)
    qi, si, d, t = closest_pairs(np.asarray(pts, float), a, b, r)
    fast = local_nearest(qi, si, d, t, prev_seg, next_seg)
    # A caller vouching for the order (the grid's pairs are sorted) skips the check, same mask.
    assert np.array_equal(local_nearest(qi, si, d, t, prev_seg, next_seg, in_order=True), fast)
    perm = list(range(len(qi)))
    rnd.shuffle(perm)
    perm = np.asarray(perm, np.int64)
    slow = np.zeros(len(qi), bool)
    if len(qi):
        slow[perm] = local_nearest(qi[perm], si[perm], d[perm], t[perm], prev_seg, next_seg)
    assert np.array_equal(fast, slow)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 40), st.booleans())
def test_each_ploughing_sample_is_counted_once(seed, n, batch):
    """The count of ploughs is the number of samples with at least one violating pair (the
    deepest pair of each sample's run), as the detail lists them, chunked or in one batch."""
    import numpy as np
    from sublayer.core.interference import check_moves
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 4, (n + 1, 2))
    z = 1.0 + rng.uniform(0, 0.4, n + 1)
    p0 = np.column_stack([pts[:-1], z[:-1]])
    p1 = np.column_stack([pts[1:], z[1:]])
    ext = rng.random(n) < 0.8
    trav = ~ext
    for chunk in (3, 256):
        r = check_moves(p0, p1, ext, trav, P.w, P.tau, P.alpha_deg, 0.02, chunk=chunk, detail=True,
                        rise=0.5 if batch else None)
        for key in ("ploughs", "drags"):
            pairs, ts = r.get(f"{key}_pairs", []), r.get(f"{key}_t", [])
            assert r[key] == len({(q, t) for (q, _, _), t in zip(pairs, ts)})
            if pairs:
                assert r[f"{key[:-1]}_max"] >= max(dp for _, _, dp in pairs)


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 40), st.sampled_from([0.0, 0.05, 0.2]))
# Draws where a chunk of 1 compares a lower bead that a chunk of 256 leaves out (rare in random
# strands): the deepest figures must not see it.
@example(300, 10, 0.05)
@example(952, 10, 0.05)
def test_the_counts_do_not_depend_on_the_chunks(seed, n, tol):
    """The replay pairs its samples chunk by chunk, each chunk within the reach its own beads
    allow: the ploughs and drags counted, and the deepest of each, are the same for any chunk
    size. (A bead's end is
    measured to its foot on the query's move, up to half a sample step from the sample: the
    reach must allow for it.)"""
    import numpy as np
    from sublayer.core.interference import check_moves
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 4, (n + 1, 2))
    z = 1.0 + np.round(rng.uniform(0, 0.3, n + 1), 2) * (rng.random(n + 1) < 0.6)
    p0 = np.column_stack([pts[:-1], z[:-1]])
    p1 = np.column_stack([pts[1:], z[1:]])
    ext = rng.random(n) < 0.8
    got = []
    for chunk in (1, 4, 256):
        r = check_moves(p0, p1, ext, ~ext, P.w, P.tau, P.alpha_deg, tol, chunk=chunk)
        got.append((r["ploughs"], r["drags"], r["plough_max"], r["drag_max"]))
    assert got[0] == got[1] == got[2]


@settings(max_examples=120, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 60), st.floats(0.05, 1.5), st.floats(0.0, 0.4))
def test_the_settles_batch_pairs_are_the_chunked_ones_on_random_strands(seed, n, step, floor):
    """The lift's one batch (beads bounded by print order and, on a sample's own strand, to
    those beyond the one-bead window behind it) gives the very pairs of the chunk-by-chunk
    replay, in the same order: strands of short and long segments, breaks, fixed beads."""
    import numpy as np
    from sublayer.core.interference import check_moves
    rng = np.random.default_rng(seed)
    # A wandering strand: segments of about `step`, some much longer, heights around 1 mm.
    ang = np.cumsum(rng.normal(0, 1.2, n))
    ln = step * rng.uniform(0.2, 1.0, n) * np.where(rng.random(n) < 0.15, 6.0, 1.0)
    pts = np.vstack([[0.0, 0.0], np.cumsum(np.column_stack([np.cos(ang), np.sin(ang)]) * ln[:, None], axis=0)])
    z = 1.0 + np.round(rng.uniform(-0.15, 0.15, n + 1), 3)
    p0 = np.column_stack([pts[:-1], z[:-1]])
    p1 = np.column_stack([pts[1:], z[1:]])
    ext = rng.random(n) < 0.85
    fixed = rng.random(n) < 0.4
    query = np.arange(n) >= int(rng.integers(0, n))
    got = []
    for batch in (True, False):
        lin: list = []
        check_moves(p0, p1, ext, ~ext, P.w, P.tau, P.alpha_deg, -1.0, drags=False, linear=lin, query=query,
                    rise=0.4, fixed=fixed, floor=floor, cap=1.2, batch=batch)
        got.append([np.concatenate(x) for x in zip(*lin)] if lin else [np.zeros(0)] * 6)
    for a, b in zip(*got):
        assert np.array_equal(a, b)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(_coord, _coord, _coord, _coord, st.floats(0, 1), st.floats(0, 1)), min_size=1, max_size=30),
       st.lists(st.tuples(_coord, _coord, st.floats(0, 1)), min_size=1, max_size=40),
       st.floats(0.05, 6.0), st.sampled_from([None, 0.1, 0.7, 3.0]), st.floats(0.0, 0.6))
def test_grid_height_bound_covers_every_pair_and_the_level_filter_drops_only_level_ones(segs, pts, r, cell, h):
    """reach_heights bounds |z - zq| over every segment a query can be paired with (its heights
    between its two ends), and `level` leaves out exactly the pairs whose segment lies within h
    of the query's height everywhere, nothing else (the rest as without it)."""
    import numpy as np
    s = np.asarray(segs, float)
    a, b, za, zb = s[:, :2], s[:, 2:4], s[:, 4], s[:, 5]
    qq = np.asarray(pts, float)
    q, zq = qq[:, :2], qq[:, 2]
    g = SegmentGrid(a, b, r, cell=cell)
    bound = g.reach_heights(q, zq, za, zb)
    qi, si, d, t = g.closest(q)
    if len(qi):
        worst = np.maximum(np.abs(za[si] - zq[qi]), np.abs(zb[si] - zq[qi]))
        assert (bound[qi] >= worst - 1e-12).all()
    lo, hi = np.minimum(za, zb), np.maximum(za, zb)
    q2, s2, d2, t2 = g.closest(q, level=(zq, lo, hi, h))
    level = np.maximum(hi[si] - zq[qi], zq[qi] - lo[si]) <= h
    assert np.array_equal(q2, qi[~level]) and np.array_equal(s2, si[~level])
    assert np.array_equal(d2, d[~level]) and np.array_equal(t2, t[~level])
