"""Which mesh belongs to which G-code file.

Rules, first match wins:
1. the mesh the user chose for this file (stored in the file's metadata);
2. a mesh with the same base name in the same folder (wedge.gcode <- wedge.stl);
3. the objects the slicer labelled (M486 A"...", EXCLUDE_OBJECT_DEFINE NAME=..., "; printing
   object ...") when they name exactly one mesh in the folder;
4. a mesh whose base name starts the G-code's name followed by a separator, as slicers name
   their output (wedge_0.2mm_PLA_MK3S_12m.gcode <- wedge.stl); the longest such name wins.

Object names are found with a regular expression over the head of the file; the plugin does not
interpret G-code.
"""
from __future__ import annotations

import re
from typing import Iterable, List, Optional, Sequence

MESH_EXTENSIONS = ("stl", "obj", "3mf", "ply")
GCODE_EXTENSIONS = ("gcode", "gco", "g")
# Written as the first line of every file the plugin produces; read back to never process twice.
MARKER = b"; sublayer-processed"

_HEAD_BYTES = 2 * 1024 * 1024  # object labels sit in the header and the first layer
_OBJECT_PATTERNS = [
    re.compile(rb'^[ \t]*M486\b[^;\n]*?\bA"?([^"\n;]+?)"?[ \t]*(?:;|$)', re.M),
    re.compile(rb"^[ \t]*EXCLUDE_OBJECT_DEFINE\b[^\n]*?\bNAME=(\"[^\"]+\"|'[^']+'|\S+)", re.M),
    re.compile(rb"^;[ \t]*printing object[ \t]+([^\n]+?)[ \t]*$", re.M),
]
# Slicers append the instance to the object's name: "wedge.stl id:0 copy 0", "wedge.stl_id_0_copy_0".
_INSTANCE_SUFFIX = re.compile(r"[ _]id[:_]\d+[ _]copy[ _]\d+$", re.I)
# Parts of one model file keep its name with a counter: "two_wedges.stl_2" is in two_wedges.stl.
_PART_OF_FILE = re.compile(r"^(.+?\.(?:stl|obj|3mf|ply))[ _]\d+$", re.I)
_SEPARATORS = "_-. "


def extension(name: str) -> str:
    return name.rpartition(".")[2].lower() if "." in name else ""


def is_mesh(name: str) -> bool:
    return extension(name) in MESH_EXTENSIONS


def is_gcode(name: str) -> bool:
    return extension(name) in GCODE_EXTENSIONS


def stem(name: str) -> str:
    base = name.rpartition("/")[2]
    return base.rpartition(".")[0] if "." in base else base


def _normal(name: str) -> str:
    """Compare names the way a user would: case, spaces and punctuation do not matter."""
    return re.sub(r"[^0-9a-z]+", "_", name.lower()).strip("_")


def read_head(path: str, size: int = _HEAD_BYTES) -> bytes:
    with open(path, "rb") as f:
        return f.read(size)


def is_processed(head: bytes) -> bool:
    """True when the file starts with the plugin's marker (checked on the first kilobytes)."""
    return MARKER in head[:8192]


def object_names(head: bytes) -> List[str]:
    """Object names the slicer wrote, without instance suffixes, in order of first appearance."""
    found: List[str] = []
    for pattern in _OBJECT_PATTERNS:
        for match in pattern.finditer(head):
            raw = match.group(1).decode("utf-8", "replace").strip().strip("\"'")
            name = _INSTANCE_SUFFIX.sub("", raw).strip()
            name = _PART_OF_FILE.sub(r"\1", name)
            if name and name not in found:
                found.append(name)
    return found


def _same_folder(gcode_path: str, meshes: Iterable[str]) -> List[str]:
    folder = gcode_path.rpartition("/")[0]
    return [m for m in meshes if m.rpartition("/")[0] == folder and is_mesh(m)]


def _by_objects(names: Sequence[str], meshes: Sequence[str]) -> Optional[str]:
    wanted = set()
    for name in names:
        wanted.add(_normal(name))
        if is_mesh(name):
            wanted.add(_normal(stem(name)))
    hits = {m for m in meshes if _normal(stem(m)) in wanted or _normal(m.rpartition("/")[2]) in wanted}
    return hits.pop() if len(hits) == 1 else None


def _by_prefix(gcode_stem: str, meshes: Sequence[str]) -> Optional[str]:
    best = None
    lowered = gcode_stem.lower()
    for mesh in meshes:
        s = stem(mesh).lower()
        if len(lowered) > len(s) and lowered.startswith(s) and lowered[len(s)] in _SEPARATORS:
            if best is None or len(s) > len(stem(best)):
                best = mesh
    return best


def find_mesh(
    gcode_path: str,
    meshes: Iterable[str],
    names: Sequence[str] = (),
    chosen: Optional[str] = None,
) -> Optional[str]:
    """The mesh (a storage path out of `meshes`) that belongs to `gcode_path`, or None.

    `names` are the object names from object_names(); `chosen` a mesh the user picked.
    """
    meshes = list(meshes)
    if chosen:
        return chosen if chosen in meshes else None
    local = _same_folder(gcode_path, meshes)
    gcode_stem = stem(gcode_path)
    exact = [m for m in local if stem(m) == gcode_stem]
    if not exact:
        exact = [m for m in local if stem(m).lower() == gcode_stem.lower()]
    if exact:
        # Several formats of one model: prefer the order of MESH_EXTENSIONS (STL first).
        return sorted(exact, key=lambda m: MESH_EXTENSIONS.index(extension(m)))[0]
    if names:
        hit = _by_objects(names, local)
        if hit:
            return hit
    return _by_prefix(gcode_stem, local)


def gcodes_for_mesh(mesh_path: str, gcodes: Iterable[str], meshes: Iterable[str]) -> List[str]:
    """G-code files in the mesh's folder that rules 2 and 4 pair with this mesh (cheap: no file reads)."""
    meshes = list(meshes)
    folder = mesh_path.rpartition("/")[0]
    return [
        g
        for g in gcodes
        if g.rpartition("/")[0] == folder and find_mesh(g, meshes) == mesh_path
    ]
