"""The live engine gives what the offline command gives, for the lines the host sends."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sublayer.core import mesh as mesh_mod, pipeline, stream
from sublayer.core.config import defaults

from gcode_gen import strip_comments

ROOT = Path(__file__).resolve().parent.parent
G = ROOT / "fixtures" / "gcode"
M = ROOT / "fixtures" / "meshes"
CASES = [("wedge10_h0.6_prusa_rel.gcode", "wedge10.stl"), ("wedge10_h0.6_prusa_abs.gcode", "wedge10.stl"),
         ("wedge10_h0.6_cura_abs.gcode", "wedge10.stl"), ("dome_h0.6_prusa_rel.gcode", "dome.stl"),
         ("dome_adaptive_slic3r_abs.gcode", "dome.stl"), ("roof_h0.6_prusa_rel.gcode", "roof.stl")]


def commands(text: str) -> list[str]:
    """The offline file's lines but the layer markers it adds to a file without them (the host
    strips comments, so those are the only ones; the printer never sees a comment)."""
    return [l for l in text.split("\n") if l and not l.startswith(";")]


def stream_through(engine: stream.StreamEngine, lines: list[str]) -> list[str]:
    out: list[str] = []
    for line in lines:
        k = engine.feed(line)
        if k is not None:
            out += engine.process(k)[0]
    k = engine.close()
    if k is not None:
        out += engine.process(k)[0]
    return out


@pytest.mark.parametrize("gfile,mfile", CASES)
def test_stream_equals_offline(tmp_path, gfile, mfile):
    text = strip_comments((G / gfile).read_text())   # what OctoPrint sends
    src = tmp_path / "in.gcode"
    src.write_text(text)
    cfg = defaults()   # ordering on: its search is bounded by expansions, so both runs agree
    offline = tmp_path / "out.gcode"
    stats = pipeline.process_file(str(src), str(M / mfile), str(offline), config=cfg, transform="none")
    assert stats["vertices_displaced"] > 0
    mesh, _ = mesh_mod.load_mesh(M / mfile)
    live = stream_through(stream.make_engine(mesh, "none", cfg), [l for l in text.split("\n") if l])
    assert live == commands(offline.read_text())


def test_a_two_tool_stream_with_its_comments_equals_offline(tmp_path):
    """A host that keeps comments (the wipe tower is labelled): the live engine orders within
    each tool's block as the offline command does."""
    text = (G / "wedge10_h0.6_prusa_2tools.gcode").read_text()
    offline = tmp_path / "out.gcode"
    cfg = defaults()
    stats = pipeline.process_file(str(G / "wedge10_h0.6_prusa_2tools.gcode"), str(M / "wedge10.stl"), str(offline),
                                  config=cfg, transform="none")
    assert stats["vertices_displaced"] > 0 and stats["subpaths"] > 0
    mesh, _ = mesh_mod.load_mesh(M / "wedge10.stl")
    live = stream_through(stream.make_engine(mesh, "none", cfg), [l for l in text.split("\n") if l])
    assert live == [l for l in offline.read_text().split("\n") if l]


def test_a_wipe_tower_without_comments_is_refused_offline_and_passed_through_live(tmp_path):
    """Stripped of its role labels, a wipe tower is extrusion like the object's: offline the
    mesh is refused with a one-line error that says so, live the print passes through."""
    text = strip_comments((G / "wedge10_h0.6_prusa_2tools.gcode").read_text())
    src = tmp_path / "in.gcode"
    src.write_text(text)
    with pytest.raises(mesh_mod.MeshError, match="wipe tower"):
        pipeline.process_file(str(src), str(M / "wedge10.stl"), str(tmp_path / "out.gcode"), transform="none")
    mesh, _ = mesh_mod.load_mesh(M / "wedge10.stl")
    eng = stream.make_engine(mesh, "auto", defaults())
    lines = [l for l in text.split("\n") if l]
    assert stream_through(eng, lines) == lines
    assert "does not match" in eng.status()["placement_error"]


