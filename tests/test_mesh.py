"""core.mesh: loading every format, placement, the cross-section extents and the fit check.

Meshes are generated in code and written to tmp files in each format. One test slices a mesh
with the real PrusaSlicer (skipped when it is not installed) and checks the fit against the
G-code it wrote; two look at the shared benchmark meshes when they are present.
"""
from __future__ import annotations

import io
import os
import re
import shutil
import subprocess
import zipfile

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from sublayer.core import mesh as core_mesh
from sublayer.core.mesh import (
    Mesh,
    MeshError,
    check_fit,
    load_mesh,
    parse_transform,
    place,
    rotate_y_up,
    scaled,
    section_extents,
)

SHARED = "/work/shared/meshes"


def _box(extents=(20.0, 10.0, 5.0), at=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(np.asarray(at) - m.bounds[0])  # min corner at `at`
    return m


def _wedge() -> trimesh.Trimesh:
    """20 x 20 mm, top rising from z = 2 to z = 5.5 along +X (convex hull of 8 corners)."""
    m = trimesh.creation.box(extents=(20, 20, 2))
    x, y, z = m.vertices.T + [[10], [10], [0]]
    top = 2.0 + x * np.tan(np.radians(10))
    return trimesh.Trimesh(np.column_stack([x, y, np.where(z > 0, top, 0.0)]), m.faces, process=False)


def _write_obj_with_normals(m: trimesh.Trimesh, path) -> None:
    """OBJ the way scanners write it: one position per (vertex, normal) pair, so positions repeat."""
    lines = []
    for i, face in enumerate(m.faces):
        for v in m.vertices[face]:
            lines.append(f"v {v[0]:.6f} {v[1]:.6f} {v[2]:.6f}")
        n = m.face_normals[i]
        lines.append(f"vn {n[0]:.6f} {n[1]:.6f} {n[2]:.6f}")
    for i in range(len(m.faces)):
        a = 3 * i + 1
        lines.append(f"f {a}//{i + 1} {a + 1}//{i + 1} {a + 2}//{i + 1}")
    path.write_text("\n".join(lines) + "\n")


def _two_object_3mf(unit: str = "millimeter") -> bytes:
    scene = trimesh.Scene()
    scene.add_geometry(_box((10, 10, 10)), node_name="cube", transform=trimesh.transformations.translation_matrix([40, 50, 0]))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=5)
    ball.apply_translation([0, 0, 5])
    scene.add_geometry(ball, node_name="ball", transform=trimesh.transformations.translation_matrix([150, 50, 0]))
    data = scene.export(file_type="3mf")
    if unit == "millimeter":
        return data
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as zin, zipfile.ZipFile(out, "w") as zout:
        for item in zin.infolist():
            body = zin.read(item.filename)
            if item.filename.lower().endswith(".model"):
                body = body.replace(b'unit="millimeter"', f'unit="{unit}"'.encode())
            zout.writestr(item, body)
    return out.getvalue()


# ----------------------------------------------------------------------------- loading


@pytest.mark.parametrize("kind", ["stl_binary", "stl_ascii", "obj_vn", "ply_binary", "ply_ascii"])
def test_each_format_loads_the_same_closed_box(tmp_path, kind):
    box = _box((20, 10, 5), at=(1, 2, 3))
    if kind == "stl_binary":
        path = tmp_path / "box.stl"
        path.write_bytes(box.export(file_type="stl"))
    elif kind == "stl_ascii":
        path = tmp_path / "box.stl"
        path.write_text(box.export(file_type="stl_ascii"))
        assert path.read_text().startswith("solid")
    elif kind == "obj_vn":
        path = tmp_path / "box.obj"
        _write_obj_with_normals(box, path)
    elif kind == "ply_binary":
        path = tmp_path / "box.ply"
        path.write_bytes(box.export(file_type="ply", encoding="binary"))
    else:
        path = tmp_path / "box.ply"
        path.write_bytes(box.export(file_type="ply", encoding="ascii"))

    mesh, warnings = load_mesh(path)
    assert warnings == []
    assert mesh.name == path.name
    assert mesh.watertight
    assert mesh.vertices.shape == (8, 3) and mesh.vertices.dtype == np.float64
    assert mesh.faces.shape == (12, 3) and mesh.faces.dtype == np.int64
    np.testing.assert_allclose(mesh.vertices.min(axis=0), [1, 2, 3], atol=1e-5)
    np.testing.assert_allclose(mesh.vertices.max(axis=0), [21, 12, 8], atol=1e-5)
    assert mesh.objects == []
    volume = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).volume
    assert volume == pytest.approx(1000.0, rel=1e-5)


