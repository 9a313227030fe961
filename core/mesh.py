"""Load the mesh a G-code was sliced from and put it in the G-code's frame.

Three steps, each a function of its inputs:

* ``load_mesh`` reads STL (ASCII or binary), OBJ, PLY or 3MF through trimesh, flattens scenes
  with their transforms, merges vertices by position and drops collapsed faces. The result is a
  plain ``Mesh`` of numpy arrays.
* ``place`` moves it onto the bed the way the slicer did (``auto``: XY centre onto the centre of
  the object's extrusion, bottom onto the bed), or as given, or by an explicit offset, or by a
  3MF project's own build transforms.
* ``check_fit`` compares the placed mesh with the per-layer extents of the object's extrusion and
  refuses a mesh that is not the one that was sliced, naming the likely cause (units, Y-up,
  offset). Anti-aliasing against the wrong mesh would move every vertex for nothing; refusing is
  the safe answer.

Why vertices are merged by position only: OBJ files with ``vn`` normals repeat a position once
per normal, which leaves a closed mesh looking open. Why only faces with a repeated vertex are
dropped and zero-area slivers are kept: slivers close T-junctions (3DBenchy has 19); dropping
them opens the mesh, dropping the collapsed ones makes it watertight.
"""
from __future__ import annotations

import io
import math
import os
import zipfile
from dataclasses import dataclass, field

import numpy as np

from .errors import SublayerError
from .spatial import ranges

__all__ = [
    "MeshError",
    "Mesh",
    "Placed",
    "load_mesh",
    "parse_transform",
    "place",
    "check_fit",
    "section_extents",
    "rotate_y_up",
    "scaled",
    "FORMATS",
]

FORMATS = ("stl", "obj", "ply", "3mf")
MODES = ("auto", "none", "explicit", "3mf")

# 3MF declares its unit (core spec 1.x, attribute model@unit); everything here works in mm.
_3MF_UNIT_MM = {
    "micron": 0.001,
    "millimeter": 1.0,
    "millimeters": 1.0,
    "centimeter": 10.0,
    "inch": 25.4,
    "foot": 304.8,
    "meter": 1000.0,
}

# Uploads come from the network: refuse a 3MF whose parts unpack to more than this (zip bomb).
_3MF_MAX_UNPACKED = 512 * 1024 * 1024
# Where slicers keep object names that the 3MF core model leaves out (PrusaSlicer; Orca/Bambu).
_3MF_NAME_CONFIGS = ("metadata/slic3r_pe_model.config", "metadata/model_settings.config")

# A correct mesh can still differ from the extrusion on a few layers (tips the slicer drops,
# tiny features below the minimum width); more than this fraction of layers off is a mismatch.
_BAD_LAYER_FRACTION = 0.1
# Scale factors users get wrong, and what the mesh would then be in.
_UNIT_HINTS = (
    (1000.0, "metres"),
    (25.4, "inches"),
    (10.0, "centimetres"),
    (0.1, "tenths of a millimetre"),
    (1 / 25.4, "inches scaled twice"),
    (0.001, "micrometres"),
)
# Bound on (edge, layer) pairs held at once in section_extents (about 100 MB of temporaries).
_PAIR_CHUNK = 2_000_000


class MeshError(SublayerError):
    """A mesh that cannot be used; the message is one line naming the file."""


@dataclass(frozen=True, eq=False)
class Mesh:
    vertices: np.ndarray  # (V,3) float64, file units as given (3MF: converted to mm)
    faces: np.ndarray  # (F,3) int64
    name: str  # file name it came from
    watertight: bool
    objects: list = field(default_factory=list)  # 3MF: [(name, 4x4 build transform, mm)]; [] otherwise


@dataclass(frozen=True, eq=False)
class Placed:
    vertices: np.ndarray  # (V,3) bed coordinates, mm
    faces: np.ndarray  # (F,3) int64
    offset: np.ndarray  # (3,) translation applied (after any 3MF build transforms)
    mode: str  # "auto" | "none" | "explicit" | "3mf"

    def bounds(self) -> np.ndarray:
        """(2,3): min and max corner of the placed mesh."""
        return np.array([self.vertices.min(axis=0), self.vertices.max(axis=0)])


