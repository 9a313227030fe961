"""The fast parsers (vectorised whole-file path, one-line path) against the per-line reference:
every array, role, hint, layer mark, warning and the end state must be identical."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from sublayer.core import gcode
from sublayer.core.gcode import State

from gcode_gen import strip_comments

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures" / "gcode"
ALL = sorted(FIXTURES.glob("*.gcode"))
ARRAYS = ("kind", "xyz", "de", "e_file", "f", "has_e", "has_z", "rel_e", "unsafe", "role", "layer_marks")


def _same_float(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1, a) == math.copysign(1, b))


def _same_state(a: State, b: State) -> bool:
    for k, va in vars(a).items():
        vb = getattr(b, k)
        if isinstance(va, float) or isinstance(vb, float):
            if not _same_float(float(va), float(vb)):
                return False
        elif va != vb:
            return False
    return True


def assert_same(fast: gcode.Program, ref: gcode.Program) -> None:
    for k in ARRAYS:
        a, b = getattr(fast, k), getattr(ref, k)
        assert a.dtype == b.dtype and a.shape == b.shape, (k, a.dtype, b.dtype, a.shape, b.shape)
        if a.dtype.kind == "f":
            ok = np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a), np.signbit(b))
        else:
            ok = np.array_equal(a, b)
        if not ok:
            rows = np.flatnonzero(~(np.isclose(a, b, rtol=0, atol=0, equal_nan=True) if a.dtype.kind == "f" else a == b)
                                  .reshape(len(a), -1).all(axis=1))
            i = int(rows[0]) if len(rows) else 0
            raise AssertionError(f"{k} differs at line {i + 1}: {fast.lines[i]!r}: {a[i]} vs {b[i]}")
    for k in ("lines", "roles", "hints", "warnings", "crlf", "name"):
        assert getattr(fast, k) == getattr(ref, k), k
    assert _same_state(fast.start, ref.start), (fast.start, ref.start)
    assert _same_state(fast.end, ref.end), (fast.end, ref.end)


def bulk(lines: list[str], start: State | None = None, name: str = "t.gcode") -> gcode.Program | None:
    crlf = bool(lines) and lines[0].endswith("\r")
    return gcode._parse_bulk(lines, "\n".join(lines), crlf, name, start)


def reference(lines: list[str], start: State | None = None, name: str = "t.gcode") -> gcode.Program:
    return gcode._parse_reference(lines, name=name, start=start)


# ---- real slicer output -----------------------------------------------------------------------

@pytest.mark.parametrize("path", ALL, ids=lambda p: p.name)
def test_fixture_fast_equals_reference(path):
    text = path.read_text()
    ref = gcode._parse_reference(text, name=path.name)
    fast = bulk(text.split("\n"), name=path.name)
    assert fast is not None, "slicer output must take the vectorised path"
    assert_same(fast, ref)
    assert_same(gcode.parse(text, name=path.name), ref)
    assert len(ref) >= gcode._BULK_MIN       # so parse() above went through the fast path


@pytest.mark.parametrize("path", ALL, ids=lambda p: p.name)
def test_fixture_variants(path):
    """Comments stripped (what OctoPrint sends), CRLF line ends, and the second half parsed
    from the first half's end state, as the daemon parses a layer."""
    text = path.read_text()
    for variant in (strip_comments(text), text.replace("\n", "\r\n")):
        lines = variant.split("\n")
        fast = bulk(lines, name=path.name)
        assert fast is not None
        assert_same(fast, reference(lines, name=path.name))
    lines = text.split("\n")
    half = len(lines) // 2
    mid = reference(lines[:half]).end
    fast = bulk(lines[half:], start=mid)
    assert fast is not None
    assert_same(fast, reference(lines[half:], start=mid))


