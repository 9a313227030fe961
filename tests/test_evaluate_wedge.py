"""The core issue's acceptance test: anti-aliasing the 10 degree wedge at 0.6 mm brings the
mean vertical error on 5-15 degree slopes to at most a third of the flat 0.6 mm slicing's."""
from __future__ import annotations

from sublayer.core.config import defaults
from sublayer.core.evaluate import evaluate_programs, load_program
from sublayer.core.mesh import load_mesh
from sublayer.core.pipeline import process_file

FLAT = "fixtures/gcode/wedge10_h0.6_prusa_rel.gcode"
THIN = "fixtures/gcode/wedge10_h0.2_prusa_rel.gcode"
WEDGE = "fixtures/meshes/wedge10.stl"


def test_antialiased_wedge_has_a_third_of_flat_error(tmp_path):
    out = str(tmp_path / "aa.gcode")
    process_file(FLAT, WEDGE, out)
    cfg = defaults()
    mesh, _ = load_mesh(WEDGE)
    ev = evaluate_programs(mesh, [load_program(p) for p in (FLAT, out, THIN)], cfg, transform="none")
    flat, aa, thin = (f.bands["5-15"]["vertical"] for f in ev.files)
    assert flat["coverage"] > 0.99 and aa["coverage"] > 0.99
    assert aa["mean"] <= flat["mean"] / 3, (flat["mean"], aa["mean"])
    # the anti-aliased file is judged on the same samples: not fewer, not elsewhere
    assert ev.files[0].bands["5-15"]["samples"] == ev.files[1].bands["5-15"]["samples"]
