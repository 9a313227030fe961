"""`make demo`: the whole product on the bundled wedge, on a laptop, in under a minute.

1. `sublayer process`: anti-alias the bundled 10-degree wedge (PrusaSlicer, 0.6 mm layers).
2. `sublayer evaluate`: flat 0.6 mm, flat 0.2 mm and anti-aliased 0.6 mm side by side, with an
   HTML report of error maps.
3. `sublayer serve`: the live daemon with the built-in simulated printer; the bundled G-code is
   streamed through it the way OctoPrint would send it, layers anti-aliased on the fly.
"""
from __future__ import annotations

import asyncio
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIX = ROOT / "fixtures"
OUT = Path(os.environ.get("SUBLAYER_DEMO_OUT", ROOT / "out"))


def step(title: str) -> None:
    print(f"\n== {title}", flush=True)


def main() -> int:
    from sublayer.core import config as config_mod
    from sublayer.core.pipeline import process_file
    from sublayer.daemon.cmd_process import summary

    OUT.mkdir(parents=True, exist_ok=True)
    flat06 = FIX / "gcode" / "wedge10_h0.6_prusa_rel.gcode"
    flat02 = FIX / "gcode" / "wedge10_h0.2_prusa_rel.gcode"
    mesh = FIX / "meshes" / "wedge10.stl"
    aa06 = OUT / "wedge10_h0.6.aa.gcode"
    cfg = config_mod.defaults()

    step(f"1. sublayer process {flat06.relative_to(ROOT)} --mesh {mesh.relative_to(ROOT)} -o {aa06}")
    t0 = time.perf_counter()
    stats = process_file(str(flat06), str(mesh), str(aa06), config=cfg)
    print(summary(stats, time.perf_counter() - t0))

    step("2. sublayer evaluate: flat 0.6 mm vs anti-aliased 0.6 mm vs flat 0.2 mm")
    from sublayer.core.report import evaluate_files
    report = evaluate_files(str(mesh), [str(flat06), str(aa06), str(flat02)], str(OUT / "report"), cfg)
    print(report["table"])
    print(f"   report: {OUT / 'report' / 'index.html'}")

    # The placement found from the file, as the OctoPrint plugin sends it: the daemon then
    # anti-aliases from the second layer instead of passing layers while it registers the mesh.
    from sublayer.core.pipeline import find_placement
    placement = find_placement(str(flat06), str(mesh), cfg)
    step(f"3. sublayer serve --printer virtual --mesh wedge10.stl --transform {placement}, "
         "and the print streamed through it")
    return asyncio.run(_stream(cfg, str(mesh), str(flat06), placement))


async def _stream(cfg: dict, mesh: str, gcode: str, transform: str = "auto") -> int:
    from sublayer.daemon.sender import commands, send
    from sublayer.daemon.service import Daemon

    run_dir = OUT / "run"
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg["host"]["link"] = str(run_dir / "printer")
    cfg["api"]["state_dir"] = str(run_dir / "state")
    cfg["printer"]["virtual_speedup"] = 50
    daemon = Daemon(cfg, mesh, transform, "virtual")
    await daemon.start()
    runner = None
    try:
        from sublayer.daemon.api import start_api
        runner = await start_api(daemon, cfg)
        print(f"   dashboard: http://{cfg['api']['bind']}:{cfg['api']['port']}/  (while the demo runs)")
    except Exception as exc:  # the demo still streams without the dashboard
        print(f"   (dashboard not started: {exc})")
    lines = commands(Path(gcode).read_text().split("\n"))
    done = {}
    loop = asyncio.get_running_loop()

    tty = sys.stdout.isatty()
    marks = {round(n * f) for n in [len(lines)] for f in (0.25, 0.5, 0.75, 1.0)}

    def progress(i: int, n: int) -> None:
        if (tty and i % 50 == 0) or i in marks:
            snap = daemon.snapshot()
            job, c = snap["job"], snap["counters"]
            text = (f"   host sent {i:5d}/{n} lines  printing layer {job.get('layer', 0):3d}  "
                    f"anti-aliased {c.get('layers_processed', 0):2d}  passed {c.get('layers_passed', 0):2d}")
            sys.stdout.write(("\r" + text) if tty else (text + "\n"))
            sys.stdout.flush()

    def host() -> None:
        done.update(send(cfg["host"]["link"], lines, timeout=30, progress=progress))

    t0 = time.perf_counter()
    await loop.run_in_executor(None, host)
    # Let the printer drain what is still buffered.
    for _ in range(200):
        snap = daemon.snapshot()
        if snap["job"].get("buffer_lines", 0) == 0:
            break
        await asyncio.sleep(0.05)
    snap = daemon.snapshot()
    if tty:
        print()
    c = snap["counters"]
    print(f"   streamed {done.get('sent', 0):,} host lines in {time.perf_counter() - t0:.1f} s; the printer received "
          f"{snap['job'].get('lines_sent', 0):,} lines; layers anti-aliased {c.get('layers_processed', 0)}, "
          f"passed through {c.get('layers_passed', 0)} {dict(c.get('passed_reasons', {}))}")
    if daemon.sim is not None:
        print(f"   simulated printer: {daemon.sim.summary()}")
    if runner is not None:
        await runner.cleanup()
    await daemon.stop()
    print(f"\nDone. Output in {OUT}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