def test_load_from_bytes_uses_the_suffix_and_matches_the_file(tmp_path):
    data = _wedge().export(file_type="stl")
    (tmp_path / "wedge.stl").write_bytes(data)
    from_file, _ = load_mesh(tmp_path / "wedge.stl")
    from_bytes, _ = load_mesh("upload/wedge.stl", data=data)
    assert from_bytes.name == "wedge.stl"
    np.testing.assert_array_equal(from_file.vertices, from_bytes.vertices)
    np.testing.assert_array_equal(from_file.faces, from_bytes.faces)
    with pytest.raises(MeshError, match=r"wedge\.obj"):
        load_mesh("wedge.obj", data=data)  # binary STL bytes are no OBJ


def test_3mf_with_two_objects_keeps_their_build_placement(tmp_path):
    path = tmp_path / "plate.3mf"
    path.write_bytes(_two_object_3mf())
    mesh, warnings = load_mesh(path)
    assert warnings == []
    assert mesh.watertight
    names = sorted(n for n, _ in mesh.objects)
    assert names == ["ball", "cube"]
    offsets = {n: t[:3, 3] for n, t in mesh.objects}
    np.testing.assert_allclose(offsets["cube"], [40, 50, 0])
    np.testing.assert_allclose(offsets["ball"], [150, 50, 0])
    # both bodies are in the one mesh, each where its build item put it
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    np.testing.assert_allclose(lo, [40, 45, 0], atol=1e-6)
    np.testing.assert_allclose(hi, [155, 60, 10], atol=1e-6)

    placed = place(mesh, "3mf")
    np.testing.assert_array_equal(placed.vertices, mesh.vertices)
    np.testing.assert_array_equal(placed.offset, [0, 0, 0])
    assert placed.mode == "3mf"


def test_mirrored_3mf_instance_keeps_outward_normals():
    scene = trimesh.Scene()
    scene.add_geometry(_box((10, 10, 10)), node_name="left", transform=np.diag([-1.0, 1, 1, 1]))
    mesh, _ = load_mesh("mirror.3mf", data=scene.export(file_type="3mf"))
    solid = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert solid.volume == pytest.approx(1000.0)  # signed: inward normals would give -1000
    np.testing.assert_allclose(mesh.vertices.min(axis=0), [-10, 0, 0])


def test_3mf_in_inches_is_converted_to_mm_with_a_warning(tmp_path):
    mesh, warnings = load_mesh("plate.3mf", data=_two_object_3mf(unit="inch"))
    assert any("inch" in w and "plate.3mf" in w for w in warnings)
    np.testing.assert_allclose(mesh.vertices.max(axis=0), np.array([155, 60, 10]) * 25.4, atol=1e-6)
    offsets = {n: t[:3, 3] for n, t in mesh.objects}
    np.testing.assert_allclose(offsets["ball"], np.array([150, 50, 0]) * 25.4)


def test_3mf_that_unpacks_too_large_is_refused(monkeypatch):
    data = _two_object_3mf()
    monkeypatch.setattr(core_mesh, "_3MF_MAX_UNPACKED", 4096)
    with pytest.raises(MeshError, match=r"^plate\.3mf: 3MF unpacks to \d+ MiB, more than the 0 MiB allowed"):
        load_mesh("plate.3mf", data=data)


