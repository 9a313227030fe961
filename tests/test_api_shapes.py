"""The daemon's internal layer records -> the API's published LayerStats / LayerDetail, on real
slicer output from fixtures/gcode."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from sublayer.daemon import api_shapes

GCODE = Path(__file__).resolve().parents[1] / "fixtures" / "gcode"


def _layer(name: str, k: int) -> list[str]:
    lines = (GCODE / name).read_text().splitlines()
    marks = [i for i, l in enumerate(lines) if l.startswith((";LAYER_CHANGE", ";LAYER:"))]
    if not marks:      # Slic3r 1.3 writes no layer comments: its layer change is a Z-only move
        marks = [i for i, l in enumerate(lines) if re.match(r"G1 Z[\d.]+ F", l)][1:]
    return lines[marks[k]:marks[k + 1]]


def _raised(lines: list[str], dz: float) -> list[str]:
    """The same layer with every extruding move's Z raised by dz: what anti-aliasing might send."""
    out = []
    for line in lines:
        if line.startswith("G1") and " E" in line and (" X" in line or " Y" in line):
            out.append(line.split(";")[0].rstrip() + f" Z{3.6 + dz:.3f}")
        else:
            out.append(line)
    return out


@pytest.mark.parametrize("name", ["wedge10_h0.6_prusa_rel.gcode", "wedge10_h0.6_prusa_abs.gcode",
                                  "wedge10_h0.6_cura_abs.gcode", "wedge10_h0.6_slic3r_abs.gcode"])
def test_paths_from_slicer_lines(name):
    lines = _layer(name, 5)
    d = api_shapes.layer_detail({"index": 5, "before": lines, "after": lines, "status": "passed"}, 5)
    assert d["n"] == 5 and d["passed"] is True
    assert len(d["before"]) >= 2 and len(d["after"]) == len(d["delta"]) == len(d["before"])
    pts = np.concatenate([np.asarray(p) for p in d["after"]])
    assert pts.shape[1] == 3 and np.isfinite(pts).all()
    # on the bed around the part (fixtures are bed-centred at ~128,105), never the unknown 0,0 start
    assert (pts[:, :2] > 50).all() and (pts[:, :2] < 200).all()
    assert all(len(dl) == len(p) for dl, p in zip(d["delta"], d["after"]))
    assert max(abs(v) for row in d["delta"] for v in row) == 0


def test_delta_is_after_minus_flat_layer():
    before = _layer("wedge10_h0.6_prusa_rel.gcode", 5)
    after = _raised(before, 0.2)
    d = api_shapes.layer_detail({"index": 5, "before": before, "after": after, "status": "processed"}, 5)
    assert d["z"] == pytest.approx(3.6) and d["passed"] is False
    moved = [v for row in d["delta"] for v in row[1:]]
    assert moved and all(v == pytest.approx(0.2) for v in moved)


def test_layer_stats_and_status_normalised():
    info = {"index": 7, "time_ms": 12.5, "estimated_print_s": 3.2, "status": "passed", "reason": "deadline",
            "stats": {"vertices_displaced": 4, "max_abs_delta": 0.1}, "before": ["G1"], "after": ["G1"]}
    s = api_shapes.layer_stats(info)
    assert s["n"] == 7 and s["processing_time"] == 0.0125 and s["print_time"] == 3.2
    assert s["passed"] is True and s["vertices_displaced"] == 4 and "before" not in s
    snap = {"job": {"mesh": "part.stl"}, "printer": {"temperatures": {"T0": (200.5, 210.0), "B": [60, None]}},
            "last_layer": info}
    out = api_shapes.status(snap)
    assert out["job"]["mesh"] == {"name": "part.stl"}
    assert out["printer"]["temperatures"]["T0"] == {"actual": 200.5, "target": 210.0}
    assert out["last_layer"]["n"] == 7
    assert snap["job"]["mesh"] == "part.stl"      # the daemon's own record is not changed


def test_published_shape_passes_through():
    raw = {"n": 1, "z": 0.3, "before": [[[0, 0, 0.3], [1, 0, 0.3]]], "after": [[[0, 0, 0.4], [1, 0, 0.3]]],
           "delta": [[0.1, 0]]}
    assert api_shapes.layer_detail(raw, 1) == raw


def test_previous_layer_gives_start_position_and_z():
    # Cura sets a layer's Z at the end of the previous layer: without it the Z is unknown
    prev, lines = _layer("wedge10_h0.6_cura_abs.gcode", 4), _layer("wedge10_h0.6_cura_abs.gcode", 5)
    alone = api_shapes.layer_detail({"index": 5, "before": lines, "after": lines}, 5)
    joined = api_shapes.layer_detail({"index": 5, "before": lines, "after": lines}, 5,
                                     prev={"index": 4, "before": prev, "after": prev})
    assert alone["z"] == 0.0
    assert joined["z"] == pytest.approx(3.6)
    # the first path now starts where the previous layer's last move ended
    assert sum(map(len, joined["after"])) == sum(map(len, alone["after"])) + 1


def test_engine_statistics_get_published_names():
    info = {"index": 3, "status": "processed", "time_ms": 40.0, "estimated_print_s": 9.0,
            "stats": {"displaced": 120, "max_delta": 0.28, "t_order": 0.012, "seams_after": 2,
                      "vertices": 900, "h": 0.6, "z": 1.8}}
    s = api_shapes.layer_stats(info)
    assert (s["vertices_displaced"], s["max_abs_delta"], s["ordering_time"], s["seams"], s["height"]) == \
        (120, 0.28, 0.012, 2, 0.6)
    assert s["passed"] is False and s["processing_time"] == 0.04
    skipped = api_shapes.layer_stats({"index": 4, "status": "processed", "stats": {"passed": "outside mesh"}})
    assert skipped["passed"] is True and skipped["reason"] == "outside mesh"
