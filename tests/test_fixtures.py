"""The committed fixtures: present, made by the slicer they claim, in the mesh's frame,
carrying the features they are named for, and the meshes rebuild byte for byte."""
from __future__ import annotations

import importlib.util
import json
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

FIX = Path(__file__).resolve().parent.parent / "fixtures"
GCODE = FIX / "gcode"
MESHES = FIX / "meshes"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"fixtures_{name}", FIX / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


meshes = _load("meshes")
make = _load("make_fixtures")
MANIFEST = json.loads((GCODE / "manifest.json").read_text())
ENTRIES = {e["out"]: e for e in MANIFEST["files"]}


def _read(name: str) -> str:
    return (GCODE / name).read_text(encoding="utf-8")


def _stl(path: Path) -> np.ndarray:
    """Triangles (n, 3, 3) of a binary STL."""
    data = path.read_bytes()
    n = int(np.frombuffer(data, "<u4", 1, 80)[0])
    assert len(data) == 84 + 50 * n, f"{path}: size does not match {n} triangles"
    rec = np.frombuffer(data, np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)),
                                        ("a", "<u2")]), n, 84)
    return rec["v"].astype(np.float64)


def test_manifest_covers_every_job_and_file():
    assert set(ENTRIES) == {j.out for j in make.JOBS}
    on_disk = {p.name for p in GCODE.glob("*.gcode")}
    assert on_disk == set(ENTRIES)
    total = sum((GCODE / n).stat().st_size for n in ENTRIES)
    assert total < 5_000_000


@pytest.mark.parametrize("name", sorted(ENTRIES))
def test_file_has_slicer_header_with_version(name):
    entry = ENTRIES[name]
    text = _read(name)
    assert len(text) > 10_000
    head = text.splitlines()[:40]
    found = [m.group(1) for ln in head if (m := re.match(entry["header_re"], ln))]
    assert found == [entry["version"]], f"{name}: header {entry['header_re']!r} not in first lines"
    assert MANIFEST["slicers"][entry["slicer"]].startswith(entry["version"])


@pytest.mark.parametrize("name", sorted(ENTRIES))
def test_file_carries_its_features(name):
    entry = ENTRIES[name]
    assert make.check_features(_read(name), tuple(entry["features"])) == []


def test_feature_checks_reject_files_without_the_feature():
    rel = _read("wedge10_h0.6_prusa_rel.gcode")
    assert set(make.check_features(rel, ("M82", "fwretract", "zhop", "labels",
                                         "variable_height", "no_layer_comments"))) == {
        "M82", "fwretract", "zhop", "labels", "variable_height", "no_layer_comments"}
    s3 = _read("wedge10_h0.6_slic3r_abs.gcode")
    assert set(make.check_features(s3, ("layer_comments", "types", "skirt", "M83",
                                        "estimate"))) == {
        "layer_comments", "types", "skirt", "M83", "estimate"}
    assert make.check_features(_read("wedge10_h0.6_prusa_fwretract.gcode"), ("retract",)) \
        == ["retract"]


def test_z_hops_and_layers_are_found_from_moves():
    zhop = _read("wedge10_h0.6_prusa_zhop.gcode")
    assert make.count_z_hops(zhop) >= 10
    assert make.count_z_hops(_read("wedge10_h0.6_prusa_rel.gcode")) == 0
    # Z-hops must not look like layers: both files have the same 9 layers.
    want = [round(0.6 * k, 3) for k in range(1, 10)]
    for name in ("wedge10_h0.6_prusa_zhop.gcode", "wedge10_h0.6_prusa_rel.gcode",
                 "wedge10_h0.6_slic3r_abs.gcode", "wedge10_h0.6_cura_abs.gcode"):
        assert [round(z, 3) for z in make.layer_heights(_read(name))] == want, name


def test_meshes_rebuild_byte_identically():
    built = meshes.build_all()
    assert set(built) == {p.name for p in MESHES.glob("*.stl")}
    for name, data in built.items():
        assert (MESHES / name).read_bytes() == data, f"{name} differs from meshes.py output"


def _closed_and_outward(tri: np.ndarray) -> float:
    """Check every directed edge is matched by its reverse; return the signed volume."""
    keys = np.round(tri, 5).reshape(-1, 3)
    _, idx = np.unique(keys, axis=0, return_inverse=True)
    f = idx.reshape(-1, 3)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    fwd = {tuple(e) for e in edges}
    assert len(fwd) == len(edges), "an edge is used twice in the same direction"
    assert all((b, a) in fwd for a, b in fwd), "mesh is not closed"
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6)