# ----------------------------------------------------------------------------- loading


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 160 else text[:157] + "..."


def _suffix(path: str) -> str:
    return os.path.splitext(path)[1].lower().lstrip(".")


_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])


def _binary_stl(data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices (3F,3) and faces of a binary STL, or None when the bytes are not one (ASCII)."""
    if len(data) < 84:
        return None
    count = int(np.frombuffer(data, "<u4", 1, 80)[0])
    if count == 0 or len(data) != 84 + 50 * count:
        return None
    rec = np.frombuffer(data, _STL_RECORD, count, 84)
    vertices = rec["v"].reshape(-1, 3).astype(np.float64)
    return vertices, np.arange(3 * count, dtype=np.int64).reshape(-1, 3)


def _read_bytes(display: str, path: str, data: bytes | None) -> bytes:
    """The file's bytes (or the upload's); a missing, unreadable or empty file is a MeshError."""
    if data is None:
        if not os.path.isfile(path):
            raise MeshError(f"{display}: no such file")
        try:
            with open(path, "rb") as fh:
                data = fh.read()
        except OSError as exc:
            raise MeshError(f"{display}: cannot read: {exc.strerror or exc}") from None
    if len(data) == 0:
        raise MeshError(f"{display}: file is empty")
    return data


def _read_scene(display: str, fmt: str, path: str, data: bytes | None):
    """(trimesh scene, raw bytes) from a file or bytes; every failure is a MeshError naming the file."""
    import trimesh  # deferred: importing trimesh costs ~0.3 s, the CLI's --help should not pay it

    data = _read_bytes(display, path, data)
    if fmt == "3mf":
        _check_zip_size(display, data)
    try:
        return trimesh.load_scene(io.BytesIO(data), file_type=fmt, process=False), data
    except Exception as exc:  # trimesh's loaders raise anything from KeyError to BadZipFile
        raise MeshError(f"{display}: not a readable {fmt.upper()} file ({_one_line(exc)})") from None


def _check_zip_size(display: str, data: bytes) -> None:
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            unpacked = sum(info.file_size for info in z.infolist())
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise MeshError(f"{display}: not a readable 3MF file ({_one_line(exc)})") from None
    if unpacked > _3MF_MAX_UNPACKED:
        raise MeshError(
            f"{display}: 3MF unpacks to {unpacked / 2**20:.0f} MiB, more than the "
            f"{_3MF_MAX_UNPACKED / 2**20:.0f} MiB allowed"
        )


def _slicer_object_names(data: bytes) -> dict[str, str]:
    """{3MF object id: name} from a slicer's config part; {} when there is none or it is unreadable."""
    try:
        from lxml import etree

        with zipfile.ZipFile(io.BytesIO(data)) as z:
            parts = {info.filename.lower(): info.filename for info in z.infolist()}
            names: dict[str, str] = {}
            for wanted in _3MF_NAME_CONFIGS:
                if wanted not in parts:
                    continue
                parser = etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False)
                root = etree.fromstring(z.read(parts[wanted]), parser=parser)
                for obj in root.iter("object"):
                    for meta in obj.iter("metadata"):
                        if meta.get("key") == "name" and meta.get("value") and obj.get("id"):
                            names.setdefault(obj.get("id"), meta.get("value"))
                            break
            return names
    except Exception:  # names are a courtesy for reports; a broken config part must not stop a load
        return {}


