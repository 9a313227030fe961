"""Ordering benchmark: time per layer, seams, ploughs and drags on the Kitten and Benchy jobs.

    .venv/bin/python bench/bench_order.py                 # every job found in bench/out/
    .venv/bin/python bench/bench_order.py kitten60_h0.4   # jobs whose name contains this
    .venv/bin/python bench/bench_order.py --stages benchy # also CPU time per stage of the ordering
    .venv/bin/python bench/bench_order.py --repeat 5      # best of 5 runs for the CPU figures (default 3)

Jobs come from bench/make_jobs.py (bench/out/<mesh>.stl + <mesh>_h*_n*_prusa.gcode). Each job
runs the same engine twice in one process, in place (no reordering) and ordered, and prints side
by side: the ordering's time per layer (p50/p99/max against order.time_budget), its CPU total
against the core stage (a whole `process_file` run without ordering, --no-reorder --no-check;
issue 3's target: <= 0.5) and what the ordered pass costs beyond the in-place one (the ordering
plus the writer's extra travels and pieces) against the same core stage, the added time against
the anti-aliasing alone, seams per layer for the slicer's order, the greedy start and the
search's result, and the checker's ploughs and drags per 10k samples for both outputs (GCodeZAA, measured on a 60 mm dome: 120 / 1370 per 10k;
target <= 5 / 5).
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from timing import timed

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out"


def jobs(filters: list[str]) -> list[tuple[Path, Path]]:
    found = []
    for g in sorted(OUT.glob("*_prusa.gcode")):
        mesh = OUT / (re.sub(r"_h[\d.]+_n[\d.]+_prusa$", "", g.stem) + ".stl")
        if mesh.exists() and (not filters or any(f in g.name for f in filters)):
            found.append((g, mesh))
    return found


# The ordering's stages, as order_layer calls them: (module attribute, label).
STAGES = (("order.split_all", "split"), ("order.constraint_edges", "graph"), ("order.search", "search"),
          ("order.lift.lift_ploughs", "lift"), ("order.Contour", "contour"), ("order._near_paths", "near_paths"),
          ("order._pieces", "pieces"))


def stage_timers(cpu: dict) -> list:
    """Wrap the ordering's stages so each adds its CPU time to cpu[label] (outermost call only:
    split_all's own _pieces count as splitting). Returns what to put back."""
    from sublayer.core import order
    depth = [0]
    undo = []
    for attr, label in STAGES:
        mod = order
        parts = attr.split(".")[1:]
        for name in parts[:-1]:
            mod = getattr(mod, name)
        inner = getattr(mod, parts[-1])

        def staged(*args, _inner=inner, _label=label, **kwargs):
            depth[0] += 1
            c0 = time.process_time()
            try:
                return _inner(*args, **kwargs)
            finally:
                depth[0] -= 1
                if depth[0] == 0:
                    cpu[_label] = cpu.get(_label, 0.0) + time.process_time() - c0
        setattr(mod, parts[-1], staged)
        undo.append((mod, parts[-1], inner))
    return undo


def run_job(gcode: Path, mesh_path: Path, stages: bool = False, repeat: int = 3) -> dict:
    """Both passes and the core stage, each `repeat` times: CPU figures are the best run's (the
    outputs are the same every time), the per-layer ordering times each layer's best."""
    from sublayer.core import emit, layers as layers_mod, pipeline
    from sublayer.core import mesh as mesh_mod
    from sublayer.core.config import defaults
    from sublayer.core.gcode import parse
    from sublayer.core.interference import check_program

    cfg = defaults()
    program = parse(gcode.read_text(), name=gcode.name)
    lay = layers_mod.split(program)
    params = pipeline.params_for(program, cfg)
    mesh, _ = mesh_mod.load_mesh(str(mesh_path))
    placed = pipeline.place_for(program, lay, mesh, "none", params, gcode.name)
    engine = pipeline.make_engine(placed.vertices, placed.faces, params, cfg)
    res = {"layers": len(lay), "budget_ms": float(cfg["order"]["time_budget"])}
    # CPU time of the ordering alone (robust to a shared machine's load): wrap the engine's hook.
    cpu_order: list[float] = []
    inner = pipeline.order_layer
    pipeline.order_layer = timed(inner, cpu_order.append, time.process_time)
    stage_cpu: dict = {}
    best_order = None
    for rep in range(repeat):
        for reorder in (False, True):
            undo = stage_timers(stage_cpu) if stages and reorder and rep == 0 else []
            cpu_order.clear()
            t0, c0 = time.perf_counter(), time.process_time()
            out: list[str] = []
            per = []
            state, below = emit.PrinterState(), None
            for k in range(len(lay)):
                a, b = int(lay.start[k]), int(lay.stop[k])
                if k == 0 or not np.isfinite(lay.h[k]) or program.unsafe[a:b].any():
                    out.extend(program.lines[a:b])
                    below = None
                    continue
                r, state, below = engine.layer(program, a, b, float(lay.z[k]), float(lay.h[k]), state, below, reorder)
                out.extend(r.lines)
                per.append(r.stats)
            total, cpu = time.perf_counter() - t0, time.process_time() - c0
            for mod, name, inner_fn in undo:
                setattr(mod, name, inner_fn)
            if rep == 0:
                chk = check_program(parse(out), params, float(cfg["order"]["plough_tolerance"]))
                res[reorder] = {"total": total, "cpu": cpu, "per": per, "check": chk, "lines": len(out)}
            else:
                res[reorder]["total"] = min(res[reorder]["total"], total)
                res[reorder]["cpu"] = min(res[reorder]["cpu"], cpu)
            if reorder:
                if rep == 0:
                    res["cpu_order_staged"] = sum(cpu_order)     # the run the stage timers were on
                best_order = np.array(cpu_order) if best_order is None else np.minimum(best_order, cpu_order)
    pipeline.order_layer = inner
    res["cpu_order"] = best_order * 1e3
    res["stages"] = stage_cpu
    res["repeat"] = repeat
    # The core stage as issue 3's target means it: the whole run without ordering (parse, mesh,
    # anti-alias, write; --no-reorder --no-check), CPU time.
    with tempfile.TemporaryDirectory() as tmp:
        core = []
        for _ in range(repeat):
            c0 = time.process_time()
            pipeline.process_file(str(gcode), str(mesh_path), os.path.join(tmp, "out.gcode"), config=cfg,
                                  transform="none", reorder=False, check=False)
            core.append(time.process_time() - c0)
        res["cpu_core"] = min(core)
    return res