def test_3mf_object_names_come_from_the_slicer_config():
    with zipfile.ZipFile(io.BytesIO(_two_object_3mf())) as zin:
        parts = {name: zin.read(name) for name in zin.namelist()}
    model = parts["3D/3dmodel.model"].decode()
    ids = dict(re.findall(r'<object id="(\d+)" name="(\w+)"', model))
    assert len(ids) == 2
    # a PrusaSlicer project: objects unnamed in the model, their names in the slicer's config part
    parts["3D/3dmodel.model"] = re.sub(r' (name|partnumber)="\w+"', "", model).encode()
    parts["Metadata/Slic3r_PE_model.config"] = (
        "<config>" + "".join(f'<object id="{i}"><metadata type="object" key="name" value="{n}.stl"/></object>'
                             for i, n in ids.items()) + "</config>").encode()
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as zout:
        for name, body in parts.items():
            zout.writestr(name, body)
    mesh, _ = load_mesh("project.3mf", data=out.getvalue())
    assert sorted(n for n, _ in mesh.objects) == sorted(f"{n}.stl" for n in ids.values())


def test_open_box_loads_with_a_watertight_warning(tmp_path):
    box = _box()
    box.update_faces(np.arange(len(box.faces)) != 3)
    path = tmp_path / "open.stl"
    path.write_bytes(box.export(file_type="stl"))
    mesh, warnings = load_mesh(path)
    assert not mesh.watertight
    assert len(mesh.faces) == 11
    assert warnings == ["open.stl: mesh is not watertight (3 open edges); continuing"]


def test_collapsed_faces_are_dropped_and_slivers_kept(tmp_path):
    box = _box()
    v = np.vstack([box.vertices, box.vertices[:1]])  # a duplicate of vertex 0
    collapsed = [0, len(v) - 1, 1]  # becomes (0, 0, 1) after merging by position
    faces = np.vstack([box.faces, collapsed])
    path = tmp_path / "dup.stl"
    path.write_bytes(trimesh.Trimesh(v, faces, process=False).export(file_type="stl"))
    mesh, warnings = load_mesh(path)
    assert len(mesh.faces) == 12 and len(mesh.vertices) == 8
    assert mesh.watertight
    assert warnings == ["dup.stl: dropped 1 degenerate faces"]


@pytest.mark.parametrize(
    "fname, data, pattern",
    [
        ("noise.stl", bytes(range(256)) * 3, r"noise\.stl: not a mesh"),
        ("words.stl", b"these are not triangles\n", r"words\.stl: not a mesh"),
        ("noise.3mf", b"PK\x03\x04 definitely not a zip", r"noise\.3mf: not a readable 3MF file"),
        ("noise.ply", b"garbage", r"noise\.ply: not a readable PLY file"),
        ("comments.obj", b"# only a comment\n", r"comments\.obj: not a mesh"),
        ("points.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", r"points\.obj: has no faces"),
        ("empty.stl", b"", r"empty\.stl: file is empty"),
        ("part.step", b"ISO-10303-21;", r"part\.step: unknown mesh format \.step"),
        ("part", b"solid x", r"part: unknown mesh format \(no suffix\)"),
    ],
)
def test_bad_files_raise_a_one_line_error_naming_the_file(tmp_path, fname, data, pattern):
    path = tmp_path / fname
    path.write_bytes(data)
    with pytest.raises(MeshError, match=pattern) as info:
        load_mesh(path)
    assert "\n" not in str(info.value)
    with pytest.raises(MeshError, match=pattern):
        load_mesh(fname, data=data)


def test_missing_file_names_the_path(tmp_path):
    missing = tmp_path / "nowhere" / "kitten.obj"
    with pytest.raises(MeshError, match=r"nowhere/kitten\.obj: no such file"):
        load_mesh(missing)


