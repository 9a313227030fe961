"""Benchmark the vertical ray caster, numpy vs embree, on queries laid out like a real job.

Per mesh: layers at 0.3 mm; per layer the query points are the slice contour (mid-layer plane,
resampled to <= 0.8 mm, the nozzle width) plus a grid inside the slice, both rounded to
0.001 mm as G-code is, queried at the layer's
top z with a window of +-0.3 mm, one call per layer. Each (mesh, backend) runs in its own
subprocess pinned to one core (sched_setaffinity to CPU 0, OMP/TBB threads 1), so peak RSS
(VmHWM) belongs to that backend alone. CPU time is the figure to compare on a shared machine.

    .venv/bin/python bench/bench_raycast.py            # both meshes, both backends
    .venv/bin/python bench/bench_raycast.py --quick    # kitten only
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

MESHES = Path(os.environ.get("SUBLAYER_MESHES", "/work/shared/meshes"))
LAYER = 0.3  # mm
WINDOW = 0.3  # mm, dz in [-WINDOW, +WINDOW]
SPACING = 0.8  # mm, contour resampling (nozzle width)
GRID = {"kitten": 1.6, "benchy": 1.6}  # mm, spacing of the grid points inside the slice
REPEATS = 3


def load(name: str) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    if name == "kitten":
        m = trimesh.load(MESHES / "kitten.obj", force="mesh", process=False)
        v = np.asarray(m.vertices, dtype=np.float64)
        v = np.column_stack([v[:, 0], -v[:, 2], v[:, 1]])  # Y-up -> Z-up
        v *= 60.0 / np.ptp(v[:, 2])
    else:
        m = trimesh.load(MESHES / "3DBenchy.stl", force="mesh")
        v = np.asarray(m.vertices, dtype=np.float64)
    v = v - [0.0, 0.0, v[:, 2].min()]
    mesh = trimesh.Trimesh(v, np.asarray(m.faces), process=True)  # merge duplicate vertices
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def inside(points: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Even-odd test of 2D points against closed contours given as segments (S, 2, 2)."""
    a, b = seg[:, 0], seg[:, 1]
    py = points[:, 1:2]
    straddle = (a[:, 1] > py) != (b[:, 1] > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return ((straddle & (xc > points[:, :1])).sum(axis=1) % 2) == 1


def layers(vertices: np.ndarray, faces: np.ndarray, grid: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per layer: (xy (n,2), z (n,)) query points, as the anti-aliasing stage would ask them."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    out = []
    top = vertices[:, 2].max()
    for k in range(1, int(top / LAYER) + 1):
        zs = (k - 0.5) * LAYER
        seg = trimesh.intersections.mesh_plane(mesh, [0, 0, 1], [0, 0, zs])[:, :, :2]
        if len(seg) == 0:
            continue
        length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
        parts = np.maximum(np.ceil(length / SPACING), 1).astype(int)
        t = np.arange(parts.sum()) - np.repeat(np.cumsum(parts) - parts, parts)
        t = t / np.repeat(parts, parts)
        s = np.repeat(np.arange(len(seg)), parts)
        contour = seg[s, 0] + t[:, None] * (seg[s, 1] - seg[s, 0])
        lo, hi = seg.reshape(-1, 2).min(axis=0), seg.reshape(-1, 2).max(axis=0)
        gx, gy = np.meshgrid(np.arange(lo[0], hi[0], grid), np.arange(lo[1], hi[1], grid))
        g = np.column_stack([gx.ravel(), gy.ravel()])
        g = g[inside(g, seg)] if len(g) else g
        # G-code carries 3 decimals: real query points are never exactly on a mesh edge
        xy = np.round(np.concatenate([contour, g]), 3)
        out.append((xy, np.full(len(xy), k * LAYER)))
    return out


def prepare(name: str, path: str) -> None:
    """Mesh and per-layer queries to a file, so that workers measure only the caster."""
    v, f = load(name)
    queries = layers(v, f, GRID[name])
    np.savez(path, v=v, f=f, n=[len(z) for _, z in queries], xy=np.concatenate([q[0] for q in queries]),
             z=np.concatenate([q[1] for q in queries]))


def vm_hwm_mb() -> float:
    """Peak resident memory of this process (VmHWM; ru_maxrss would carry the parent's peak over exec)."""
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def agreement(name: str, jitter: float) -> tuple[int, int]:
    """Hit-mask mismatches and |dz| disagreements > 1e-6 mm with queries moved by ~jitter mm."""
    from sublayer.core.raycast import Caster

    data = np.load(f"/tmp/bench_raycast_{name}_queries.npz")
    xy = data["xy"] + np.random.default_rng(0).uniform(-jitter, jitter, data["xy"].shape)
    cut = np.cumsum(data["n"])[:-1]
    res = []
    for backend in ("numpy", "embree"):
        c = Caster(data["v"], data["f"], backend=backend)
        res.append(np.concatenate([c.nearest(p, z, -WINDOW, WINDOW)[0]
                                   for p, z in zip(np.split(xy, cut), np.split(data["z"], cut))]))
    a, b = res
    both = np.isfinite(a) & np.isfinite(b)
    return int((np.isfinite(a) != np.isfinite(b)).sum()), int((np.abs(a[both] - b[both]) > 1e-6).sum())


def worker(name: str, backend: str, outfile: str) -> None:
    os.sched_setaffinity(0, {0})
    from sublayer.core.raycast import Caster

    data = np.load(outfile.replace(f"_{backend}.npz", "_queries.npz"))
    v, f = data["v"], data["f"]
    cut = np.cumsum(data["n"])[:-1]
    queries = list(zip(np.split(data["xy"], cut), np.split(data["z"], cut)))
    rss0 = vm_hwm_mb()
    t0, c0 = time.perf_counter(), time.process_time()
    caster = Caster(v, f, backend=backend)
    build, build_cpu = time.perf_counter() - t0, time.process_time() - c0
    rss1 = vm_hwm_mb()
    best = best_cpu = np.inf
    for _ in range(REPEATS):
        t0, c0 = time.perf_counter(), time.process_time()
        res = [caster.nearest(xy, z, -WINDOW, WINDOW) for xy, z in queries]
        best, best_cpu = min(best, time.perf_counter() - t0), min(best_cpu, time.process_time() - c0)
    rss2 = vm_hwm_mb()
    # python-heap peak (numpy arrays included; Embree's own C++ heap is not traced)
    tracemalloc.start()
    Caster(v, f, backend=backend)
    build_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.reset_peak()
    for xy, z in queries:
        caster.nearest(xy, z, -WINDOW, WINDOW)
    query_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    npts = sum(len(z) for _, z in queries)
    dz = np.concatenate([r[0] for r in res])
    nz = np.concatenate([r[1] for r in res])
    np.savez(outfile, dz=dz, nz=nz)
    print(json.dumps({
        "mesh": name, "backend": caster.backend, "faces": len(f), "layers": len(queries),
        "points": npts, "build_s": build, "query_s": best, "build_cpu_s": build_cpu, "query_cpu_s": best_cpu, "hits": int(np.isfinite(dz).sum()),
        "top": int((nz > 0).sum()), "rss_build_mb": rss1 - rss0,
        "rss_query_mb": rss2 - rss1,
        "trace_build_mb": build_peak / 2**20, "trace_query_mb": query_peak / 2**20,
        "index_mb": getattr(caster._impl, "nbytes", 0) / 2**20,
    }))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="kitten only")
    ap.add_argument("--worker", nargs=3, metavar=("MESH", "BACKEND", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(*args.worker)
        return
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", TBB_NUM_THREADS="1")
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
               platform.processor())
    print(f"# ray casting, one core (CPU 0), {cpu}, python {platform.python_version()}, numpy {np.__version__}")
    print(f"# layers {LAYER} mm, window +-{WINDOW} mm, contour <= {SPACING} mm + grid inside, best of {REPEATS}")
    rows = []
    for name in (["kitten"] if args.quick else ["kitten", "benchy"]):
        got = {}
        prepare(name, f"/tmp/bench_raycast_{name}_queries.npz")
        for backend in ("numpy", "embree"):
            out = f"/tmp/bench_raycast_{name}_{backend}.npz"
            r = subprocess.run([sys.executable, __file__, "--worker", name, backend, out], env=env,
                               capture_output=True, text=True, check=True)
            got[backend] = json.loads(r.stdout.strip().splitlines()[-1]), np.load(out)
        (a, ra), (b, rb) = got["numpy"], got["embree"]
        both = np.isfinite(ra["dz"]) & np.isfinite(rb["dz"])
        diff = float(np.abs(ra["dz"][both] - rb["dz"][both]).max()) if both.any() else 0.0
        mism = int((np.isfinite(ra["dz"]) != np.isfinite(rb["dz"])).sum())
        far = int((np.abs(ra["dz"][both] - rb["dz"][both]) > 1e-6).sum())
        rows.append((name, a, b, diff, mism, far, agreement(name, 1e-5)))
    print()
    print("| mesh | faces | layers | points | figure | numpy | embree | numpy/embree |")
    print("|---|---:|---:|---:|---|---:|---:|---:|")
    for name, a, b, diff, mism, far, jittered in rows:
        head = f"| {name} | {a['faces']:,} | {a['layers']} | {a['points']:,} |"
        for key, label, fmt in (("build_s", "build, wall (s)", "{:.3f}"), ("build_cpu_s", "build, CPU (s)", "{:.3f}"),
                                ("query_s", "query all layers, wall (s)", "{:.3f}"),
                                ("query_cpu_s", "query all layers, CPU (s)", "{:.3f}"),
                                ("rss_build_mb", "peak RSS growth, build (MB)", "{:.1f}"),
                                ("rss_query_mb", "peak RSS growth, queries (MB)", "{:.1f}"),
                                ("trace_build_mb", "traced peak, build (MB)", "{:.1f}"),
                                ("trace_query_mb", "traced peak, queries (MB)", "{:.1f}")):
            ratio = a[key] / b[key] if b[key] else float("nan")
            print(f"{head} {label} | {fmt.format(a[key])} | {fmt.format(b[key])} | {ratio:.2f} |")
            head = "| | | | |"
        us = 1e6 * a["query_cpu_s"] / a["points"], 1e6 * b["query_cpu_s"] / b["points"]
        print(f"{head} CPU us/point | {us[0]:.2f} | {us[1]:.2f} | {us[0] / us[1]:.2f} |")
        print(f"{head} hits (top-facing) | {a['hits']:,} ({a['top']:,}) | {b['hits']:,} ({b['top']:,}) | |")
        print(f"# {name}: hit-mask mismatches {mism} of {a['points']:,}; both hit: max |dz difference| "
              f"{diff:.2e} mm, {far} points differ by > 1e-6 mm; numpy index {a['index_mb']:.1f} MB")
        print(f"# {name}: same queries moved by up to 1e-5 mm (off float32 vertex coordinates): "
              f"mismatches {jittered[0]}, dz differing by > 1e-6 mm {jittered[1]}")


if __name__ == "__main__":
    main()
