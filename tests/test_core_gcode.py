"""The G-code model: parsing real slicer output, numbers, modes, layers."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from sublayer.core import gcode, layers
from sublayer.core.errors import GcodeError

from gcode_gen import layer_program, strip_comments, zigzag

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures" / "gcode"
ALL = sorted(FIXTURES.glob("*.gcode"))


def test_numbers_and_wrappers():
    p = gcode.parse("G90\nM83\nN7 G1 Z.6 X-.5 Y+1.25 E.1 F600*85 ; c\nG1 X 2 E0.2\n")
    assert p.xyz[2].tolist() == [-0.5, 1.25, 0.6]
    assert p.de[2] == pytest.approx(0.1) and p.f[2] == 600
    assert p.xyz[3, 0] == 2 and p.de[3] == pytest.approx(0.2)


def test_absolute_e_and_g92():
    p = gcode.parse("M82\nG1 X1 E1\nG1 X2 E3\nG92 E0\nG1 X3 E0.5\n")
    assert p.de[:5].tolist() == [0, 1, 2, 0, 0.5]
    assert p.e_file[4] == 0.5


def test_g90_resets_relative_e_like_marlin():
    p = gcode.parse("M83\nG90\nG1 X1 E5\nG1 X2 E6\n")
    assert p.de[3] == pytest.approx(1.0)  # absolute again after G90


def test_relative_xyz_block_is_unsafe_and_tracked():
    p = gcode.parse("G90\nG1 X10 Y10\nG91\nG1 X1 Y-2 Z0.5\nG90\nG1 X3\n", name="r.gcode")
    assert p.xyz[3].tolist() == [11, 8, 0.5]
    assert p.unsafe[3] and not p.unsafe[5]
    assert any("G91" in w and "r.gcode:4" in w for w in p.warnings)


def test_an_arc_plane_other_than_xy_is_unsafe_until_g17():
    """Arcs are followed in XY: after G18 or G19 nothing may be rewritten until G17, in both
    parsers and across a stream's lines (the state carries the plane)."""
    text = "G1 X0 Y0\nG18\nG2 X10 Z0 I5 K0 E1\nG1 X1 E1\nG17\nG1 X2 E1\n"
    for p in (gcode.parse(text, name="p.gcode"), gcode._parse_reference(text, name="p.gcode")):
        assert p.unsafe.tolist()[:6] == [False, True, True, True, False, False]
        assert any("G18" in w and "p.gcode:2" in w for w in p.warnings)
    st = gcode.parse("G19\n").end
    assert not st.plane_xy and gcode.parse("G1 X1 E1\n", start=st).unsafe[0]
    assert not gcode.parse("G17\nG1 X1 E1\n", start=st).unsafe[1]


def test_arcs_and_firmware_retraction_kinds():
    p = gcode.parse("G1 X0 Y0\nG2 X10 Y0 I5 J0 E1\nG10\nG11\n")
    assert p.kind[1] == gcode.ARC and p.kind[2] == gcode.FW_RETRACT and p.kind[3] == gcode.FW_UNRETRACT
    assert p.xyz[1, 0] == 10


@pytest.mark.parametrize("text,msg", [("", "empty"), ("hello world\n", "not G-code"), ("\x00\x01", "binary")])
def test_not_gcode(text, msg):
    with pytest.raises(GcodeError, match=msg):
        gcode.parse(text, name="bad.gcode", strict=True)


def test_klipper_macros_are_gcode():
    gcode.parse("START_PRINT BED=60\nG28\nG1 X1\n", strict=True)


@pytest.mark.parametrize("v,d,s", [(1.0, 3, "1"), (0.1000, 3, "0.1"), (-0.0000001, 3, "0"), (2.34567, 3, "2.346"),
                                   (0.000015, 5, "0.00002"), (-1.5, 5, "-1.5"), (100.0, 1, "100")])
def test_fmt(v, d, s):
    assert gcode.fmt(v, d) == s
    assert gcode.fmt_array(np.array([v]), d) == [s]