def test_mesh_geometry():
    t10 = math.tan(math.radians(10))
    cases = {
        # name: (bbox min, bbox max, analytic volume, relative tolerance)
        "wedge10.stl": ((115, 95, 0), (135, 115, 2 + 20 * t10), 20 * 20 * (4 + 20 * t10) / 2, 1e-6),
        "roof.stl": ((110, 95, 0), (140, 115, 2 + 15 * math.tan(math.radians(12))),
                     30 * 20 * 2 + 30 * 15 * math.tan(math.radians(12)) / 2 * 20, 1e-6),
        "dome.stl": ((110, 90, 0), (140, 120, 5), math.pi * 25 * (75 - 5) / 3, 5e-3),
    }
    for name, (lo, hi, vol, tol) in cases.items():
        tri = _stl(MESHES / name)
        pts = tri.reshape(-1, 3)
        assert np.allclose(pts.min(0), lo, atol=1e-3), name
        assert np.allclose(pts.max(0), hi, atol=1e-3), name
        assert _closed_and_outward(tri) == pytest.approx(vol, rel=tol), name
    two = _stl(MESHES / "two_wedges.stl")
    assert _closed_and_outward(two) == pytest.approx(2 * cases["wedge10.stl"][2], rel=1e-6)


def _extrusions(text: str) -> list[tuple[float, float, float, str]]:
    """(x, y, z, ;TYPE role) of every extruding move, from the fixture checker's walker."""
    out, x, y, z = [], 0.0, 0.0, 0.0
    for ax, de, role in make._moves(text):
        x, y, z = float(ax.get("X", x)), float(ax.get("Y", y)), float(ax.get("Z", z))
        if make._extrudes(ax, de):
            out.append((x, y, z, role))
    return out


@pytest.mark.parametrize("name", sorted(ENTRIES))
def test_gcode_is_in_the_mesh_frame(name):
    entry = ENTRIES[name]
    pts = _stl(MESHES / entry["mesh"]).reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    ext = _extrusions(_read(name))
    xyz = np.array([e[:3] for e in ext])
    # A wipe tower stands beside the object, and the skirt goes round both.
    body = np.array([e[:3] for e in ext if not e[3].lower().startswith(("skirt", "wipe"))])
    framed = body if any("wipe" in e[3].lower() for e in ext) else xyz
    # Every slicer here centres nothing itself: the print's centre is the mesh's centre.
    centre = (framed[:, :2].min(0) + framed[:, :2].max(0)) / 2
    assert np.allclose(centre, (lo[:2] + hi[:2]) / 2, atol=0.5), name
    if any(e[3] for e in ext):  # typed files: the object's own paths lie inside the mesh
        assert (body[:, :2] >= lo[:2] - 0.01).all() and (body[:, :2] <= hi[:2] + 0.01).all()
    top = xyz[:, 2].max()
    assert hi[2] - 0.6 <= top <= hi[2] + 0.35, f"{name}: top layer z {top} vs mesh {hi[2]}"


@settings(max_examples=60, deadline=None)
@given(layers=st.lists(st.tuples(st.integers(1, 4), st.integers(0, 3)), min_size=1, max_size=8),
       relative=st.booleans(), hop=st.sampled_from([0.2, 0.4, 0.6]))
def test_checker_counts_layers_and_hops_in_synthetic_gcode(layers, relative, hop):
    """The fixture checker's layer and z-hop counts on G-code written to a known plan:
    per layer, some extruding segments and some retracted travels with a z-hop."""
    lines = ["M83" if relative else "M82", "G92 E0"]
    e, z, want_z, want_hops = 0.0, 0.0, [], 0
    for k, (segments, hops) in enumerate(layers):
        z = round(0.3 * (k + 1), 3)
        lines.append(f"G1 Z{z:g} F600")
        want_z.append(z)
        for s in range(segments):
            e += 0.5
            lines.append(f"G1 X{10 + s} Y{10 + k} E{0.5 if relative else e:.5f}")
        for h in range(hops):
            e -= 0.8
            lines.append(f"G1 E{-0.8 if relative else e:.5f} F2100")
            lines += [f"G1 Z{z + hop:g} F600", f"G1 X{30 + h} Y{5 + k} F9000", f"G1 Z{z:g}"]
            e += 0.8
            lines.append(f"G1 E{0.8 if relative else e:.5f} F2100")
            e += 0.5
            lines.append(f"G1 X{31 + h} Y{6 + k} E{0.5 if relative else e:.5f}")
            want_hops += 1
    text = "\n".join(lines) + "\n"
    assert make.layer_heights(text) == want_z
    assert make.count_z_hops(text) == want_hops
    assert make.count_retractions(text) == want_hops
