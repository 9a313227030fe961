"""core.printtime: against PrusaSlicer's own estimates, closed-form cases, and monotonicity."""
from __future__ import annotations

import dataclasses
import glob
import json
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sublayer.core import printtime
from sublayer.core.config import defaults, merge
from sublayer.core.errors import ConfigError
from sublayer.core.gcode import MOVE, parse

FIX = "fixtures/gcode"


def _with_estimate() -> list[str]:
    with open(os.path.join(FIX, "manifest.json"), encoding="utf-8") as fh:
        files = json.load(fh)["files"]
    return sorted(f["out"] for f in files if "estimate" in f["features"])


def _load(name: str):
    with open(os.path.join(FIX, name), encoding="utf-8") as fh:
        return parse(fh.read(), name=name)


@pytest.mark.parametrize("name", _with_estimate())
def test_within_10_percent_of_the_slicers_estimate(name):
    prog = _load(name)
    ref = printtime.slicer_estimate(prog)
    assert ref is not None and ref > 60
    est = printtime.estimate(prog)
    assert est.total == pytest.approx(ref, rel=0.10)
    assert est.moves > 100
    assert np.all(est.per_line >= 0)


def test_every_estimating_fixture_is_covered():
    files = set(os.path.basename(p) for p in glob.glob(os.path.join(FIX, "*.gcode")))
    assert set(_with_estimate()) <= files and len(_with_estimate()) >= 10


def _last_move(prog) -> int:
    return int(np.nonzero(prog.kind == MOVE)[0][-1])


LIMITS = "M201 X1000 Y1000 Z200 E5000\nM203 X200 Y200 Z12 E60\nM204 P1000 R1500 T1500\nM205 X8 Y8 Z0.4 E5\n"


def test_one_long_move_is_a_trapezoid():
    """100 mm at 100 mm/s, a = 1000 mm/s^2, start and end at the jerk speed 8 mm/s."""
    prog = parse(LIMITS + "G90\nM83\nG1 X0 Y0 F6000\nG1 X100 E5 F6000\n")
    est = printtime.estimate(prog)
    v, a, j = 100.0, 1000.0, 8.0
    d = (v * v - j * j) / (2 * a)
    want = 2 * (v - j) / a + (100 - 2 * d) / v
    assert est.per_line[_last_move(prog)] == pytest.approx(want, rel=1e-9)


def test_short_move_is_a_triangle_and_a_straight_run_does_not_stop():
    prog = parse(LIMITS + "G90\nM83\nG1 X0 Y0 F6000\nG1 X2 E1 F6000\n")
    v_peak = math.sqrt((2 * 1000 * 2 + 2 * 64) / 2)
    assert printtime.estimate(prog).per_line[_last_move(prog)] == pytest.approx(2 * (v_peak - 8) / 1000, rel=1e-9)
    # the same 100 mm cut into 100 collinear moves takes as long as one move
    many = "".join(f"G1 X{i} E0.05\n" for i in range(1, 101))
    one = printtime.estimate(parse(LIMITS + "G90\nM83\nG1 X0 Y0 F6000\nG1 X100 E5\n")).total
    split = printtime.estimate(parse(LIMITS + "G90\nM83\nG1 X0 Y0 F6000\n" + many)).total
    assert split == pytest.approx(one, rel=1e-6)


def test_corners_cost_time_and_limits_in_the_file_win():
    square = "G90\nM83\nG1 X0 Y0 F6000\n" + "".join(
        f"G1 X{x} Y{y} E1\n" for _ in range(10) for x, y in ((20, 0), (20, 20), (0, 20), (0, 0)))
    base = printtime.estimate(parse(LIMITS + square)).total
    slow = printtime.estimate(parse(LIMITS + "M204 P200\n" + square)).total
    stiff = printtime.estimate(parse(LIMITS + "M205 X20 Y20\n" + square)).total
    assert slow > 1.3 * base
    assert stiff < base
    straight = printtime.estimate(parse(LIMITS + "G90\nM83\nG1 X0 Y0 F6000\n" + "G1 X800 E1\n")).total
    assert base > straight  # same length, 40 corners