def _flatten(scene, display: str) -> tuple[np.ndarray, np.ndarray, list]:
    """Concatenate every mesh instance of the scene with its world transform applied."""
    import trimesh

    verts, faces, nodes = [], [], []
    count = 0
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        v = np.asarray(geom.vertices, dtype=np.float64)
        v = v @ transform[:3, :3].T + transform[:3, 3]
        f = np.asarray(geom.faces, dtype=np.int64)
        if np.linalg.det(transform[:3, :3]) < 0:  # a mirrored instance: keep normals pointing out
            f = f[:, ::-1]
        verts.append(v)
        faces.append(f + count)
        nodes.append((str(node), np.array(transform, dtype=np.float64)))
        count += len(v)
    if not verts:
        kinds = sorted({type(g).__name__ for g in scene.geometry.values()})
        if kinds:
            raise MeshError(f"{display}: has no faces (only {', '.join(kinds)})")
        raise MeshError(f"{display}: not a mesh (no geometry found)")
    return np.vstack(verts), np.vstack(faces), nodes


def _merge_by_position(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge identical positions, drop faces that collapse to a repeated vertex, drop unused vertices."""
    # lexsort + neighbour compare: np.unique(axis=0) is ~10x slower on 675k STL corners
    order = np.lexsort(vertices.T[::-1])
    ordered = vertices[order]
    first = np.r_[True, np.any(ordered[1:] != ordered[:-1], axis=1)]
    inverse = np.empty(len(vertices), dtype=np.int64)
    inverse[order] = np.cumsum(first) - 1
    unique = ordered[first]
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    f = f[keep]
    used = np.zeros(len(unique), dtype=bool)
    used[f.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return unique[used], remap[f].astype(np.int64)


def _edge_counts(faces: np.ndarray) -> tuple[int, int]:
    """(open edges, non-manifold edges): undirected edges used by 1 face, and by more than 2."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    n = int(edges.max()) + 1 if len(edges) else 1
    _, counts = np.unique(edges[:, 0] * n + edges[:, 1], return_counts=True)
    return int(np.count_nonzero(counts == 1)), int(np.count_nonzero(counts > 2))


def load_mesh(path: str | os.PathLike, data: bytes | None = None) -> tuple[Mesh, list[str]]:
    """Read STL (ASCII/binary), OBJ, PLY or 3MF; with ``data``, read those bytes as the type of
    ``path``'s suffix (HTTP uploads). Scenes are concatenated with their transforms applied.

    Returns (mesh, warnings). 3MF coordinates are converted to mm from the file's declared unit
    and ``Mesh.objects`` lists each build item (name, 4x4 transform in mm) so callers can report
    them. Raises MeshError for a missing file, unknown format, not a mesh, empty file, no faces.
    """
    spath = os.fspath(path)
    name = os.path.basename(spath) or spath
    fmt = _suffix(spath)
    if fmt not in FORMATS:
        raise MeshError(
            f"{name}: unknown mesh format {('.' + fmt) if fmt else '(no suffix)'}; "
            f"expected one of {', '.join('.' + f for f in FORMATS)}"
        )
    if fmt == "stl":
        raw = _read_bytes(name if data is not None else spath, spath, data)
        fast = _binary_stl(raw)
    else:
        fast = None
    if fast is not None:
        # A binary STL is a flat array of triangles: reading it directly avoids trimesh's import
        # and its temporaries (the difference between fitting a Pi Zero's memory or not).
        vertices, faces = fast
        scene, nodes = None, []
    else:
        scene, raw = _read_scene(name if data is not None else spath, fmt, spath, data)
        vertices, faces, nodes = _flatten(scene, name)
    warnings: list[str] = []

    objects: list = []
    if fmt == "3mf":
        unit = str(scene.metadata.get("units", "millimeter")).lower()
        scale = _3MF_UNIT_MM.get(unit)
        if scale is None:
            warnings.append(f"{name}: unknown 3MF unit {unit!r}; taking millimetres")
            scale = 1.0
        elif scale != 1.0:
            warnings.append(f"{name}: 3MF unit is {unit}; converted to mm (x{scale:g})")
        vertices = vertices * scale
        # trimesh names a build item by the object's name attribute, else by its id; slicers
        # keep the name the user sees in their own config part
        slicer_names = _slicer_object_names(raw)
        for node_name, tf in nodes:
            node_name = slicer_names.get(node_name, node_name)
            tf = tf.copy()
            tf[:3, 3] *= scale
            objects.append((node_name, tf))

    if not np.all(np.isfinite(vertices)):
        raise MeshError(f"{name}: has non-finite vertex coordinates")
    n_faces_in = len(faces)
    vertices, faces = _merge_by_position(vertices, faces)
    if len(faces) == 0:
        raise MeshError(f"{name}: has no faces (all {n_faces_in} are degenerate)")
    if len(faces) < n_faces_in:
        warnings.append(f"{name}: dropped {n_faces_in - len(faces)} degenerate faces")

    open_edges, non_manifold = _edge_counts(faces)
    watertight = open_edges == 0 and non_manifold == 0
    if not watertight:
        what = []
        if open_edges:
            what.append(f"{open_edges} open edges")
        if non_manifold:
            what.append(f"{non_manifold} non-manifold edges")
        warnings.append(f"{name}: mesh is not watertight ({', '.join(what)}); continuing")
    return Mesh(vertices, faces, name, watertight, objects), warnings


def rotate_y_up(mesh: Mesh) -> Mesh:
    """The mesh turned from Y-up to Z-up: (x, y, z) -> (x, -z, y), +90 degrees about X."""
    rot = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    tf = np.eye(4)
    tf[:3, :3] = rot
    objects = [(n, tf @ t) for n, t in mesh.objects]
    return Mesh(mesh.vertices @ rot.T, mesh.faces, mesh.name, mesh.watertight, objects)


def scaled(mesh: Mesh, factor: float) -> Mesh:
    """The mesh scaled about the origin (e.g. x1000 for a mesh in metres)."""
    if not (math.isfinite(factor) and factor > 0):
        raise MeshError(f"{mesh.name}: scale factor must be a positive number, got {factor!r}")
    objects = []
    for n, t in mesh.objects:
        t = t.copy()
        t[:3, 3] *= factor
        objects.append((n, t))
    return Mesh(mesh.vertices * factor, mesh.faces, mesh.name, mesh.watertight, objects)


# ----------------------------------------------------------------------------- placement


def parse_transform(text: str, option: str = "transform") -> tuple[str, np.ndarray | None]:
    """'auto' | 'none' | '3mf' | 'x,y,z' (mm) -> (mode, offset or None).

    Bad text raises MeshError naming ``option`` (the CLI flag or config key the text came from).
    """
    s = str(text).strip().lower()
    if s in ("auto", "none", "3mf"):
        return s, None
    parts = [p.strip() for p in s.split(",")]
    if len(parts) == 3:
        try:
            offset = np.array([float(p) for p in parts], dtype=np.float64)
        except ValueError:
            offset = None
        if offset is not None and np.all(np.isfinite(offset)):
            return "explicit", offset
    raise MeshError(f"{option}: expected auto, none, 3mf or x,y,z in mm, got {text!r}")


def place(
    mesh: Mesh,
    mode: str,
    object_xy: np.ndarray | None = None,
    offset: np.ndarray | None = None,
    bed_z: float = 0.0,
) -> Placed:
    """Put the mesh in bed coordinates.

    auto: centre of the mesh's XY bbox onto the centre of ``object_xy``'s XY bbox ((n,2) XY of the
    object's extrusion, skirt/brim/purge excluded by the caller), lowest point onto ``bed_z``.
    none: as is. explicit: add ``offset``. 3mf: the file's build placement as is (a slicer's 3MF
    project is already in bed coordinates; load_mesh applied the build transforms).
    """
    v = mesh.vertices
    if mode == "auto":
        pts = None if object_xy is None else np.asarray(object_xy, dtype=np.float64).reshape(-1, 2)
        if pts is None or len(pts) == 0 or not np.all(np.isfinite(pts)):
            raise MeshError(f"{mesh.name}: auto placement needs the object's extrusion, and the G-code has none")
        lo, hi = v.min(axis=0), v.max(axis=0)
        target = (pts.min(axis=0) + pts.max(axis=0)) / 2
        shift = np.array([*(target - (lo[:2] + hi[:2]) / 2), bed_z - lo[2]])
    elif mode == "none":
        shift = np.zeros(3)
    elif mode == "explicit":
        if offset is None or np.shape(offset) != (3,) or not np.all(np.isfinite(offset)):
            raise MeshError(f"{mesh.name}: explicit placement needs an offset x,y,z in mm")
        shift = np.asarray(offset, dtype=np.float64)
    elif mode == "3mf":
        if not mesh.objects:
            raise MeshError(f"{mesh.name}: placement 3mf needs a 3MF file with build items")
        shift = np.zeros(3)
    else:
        raise MeshError(f"{mesh.name}: unknown placement {mode!r}; expected one of {', '.join(MODES)}")
    return Placed(v + shift, mesh.faces, shift, mode)


# ----------------------------------------------------------------------------- fit check


def section_extents(vertices: np.ndarray, faces: np.ndarray, zs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """XY bounding box of the mesh's cross-section at each height in ``zs``.

    Returns (lo (L,2), hi (L,2)); NaN where the plane misses the mesh. The section's extreme
    points lie where edges cross the plane, so it is enough to intersect every edge with every
    plane inside its z range: for each edge the range of planes is two searchsorted calls, and
    the (edge, plane) pairs are expanded and reduced per plane with minimum/maximum.reduceat.
    """
    zs = np.asarray(zs, dtype=np.float64).reshape(-1)
    n_layers = len(zs)
    lo = np.full((n_layers, 2), np.inf)
    hi = np.full((n_layers, 2), -np.inf)
    order = np.argsort(zs, kind="stable")
    zsorted = zs[order]

    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    a, b = vertices[e[:, 0]], vertices[e[:, 1]]
    swap = a[:, 2] > b[:, 2]  # orient each edge upwards
    a, b = np.where(swap[:, None], b, a), np.where(swap[:, None], a, b)
    # closed range [za, zb]: a plane through a vertex, or exactly on a flat top, still cuts
    first = np.searchsorted(zsorted, a[:, 2], side="left")
    count = np.searchsorted(zsorted, b[:, 2], side="right") - first
    hit = count > 0
    a, b, first, count = a[hit], b[hit], first[hit], count[hit]
    ends = np.cumsum(count)

    start = 0
    while start < len(count):
        base = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, base + _PAIR_CHUNK, side="right")), start + 1)
        c = count[start:stop]
        edge = np.repeat(np.arange(start, stop), c)
        within = ranges(0, c)
        layer = first[edge] + within  # index into zsorted
        pa, pb = a[edge], b[edge]
        dz = pb[:, 2] - pa[:, 2]
        t = np.divide(zsorted[layer] - pa[:, 2], dz, out=np.zeros_like(dz), where=dz > 0)
        xy = pa[:, :2] + t[:, None] * (pb[:, :2] - pa[:, :2])
        by_layer = np.argsort(layer, kind="stable")
        layer, xy = layer[by_layer], xy[by_layer]
        cuts = np.flatnonzero(np.r_[True, layer[1:] != layer[:-1]])
        rows = order[layer[cuts]]
        lo[rows] = np.minimum(lo[rows], np.minimum.reduceat(xy, cuts, axis=0))
        hi[rows] = np.maximum(hi[rows], np.maximum.reduceat(xy, cuts, axis=0))
        start = stop

    empty = ~np.isfinite(lo[:, 0])
    lo[empty] = np.nan
    hi[empty] = np.nan
    return lo, hi