def _one_polyline_lines(xyz, e, f, prev_f):
    """The moves of one polyline written the plain way, word by word with gcode.fmt: what
    MoveText must give for every polyline of a set."""
    out, prev, pf = [], [float(v) for v in np.round(xyz[0], 3)], round(prev_f, 1)
    for v in range(1, len(xyz)):
        q = [float(np.round(x, 3)) for x in xyz[v]]
        words = ["G1"] + [a + gcode.fmt(q[i], 3) for i, a in enumerate("XYZ") if q[i] != prev[i]]
        words.append("E" + gcode.fmt(float(np.round(e[v], 5)), 5))
        fq = float(np.round(f[v], 1))
        if fq != pf:
            words.append("F" + gcode.fmt(fq, 1))
        out.append(" ".join(words))
        prev, pf = q, fq
    return out


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 6), st.booleans())
def test_move_text_writes_each_polyline_as_alone(seed, n, absolute):
    """MoveText formats every vertex of a set of polylines at once; each polyline's lines are
    the ones it gets written alone (axes left out where unchanged to the micron, E always, F
    where it changes, the first move's F against the printer's feed), relative or absolute E."""
    rng = np.random.default_rng(seed)
    cnt = rng.integers(1, 7, n)
    off = np.concatenate([[0], cnt.cumsum()])
    m = int(off[-1])
    # Repeated and near-repeated coordinates (equal to the micron or not), feeds that repeat.
    xyz = np.round(rng.uniform(-5, 5, (m, 3)), int(rng.integers(1, 5)))
    xyz[rng.random((m, 3)) < 0.3] = 1.0
    xyz[rng.random((m, 3)) < 0.1] += 4e-4
    e = rng.uniform(-0.1, 1, m)
    f = rng.choice([1200.0, 1200.04, 1800.0, 600.16], m)
    use = np.sort(rng.choice(n, int(rng.integers(1, n + 1)), replace=False))
    text = gcode.MoveText(xyz, e, f, off, use)
    for k in use.tolist():
        sl = slice(int(off[k]), int(off[k + 1]))
        prev_f = float(rng.choice([1200.0, 1800.0, 900.0]))
        ev = e[sl].copy()
        if absolute:
            ev[1:] = 3.0 + np.cumsum(e[sl][1:])
        got = text.lines(k, prev_f, ev[1:] if absolute else None)
        assert got == _one_polyline_lines(xyz[sl], ev, f[sl], prev_f)


@pytest.mark.parametrize("path", ALL, ids=[p.name for p in ALL])
def test_fixture_layers_same_with_and_without_comments(path):
    text = path.read_text()
    a = layers.split(gcode.parse(text))
    b = layers.split(gcode.parse(strip_comments(text)))
    assert len(a) == len(b) > 3
    assert np.allclose(a.z, b.z)
    assert (a.extrusions == b.extrusions).all()
    assert not a.spiral


@pytest.mark.parametrize("path", [p for p in ALL if "prusa" in p.name], ids=lambda p: p.name)
def test_prusa_layers_match_layer_comments(path):
    prog = gcode.parse(path.read_text())
    lay = layers.split(prog)
    zs = [float(l.split(":")[1]) for l in prog.lines if l.startswith(";Z:")]
    # Every layer the slicer announced that has extrusion is found, at that height.
    assert np.allclose(np.unique(np.round(lay.z, 3)), np.unique(np.round(zs, 3))[-len(lay):])


def test_zhop_travel_is_not_a_layer():
    text = "\n".join(["G90", "M83", "G1 Z0.3", "G1 X0 Y0", "G1 X10 E1", "G1 Z0.7", "G1 X20 Y5",
                      "G1 Z0.3", "G1 X30 E1", "G1 Z0.6", "G1 X0 E1"])
    lay = layers.split(gcode.parse(text))
    assert np.allclose(lay.z, [0.3, 0.6]) and np.allclose(lay.h, [0.3, 0.3])


def test_spiral_vase_detected():
    lines = ["G90", "M83", "G1 Z0.2", "G1 X0 Y0"]
    z = 0.2
    for i in range(400):
        z += 0.01
        ang = i * 0.3
        lines.append(f"G1 X{10 * np.cos(ang):.3f} Y{10 * np.sin(ang):.3f} Z{z:.3f} E0.1")
    assert layers.split(gcode.parse("\n".join(lines))).spiral


@settings(max_examples=30, deadline=None)
@given(n_layers=st.integers(2, 6), h=st.sampled_from([0.1, 0.2, 0.3, 0.6]), rel=st.booleans(),
       spacing=st.floats(0.5, 3.0))
def test_layers_with_and_without_comments_property(n_layers, h, rel, spacing):
    zs = [h * (k + 1) for k in range(n_layers)]
    paths = [[zigzag(0, 10, 0, 5, spacing, along_x=k % 2 == 0)] for k in range(n_layers)]
    text = layer_program(paths, zs, relative_e=rel)
    a = layers.split(gcode.parse(text))
    b = layers.split(gcode.parse(strip_comments(text)))
    assert np.allclose(a.z, zs) and np.allclose(b.z, zs)
    assert np.allclose(a.h, h)