def test_dwell_adds_and_waits_stop_the_planner():
    a = printtime.estimate(parse(LIMITS + "G90\nM83\nG1 X0 Y0 F6000\nG1 X50 E1\nG1 X100 E1\n"))
    b = printtime.estimate(parse(LIMITS + "G90\nM83\nG1 X0 Y0 F6000\nG1 X50 E1\nG4 P1500\nG1 X100 E1\n"))
    c = printtime.estimate(parse(LIMITS + "G90\nM83\nG1 X0 Y0 F6000\nG1 X50 E1\nG4 S2\nG1 X100 E1\n"))
    assert b.dwell == pytest.approx(1.5) and c.dwell == pytest.approx(2.0)
    # after a dwell the next move starts from rest: more than the dwell itself is added
    assert b.total > a.total + 1.5 and c.total > a.total + 2.0


def test_config_limits_apply_when_the_file_has_none():
    body = "G90\nM83\nG1 X0 Y0 F6000\n" + "".join(f"G1 X{10 * (i % 2)} Y{i} E0.5\n" for i in range(1, 60))
    prog = parse(body)
    cfg = merge({"evaluate": {"limits": {"accel_print": 300}}})
    slow = printtime.estimate(prog, printtime.Limits.from_config(cfg)).total
    dflt = printtime.estimate(prog, printtime.Limits.from_config(defaults())).total
    assert slow > 1.2 * dflt
    with pytest.raises(ConfigError, match="evaluate.limits.jerk_xy"):
        printtime.Limits.from_config({"evaluate": {"limits": {"jerk_xy": 0}}})


def test_parse_duration_and_cura_elapsed():
    assert printtime.parse_duration("1d 2h 3m 4s") == 86400 + 7200 + 180 + 4
    assert printtime.parse_duration("3m 2s") == 182
    assert printtime.parse_duration("soon") is None
    cura = _load("wedge10_h0.6_cura_abs.gcode")
    ref = printtime.slicer_estimate(cura)
    assert ref is not None and ref > 100
    assert printtime.estimate(cura).total == pytest.approx(ref, rel=0.10)


def _program(moves):
    lines = [LIMITS, "G90", "M83", "G1 X100 Y100 Z0.3 F6000"]
    for x, y, e, f in moves:
        lines.append(f"G1 X{x:.3f} Y{y:.3f}" + (f" E{e:.4f}" if e else "") + f" F{f:.0f}")
    return parse("\n".join(lines) + "\n")


_move = st.tuples(st.floats(80, 120), st.floats(80, 120), st.sampled_from([0.0, 0.05, 0.5]),
                  st.floats(300, 12000))


@settings(max_examples=60)
@given(st.lists(_move, min_size=1, max_size=30), st.lists(st.floats(1.0, 4.0), min_size=30, max_size=30),
       st.lists(st.booleans(), min_size=30, max_size=30))
def test_faster_feed_never_takes_longer(moves, factors, which):
    """Raising the feed rate of any subset of moves never lengthens the estimate."""
    prog = _program(moves)
    slow = printtime.estimate(prog).total
    f = prog.f.copy()
    first = len(prog) - len(moves) - 1          # the last len(moves) lines carry the moves
    for i in range(len(moves)):
        if which[i]:
            f[first + 1 + i] *= factors[i]
    fast = printtime.estimate(dataclasses.replace(prog, f=f)).total
    assert fast <= slow * (1 + 1e-9) + 1e-12


@pytest.mark.parametrize("k", [0.5, 0.8, 1.25, 2.0])
def test_fixture_time_is_monotonic_in_a_global_feed_factor(k):
    prog = _load("wedge10_h0.6_prusa_rel.gcode")
    base = printtime.estimate(prog).total
    scaled = printtime.estimate(dataclasses.replace(prog, f=prog.f * k)).total
    assert (scaled < base) if k > 1 else (scaled > base)


@pytest.mark.parametrize("arc", ["G3 X-10 Y0 I-10 J0 E1", "G3 X-10 Y0 R10 E1", "G2 X-10 Y0 I-10 J0 E1"])
def test_arcs_are_timed_by_their_length(arc):
    """A half circle of radius 10 mm at 10 mm/s takes pi seconds (jerk 8 mm/s: ~no ramps)."""
    prog = parse(LIMITS + f"G90\nM83\nG1 X10 Y0 F600\n{arc} F600\n")
    t = printtime.estimate(prog).per_line[-2]
    assert t == pytest.approx(math.pi, rel=0.02)