def test_fixture_streamed_line_by_line():
    """The one-line path, chained over a whole file, ends where the whole-file parse ends and
    gives each line the reference's row."""
    text = (FIXTURES / "wedge10_h0.6_prusa_zhop.gcode").read_text()
    lines = strip_comments(text).split("\n")
    whole = reference(lines)
    s = State()
    for i, line in enumerate(lines):
        one = gcode.parse([line], name="t.gcode", start=s)
        assert_same(one, reference([line], start=s))
        assert np.array_equal(one.xyz[0], whole.xyz[i]) and one.de[0] == whole.de[i]
        assert one.extruding[0] == whole.extruding[i]
        s = one.end
    assert _same_state(s, whole.end)


def test_wrappers_fall_back_to_the_reference():
    lines = ["N1 G1 X1 E1*12", "G1 X2 (note) E2", "G1 X3 E3"]
    assert bulk(lines) is None
    assert_same(gcode.parse(lines * 100, name="t.gcode"), reference(lines * 100))


# ---- made-up programs ---------------------------------------------------------------------------

def _num(draw) -> str:
    v = draw(st.floats(-500, 500, allow_nan=False, allow_infinity=False))
    style = draw(st.sampled_from(["fix3", "fix5", "int", "lead", "trail", "plus", "long", "g"]))
    if style == "fix3":
        return f"{v:.3f}"
    if style == "fix5":
        return f"{v:.5f}"
    if style == "int":
        return str(int(v))
    if style == "lead":            # Z.6, E-.5
        s = f"{abs(v) % 1:.3f}"[1:] or ".0"
        return ("-" if v < 0 else "") + s
    if style == "trail":           # X10.
        return f"{int(v)}."
    if style == "plus":
        return f"+{abs(v):.2f}"
    if style == "long":            # more digits than a float holds
        return f"{v:.20f}"
    return repr(v)                 # may be 1e-05 style: "E" becomes a word, as in the reference


@st.composite
def words(draw, letters: str) -> str:
    out = []
    for c in draw(st.lists(st.sampled_from(letters), max_size=5)):
        sep = draw(st.sampled_from(["", "", " "]))
        out.append(c + sep + _num(draw))
    joiner = draw(st.sampled_from([" ", " ", "", "\t"]))
    return joiner.join(out)


COMMENTS = [";TYPE:Perimeter", "; TYPE:Skirt/Brim", ";TYPE:External perimeter", ";LAYER_CHANGE",
            ";LAYER:3", ";Z:0.6", "; layer_height = 0.3", "; nozzle_diameter = 0.6",
            ";Layer height: 0.25", "; estimated printing time (normal mode) = 1h 2m 3s",
            "; some_key = text", ";WIDTH:0.45", ";", "; TYPE:"]
FIXED = ["G90", "G91", "M82", "M83", "M820", "M83.1", "G20", "G21", "G10", "G10 P1 R200", "G10 L2",
         "G11", "G28", "G28 X", "G28 X0 Y0", "G28 Z", "M104 S200", "T0", "START_PRINT BED=60",
         "G4 P100", "G17", "G18", "G19", "G18.1", "G1 X1.2.3 Y4", "G1 X- Y2", "G1 X1e3", "G01 X5", "G1.0 Y3", "G1.5 X1",
         "G", "GX1", "g1 x7 e.2", "M117 G1 X99", "", "   ", "\t", "G1 X1 X2 E1 E3", "G X1 G1"]
WRAPPED = ["N12 G1 X1 E.5*34", "n5 g1 x2", "G1 (move) X3", "N7 M83*1"]