def _fmt(v: float) -> str:
    """A size the way a person reads it: 58.1, 0.645, 645."""
    a = abs(v)
    if a >= 100:
        return f"{v:.0f}"
    if a >= 1 or a == 0:
        return f"{v:.1f}"
    return f"{v:.2g}"


def _size(sx: float, sy: float) -> str:
    return f"{_fmt(sx)} x {_fmt(sy)} mm"


def _diagnose(mesh_size: np.ndarray, ext_size: np.ndarray, size_tol: np.ndarray) -> str:
    """Why the sizes differ: the first scale/orientation that makes the mesh fit, else a guess."""
    sx, sy, sz = mesh_size
    orientations = (
        ("", np.array([sx, sy, sz])),
        ("Y-up", np.array([sx, sz, sy])),
        ("rotated 90 degrees about Z", np.array([sy, sx, sz])),
        ("Y-up and rotated 90 degrees about Z", np.array([sz, sx, sy])),
    )
    for factor, unit in ((1.0, ""),) + _UNIT_HINTS:
        for turn, size in orientations:
            if factor == 1.0 and not turn:
                continue
            scaled_size = size * factor
            if np.all(np.abs(scaled_size - ext_size) <= size_tol + 0.03 * ext_size):
                causes = []
                if unit:
                    causes.append(f"in {unit} (x{factor:g} fits)")
                if turn:
                    causes.append(turn)
                fix = []
                if turn.startswith("Y-up"):
                    fix.append("rotate it to Z-up")
                if unit:
                    fix.append(f"scale it x{factor:g}")
                return "the mesh looks " + " and ".join(causes) + ("; " + " and ".join(fix) if fix else "")
    # no unit fits: perhaps scaled in the slicer by some factor, the same on every axis
    for turn, size in orientations:
        factor = float(np.median(ext_size / np.maximum(size, 1e-12)))
        if np.all(np.abs(size * factor - ext_size) <= size_tol + 0.03 * ext_size):
            turned = f"{turn} and " if turn else ""
            return f"the mesh looks {turned}scaled x{factor:.3g} in the slicer; export the mesh the slicer printed"
    if abs(sz - ext_size[2]) <= size_tol[2] and np.all(ext_size[:2] >= mesh_size[:2] - size_tol[:2]):
        # The right height and at least the mesh's footprint: something printed beside it.
        return ("the extrusion is wider than the mesh at its height: a wipe tower, a draft shield or "
                "another object? Without the slicer's comments (role labels) they cannot be told "
                "apart; give the file with its comments")
    ratio = float(np.max(ext_size[:2]) / max(float(np.max(mesh_size[:2])), 1e-12))
    if ratio > 5:
        return "is the mesh in metres or Y-up?"
    if ratio < 0.2:
        return "is the mesh in micrometres, or not the sliced one?"
    return "is it the mesh that was sliced, at the slicer's scale and orientation?"


