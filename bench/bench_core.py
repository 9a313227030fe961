"""Core engine benchmark: `process_file` on the Kitten and Benchy jobs, one core, both backends.

    .venv/bin/python bench/bench_core.py [--repeat 3] [--cpu N] [--record]

Every run is a fresh subprocess pinned to one CPU (os.sched_setaffinity, BLAS/OMP threads 1),
so peak memory (ru_maxrss) is that job's own. Per stage: parse, mesh (load + place + caster
build), anti-alias, order, write (emit, join and file, then the output parsed again for its print
time and replayed by the nozzle checker), and the rest (layer split, per-layer
bookkeeping). Stage times come from the pipeline's own timers, once with the wall clock and once
with the process CPU clock (the timers' clock is swapped in the child), because the machine is
shared: CPU time is the figure that survives other people's load. Best of --repeat per figure.

Also: the whole `sublayer process` command (interpreter + imports included), the import cost
alone, the parse stage against the per-line reference parser, and the live stream's per-line
feed rate (core.stream feed, and the one-line parse under it). --record writes the table into
bench/RESULTS.md under "## Core engine".
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from timing import timed

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out"
JOBS = [  # (label, gcode, mesh)
    ("kitten 0.4 mm / 0.6 nozzle (paper-sized)", "kitten60_h0.4_n0.6_prusa.gcode", "kitten60.stl"),
    ("kitten 0.3 mm / 0.4 nozzle", "kitten60_h0.3_n0.4_prusa.gcode", "kitten60.stl"),
    ("benchy 0.3 mm / 0.4 nozzle", "benchy_h0.3_n0.4_prusa.gcode", "benchy.stl"),
]
BACKENDS = ("numpy", "embree")
STAGES = ("parse", "mesh", "antialias", "order", "write", "rest", "total")
THREAD_ENV = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                               "TBB_NUM_THREADS", "NUMEXPR_NUM_THREADS")}


# ---- child: one job, one backend, one clock ------------------------------------------------------

def child(gcode: str, mesh: str, backend: str, clock: str, cpu: int) -> dict:
    os.sched_setaffinity(0, {cpu})
    t_start = time.perf_counter()
    c_start = time.process_time()
    if clock == "cpu":                      # the pipeline's timers read time.perf_counter
        time.perf_counter = time.process_time
    import numpy  # noqa: F401
    import trimesh  # noqa: F401
    from sublayer.core import mesh as mesh_mod, pipeline
    t_import = time.perf_counter() - (c_start if clock == "cpu" else t_start)
    load = {}
    mesh_mod.load_mesh = timed(mesh_mod.load_mesh, lambda dt: load.__setitem__("t", dt))
    fd, out = tempfile.mkstemp(suffix=".gcode")
    os.close(fd)
    try:
        t0 = time.perf_counter()
        s = pipeline.process_file(str(OUT / gcode), str(OUT / mesh), out, backend=backend)
        total = time.perf_counter() - t0
    finally:
        os.unlink(out)
    stages = {"parse": s["t_parse"], "mesh": load.get("t", 0.0) + s["t_mesh"],
              "antialias": s["t_antialias"], "order": s["t_order"],
              "write": s["t_write"] + s["t_write_file"], "total": total}
    stages["rest"] = total - sum(v for k, v in stages.items() if k != "total")
    return {"stages": stages, "import": t_import, "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "vertices": s["vertices"], "lines_in": s["lines_in"], "lines_out": s["lines_out"],
            "layers": s["layers"], "backend": s["backend"]}


def run_child(gcode: str, mesh: str, backend: str, clock: str, cpu: int) -> dict:
    env = dict(os.environ, **THREAD_ENV)
    cmd = [sys.executable, __file__, "--child", gcode, mesh, backend, clock, str(cpu)]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    if p.returncode != 0:
        raise SystemExit(f"child failed: {' '.join(cmd)}\n{p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def run_cli(gcode: str, mesh: str, backend: str, cpu: int) -> tuple[float, float]:
    """The real command, interpreter start and imports included: (wall s, CPU s)."""
    exe = Path(sys.executable).with_name("sublayer")
    with tempfile.TemporaryDirectory() as d:
        cmd = ["taskset", "-c", str(cpu), str(exe), "process", str(OUT / gcode), "--mesh", str(OUT / mesh),
               "-o", os.path.join(d, "o.gcode"), "--backend", backend]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, env=dict(os.environ, **THREAD_ENV))
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)


# ---- in-process: parse against the reference, stream feed rate ---------------------------------------

def parse_figures(gcode: str, repeat: int) -> dict:
    from sublayer.core import gcode as g
    from sublayer.core.pipeline import read_text
    text = read_text(str(OUT / gcode))

    def best(f) -> float:
        b = float("inf")
        for _ in range(repeat):
            c = time.process_time()
            f()
            b = min(b, time.process_time() - c)
        return b
    return {"fast": best(lambda: g.parse(text, strict=True)),
            "reference": best(lambda: g._parse_reference(text, strict=True))}


def feed_figures(gcode: str, mesh: str, n_lines: int = 20000) -> dict:
    """Lines per second (CPU) of StreamEngine.feed, and of the one-line parse it calls, with
    the per-line reference for comparison. Comments stripped, as OctoPrint sends."""
    from sublayer.core import gcode as g
    from sublayer.core.mesh import load_mesh
    from sublayer.core.stream import StreamEngine
    lines = []
    for raw in (OUT / gcode).read_text().split("\n"):
        code = raw.split(";", 1)[0].strip()
        if code:
            lines.append(code)
        if len(lines) >= n_lines:
            break

    def rate(step) -> float:
        s = g.State()
        c = time.process_time()
        for line in lines:
            s = step(line, s)
        return len(lines) / (time.process_time() - c)

    def one(line, s):
        p = g.parse([line], start=s)
        p.extruding[0]
        return p.end

    def ref(line, s):
        p = g._parse_reference([line], start=s)
        p.extruding[0]
        return p.end
    eng = StreamEngine(load_mesh(str(OUT / mesh))[0], backend="numpy")
    c = time.process_time()
    for line in lines:
        eng.feed(line)
    feed = len(lines) / (time.process_time() - c)
    return {"feed": feed, "parse_one": rate(one), "parse_one_reference": rate(ref), "lines": len(lines)}


# ---- report ---------------------------------------------------------------------------------------------

def machine() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        m = re.search(r"Model name:\s*(.+)", out)
        model = m.group(1).strip() if m else "?"
    except OSError:
        model = "?"
    return f"{os.cpu_count()}-core {platform.machine()}, `lscpu` model name \"{model}\""


def fmt_s(v: float) -> str:
    return f"{v:.3f}"


def table(results: dict, cli: dict, parse: dict) -> list[str]:
    rows = ["| job | figure | numpy | embree | numpy/embree |", "|---|---|---:|---:|---:|"]
    for label, gcode, _ in JOBS:
        if gcode not in results:
            continue
        r = results[gcode]
        first = True
        for clock in ("cpu", "wall"):
            for st in STAGES:
                a, b = r["numpy"][clock][st], r["embree"][clock][st]
                name = f"{st}, {clock} (s)"
                if st == "total":
                    name = f"**total process_file, {clock} (s)**"
                rows.append(f"| {label if first else ''} | {name} | {fmt_s(a)} | {fmt_s(b)} | {a / b if b else float('nan'):.2f} |")
                first = False
        for key, name in (("import", "imports (numpy, trimesh, sublayer), wall (s)"),):
            rows.append(f"| | {name} | {r['numpy']['wall'][key]:.3f} | {r['embree']['wall'][key]:.3f} | |")
        if cli.get(gcode):
            cn, ce = cli[gcode]["numpy"], cli[gcode]["embree"]
            rows.append(f"| | whole `sublayer process` incl. interpreter + imports, wall (s) | {cn[0]:.3f} | {ce[0]:.3f} | {cn[0] / ce[0]:.2f} |")
            rows.append(f"| | whole `sublayer process` incl. interpreter + imports, CPU (s) | {cn[1]:.3f} | {ce[1]:.3f} | {cn[1] / ce[1]:.2f} |")
        rows.append(f"| | peak RSS (MB) | {r['numpy']['maxrss_mb']:.0f} | {r['embree']['maxrss_mb']:.0f} | |")
        n = r["numpy"]
        rows.append(f"| | vertices / lines in / lines out / layers | {n['vertices']:,} / {n['lines_in']:,} / {n['lines_out']:,} / {n['layers']} | | |")
        p = parse[gcode]
        rows.append(f"| | parse CPU (s): fast / per-line reference | {p['fast']:.3f} / {p['reference']:.3f} | | {p['reference'] / p['fast']:.1f}x faster |")
    return rows


def record(lines: list[str]) -> None:
    """Put the table at the top of RESULTS.md's "## Core engine" section as a dated subsection:
    the earlier runs and the notes written under them stay."""
    path = ROOT / "bench" / "RESULTS.md"
    text = path.read_text() if path.exists() else ""
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    block = f"### Recorded {stamp} (`bench/bench_core.py --record`)\n\n" + "\n".join(lines).rstrip() + "\n\n"
    m = re.search(r"^## Core engine\n+", text, flags=re.M)
    if m:
        text = text[:m.end()] + block + text[m.end():]
    else:
        text = text.rstrip("\n") + "\n\n## Core engine\n\n" + block
    path.write_text(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cpu", type=int, default=max(os.sched_getaffinity(0)))
    ap.add_argument("--jobs", default="all", help="comma-separated G-code names from bench/out, or all")
    ap.add_argument("--cli-all", action="store_true",
                    help="time the whole CLI on every job (default: the paper-sized Kitten only)")
    ap.add_argument("--record", action="store_true", help="write the table into bench/RESULTS.md")
    args = ap.parse_args()
    jobs = JOBS if args.jobs == "all" else [j for j in JOBS if j[1] in args.jobs.split(",")]
    missing = [j[1] for j in jobs if not (OUT / j[1]).exists()]
    if missing:
        raise SystemExit(f"missing {missing}: run bench/make_jobs.py first")
    os.sched_setaffinity(0, {args.cpu})
    load_before = os.getloadavg()
    results, cli, parse = {}, {}, {}
    for label, gcode, mesh in jobs:
        results[gcode] = {}
        cli[gcode] = {}
        for backend in BACKENDS:
            best: dict = {}
            for clock in ("cpu", "wall"):
                runs = [run_child(gcode, mesh, backend, clock, args.cpu) for _ in range(args.repeat)]
                best[clock] = {st: min(r["stages"][st] for r in runs) for st in STAGES}
                best[clock]["import"] = min(r["import"] for r in runs)
                best["maxrss_mb"] = min(r["maxrss_mb"] for r in runs)
                for k in ("vertices", "lines_in", "lines_out", "layers"):
                    best[k] = runs[0][k]
            results[gcode][backend] = best
            c = best["cpu"]
            cli_txt = ""
            if args.cli_all or gcode == JOBS[0][1]:
                clis = [run_cli(gcode, mesh, backend, args.cpu) for _ in range(args.repeat)]
                cli[gcode][backend] = (min(x[0] for x in clis), min(x[1] for x in clis))
                cli_txt = f"CLI wall {cli[gcode][backend][0]:.3f} CPU {cli[gcode][backend][1]:.3f} | "
            print(f"{label:42s} {backend:6s} CPU parse {c['parse']:.3f} mesh {c['mesh']:.3f} "
                  f"anti-alias {c['antialias']:.3f} order {c['order']:.3f} write {c['write']:.3f} "
                  f"rest {c['rest']:.3f} total {c['total']:.3f} | wall total {best['wall']['total']:.3f} | {cli_txt}"
                  f"peak {best['maxrss_mb']:.0f} MB | {best['vertices']:,} vertices, "
                  f"lines {best['lines_in']:,} -> {best['lines_out']:,}", flush=True)
        parse[gcode] = parse_figures(gcode, args.repeat)
        print(f"{label:42s} parse CPU fast {parse[gcode]['fast']:.3f} s, reference {parse[gcode]['reference']:.3f} s", flush=True)
    feed = feed_figures(JOBS[0][1], JOBS[0][2])
    print(f"stream feed {feed['feed']:,.0f} lines/s; one-line parse {feed['parse_one']:,.0f} lines/s "
          f"(reference {feed['parse_one_reference']:,.0f}) over {feed['lines']:,} lines, CPU", flush=True)
    load_after = os.getloadavg()
    lines = [
        f"`bench/bench_core.py` (`core/pipeline.py: process_file`), {datetime.date.today()}, machine: "
        f"{machine()}, python {platform.python_version()}. Shared machine: load average "
        f"{load_before[0]:.1f} before, {load_after[0]:.1f} after the run (2 cores).",
        "",
        f"Each run is a fresh subprocess pinned to CPU {args.cpu} (`sched_setaffinity`, BLAS/OMP threads 1);"
        f" best of {args.repeat} per figure. Stage times are the pipeline's own timers, once on the CPU"
        " clock and once on the wall clock; with other jobs on the machine the **CPU** rows are the ones"
        " to compare. \"mesh\" = load + place + caster build; \"write\" = emit + join + file + the output's re-parse, print-time estimate and nozzle check; \"rest\" ="
        " layer split and per-layer bookkeeping. Imports are outside process_file; the CLI rows include"
        " them and the interpreter start.",
        "",
        *table(results, cli, parse),
        "",
        f"- Live stream, comments stripped, {feed['lines']:,} lines of the paper-sized Kitten job, CPU:"
        f" `StreamEngine.feed` {feed['feed']:,.0f} lines/s; the one-line `parse([line], start=state)`"
        f" + `extruding` under it {feed['parse_one']:,.0f} lines/s (per-line reference"
        f" {feed['parse_one_reference']:,.0f} lines/s).",
    ]
    print("\n".join(lines))
    if args.record:
        record(lines)
        print("recorded in bench/RESULTS.md")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        g, m, b, clock, cpu = sys.argv[2:7]
        print(json.dumps(child(g, m, b, clock, int(cpu))))
    else:
        main()
