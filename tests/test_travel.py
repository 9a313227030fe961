"""core.travel: the writer's own travels. Each travel's G-code is replayed as the printer would
move (absolute XYZ) and checked against what it must clear."""
from __future__ import annotations

import math
import re

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sublayer.core import travel
from sublayer.core.gcode import State, parse

from gcode_gen import FieldCaster

R = travel.Retraction(length=0.8, min_travel=2.0, travel_f=9000.0)
CLEAR = 0.2


def replay(src: tuple, lines: list[str]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The moves (start, end) the lines make from src, in absolute XYZ."""
    prog = parse("\n".join(lines), start=State(x=src[0], y=src[1], z=src[2], e=0.0, rel_e=True))
    moved = np.linalg.norm(prog.xyz - prog.start_xyz, axis=1) > 1e-9
    return [(prog.start_xyz[i], prog.xyz[i]) for i in np.nonzero(moved)[0]]


def z_only(moves) -> int:
    return sum(1 for a, b in moves if np.allclose(a[:2], b[:2]) and abs(a[2] - b[2]) > 1e-9)


def test_a_short_hop_with_nothing_to_clear_is_one_straight_move():
    lines, _ = travel.travel_lines((10.0, 10.0, 1.4), (11.0, 10.0, 1.3), -math.inf, True, 0.0, R, 1200.0,
                                   floor_z=1.2, clearance=CLEAR)
    moves = replay((10.0, 10.0, 1.4), lines)
    assert len(moves) == 1 and z_only(moves) == 0
    assert np.allclose(moves[0][1], (11.0, 10.0, 1.3))


def test_a_bead_in_the_way_lifts_the_travel_by_the_clearance():
    lines, _ = travel.travel_lines((10.0, 10.0, 1.2), (11.0, 10.0, 1.2), 1.5, True, 0.0, R, 1200.0,
                                   floor_z=1.2, clearance=CLEAR)
    moves = replay((10.0, 10.0, 1.2), lines)
    xy_moves = [m for m in moves if not np.allclose(m[0][:2], m[1][:2])]
    assert len(xy_moves) == 1 and abs(xy_moves[0][0][2] - 1.7) < 1e-6 and abs(xy_moves[0][1][2] - 1.7) < 1e-6
    assert np.allclose(moves[-1][1], (11.0, 10.0, 1.2))


def test_a_travel_never_runs_below_the_layer_even_between_two_low_ends():
    # Both ends sit below the layer's Z: the flat beads of the layer are in between.
    lines, _ = travel.travel_lines((10.0, 10.0, 1.0), (11.0, 10.0, 1.05), -math.inf, True, 0.0, R, 1200.0,
                                   floor_z=1.2, clearance=CLEAR)
    moves = replay((10.0, 10.0, 1.0), lines)
    for a, b in moves:
        if not np.allclose(a[:2], b[:2]):
            assert min(a[2], b[2]) >= 1.2 - 1e-6
    assert np.allclose(moves[-1][1], (11.0, 10.0, 1.05))


@settings(max_examples=200, deadline=None)
@given(z0=st.floats(0.9, 1.6), z1=st.floats(0.9, 1.6), need=st.one_of(st.just(-math.inf), st.floats(0.8, 1.9)),
       dx=st.floats(0.0, 6.0), hop=st.sampled_from([0.0, 0.4]))
def test_every_travel_clears_what_it_must_and_ends_where_asked(z0, z1, need, dx, hop):
    r = travel.Retraction(length=0.8, min_travel=2.0, travel_f=9000.0, hop=hop)
    src, dst = (10.0, 10.0, z0), (10.0 + dx, 10.0, z1)
    lines, _ = travel.travel_lines(src, dst, need, True, 0.0, r, 1200.0, floor_z=1.2, clearance=CLEAR)
    moves = replay(src, lines)
    if moves:
        assert np.allclose(moves[-1][1], dst, atol=1e-3)
    for a, b in moves:
        if np.allclose(a[:2], b[:2]):
            continue
        low = min(a[2], b[2])
        # Over the way, never below the layer nor into what must be cleared.
        assert low >= 1.2 - 1e-3
        if np.isfinite(need):
            assert low >= need - travel.SKIM - 1e-3
    # Vertical moves only where the straight line would not do.
    straight_ok = not (hop and dx >= r.min_travel) and (not np.isfinite(need) or need <= min(max(z0, 1.2), max(z1, 1.2)) + travel.SKIM)
    if straight_ok and dx > 1e-3:
        # A rise is counted from 1e-4: the writer rises from 5e-4 below the floor, and one of
        # 0.5-1 um is still the one rise expected.
        assert sum(1 for a, b in moves if np.allclose(a[:2], b[:2]) and a[2] < b[2] - 1e-4) == (1 if z0 < 1.2 - 5e-4 else 0)


def test_a_source_travel_after_a_moved_path_clears_what_lies_on_its_real_way():
    from sublayer.core import antialias, emit, layers
    from sublayer.core.antialias import Params
    from sublayer.core.interference import check_program
    # Layer 2 (z 1.2): A along y = 0 (raised 0.28), D below it (lowered 0.1), E far away, then
    # the source's travel from E's end (20, 6) to (5, 3) and C. Printed as E, A, D, then the
    # rest, the printer is at D's end (5, -3) when that travel starts: its real way crosses A,
    # the way the source planned it does not.
    text = "\n".join([
        "G90", "M83", "G1 Z0.6 F600", "G1 X-5 Y-10 F9000", "G1 X25 Y-10 E1.5 F1200", "G1 Z1.2 F600",
        "G1 X0 Y0 F9000", "G1 X10 Y0 E0.5 F1200",                 # A
        "G1 X5 Y-8 F9000", "G1 X5 Y-3 E0.25 F1200",               # D
        "G1 X20 Y5 F9000", "G1 X20 Y6 E0.05 F1200",               # (untouched, far)
        "G1 X5 Y3 F9000", "G1 X0 Y3 E0.25 F1200", "G1 Z1.8 F600"])  # the travel, C
    prog = parse(text)
    lay = layers.split(prog)
    a, b, z, h = int(lay.start[1]), int(lay.stop[1]), float(lay.z[1]), float(lay.h[1])
    field = lambda x, y: np.where(np.abs(y) < 0.5, 0.28, np.where(y < -2, -0.1, 0.0))
    params = Params()
    ps = antialias.displace(prog, a, b, z, h, FieldCaster(field), params)
    A, D = [int(np.nonzero(ps.line_start == i)[0][0]) for i in (7, 9)]
    assert ps.touched[A] and ps.touched[D]
    plan = emit.Plan([("src", 10, 12), ("path", A, True), ("path", D, True), ("src", 12, b)])
    lines, _ = emit.write_layer(prog, a, b, ps, plan, params, emit.PrinterState())
    out = parse(prog.lines[:a] + lines)
    res = check_program(out, params, 0.02)
    assert res["drags"] == 0
    # and the lift is there: the travel to (5, 3) runs above A's top.
    t = [i for i in range(a, len(out)) if out.lines[i].startswith("G1 X5 Y3")]
    assert t and out.xyz[t[0], 2] >= z + 0.28 + params.clearance - 1e-6


# ---- what the writer leaves out of the source's travels -----------------------------------

def _layer_two(text: str, field):
    from sublayer.core import antialias, layers
    from sublayer.core.antialias import Params
    prog = parse(text)
    lay = layers.split(prog)
    a, b, z, h = int(lay.start[1]), int(lay.stop[1]), float(lay.z[1]), float(lay.h[1])
    params = Params()
    ps = antialias.displace(prog, a, b, z, h, FieldCaster(field), params)
    return prog, a, b, z, ps, params


def _e_only(lines: list[str]) -> list[float]:
    # E-only moves, and the Z moves a retraction rides on
    return [float(m.group(1)) for m in (re.match(r"^G1 (?:Z[-\d.]+ )?E(-?[\d.]+)", ln) for ln in lines) if m]


def test_a_travel_to_a_path_printed_elsewhere_is_left_out_and_one_retraction_serves():
    from sublayer.core import emit
    from sublayer.core.interference import check_program
    # Layer 2: C (untouched), then retracted travels to A (raised, printed last by the plan)
    # and to B (untouched). The source's travel to A leads nowhere the printer goes next.
    text = "\n".join([
        "G90", "M83", "G1 Z0.6 F600", "G1 X-5 Y-10 F9000", "G1 X45 Y-10 E1.5 F1200", "G1 Z1.2 F600",
        "G1 X30 Y-5 F9000", "G1 X40 Y-5 E0.5 F1200",                                     # C
        "G1 E-.8 F2100", "G1 X0 Y0 F9000", "G1 E.8 F2100", "G1 X10 Y0 E0.5 F1200",     # A
        "G1 E-.8 F2100", "G1 X30 Y20 F9000", "G1 E.8 F2100", "G1 X40 Y20 E0.5 F1200",  # B
        "G1 Z1.8 F600"])
    field = lambda x, y: np.where(np.abs(y) < 0.5, 0.28, 0.0)
    prog, a, b, z, ps, params = _layer_two(text, field)
    A = int(np.nonzero(ps.line_start == 11)[0][0])
    assert ps.touched[A] and not ps.touched[np.nonzero(ps.line_start == 15)[0][0]]
    plan = emit.Plan([("src", a, 11), ("src", 12, b - 1), ("path", A, True), ("src", b - 1, b)])
    lines, _ = emit.write_layer(prog, a, b, ps, plan, params, emit.PrinterState())
    assert not any(ln.startswith("G1 X0 Y0") for ln in lines[:lines.index("G1 X40 Y20 E0.5 F1200")])
    # C's end to B: one retraction, not an unretract and a retract in between.
    c_end, b_start = lines.index("G1 X40 Y-5 E0.5 F1200"), lines.index("G1 X40 Y20 E0.5 F1200")
    assert _e_only(lines[c_end:b_start]) == [-0.8, 0.8]
    assert abs(sum(_e_only(lines))) < 1e-9          # every retraction undone
    out = parse(prog.lines[:a] + lines)
    assert check_program(out, params, 0.02)["drags"] == 0
    # Without the plan moving A, the same lines are kept as the slicer wrote them.
    same, _ = emit.write_layer(prog, a, b, ps, emit.in_place_plan(ps, a, b), params, emit.PrinterState())
    assert any(ln.startswith("G1 X0 Y0") for ln in same)


def test_a_wipe_after_an_extrusion_stays():
    from sublayer.core import emit
    # C, then an unretracted move inward (the slicer's wipe) and a retracted travel to A,
    # which the plan prints last: the wipe's end is unused but it is the slicer's own.
    text = "\n".join([
        "G90", "M83", "G1 Z0.6 F600", "G1 X-5 Y-10 F9000", "G1 X45 Y-10 E1.5 F1200", "G1 Z1.2 F600",
        "G1 X30 Y-5 F9000", "G1 X40 Y-5 E0.5 F1200", "G1 X39 Y-4 F9000",                 # C, wipe
        "G1 E-.8 F2100", "G1 X0 Y0 F9000", "G1 E.8 F2100", "G1 X10 Y0 E0.5 F1200",     # A
        "G1 Z1.8 F600"])
    field = lambda x, y: np.where(np.abs(y) < 0.5, 0.28, 0.0)
    prog, a, b, z, ps, params = _layer_two(text, field)
    A = int(np.nonzero(ps.line_start == 12)[0][0])
    plan = emit.Plan([("src", a, 12), ("path", A, True), ("src", b - 1, b)])
    lines, _ = emit.write_layer(prog, a, b, ps, plan, params, emit.PrinterState())
    assert "G1 X39 Y-4 F9000" in lines
    # the writer's own travel to A, and no source travel there before it; one retraction
    assert sum(ln.startswith("G1 X0 Y0") for ln in lines) == 1
    assert _e_only(lines[lines.index("G1 X39 Y-4 F9000"):]) == [-0.8, 0.8]


def _rise_job(bump: bool) -> str:
    # Layer 2: C, a travel to A's start, A raised from its start (the Z-only move the writer
    # used to add before it). With `bump`, a raised bead printed earlier lies across the way.
    rows = ["G90", "M83", "G1 Z0.6 F600", "G1 X-5 Y-10 F9000", "G1 X45 Y-10 E1.5 F1200", "G1 Z1.2 F600"]
    if bump:
        rows += ["G1 X20 Y-6 F9000", "G1 X20 Y6 E0.5 F1200"]                                  # raised
    rows += ["G1 X30 Y-5 F9000", "G1 X40 Y-5 E0.5 F1200",                                    # C
             "G1 E-.8 F2100", "G1 X0 Y10 F9000", "G1 E.8 F2100", "G1 X10 Y10 E0.5 F1200",  # A
             "G1 Z1.8 F600"]
    return "\n".join(rows)


def test_the_travel_to_a_raised_start_rises_on_its_way_unless_a_bead_is_in_the_way():
    from sublayer.core import emit
    from sublayer.core.interference import check_program
    field = lambda x, y: np.where((np.abs(y - 10) < 0.5) | (np.abs(x - 20) < 0.5), 0.28, 0.0)
    for bump in (False, True):
        prog, a, b, z, ps, params = _layer_two(_rise_job(bump), field)
        lines, _ = emit.write_layer(prog, a, b, ps, emit.in_place_plan(ps, a, b), params, emit.PrinterState())
        out = parse(prog.lines[:a] + lines)
        assert check_program(out, params, 0.02)["drags"] == 0
        t = next(i for i in range(a, len(out)) if out.lines[i].startswith("G1 X0 Y10"))
        if not bump:
            # one straight move up to A's start, no Z-only move before A
            assert abs(out.xyz[t, 2] - (z + 0.28)) < 1e-6
            assert not any(re.match(r"^G1 Z[\d.]+$", ln) for ln in out.lines[t:t + 4])
        else:
            # lifted over the bead first, then straight down to A's start (never below it)
            assert out.start_xyz[t, 2] >= z + 0.28 + params.clearance - 1e-6
            assert abs(out.xyz[t, 2] - (z + 0.28)) < 1e-6


def test_an_idle_unretract_and_retract_pair_goes():
    from sublayer.core.tidy import drop_idle_unretracts
    lines = ["G1 X1 Y1 E0.5", "G1 E-.8 F2100", "G1 X5 Y5 F9000", "G1 E.8 F2100", "G1 F1200", ";TYPE:x",
             "G1 E-0.8 F2100", "G1 X9 Y9 F9000", "G1 E0.8 F2100", "G1 X10 Y9 E0.1"]
    got = drop_idle_unretracts(lines)
    assert got == ["G1 X1 Y1 E0.5", "G1 E-.8 F2100", "G1 X5 Y5 F9000", "G1 F1200", ";TYPE:x", "G1 F2100",
                   "G1 X9 Y9 F9000", "G1 E0.8 F2100", "G1 X10 Y9 E0.1"]
    # a move in between, or a different length, keeps both
    for between in (["G1 X6 Y6 F9000"], ["G1 Z2"]):
        keep = lines[:4] + between + lines[6:]
        assert drop_idle_unretracts(keep) == keep
    odd = lines[:6] + ["G1 E-0.7 F2100"] + lines[7:]
    assert drop_idle_unretracts(odd) == odd
    assert drop_idle_unretracts(["G11", "M73 P5", "G10", "G1 X1 Y1"]) == ["M73 P5", "G1 X1 Y1"]


def test_a_retraction_rides_on_the_writers_z_move():
    from sublayer.core.tidy import overlap_z_and_e
    lines = ["G1 E-.8 F2100", "G1 Z1.7", "G1 X5 Y5 F9000", "G1 Z1.2", "G1 E.8 F2100", "G1 X6 Y5 E.1"]
    assert overlap_z_and_e(lines, [1, 3]) == ["G1 Z1.7 E-.8 F2100", "G1 X5 Y5 F9000", "G1 Z1.2 E.8 F2100",
                                               "G1 X6 Y5 E.1"]
    # the slicer's own lines, a Z move with its own feed, or a comment: left as they are
    assert overlap_z_and_e(lines, []) == lines
    for other in (["G1 E-.8 F2100", "G1 Z1.7 F600"], ["G1 E-.8 F2100 ; retract", "G1 Z1.7"]):
        assert overlap_z_and_e(other, [0, 1]) == other
    # replayed, the pair ends where the two moves did
    a = parse("\n".join(["M83"] + lines), start=State(x=0.0, y=0.0, z=1.2, e=0.0, rel_e=True))
    b = parse("\n".join(["M83"] + overlap_z_and_e(lines, [1, 3])), start=State(x=0.0, y=0.0, z=1.2, e=0.0, rel_e=True))
    assert np.allclose(a.xyz[-1], b.xyz[-1]) and abs(a.de.sum() - b.de.sum()) < 1e-9


# ---- any plan, any heights: the writer's output prints what the source does ---------------

def _on_source(out_prog, src_prog, a: int) -> tuple[float, float]:
    """Extruded XY length of the output's layer that lies on the source's extrusions, and
    its whole extruded XY length."""
    s = np.nonzero(src_prog.extruding[a:])[0] + a
    p0, p1 = src_prog.start_xyz[s, :2], src_prog.xyz[s, :2]
    o = np.nonzero(out_prog.extruding[a:])[0] + a
    q0, q1 = out_prog.start_xyz[o, :2], out_prog.xyz[o, :2]
    on = 0.0
    for x0, x1 in zip(q0, q1):
        d = p1 - p0
        L2 = np.maximum((d ** 2).sum(axis=1), 1e-12)
        ok = np.zeros(len(s), bool)
        for q in (x0, x1):
            t = np.clip(((q - p0) * d).sum(axis=1) / L2, 0, 1)
            ok_q = np.linalg.norm(p0 + t[:, None] * d - q, axis=1) < 2e-3
            ok = ok_q if q is x0 else ok & ok_q
        if ok.any():
            on += float(np.linalg.norm(x1 - x0))
    return on, float(np.linalg.norm(q1 - q0, axis=1).sum())


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), n=st.integers(2, 6), rel=st.booleans(),
       moved_share=st.floats(0.0, 1.0))
def test_any_plan_prints_the_sources_extrusions_and_ends_where_the_source_does(seed, n, rel, moved_share):
    from sublayer.core import antialias, emit, layers
    from sublayer.core.antialias import Params
    from sublayer.core.interference import check_program
    from gcode_gen import layer_program
    rng = np.random.default_rng(seed)
    paths = [np.cumsum(rng.uniform(-6, 6, (int(rng.integers(2, 5)), 2)), axis=0) + rng.uniform(5, 25, 2)
             for _ in range(n)]
    text = layer_program([[np.array([[0.0, 0.0], [30.0, 0.0]])], paths, [np.array([[0.0, 40.0], [5.0, 40.0]])]],
                         [0.6, 1.2, 1.8], relative_e=rel)
    prog = parse(text)
    lay = layers.split(prog)
    a, b, z, h = int(lay.start[1]), int(lay.stop[1]), float(lay.z[1]), float(lay.h[1])
    kx, ky, amp = rng.uniform(0.1, 0.6), rng.uniform(0.1, 0.6), rng.uniform(0.0, 0.28)
    field = lambda x, y: np.clip(amp * np.sin(kx * x) * np.cos(ky * y) * 2, -0.28, 0.28)
    params = Params()
    ps = antialias.displace(prog, a, b, z, h, FieldCaster(field), params)
    # A plan like the ordering's: some touched paths move after the layer's last extrusion
    # (in a random order), the others stay in place.
    touched = np.nonzero(ps.touched)[0]
    moved = [int(p) for p in touched if rng.random() < moved_share]
    rng.shuffle(moved)
    ext = np.nonzero(prog.extruding[a:b])[0]
    ins = a + int(ext[-1]) + 1
    items, cur = [], a
    for p in range(len(ps)):
        ls, lt = int(ps.line_start[p]), int(ps.line_stop[p])
        if not ps.touched[p]:
            continue
        if ls > cur:
            items.append(("src", cur, ls))
        if p not in moved:
            items.append(("path", p, False))
        cur = lt
    if ins > cur:
        items.append(("src", cur, ins))
    items += [("path", p, True) for p in moved]
    if b > max(ins, cur):
        items.append(("src", max(ins, cur), b))
    lines, st_after = emit.write_layer(prog, a, b, ps, emit.Plan(items), params, emit.PrinterState())
    out = parse(prog.lines[:a] + lines + prog.lines[b:])
    # Nothing dragged or ploughed beyond what the plan itself orders (the checker's counts
    # for travels: drags).
    assert check_program(out, params, 0.02)["drags"] == 0
    # Every extrusion lies on the source's, and all of it is printed.
    on, total = _on_source(out, prog, a)
    src_len = float(np.linalg.norm(prog.xyz[prog.extruding, :2] - prog.start_xyz[prog.extruding, :2], axis=1)[
        np.nonzero(prog.extruding)[0] >= a].sum())
    assert abs(on - total) < 1e-3 and abs(total - src_len) < 1e-3
    # Retractions balance as in the source, and the job ends where the source's does.
    n_out = len(prog.lines[:a]) + len(lines)
    de_src = prog.de[a:b][~prog.extruding[a:b]].sum()
    de_out = out.de[a:n_out][~out.extruding[a:n_out]].sum()
    assert abs(de_src - de_out) < 1e-6
    assert np.allclose(out.xyz[-1], prog.xyz[-1], atol=1e-6)
    # In absolute E the writer puts the printer back on the file's count; in relative E the
    # count differs by what the anti-aliasing changed in the extrusions, nothing else.
    extra = out.de[out.extruding].sum() - prog.de[prog.extruding].sum()
    assert abs(out.e_file[-1] - prog.e_file[-1] - (extra if rel else 0.0)) < 1e-4


def _ordered_writers(name: str, mesh_name: str):
    """For each touched layer of a fixture, ordered as `sublayer process` orders it: the
    program, the layer's lines [a, b), its plan and the writer made for it (not yet run)."""
    from pathlib import Path
    from sublayer.core import antialias, emit, layers, mesh, order, pipeline
    from sublayer.core.config import defaults
    root = Path(__file__).resolve().parent.parent / "fixtures"
    prog = parse((root / "gcode" / name).read_text())
    cfg = defaults()
    lay = layers.split(prog)
    params = pipeline.params_for(prog, cfg)
    m, _ = mesh.load_mesh(str(root / "meshes" / f"{mesh_name}.stl"))
    placed = pipeline.place_for(prog, lay, m, "none", params, name)
    engine = pipeline.make_engine(placed.vertices, placed.faces, params, cfg)
    for k in range(1, len(lay)):
        a, b = int(lay.start[k]), int(lay.stop[k])
        ps = antialias.displace(prog, a, b, float(lay.z[k]), float(lay.h[k]), engine.caster, params)
        if not ps.touched.any():
            continue
        plan, _ = order.order_layer(prog, a, b, ps, params, cfg["order"])
        yield prog, a, b, plan, emit._Writer(prog, a, ps, plan, params, emit.PrinterState())


def test_a_layers_lifts_in_one_query_are_each_travels_own():
    """plan_travels.lifts asks Beads.need once for every travel of an ordered layer (the
    source's and the writer's): each answer must be what that travel alone gets."""
    checked = {"source": 0, "planned": 0}
    lifted = set()
    for prog, a, b, plan, w in _ordered_writers("roof_h0.6_prusa_rel.gcode", "roof"):
        item_of_line = {i: pos for pos, it in enumerate(plan.items) if it[0] == "src" for i in range(it[1], it[2])}

        def alone(start, end, before):
            return float(w.beads.need(np.array([start], float), np.array([end], float), before)[0])
        for i, v in w.travel_need.items():
            assert v == alone(prog.start_xyz[i, :2], prog.xyz[i, :2], item_of_line[i])
            checked["source"] += 1
        for key, (start, v) in w.planned.items():
            end, before = (prog.xyz[key[1], :2], item_of_line[key[1]]) if key[0] == "src" else (key[1], key[0])
            assert v == alone(start, end, before)
            checked["planned"] += 1
            lifted.add(bool(np.isfinite(v)))
    # The roof's ordered layers have travels of both kinds, and writer's travels with a bead in
    # reach and without.
    assert checked["source"] > 0 and checked["planned"] > 0 and lifted == {True, False}


def test_every_travel_the_writer_makes_was_asked_in_the_layers_one_query():
    """plan_travels.lifts plans every travel the writer will make, from where the printer will
    be: none is asked for on its own (a query per travel is what the one query saves). Spans
    that start after left-out lines, or end on a left-out travel or an E/F-only move, are where
    a plan went wrong before."""
    asked = {"planned": 0, "alone": 0}
    for name, mesh_name in (("roof_h0.6_prusa_rel.gcode", "roof"), ("wedge10_h0.6_prusa_zhop.gcode", "wedge10"),
                            ("wedge10_h0.6_cura_abs.gcode", "wedge10"), ("dome_h0.2_prusa_rel.gcode", "dome")):
        for prog, a, b, plan, w in _ordered_writers(name, mesh_name):
            if w.beads.grid is None:
                continue
            count = w.beads.need

            def alone(*args, _count=count, **kw):
                asked["alone"] += 1
                return _count(*args, **kw)
            w.beads.need = alone
            asked["planned"] += len(w.planned)
            for pos, item in enumerate(plan.items):
                (w.source if item[0] == "src" else w.path)(pos, item[1], item[2])
            w.finish(a, b)
    assert asked["planned"] > 50 and asked["alone"] == 0, asked
