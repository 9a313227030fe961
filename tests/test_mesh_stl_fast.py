"""The direct binary-STL reader gives what trimesh's loader gives."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sublayer.core import mesh as mesh_mod

MESHES = sorted((Path(__file__).resolve().parent.parent / "fixtures" / "meshes").glob("*.stl"))


@pytest.mark.parametrize("path", MESHES, ids=lambda p: p.name)
def test_binary_stl_fast_path_equals_trimesh(path):
    data = path.read_bytes()
    fast = mesh_mod._binary_stl(data)
    assert fast is not None
    scene, _ = mesh_mod._read_scene(path.name, "stl", str(path), data)
    v, f, _ = mesh_mod._flatten(scene, path.name)
    a = mesh_mod._merge_by_position(*fast)
    b = mesh_mod._merge_by_position(v, f)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_ascii_stl_is_not_taken_for_binary(tmp_path):
    text = "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid t\n"
    assert mesh_mod._binary_stl(text.encode()) is None
    p = tmp_path / "t.stl"
    p.write_text(text)
    m, _ = mesh_mod.load_mesh(p)
    assert len(m.faces) == 1


def test_truncated_binary_stl_is_an_error(tmp_path):
    data = (MESHES[0]).read_bytes()[:-7]
    p = tmp_path / "cut.stl"
    p.write_bytes(data)
    with pytest.raises(mesh_mod.MeshError, match="cut.stl"):
        mesh_mod.load_mesh(p)