@st.composite
def line(draw, wrappers: bool) -> str:
    kind = draw(st.sampled_from(["move", "move", "move", "arc", "g92", "fixed", "comment", "wrapped"]))
    if kind == "move":
        code = draw(st.sampled_from(["G1", "G0", "G1 ", "  G1"])) + draw(words("XYZEF"))
    elif kind == "arc":
        code = draw(st.sampled_from(["G2", "G3"])) + " " + draw(words("XYIJEF"))
    elif kind == "g92":
        code = "G92 " + draw(words("XYZE"))
    elif kind == "fixed":
        code = draw(st.sampled_from(FIXED))
    elif kind == "wrapped" and wrappers:
        code = draw(st.sampled_from(WRAPPED))
    else:
        code = ""
    if draw(st.booleans()) or kind == "comment":
        code += draw(st.sampled_from(["", " "])) + draw(st.sampled_from(COMMENTS))
    return code


@st.composite
def start_state(draw) -> State | None:
    if draw(st.booleans()):
        return None
    f = st.floats(-100, 100, allow_nan=False)
    return State(draw(f), draw(f), draw(st.one_of(f, st.just(float("nan")))), draw(f), draw(f),
                 draw(st.sampled_from([0.0, 1800.0])), draw(st.booleans()), draw(st.booleans()),
                 draw(st.booleans()), draw(st.sampled_from(["", "perimeter", "custom"])), draw(st.booleans()))


@st.composite
def program(draw, wrappers: bool) -> list[str]:
    lines = draw(st.lists(line(wrappers), min_size=1, max_size=60))
    if draw(st.booleans()):
        lines = [l + "\r" for l in lines]
    if draw(st.booleans()):
        lines.append("")           # text ending in a newline
    return lines


@settings(max_examples=200)
@given(program(wrappers=False), start_state())
def test_bulk_equals_reference(lines, start):
    fast = bulk(lines, start)
    assert fast is not None, "plain G-code must take the vectorised path"
    assert_same(fast, reference(lines, start))


@settings(max_examples=100)
@given(program(wrappers=True), start_state())
def test_parse_equals_reference(lines, start):
    ref = reference(lines, start)
    assert_same(gcode.parse(lines, name="t.gcode", start=start), ref)
    assert_same(gcode.parse("\n".join(lines), name="t.gcode", start=start), ref)
    fast = bulk(lines, start)
    if fast is not None:
        assert_same(fast, ref)
    # Long enough for parse() to choose the vectorised path itself.
    many = lines * (gcode._BULK_MIN // len(lines) + 1)
    assert_same(gcode.parse(many, name="t.gcode", start=start), reference(many, start))


@settings(max_examples=300)
@given(line(wrappers=True), start_state())
def test_one_line_equals_reference(text, start):
    one = gcode.parse([text], name="t.gcode", start=start)
    ref = reference([text], start)
    assert_same(one, ref)
    fresh = gcode.Program(*[getattr(ref, f) for f in gcode.Program.__dataclass_fields__])
    assert np.array_equal(one.extruding, fresh.extruding)
    assert np.array_equal(one.start_xyz, fresh.start_xyz, equal_nan=True)


@settings(max_examples=200)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False) | st.sampled_from([0.0, -0.0, -0.0004, 0.5, 2.5, 1e-9]),
                max_size=40), st.sampled_from([0, 1, 3, 5]))
def test_fmt_array_matches_fmt_of_rounded(values, digits):
    """The writer's vectorised formatting: the same text as np.char.mod gave, value by value."""
    r = np.round(np.asarray(values, float), digits)
    r[r == 0] = 0.0
    want = [s.rstrip("0").rstrip(".") if "." in s else s for s in np.char.mod(f"%.{digits}f", r).tolist()]
    assert gcode.fmt_array(np.asarray(values, float), digits) == want
    assert all(s == gcode.fmt(float(x), digits) for s, x in zip(want, r))


def test_long_blank_runs():
    lines = ["G1" + " " * 100 + "X" + " " * 80 + "5 E.1", " " * 300 + "G1 Y2", "M83", "\t" * 50 + "G92 E0"]
    fast = bulk(lines)
    assert fast is not None
    assert_same(fast, reference(lines))
    assert fast.xyz[0, 0] == 5.0 and fast.kind[1] == gcode.MOVE
