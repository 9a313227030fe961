"""Build the benchmark jobs into bench/out/ (gitignored): placed meshes and their G-code.

    .venv/bin/python bench/make_jobs.py            # both jobs
    .venv/bin/python bench/make_jobs.py kitten     # one job

Needs prusa-slicer (Debian package) and the meshes in /work/shared/meshes (or
$SUBLAYER_MESHES). Writes, per job, the exact mesh that was sliced (binary STL, in the
G-code's frame: mm, Z up, on z = 0, centred on the bed (125, 105)) and the G-code:

  kitten60.stl   the Kitten scan, Y-up OBJ rotated +90 deg about X ((x, y, z) -> (x, -z, y)),
                 scaled to 60 mm tall
    kitten60_h0.4_n0.6_prusa.gcode   paper-sized job: 0.6 nozzle, w 0.65, h 0.4: 150 layers,
                                     ~10^5 vertices after resampling at w (paper: 146 / 105,466)
    kitten60_h0.3_n0.4_prusa.gcode   finer, larger job: 0.4 nozzle, w 0.45, h 0.3: 200 layers
  benchy.stl     3DBenchy, already Z-up in mm, moved to the bed centre
    benchy_h0.3_n0.4_prusa.gcode     0.4 nozzle, w 0.45, h 0.3: 160 layers

Profiles: fixtures/profiles/prusa_base.ini + prusa_bench_n0.6_h0.4.ini or
prusa_bench_n0.4_h0.3.ini, sliced with --dont-arrange so the mesh and G-code frames agree.
Prints per job: triangles, lines, layers, extrusion length and the vertex count after
resampling every extruding segment to <= w.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out"
PROFILES = ROOT / "fixtures" / "profiles"
MESHES = Path(os.environ.get("SUBLAYER_MESHES", "/work/shared/meshes"))
BED_CENTER = (125.0, 105.0)

sys.path.insert(0, str(ROOT / "fixtures"))
from make_fixtures import _extrudes, _moves, layer_heights  # noqa: E402


def _load(path: Path) -> trimesh.Trimesh:
    # process=False then merge: OBJ normals would otherwise keep vertices split.
    m = trimesh.load(path, force="mesh", process=False)
    return trimesh.Trimesh(np.asarray(m.vertices, float), np.asarray(m.faces), process=True)


def place(mesh: trimesh.Trimesh, y_up: bool, height: float | None) -> trimesh.Trimesh:
    """Rotate Y-up to Z-up, scale to `height` mm tall, put on the bed centre at z = 0."""
    v = mesh.vertices.copy()
    if y_up:
        v = np.column_stack([v[:, 0], -v[:, 2], v[:, 1]])  # +90 deg about X
    if height is not None:
        v *= height / (v[:, 2].max() - v[:, 2].min())
    lo, hi = v.min(0), v.max(0)
    v += [BED_CENTER[0] - (lo[0] + hi[0]) / 2, BED_CENTER[1] - (lo[1] + hi[1]) / 2, -lo[2]]
    return trimesh.Trimesh(v, mesh.faces.copy(), process=False)


# name: source file, Y-up?, height in mm (None keeps it), placed-mesh stem, and the
# G-code variants as (file suffix, overlay profile, path width w in mm).
JOBS = {
    "kitten": ("kitten.obj", True, 60.0, "kitten60",
               (("h0.4_n0.6", "prusa_bench_n0.6_h0.4.ini", 0.65),
                ("h0.3_n0.4", "prusa_bench_n0.4_h0.3.ini", 0.45))),
    "benchy": ("3DBenchy.stl", False, None, "benchy",
               (("h0.3_n0.4", "prusa_bench_n0.4_h0.3.ini", 0.45),)),
}


def path_stats(text: str, w: float) -> tuple[float, int]:
    """Total extruded length (mm) and vertex count after resampling each segment to <= w."""
    x = y = z = 0.0
    length, verts = 0.0, 0
    prev_extruding = False
    for ax, de, _ in _moves(text):
        nx, ny, nz = float(ax.get("X", x)), float(ax.get("Y", y)), float(ax.get("Z", z))
        extruding = _extrudes(ax, de)
        if extruding:
            seg = math.hypot(nx - x, ny - y)
            length += seg
            verts += max(1, math.ceil(seg / w)) + (0 if prev_extruding else 1)
        prev_extruding = extruding
        x, y, z = nx, ny, nz
    return length, verts


def build(name: str) -> None:
    src, y_up, height, stem, variants = JOBS[name]
    mesh = place(_load(MESHES / src), y_up, height)
    OUT.mkdir(parents=True, exist_ok=True)
    stl = OUT / f"{stem}.stl"
    mesh.export(stl)
    ext = mesh.bounds[1] - mesh.bounds[0]
    print(f"{name}: {stl} {len(mesh.faces)} triangles, "
          f"{ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm, watertight={mesh.is_watertight}")
    for suffix, overlay, w in variants:
        gcode = OUT / f"{stem}_{suffix}_prusa.gcode"
        cmd = ["prusa-slicer", "--load", str(PROFILES / "prusa_base.ini"),
               "--load", str(PROFILES / overlay), "--dont-arrange",
               "--export-gcode", "-o", str(gcode), stl.name]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, cwd=OUT, capture_output=True, text=True)
        if res.returncode != 0:
            sys.exit(f"prusa-slicer failed on {stl}: {(res.stdout + res.stderr).strip()[-400:]}")
        dt = time.perf_counter() - t0
        text = gcode.read_text()
        length, verts = path_stats(text, w)
        print(f"{name}: {gcode} {text.count(chr(10))} lines, {len(layer_heights(text))} layers, "
              f"{length / 1000:.1f} m extruded, {verts} vertices after resampling at "
              f"w={w} mm (sliced in {dt:.1f} s)")


def main(argv: list[str]) -> int:
    names = argv or list(JOBS)
    for n in names:
        if n not in JOBS:
            sys.exit(f"unknown job {n!r}; known: {', '.join(JOBS)}")
        build(n)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
