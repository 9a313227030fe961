"""Evaluation benchmarks: `evaluate` on the Kitten-sized job, the paper's table 1 in shape on
the wedge and the dome, and the print-time estimate against PrusaSlicer's own.

    .venv/bin/python bench/bench_evaluate.py            # everything
    .venv/bin/python bench/bench_evaluate.py table      # table 1 only (fixtures, ~1 min)

Table 1 (Song et al.): flat h, anti-aliased h (this project's `process`) and flat h/3, all
from the same mesh; time ratios use this project's estimate (PrusaSlicer's in brackets where
the file has one); errors are mean |vertical error| in mm on the slope bands, on the same
20,000 seeded samples for every file. Targets: anti-aliased within 6 % of flat h's time and no
more error than flat h/3 on slopes under 15 degrees.
"""
from __future__ import annotations

import glob
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out"
FIX = ROOT / "fixtures"

from sublayer.core import printtime  # noqa: E402
from sublayer.core.config import defaults  # noqa: E402
from sublayer.core.evaluate import evaluate_files, evaluate_programs, load_program  # noqa: E402
from sublayer.core.mesh import load_mesh  # noqa: E402
from sublayer.core.pipeline import process_file  # noqa: E402


def _under15(f) -> float:
    """Mean |vertical error| over every visible top-facing sample below 15 degrees."""
    s = f.errors.samples
    m = s.top & (s.slope < 15.0) & np.isfinite(f.errors.vertical)
    return float(np.mean(np.abs(f.errors.vertical[m]))) if m.any() else float("nan")