def check_fit(
    placed: Placed,
    layers_z: np.ndarray,
    layers_xy_min: np.ndarray,
    layers_xy_max: np.ndarray,
    tol: float = 1.0,
    name: str = "mesh",
    gcode_name: str = "gcode",
    partial: bool = False,
) -> None:
    """Refuse a placed mesh that is not the one the G-code was sliced from.

    partial=True: the layers are only the first few of a print still arriving (the live
    daemon), so only the per-layer sections are compared, not the whole object's size.

    layers_z (L,): layer top z; layers_xy_min/max (L,2): XY extents of that layer's object
    extrusion (perimeters included; skirt, brim, support, wipe tower excluded). ``tol`` (mm) is
    the allowed difference per side, the caller folding half an extrusion width into it.

    Checks, in order: the overall footprint and height (two layers, or a layer plus ``tol``, of
    slack: slicers drop tips narrower than a bead), the position,
    then each layer's mesh section taken at mid-layer (where slicers cut) against that layer's
    extents; more than 10% of layers off is a mismatch. Raises MeshError, one line naming both
    sizes and the likely cause (units, Y-up, offset).
    """
    z = np.asarray(layers_z, dtype=np.float64).reshape(-1)
    emin = np.asarray(layers_xy_min, dtype=np.float64).reshape(-1, 2)
    emax = np.asarray(layers_xy_max, dtype=np.float64).reshape(-1, 2)
    if not (len(z) == len(emin) == len(emax)):
        raise ValueError(f"check_fit: {len(z)} layer heights but {len(emin)}/{len(emax)} extents")
    ok = np.isfinite(z) & np.all(np.isfinite(emin), axis=1) & np.all(np.isfinite(emax), axis=1)
    z, emin, emax = z[ok], emin[ok], emax[ok]
    if len(z) == 0:
        raise MeshError(f"{gcode_name}: no object extrusion to compare {name} with")
    order = np.argsort(z, kind="stable")
    z, emin, emax = z[order], emin[order], emax[order]

    # layer heights: the first layer sits on the bed at z = 0 (every slicer's frame)
    h = np.diff(z, prepend=0.0)
    if partial and len(z) > 1:
        h[0] = h[1]
    nominal = float(np.median(h[1:])) if len(z) > 1 else float(z[0])
    if not nominal > 0:
        nominal = 0.2
    h = np.where(h > 0, h, nominal)
    z_bottom = z[0] - h[0]
    # a layer of rounding either way, plus tips narrower than a bead that the slicer drops
    height_tol = max(2.0 * max(nominal, float(h[-1])), float(h[-1]) + tol)

    lo3, hi3 = placed.bounds()
    mesh_size = hi3 - lo3
    ext_lo, ext_hi = emin.min(axis=0), emax.max(axis=0)
    ext_size = np.array([*(ext_hi - ext_lo), z[-1] - z_bottom])
    # extrusion extents are bead centre lines: each side may be in by up to tol
    size_tol = np.array([2 * tol, 2 * tol, height_tol])
    mesh_fp, ext_fp = _size(*mesh_size[:2]), _size(*ext_size[:2])
    head = f"{name} does not match {gcode_name}:"

    if not partial and np.any(np.abs(mesh_size - ext_size) > size_tol):
        cause = _diagnose(mesh_size, ext_size, size_tol)
        if np.all(np.abs(mesh_size[:2] - ext_size[:2]) <= size_tol[:2]):
            raise MeshError(
                f"{head} mesh height {_fmt(mesh_size[2])} mm, extrusion {_fmt(ext_size[2])} mm "
                f"(footprint {mesh_fp} vs {ext_fp}; {cause})"
            )
        raise MeshError(
            f"{head} mesh footprint {mesh_fp}, extrusion {ext_fp}; "
            f"height {_fmt(mesh_size[2])} vs {_fmt(ext_size[2])} mm ({cause})"
        )

    mesh_c = np.array([*(lo3[:2] + hi3[:2]) / 2, lo3[2]])
    ext_c = np.array([*(ext_lo + ext_hi) / 2, z_bottom])
    if not partial and np.any(np.abs(mesh_c - ext_c) > np.array([tol, tol, height_tol])):
        d = mesh_c - ext_c
        raise MeshError(
            f"{head} mesh footprint {mesh_fp} centred at ({_fmt(mesh_c[0])}, {_fmt(mesh_c[1])}) "
            f"bottom z {_fmt(mesh_c[2])}, extrusion {ext_fp} at ({_fmt(ext_c[0])}, {_fmt(ext_c[1])}) "
            f"bottom z {_fmt(ext_c[2])} (wrong offset: off by {_fmt(d[0])}, {_fmt(d[1])}, {_fmt(d[2])} mm; "
            f"try placement auto)"
        )

    slo, shi = section_extents(placed.vertices, placed.faces, z - h / 2)
    dev = np.maximum(np.abs(slo - emin), np.abs(shi - emax)).max(axis=1)
    dev = np.where(np.isfinite(dev), dev, np.inf)  # plane missed the mesh: no section at all
    bad = dev > tol
    if np.count_nonzero(bad) > _BAD_LAYER_FRACTION * len(z):
        i = int(np.argmax(dev))  # the worst layer; a layer the mesh misses entirely counts as worst
        ext_here = _size(*(emax[i] - emin[i]))
        if np.isfinite(slo[i, 0]):
            sec = _size(*(shi[i] - slo[i]))
            where = f"mesh section {sec} from ({_fmt(slo[i, 0])}, {_fmt(slo[i, 1])})"
        else:
            where = "no mesh section"
        raise MeshError(
            f"{head} at layer z {z[i]:.2f} {where}, extrusion {ext_here} from "
            f"({_fmt(emin[i, 0])}, {_fmt(emin[i, 1])}); {np.count_nonzero(bad)} of {len(z)} layers "
            f"differ by more than {tol:g} mm (mesh footprint {mesh_fp}, extrusion {ext_fp})"
        )
