"""core.travel: the writer's own travels. Each travel's G-code is replayed as the printer would
move (absolute XYZ) and checked against what it must clear."""
from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sublayer.core import travel
from sublayer.core.gcode import State, parse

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
        assert sum(1 for a, b in moves if np.allclose(a[:2], b[:2]) and a[2] < b[2] - 1e-3) == (1 if z0 < 1.2 - 5e-4 else 0)