def test_layers_in_another_arc_plane_pass_through_offline_and_live(tmp_path):
    """Between G18 and G17 the layers are not rewritten (arcs are followed in XY only); before
    and after they are, offline and live alike."""
    lines = [l for l in strip_comments((G / "wedge10_h0.6_prusa_rel.gcode").read_text()).split("\n") if l]
    from sublayer.core import gcode, layers
    lay = layers.split(gcode.parse(lines))
    k0, k1 = 5, 7                  # layers 3-4 and 7-8 are rewritten, 5-6 would be too
    g18, g17 = int(lay.start[k0]), int(lay.start[k1])
    text_lines = lines[:g18] + ["G18"] + lines[g18:g17] + ["G17"] + lines[g17:]
    src = tmp_path / "in.gcode"
    src.write_text("\n".join(text_lines) + "\n")
    out = tmp_path / "out.gcode"
    pipeline.process_file(str(src), str(M / "wedge10.stl"), str(out), transform="none")
    got = commands(out.read_text())
    a, b = got.index("G18"), got.index("G17")
    assert got[a:b] == text_lines[g18:g17 + 1]          # untouched between the two
    assert got[:a] != text_lines[:g18] and got[b:] != text_lines[g17 + 1:]
    mesh, _ = mesh_mod.load_mesh(M / "wedge10.stl")
    assert stream_through(stream.make_engine(mesh, "none", defaults()), text_lines) == got


def test_auto_registration_finds_a_shifted_mesh(tmp_path):
    text = strip_comments((G / "dome_h0.6_prusa_rel.gcode").read_text())
    mesh, _ = mesh_mod.load_mesh(M / "dome.stl")
    shifted = mesh_mod.Mesh(mesh.vertices - np.array([100.0, 80.0, -3.0]), mesh.faces, "moved.stl", True, [])
    eng = stream.make_engine(shifted, "auto", defaults())
    out = stream_through(eng, [l for l in text.split("\n") if l])
    st = eng.status()
    assert st["placed"] and np.allclose(st["offset"][:2], [100.0, 80.0], atol=0.1)
    assert st["processed"] > 0 and out != [l for l in text.split("\n") if l]


def test_mismatched_mesh_passes_through():
    text = strip_comments((G / "dome_h0.6_prusa_rel.gcode").read_text())
    lines = [l for l in text.split("\n") if l]
    mesh, _ = mesh_mod.load_mesh(M / "dome.stl")
    big = mesh_mod.Mesh(mesh.vertices * 2.5, mesh.faces, "big.stl", True, [])
    eng = stream.make_engine(big, "auto", defaults())
    out = stream_through(eng, lines)
    assert out == lines
    assert "does not match" in eng.status()["placement_error"]


def test_a_first_layer_split_by_a_quiet_host_is_neither_placed_on_nor_changed():
    """A host pausing inside the first layer closes it early (the daemon's idle close): the rest
    of the first layer, skirt and all, must still pass through and stay out of the placement."""
    text = strip_comments((G / "dome_h0.6_prusa_rel.gcode").read_text())
    lines = [l for l in text.split("\n") if l]
    mesh, _ = mesh_mod.load_mesh(M / "dome.stl")
    eng = stream.make_engine(mesh, "auto", defaults())
    prog_lines = []
    out: list[str] = []
    extrusions = 0
    for line in lines:
        k = eng.feed(line)
        if k is not None:
            out += eng.process(k)[0]
        prog_lines.append(line)
        if line.startswith("G1") and " E" in line and ("X" in line or "Y" in line):
            extrusions += 1
            if extrusions == 10:          # the host goes quiet ten extrusions into the first layer
                k = eng.close()
                out += eng.process(k)[0]
    k = eng.close()
    if k is not None:
        out += eng.process(k)[0]
    st = eng.status()
    assert st["placed"] and st["placement_error"] is None
    assert np.allclose(st["offset"][:2], [0.0, 0.0], atol=0.1)
    # Everything up to the second layer's first extrusion went through as sent.
    from sublayer.core import gcode, layers
    lay = layers.split(gcode.parse(lines))
    assert out[: lay.start[1]] == lines[: lay.start[1]]