def table1(tmp: str) -> list[str]:
    rows = ["| model | file | layers | time | time ratio (PrusaSlicer's) | 0-5 deg | 5-15 deg | < 15 deg | 15-30 deg | all top | ploughs / drags |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    verdicts = []
    for model, mesh_name in (("wedge10", "wedge10.stl"), ("dome", "dome.stl")):
        flat = FIX / "gcode" / f"{model}_h0.6_prusa_rel.gcode"
        thin = FIX / "gcode" / f"{model}_h0.2_prusa_rel.gcode"
        mesh_path = FIX / "meshes" / mesh_name
        aa = os.path.join(tmp, f"{model}_h0.6_antialiased.gcode")
        aa_flat = os.path.join(tmp, f"{model}_h0.6_antialiased_noreorder.gcode")
        t0 = time.perf_counter()
        process_file(str(flat), str(mesh_path), aa)
        t_proc = time.perf_counter() - t0
        process_file(str(flat), str(mesh_path), aa_flat, reorder=False)
        mesh, _ = load_mesh(str(mesh_path))
        progs = [load_program(str(p)) for p in (flat, aa, thin, aa_flat)]
        ev = evaluate_programs(mesh, progs, defaults())
        base = ev.files[0]
        base_ref = base.time_slicer
        labels = ("flat h=0.6", "anti-aliased h=0.6", "flat h/3=0.2", "anti-aliased h=0.6, no reordering")
        for label, f in zip(labels, ev.files):
            b = f.bands
            ref = f"{f.time_slicer / base_ref:.3f}" if f.time_slicer and base_ref and "anti" not in label else "-"
            pd = "-" if f.ploughs is None else f"{f.ploughs} / {f.drags}"
            rows.append(f"| {model} | {label} | {f.layers} | {f.time:.0f} s | {f.time / base.time:.3f} ({ref}) | "
                        f"{_mm(b['0-5'])} | {_mm(b['5-15'])} | {_under15(f):.3f} | {_mm(b['15-30'])} | {_mm(b['top'])} | {pd} |")
        flat_f, aa_f, thin_f, noreorder_f = ev.files
        ratio = aa_f.time / flat_f.time
        ok_t = ratio <= 1.06
        ok_e = _under15(aa_f) <= _under15(thin_f)
        verdicts.append(f"{model}: anti-aliased/flat time {ratio:.3f} ({'meets' if ok_t else 'misses'} <= 1.06), "
                        f"flat h/3 / flat time {thin_f.time / flat_f.time:.3f}; error < 15 deg: anti-aliased "
                        f"{_under15(aa_f):.3f} vs flat h/3 {_under15(thin_f):.3f} mm ({'meets' if ok_e else 'misses'}); "
                        f"without reordering: time {noreorder_f.time / flat_f.time:.3f}, error < 15 deg "
                        f"{_under15(noreorder_f):.3f} mm; process {t_proc:.2f} s")
    return rows + [""] + verdicts


def _mm(band: dict) -> str:
    v = band["vertical"]["mean"]
    return "-" if not np.isfinite(v) else f"{v:.3f}"


def kitten(tmp: str) -> list[str]:
    mesh = OUT / "kitten60.stl"
    flat = OUT / "kitten60_h0.3_n0.4_prusa.gcode"
    if not (mesh.exists() and flat.exists()):
        subprocess.run([sys.executable, str(ROOT / "bench" / "make_jobs.py"), "kitten"], check=True)
    aa = os.path.join(tmp, "kitten60_h0.3_antialiased.gcode")
    t0 = time.perf_counter()
    process_file(str(flat), str(mesh), aa)
    t_proc = time.perf_counter() - t0
    lines = []
    runs = (([str(flat)], "flat file", True), ([str(flat)], "flat file, --no-interference", False),
            ([str(flat), aa], "flat + anti-aliased", True),
            ([str(flat), aa], "flat + anti-aliased, --no-interference", False))
    for files, label, inter in runs:
        rep = os.path.join(tmp, f"kitten_report_{len(files)}_{inter}")
        t0 = time.perf_counter()
        res = evaluate_files(str(mesh), files, rep, defaults(), interference=inter)
        dt = time.perf_counter() - t0
        sec = res["seconds"]
        per = ", ".join(f"{f['seconds']:.2f}" for f in res["files"])
        lines.append(f"- evaluate kitten60 h0.3 ({label}), report included: **{dt:.2f} s** "
                     f"({'meets' if dt < 10 else 'misses'} < 10 s): load+parse {sec['load']:.2f} s, "
                     f"evaluate {sec['evaluate']:.2f} s (per file {per} s), report {sec['report']:.2f} s")
    f0, f1 = res["files"]
    lines.append(f"- kitten60 h0.3: anti-aliased/flat time {f1['time'] / f0['time']:.3f}; 5-15 deg error "
                 f"{f0['bands']['5-15']['vertical']['mean']:.3f} -> {f1['bands']['5-15']['vertical']['mean']:.3f} mm; "
                 f"all top-facing {f0['bands']['top']['vertical']['mean']:.3f} -> {f1['bands']['top']['vertical']['mean']:.3f} mm; "
                 f"process {t_proc:.2f} s")
    return lines


def times() -> list[str]:
    rows = ["| file | lines | estimate | PrusaSlicer | ratio | estimate s |", "|---|---:|---:|---:|---:|---:|"]
    files = sorted(glob.glob(str(FIX / "gcode" / "*.gcode"))) + sorted(glob.glob(str(OUT / "*.gcode")))
    worst = 0.0
    for p in files:
        prog = load_program(p)
        t0 = time.perf_counter()
        est = printtime.estimate(prog)
        dt = time.perf_counter() - t0
        ref = printtime.slicer_estimate(prog)
        if ref:
            worst = max(worst, abs(est.total / ref - 1))
        rows.append(f"| {os.path.basename(p)} | {len(prog):,} | {est.total:.0f} s | "
                    f"{'-' if ref is None else f'{ref:.0f} s'} | {'-' if not ref else f'{est.total / ref:.3f}'} | {dt:.3f} |")
    return rows + ["", f"largest deviation from the slicer's estimate: {100 * worst:.1f} %"]


def main(argv: list[str]) -> int:
    what = argv[1:] or ["table", "kitten", "times"]
    with tempfile.TemporaryDirectory() as tmp:
        for part in what:
            t0 = time.perf_counter()
            lines = {"table": table1, "kitten": kitten, "times": lambda _tmp: times()}[part](tmp)
            print(f"## {part} ({time.perf_counter() - t0:.1f} s)")
            print("\n".join(lines))
            print()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
