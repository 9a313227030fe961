"""core.evaluate / core.report / `sublayer evaluate`: the report renders and the table is right."""
from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from sublayer.core.config import defaults
from sublayer.core.evaluate import evaluate_files
from sublayer.daemon.cli import main

FIX = "fixtures/gcode/"
WEDGE = "fixtures/meshes/wedge10.stl"
FILES = [FIX + "wedge10_h0.6_prusa_rel.gcode", FIX + "wedge10_h0.2_prusa_rel.gcode"]


def _cfg(samples: int = 4000) -> dict:
    cfg = defaults()
    cfg["evaluate"]["samples"] = samples
    return cfg


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    return d, evaluate_files(WEDGE, FILES, str(d), _cfg())


def test_report_files_exist_pngs_decode_and_html_references_them(report):
    from PIL import Image
    d, res = report
    page = res["report"]
    assert page == os.path.join(str(d), "index.html") and os.path.isfile(page)
    text = open(page, encoding="utf-8").read()
    srcs = re.findall(r'<img src="([^"]+)"', text)
    assert len(srcs) == 2 * len(FILES)
    for src in srcs:
        path = os.path.join(str(d), src)
        assert os.path.isfile(path) and not os.path.isabs(src)
        with Image.open(path) as im:
            im.load()
            assert im.format == "PNG" and im.size[0] > 300 and im.size[1] > 200
            px = np.asarray(im.convert("RGB"))
            assert px.std() > 10          # not a blank picture
    assert {"top", "side"} == {re.search(r"_(top|side)\.png$", s).group(1) for s in srcs}
    # self-contained: nothing fetched from elsewhere
    assert "http://" not in text and "https://" not in text and "<script" not in text
    for name in ("wedge10_h0.6_prusa_rel.gcode", "wedge10_h0.2_prusa_rel.gcode", "print time", "5-15 deg"):
        assert name in text


def test_same_colour_scale_on_every_map(report):
    """The colour bar is fixed at 0..max_error, so the same error has the same colour: the
    colour-bar column of both files' top views is identical."""
    from PIL import Image
    d, res = report
    srcs = sorted(p for p in os.listdir(str(d)) if p.endswith("_top.png"))
    bars = []
    for s in srcs:
        with Image.open(os.path.join(str(d), s)) as im:
            px = np.asarray(im.convert("RGB")).astype(int)
        bars.append(px[:, -90:, :])           # the right strip: colour bar and its labels
    assert np.array_equal(bars[0], bars[1])


def test_summary_figures(report):
    _, res = report
    a, b = res["files"]
    assert a["layers"] == 9 and b["layers"] == 27
    assert a["time_ratio"] == 1.0 and 1.6 < b["time_ratio"] < 2.4
    assert a["time_slicer"] == 182 and a["time"] == pytest.approx(182, rel=0.1)
    assert a["bands"]["5-15"]["vertical"]["mean"] > 2 * b["bands"]["5-15"]["vertical"]["mean"]
    for f in (a, b):
        assert f["ploughs"] is None or isinstance(f["ploughs"], int)
        assert f["drags"] is None or isinstance(f["drags"], int)
    json.dumps({k: v for k, v in res.items() if k != "table"}, allow_nan=False)   # strict JSON
    assert a["bands"]["0-5"]["samples"] == 0 and a["bands"]["0-5"]["vertical"]["mean"] is None
    assert a["bead_width"] == 0.8
    lines = res["table"].splitlines()
    assert lines[0].split()[0].startswith("wedge10_h0.6")
    row = next(l for l in lines if l.startswith("time ratio to first"))
    assert row.split()[-2:] == ["1.000", f"{b['time_ratio']:.3f}"]
    assert any(l.startswith("ploughs") for l in lines)


def test_cli_prints_the_table_and_writes_json(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(["evaluate", "--mesh", WEDGE, *FILES, "--report", str(tmp_path / "rep"),
               "--set", "evaluate.samples=2000", "--json", str(out), "--nozzle-width", "0.6"])
    cap = capsys.readouterr()
    assert rc == 0
    assert "print time" in cap.out and "5-15 deg: vertical mean |e| mm" in cap.out
    assert f"report: {tmp_path / 'rep' / 'index.html'}" in cap.out
    data = json.loads(out.read_text())
    assert len(data["files"]) == 2 and data["samples"] == 2000
    assert [f["bead_width"] for f in data["files"]] == [0.6, 0.6]     # the option wins over the header


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    rc = main(["evaluate", "--mesh", str(tmp_path / "missing.stl"), FILES[0]])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "missing.stl" in err[0]
    bad = tmp_path / "bad.gcode"
    bad.write_bytes(b"\x00\x01binary")
    rc = main(["evaluate", "--mesh", WEDGE, str(bad)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "bad.gcode" in err[0]
    rc = main(["evaluate", "--mesh", WEDGE, FILES[0], "--set", "evaluate.grid=0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "evaluate.grid" in err[0]


@pytest.mark.parametrize("name,mesh,marks", [("wedge10_h0.6_slic3r_abs", WEDGE, 0),
                                             ("dome_adaptive_slic3r_abs", "fixtures/meshes/dome.stl", 0),
                                             ("wedge10_h0.6_prusa_rel", WEDGE, 9)])
def test_an_anti_aliased_file_evaluated_alone_has_the_slicers_layers(tmp_path, name, mesh, marks):
    # Slic3r writes no layer markers: the anti-aliased file gets PrusaSlicer's, one per layer
    # (its extrusions are at many Z, which counted as layers before); a file with markers
    # keeps its own and gets none added.
    from sublayer.core.pipeline import process_file
    src = FIX + name + ".gcode"
    out = str(tmp_path / "aa.gcode")
    process_file(src, mesh, out)
    flat = evaluate_files(mesh, [src], None, _cfg(500))["files"][0]["layers"]
    alone = evaluate_files(mesh, [out], None, _cfg(500))["files"][0]["layers"]
    assert alone == flat
    text = open(out).read()
    assert open(src).read().count(";LAYER_CHANGE") == marks
    assert text.count(";LAYER_CHANGE") == (marks or flat)