def _with_arcs(text: str) -> str:
    """The wedge fixture with a small full circle (a G3 and a G2 half, relative E) printed at
    the end of every layer on the wedge's high side: out of reach low down, on the surface in
    the top layers. Arcs through the whole engine, offline and live."""
    out, seen = [], 0
    for line in text.split("\n"):
        seen += line.startswith(";LAYER_CHANGE")
        if line.startswith(";LAYER_CHANGE") and seen > 1:
            out += ["G1 E-0.8 F2100", "G1 X134.5 Y105 F9000", "G1 E0.8 F2100",
                    "G3 X131.5 Y105 I-1.5 J0 E0.23 F1200", "G2 X134.5 Y105 I1.5 J0 E0.23", "G1 E-0.8 F2100"]
        out.append(line)
    return "\n".join(out)


def test_stream_equals_offline_with_arcs(tmp_path):
    text = strip_comments(_with_arcs((G / "wedge10_h0.6_prusa_rel.gcode").read_text()))
    src = tmp_path / "in.gcode"
    src.write_text(text)
    cfg = defaults()
    offline = tmp_path / "out.gcode"
    stats = pipeline.process_file(str(src), str(M / "wedge10.stl"), str(offline), config=cfg, transform="none")
    assert stats["ploughs"] == 0
    out = commands(offline.read_text())
    # Some arcs moved (now G1 segments), the ones out of reach are still arcs.
    arcs_in = sum(l.startswith(("G2 ", "G3 ")) for l in text.split("\n"))
    assert 0 < sum(l.startswith(("G2 ", "G3 ")) for l in out) < arcs_in
    mesh, _ = mesh_mod.load_mesh(M / "wedge10.stl")
    live = stream_through(stream.make_engine(mesh, "none", cfg), [l for l in text.split("\n") if l])
    assert live == out


def test_a_live_print_placed_from_the_file_is_anti_aliased_from_its_second_layer(tmp_path):
    # The plugin finds the placement from the file on disk (find_placement) and hands it to
    # the daemon: the live engine is placed at once, and its output is the offline command's
    # (transform auto) without the layers an auto placement would pass while it registers.
    text = strip_comments((G / "dome_h0.6_prusa_rel.gcode").read_text())
    src = tmp_path / "in.gcode"
    src.write_text(text)
    offline = tmp_path / "out.gcode"
    pipeline.process_file(str(src), str(M / "dome.stl"), str(offline))
    placement = pipeline.find_placement(str(src), str(M / "dome.stl"))
    mesh, _ = mesh_mod.load_mesh(M / "dome.stl")
    lines = [l for l in text.split("\n") if l]
    eng = stream.make_engine(mesh, placement, defaults())
    live = stream_through(eng, lines)
    assert live == commands(offline.read_text())
    auto = stream.make_engine(mesh, "auto", defaults())
    stream_through(auto, lines)
    assert eng.status()["passed"] == 1 < auto.status()["passed"]
    # a G-code the mesh does not belong to: one line naming the file
    with pytest.raises(Exception, match="wedge10"):
        pipeline.find_placement(str(G / "wedge10_h0.6_prusa_rel.gcode"), str(M / "dome.stl"))


def test_the_retraction_learnt_does_not_depend_on_when_it_is_asked_for():
    """Live, a layer passed through is fed to the learner but not asked about: the settings
    learnt must be those of a caller that asks after every layer (offline)."""
    from sublayer.core import gcode, layers
    from sublayer.core.retraction import RetractionLearner
    program = gcode.parse((G / "wedge10_h0.6_prusa_zhop.gcode").read_text())
    lay = layers.split(program)
    every, some = RetractionLearner(), RetractionLearner()
    got_every, got_some = [], []
    for k in range(len(lay)):
        chunk = program.lines[int(lay.start[k]):int(lay.stop[k])]
        every.feed(chunk)
        some.feed(chunk)
        got_every.append(every.value())
        if k % 3 == 2:
            got_some.append((k, some.value()))
    assert all(v == got_every[k] for k, v in got_some)
    assert every.value() == some.value()