def report(name: str, r: dict) -> list[str]:
    a, o = r[False], r[True]
    t_order = np.array([p.get("t_order", 0.0) for p in o["per"] if p.get("touched", 0)]) * 1e3
    core = sum(p.get("t_antialias", 0.0) for p in a["per"])
    added = o["total"] - a["total"]
    touched = [p for p in o["per"] if p.get("touched", 0)]
    sb = np.array([p.get("seams_before", 0) for p in touched])
    sg = np.array([p.get("seams_greedy", 0) for p in touched])
    sa = np.array([p.get("seams_after", 0) for p in touched])
    ca, co = a["check"], o["check"]
    rows = [
        f"{name}: {r['layers']} layers, {len(touched)} reordered (CPU times: best of {r['repeat']} runs)",
        f"  order time per layer  p50 {np.percentile(t_order, 50):.1f} ms, p99 {np.percentile(t_order, 99):.1f} ms, "
        f"max {t_order.max():.1f} ms (budget {r['budget_ms']:.0f} ms for the search)",
        f"  order CPU per layer   p50 {np.percentile(r['cpu_order'], 50):.1f} ms, p99 {np.percentile(r['cpu_order'], 99):.1f} ms, "
        f"max {r['cpu_order'].max():.1f} ms; total {r['cpu_order'].sum() / 1e3:.2f} s CPU "
        f"(passes: in place {a['cpu']:.2f} s, ordered {o['cpu']:.2f} s CPU)",
        f"  vs the core stage     order CPU {r['cpu_order'].sum() / 1e3:.2f} s = {r['cpu_order'].sum() / 1e3 / r['cpu_core']:.2f} x "
        f"process_file --no-reorder --no-check ({r['cpu_core']:.2f} s CPU; target <= 0.5)",
        f"  added by ordering     {o['cpu'] - a['cpu']:.2f} s CPU (ordered pass - in place pass: the ordering, and the writer's "
        f"travels and pieces) = {(o['cpu'] - a['cpu']) / r['cpu_core']:.2f} x the core stage",
        f"  time                  in place {a['total']:.2f} s, ordered {o['total']:.2f} s; added {added:.2f} s = "
        f"{added / max(core, 1e-9):.2f} x the anti-aliasing alone ({core:.2f} s); order alone {t_order.sum() / 1e3:.2f} s",
        f"  subpaths              {sum(p.get('subpaths', 0) for p in touched):,} from "
        f"{sum(p.get('touched', 0) for p in touched):,} touched paths; cycles broken {sum(p.get('cycles_broken', 0) for p in touched):,}",
        f"  seams per layer       slicer order {sb.mean():.2f}, greedy {sg.mean():.2f}, search {sa.mean():.2f} "
        f"(search/slicer {sa.sum() / max(1, sb.sum()):.2f}, search/greedy {sa.sum() / max(1, sg.sum()):.2f})",
        f"  ploughs per 10k       in place {ca['ploughs_per_10k']:.1f}, ordered {co['ploughs_per_10k']:.1f} "
        f"(ratio {co['ploughs_per_10k'] / max(ca['ploughs_per_10k'], 1e-9):.3f}; deepest {co['plough_max']:.3f} mm)",
        f"  drags per 10k         in place {ca['drags_per_10k']:.1f}, ordered {co['drags_per_10k']:.1f} "
        f"(deepest {co['drag_max']:.3f} mm)",
        f"  lines                 in place {a['lines']:,}, ordered {o['lines']:,} ({o['lines'] / max(1, a['lines']):.2f} x)",
    ]
    if r.get("stages"):
        st = r["stages"]
        # (Of the first run, the one the timers were on: its total carries their small cost too.)
        rest = r["cpu_order_staged"] - sum(st.values())
        rows.append("  order CPU by stage    " + ", ".join(f"{k} {v:.2f} s" for k, v in
                                                        sorted(st.items(), key=lambda kv: -kv[1]))
                    + f", rest {rest:.2f} s")
    return rows


def main(argv: list[str]) -> int:
    stages = "--stages" in argv
    argv = [a for a in argv if a != "--stages"]
    repeat = 3
    if "--repeat" in argv:
        i = argv.index("--repeat")
        repeat = max(1, int(argv[i + 1]))
        del argv[i:i + 2]
    found = jobs(argv)
    if not found:
        print("no jobs in bench/out/: run bench/make_jobs.py first", file=sys.stderr)
        return 1
    cpu = subprocess.run(["sh", "-c", "lscpu | grep 'Model name'"], capture_output=True, text=True).stdout.strip()
    print(f"machine: {os.cpu_count()} cores, {cpu.split(':', 1)[-1].strip()}")
    for g, m in found:
        r = run_job(g, m, stages, repeat)
        print("\n".join(report(g.stem, r)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