def test_all_faces_degenerate_is_no_faces(tmp_path):
    v = np.array([[0, 0, 0], [0, 0, 0], [1, 1, 1]], float)
    path = tmp_path / "flat.stl"
    path.write_bytes(trimesh.Trimesh(v, [[0, 1, 2]], process=False).export(file_type="stl"))
    with pytest.raises(MeshError, match=r"flat\.stl: has no faces"):
        load_mesh(path)


def test_rotate_y_up_and_scaled():
    m = Mesh(np.array([[1.0, 2.0, 3.0], [0, 0, 0], [1, 0, 0]]), np.array([[0, 1, 2]]), "m.obj", False,
             [("a", np.eye(4))])
    r = rotate_y_up(m)
    np.testing.assert_allclose(r.vertices[0], [1, -3, 2])
    assert r.name == "m.obj" and r.faces is m.faces
    np.testing.assert_allclose(r.objects[0][1][:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    s = scaled(m, 1000)
    np.testing.assert_allclose(s.vertices[0], [1000, 2000, 3000])
    with pytest.raises(MeshError, match="m.obj"):
        scaled(m, 0)


# ----------------------------------------------------------------------------- placement


@pytest.mark.parametrize(
    "text, mode, offset",
    [("auto", "auto", None), (" NONE ", "none", None), ("3mf", "3mf", None),
     ("10,20.5,-0.3", "explicit", [10, 20.5, -0.3]), ("1e1, 0, 0", "explicit", [10, 0, 0])],
)
def test_parse_transform_accepts(text, mode, offset):
    got_mode, got_offset = parse_transform(text)
    assert got_mode == mode
    if offset is None:
        assert got_offset is None
    else:
        np.testing.assert_allclose(got_offset, offset)


@pytest.mark.parametrize("text", ["", "centre", "1,2", "1,2,3,4", "a,b,c", "1,nan,2", "1,inf,0", "1;2;3"])
def test_parse_transform_rejects_naming_the_option(text):
    with pytest.raises(MeshError, match=r"^--mesh-transform: expected auto, none, 3mf or x,y,z"):
        parse_transform(text, option="--mesh-transform")


@settings(max_examples=60, deadline=None)
@given(
    dx=st.floats(-150, 150), dy=st.floats(-150, 150), dz=st.floats(-50, 50),
    tx=st.floats(20, 230), ty=st.floats(20, 200), bed=st.floats(0, 2),
)
def test_auto_placement_recovers_a_random_offset(dx, dy, dz, tx, ty, bed):
    wedge = _wedge()
    mesh = Mesh(wedge.vertices + [dx, dy, dz], wedge.faces.astype(np.int64), "w.stl", True, [])
    # the extrusion: the wedge's outline where the slicer put it, inset by a bead half-width
    outline = np.array([[0.2, 0.2], [19.8, 0.2], [19.8, 19.8], [0.2, 19.8], [10, 10]]) + [tx - 10, ty - 10]
    placed = place(mesh, "auto", object_xy=outline, bed_z=bed)
    lo, hi = placed.bounds()
    np.testing.assert_allclose((lo[:2] + hi[:2]) / 2, [tx, ty], atol=1e-9)
    assert lo[2] == pytest.approx(bed, abs=1e-9)
    np.testing.assert_allclose(placed.offset, [tx - 10 - dx, ty - 10 - dy, bed - dz], atol=1e-9)
    np.testing.assert_allclose(placed.vertices - mesh.vertices, np.broadcast_to(placed.offset, mesh.vertices.shape),
                               atol=1e-9)
    assert placed.mode == "auto"


def test_place_modes_and_their_errors():
    wedge = _wedge()
    mesh = Mesh(wedge.vertices, wedge.faces.astype(np.int64), "w.stl", True, [])
    none = place(mesh, "none")
    np.testing.assert_array_equal(none.vertices, mesh.vertices)
    explicit = place(mesh, "explicit", offset=np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(explicit.bounds()[0], wedge.bounds[0] + [1, 2, 3])
    with pytest.raises(MeshError, match=r"w\.stl: auto placement needs"):
        place(mesh, "auto", object_xy=np.empty((0, 2)))
    with pytest.raises(MeshError, match=r"w\.stl: explicit placement needs"):
        place(mesh, "explicit")
    with pytest.raises(MeshError, match=r"w\.stl: placement 3mf needs a 3MF"):
        place(mesh, "3mf")
    with pytest.raises(MeshError, match=r"w\.stl: unknown placement 'centre'"):
        place(mesh, "centre")


# ----------------------------------------------------------------------------- sections


def test_section_extents_match_trimesh_sections():
    ball = trimesh.creation.icosphere(subdivisions=3, radius=10)
    zs = np.array([5.0, -9.9, 0.0, 3.3, 9.99, -20.0, 11.0, 7.123])  # unsorted, two miss the ball
    lo, hi = section_extents(ball.vertices, ball.faces, zs)
    for i, z in enumerate(zs):
        segments = trimesh.intersections.mesh_plane(ball, plane_normal=[0, 0, 1], plane_origin=[0, 0, z])
        if len(segments) == 0:
            assert np.all(np.isnan(lo[i])) and np.all(np.isnan(hi[i]))
            continue
        points = segments.reshape(-1, 3)[:, :2]
        np.testing.assert_allclose(lo[i], points.min(axis=0), atol=1e-9)
        np.testing.assert_allclose(hi[i], points.max(axis=0), atol=1e-9)
    assert np.isnan(lo[5]).all() and np.isnan(lo[6]).all()


def test_section_extents_flat_top_and_chunking(monkeypatch):
    box = _box((20, 10, 5), at=(1, 2, 0))
    zs = np.linspace(0, 5, 26)  # includes the bottom and the top face exactly
    lo, hi = section_extents(box.vertices, box.faces, zs)
    np.testing.assert_allclose(lo, np.broadcast_to([1, 2], lo.shape))
    np.testing.assert_allclose(hi, np.broadcast_to([21, 12], hi.shape))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=10)
    zs = np.linspace(-10.5, 10.5, 200)
    whole = section_extents(ball.vertices, ball.faces, zs)
    monkeypatch.setattr(core_mesh, "_PAIR_CHUNK", 37)  # many chunks, each a handful of pairs
    chunked = section_extents(ball.vertices, ball.faces, zs)
    np.testing.assert_array_equal(whole[0], chunked[0])
    np.testing.assert_array_equal(whole[1], chunked[1])


# ----------------------------------------------------------------------------- fit check


def _layers_of(mesh_vertices, faces, h=0.2, inset=0.2, z_top=None):
    """Extrusion extents a slicer would give: sections at mid-layer, inset by a bead half-width."""
    top = mesh_vertices[:, 2].max() if z_top is None else z_top
    z = np.arange(h, top + 1e-9, h)
    lo, hi = section_extents(mesh_vertices, faces, z - h / 2)
    keep = np.isfinite(lo[:, 0])
    return z[keep], lo[keep] + inset, hi[keep] - inset


@pytest.fixture
def ball_on_bed():
    # a ball 30 mm across resting on the bed at (125, 105): every layer's section differs
    ball = trimesh.creation.icosphere(subdivisions=3, radius=15)
    ball.apply_translation([125, 105, 15])
    return Mesh(ball.vertices, ball.faces.astype(np.int64), "ball.stl", True, [])


def test_check_fit_passes_for_matching_extents(ball_on_bed):
    z, lo, hi = _layers_of(ball_on_bed.vertices, ball_on_bed.faces)
    xy = np.vstack([lo, hi])
    placed = place(ball_on_bed, "auto", object_xy=xy)
    check_fit(placed, z, lo, hi, tol=0.6, name="ball.stl", gcode_name="ball.gcode")
    # a few odd layers (the slicer dropping a thin tip, a small feature) are tolerated
    lo2 = lo.copy()
    lo2[-3:] -= 5.0
    check_fit(placed, z, lo2, hi, tol=0.6)


def test_check_fit_refuses_when_many_layers_differ(ball_on_bed):
    z, lo, hi = _layers_of(ball_on_bed.vertices, ball_on_bed.faces)
    # same footprint and height, different shape: a ball that stays wide for longer
    lo2, hi2 = lo.copy(), hi.copy()
    upper = z > 20
    lo2[upper] = lo.min(axis=0)
    hi2[upper] = hi.max(axis=0)
    placed = place(ball_on_bed, "none")
    with pytest.raises(MeshError) as info:
        check_fit(placed, z, lo2, hi2, tol=0.6, name="ball.stl", gcode_name="ball.gcode")
    msg = str(info.value)
    assert msg.startswith("ball.stl does not match ball.gcode: at layer z ")
    assert "layers differ by more than 0.6 mm" in msg
    assert "mesh footprint 30.0 x 30.0 mm, extrusion 29.6 x 29.6 mm" in msg


def _fails(mesh: Mesh, z, lo, hi, mode="auto", **kw) -> str:
    placed = place(mesh, mode, object_xy=np.vstack([lo, hi]), **kw)
    with pytest.raises(MeshError) as info:
        check_fit(placed, z, lo, hi, tol=0.6, name=mesh.name, gcode_name="part.gcode")
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{mesh.name} does not match part.gcode: ")
    return msg


def test_check_fit_names_a_mesh_in_metres(ball_on_bed):
    z, lo, hi = _layers_of(ball_on_bed.vertices, ball_on_bed.faces)
    msg = _fails(scaled(ball_on_bed, 0.001), z, lo, hi)
    assert "mesh footprint 0.03 x 0.03 mm, extrusion 29.6 x 29.6 mm" in msg
    assert "metres (x1000 fits)" in msg


def test_check_fit_names_a_mesh_in_inches(ball_on_bed):
    z, lo, hi = _layers_of(ball_on_bed.vertices, ball_on_bed.faces)
    msg = _fails(scaled(ball_on_bed, 1 / 25.4), z, lo, hi)
    assert "mesh footprint 1.2 x 1.2 mm, extrusion 29.6 x 29.6 mm" in msg
    assert "inches (x25.4 fits)" in msg


def test_check_fit_names_a_y_up_mesh():
    wedge = _wedge()
    wedge.apply_translation([115, 95, 0])
    # the Y-up file a user may have: rotate_y_up's inverse, (x, y, z) -> (x, z, -y)
    yup = np.column_stack([wedge.vertices[:, 0], wedge.vertices[:, 2], -wedge.vertices[:, 1]])
    z, lo, hi = _layers_of(wedge.vertices, wedge.faces)
    msg = _fails(Mesh(yup, wedge.faces.astype(np.int64), "wedge.obj", True, []), z, lo, hi)
    assert "mesh footprint 20.0 x 5.5 mm, extrusion 19.6 x 19.6 mm" in msg
    assert "Y-up" in msg and "rotate it to Z-up" in msg
    # and the helper undoes it
    fixed = rotate_y_up(Mesh(yup, wedge.faces.astype(np.int64), "wedge.obj", True, []))
    check_fit(place(fixed, "auto", object_xy=np.vstack([lo, hi])), z, lo, hi, tol=0.6)


def test_check_fit_names_a_mesh_scaled_in_the_slicer(ball_on_bed):
    z, lo, hi = _layers_of(ball_on_bed.vertices, ball_on_bed.faces)
    small = Mesh((ball_on_bed.vertices - [125, 105, 0]) / 60, ball_on_bed.faces, "ball.obj", True, [])
    msg = _fails(small, z, lo, hi)
    assert "mesh footprint 0.5 x 0.5 mm, extrusion 29.6 x 29.6 mm" in msg
    assert "scaled x59." in msg and "in the slicer" in msg


def test_check_fit_names_a_shifted_mesh(ball_on_bed):
    z, lo, hi = _layers_of(ball_on_bed.vertices, ball_on_bed.faces)
    msg = _fails(ball_on_bed, z, lo, hi, mode="explicit", offset=np.array([0.0, 4.0, 0.0]))
    assert "mesh footprint 30.0 x 30.0 mm centred at (125, 109)" in msg
    assert "extrusion 29.6 x 29.6 mm at (125, 105)" in msg
    assert "wrong offset" in msg
    msg = _fails(ball_on_bed, z, lo, hi, mode="explicit", offset=np.array([0.0, 0.0, 3.0]))
    assert "bottom z 3.0" in msg and "wrong offset" in msg


def test_check_fit_names_a_mesh_of_another_height(ball_on_bed):
    z, lo, hi = _layers_of(ball_on_bed.vertices, ball_on_bed.faces)
    flat = Mesh(ball_on_bed.vertices * [1, 1, 0.5], ball_on_bed.faces, "flat.stl", True, [])
    flat = place(flat, "none")
    with pytest.raises(MeshError, match=r"flat\.stl does not match part\.gcode: mesh height 15\.0 mm, extrusion 30\.0 mm"):
        check_fit(flat, z, lo, hi, tol=0.6, name="flat.stl", gcode_name="part.gcode")


def test_check_fit_without_layers():
    box = _box()
    placed = place(Mesh(box.vertices, box.faces, "b.stl", True, []), "none")
    with pytest.raises(MeshError, match=r"^p\.gcode: no object extrusion to compare b\.stl with"):
        check_fit(placed, np.array([]), np.empty((0, 2)), np.empty((0, 2)), name="b.stl", gcode_name="p.gcode")


# ----------------------------------------------------------------------------- a real slicer


def _gcode_object_layers(path):
    """Per-layer XY extents of object extrusion in a PrusaSlicer file (skirt, brim, custom excluded)."""
    skip = ("skirt", "brim", "custom", "wipe", "support")
    pos = {"X": 0.0, "Y": 0.0, "Z": 0.0, "E": 0.0}
    relative_e, role, layers = False, "", {}
    for line in open(path):
        if line.startswith(";TYPE:"):
            role = line[6:].strip().lower()
        words = line.split(";", 1)[0].split()
        if not words:
            continue
        if words[0] in ("M82", "M83"):
            relative_e = words[0] == "M83"
        elif words[0] == "G92":
            pos.update({w[0]: float(w[1:]) for w in words[1:] if w[0] in pos})
        elif words[0] in ("G0", "G1"):
            new = dict(pos)
            for w in words[1:]:
                if w[0] in new:
                    new[w[0]] = float(w[1:]) + (pos["E"] if w[0] == "E" and relative_e else 0.0)
            moved = (new["X"], new["Y"]) != (pos["X"], pos["Y"])
            if new["E"] > pos["E"] and moved and not any(s in role for s in skip):
                layers.setdefault(new["Z"], []).extend([(pos["X"], pos["Y"]), (new["X"], new["Y"])])
            pos = new
    z = np.array(sorted(layers))
    pts = [np.array(layers[k]) for k in z]
    return z, np.array([p.min(axis=0) for p in pts]), np.array([p.max(axis=0) for p in pts]), np.vstack(pts)


@pytest.mark.skipif(shutil.which("prusa-slicer") is None, reason="prusa-slicer not installed")
def test_check_fit_against_prusaslicer_output(tmp_path):
    cone = trimesh.creation.cone(radius=10, height=15, sections=64)
    cone.apply_translation([120, 100, 0])
    stl = tmp_path / "cone.stl"
    stl.write_bytes(cone.export(file_type="stl"))
    gcode = tmp_path / "cone.gcode"
    subprocess.run(["prusa-slicer", "--export-gcode", "--dont-arrange", "--skirts", "1", "--layer-height", "0.2",
                    "--output", str(gcode), str(stl)], check=True, capture_output=True, timeout=120)
    z, lo, hi, pts = _gcode_object_layers(gcode)
    assert len(z) > 50

    mesh, _ = load_mesh(stl)
    placed = place(mesh, "auto", object_xy=pts)
    np.testing.assert_allclose(placed.offset, [0, 0, 0], atol=0.3)  # --dont-arrange kept the frame
    check_fit(placed, z, lo, hi, tol=0.6, name="cone.stl", gcode_name="cone.gcode")
    check_fit(place(mesh, "none"), z, lo, hi, tol=0.6)

    with pytest.raises(MeshError, match=r"cone\.stl does not match cone\.gcode: mesh footprint 0\.79 x 0\.79 mm, "
                                        r"extrusion 19\.\d x 19\.\d mm.*inches \(x25\.4 fits\)"):
        check_fit(place(scaled(mesh, 1 / 25.4), "auto", object_xy=pts), z, lo, hi, tol=0.6,
                  name="cone.stl", gcode_name="cone.gcode")
    with pytest.raises(MeshError, match=r"wrong offset"):
        check_fit(place(mesh, "explicit", offset=np.array([2.0, 0, 0])), z, lo, hi, tol=0.6)


@pytest.mark.skipif(shutil.which("prusa-slicer") is None, reason="prusa-slicer not installed")
def test_prusaslicer_3mf_project_is_placed_by_its_build_transforms(tmp_path):
    cone = trimesh.creation.cone(radius=8, height=10, sections=48)
    stl = tmp_path / "cone.stl"
    stl.write_bytes(cone.export(file_type="stl"))
    project, gcode = tmp_path / "project.3mf", tmp_path / "project.gcode"
    for args in (["--export-3mf", "--center", "90,70", "--output", str(project), str(stl)],
                 ["--export-gcode", "--dont-arrange", "--output", str(gcode), str(project)]):
        subprocess.run(["prusa-slicer", *args], check=True, capture_output=True, timeout=120)
    z, lo, hi, _ = _gcode_object_layers(gcode)
    mesh, warnings = load_mesh(project)
    assert warnings == []
    assert [n for n, _ in mesh.objects] == ["cone.stl"]
    placed = place(mesh, "3mf")
    np.testing.assert_allclose((placed.bounds()[0, :2] + placed.bounds()[1, :2]) / 2, [90, 70], atol=1e-6)
    check_fit(placed, z, lo, hi, tol=0.6, name="project.3mf", gcode_name="project.gcode")


# ----------------------------------------------------------------------------- shared meshes


@pytest.mark.skipif(not os.path.exists(f"{SHARED}/kitten.obj"), reason="shared meshes absent")
def test_kitten_obj_with_normals_is_watertight_after_merging():
    mesh, warnings = load_mesh(f"{SHARED}/kitten.obj")
    assert warnings == []
    assert mesh.watertight
    assert mesh.vertices.shape == (14472, 3) and mesh.faces.shape == (28944, 3)
    up = rotate_y_up(mesh)
    size = np.ptp(up.vertices, axis=0)
    np.testing.assert_allclose(size, [0.6448, 0.5858, 0.9888], atol=1e-3)  # Y-up file: height was Y


@pytest.mark.skipif(not os.path.exists(f"{SHARED}/3DBenchy.3mf"), reason="shared meshes absent")
def test_benchy_3mf_loads_on_the_bed():
    mesh, warnings = load_mesh(f"{SHARED}/3DBenchy.3mf")
    assert mesh.watertight  # its 8 collapsed faces dropped; its zero-area slivers kept
    assert warnings == ["3DBenchy.3mf: dropped 8 degenerate faces"]
    assert [n for n, _ in mesh.objects] == ["3DBenchy"]
    placed = place(mesh, "3mf")
    np.testing.assert_allclose(placed.bounds(), [[-29.176, -15.502, 0], [30.825, 15.502, 48.0]], atol=1e-3)
