"""`sublayer process IN.gcode --mesh MESH -o OUT.gcode`: anti-alias a file offline."""
from __future__ import annotations

import argparse
import json
import sys
import time

from sublayer.core import config as config_mod
from sublayer.core.errors import SublayerError
from sublayer.core.pipeline import process_file

from .progress import Progress


def add_common(p: argparse.ArgumentParser) -> None:
    """Options every command that runs the engine shares."""
    p.add_argument("--config", help="configuration file (default: the documented defaults)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one configuration key, e.g. --set nozzle.width=0.4 (repeatable)")
    p.add_argument("--nozzle-width", type=float, help="nozzle width w in mm (overrides the G-code header)")


def load_config(args: argparse.Namespace) -> dict:
    import yaml
    cfg = config_mod.load(args.config)
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise SublayerError(f"--set {item}: expected SECTION.KEY=VALUE")
        cfg = config_mod.set_dotted(cfg, key.strip(), yaml.safe_load(value))
    return cfg


def register(sub) -> None:
    p = sub.add_parser("process", help="anti-alias a G-code file against its mesh")
    p.add_argument("gcode", help="input G-code (flat layers, as the slicer wrote it)")
    p.add_argument("--mesh", required=True, help="the mesh it was sliced from (STL, OBJ, PLY, 3MF)")
    p.add_argument("-o", "--output", required=True, help="output G-code")
    p.add_argument("--transform", default="auto",
                   help="mesh placement: auto (default), none (mesh already in bed coordinates), or X,Y,Z offset in mm")
    p.add_argument("--no-reorder", action="store_true", help="do not reorder paths (for comparisons)")
    p.add_argument("--backend", default="auto", choices=["auto", "numpy", "embree"], help="ray casting backend")
    p.add_argument("--stats", help="write statistics as JSON to this file")
    p.add_argument("--no-check", action="store_true", help="skip replaying the output for ploughs and drags")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
    add_common(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    overrides = {"w": args.nozzle_width} if args.nozzle_width else None
    bar = None if args.quiet else Progress("processing")
    t0 = time.perf_counter()
    stats = process_file(args.gcode, args.mesh, args.output, config=cfg, transform=args.transform,
                         progress=bar.update if bar else None, reorder=not args.no_reorder,
                         backend=args.backend, overrides=overrides, check=not args.no_check)
    if bar:
        bar.close()
    for w in stats.get("warnings", []):
        print(f"sublayer: warning: {w}", file=sys.stderr)
    if args.stats:
        with open(args.stats, "w", encoding="utf-8") as fh:
            json.dump(stats, fh, indent=1, sort_keys=True)
    if not args.quiet:
        print(summary(stats, time.perf_counter() - t0), file=sys.stderr)
    return 0


def summary(s: dict, seconds: float) -> str:
    rows = [
        ("layers", f"{s['layers']} ({s.get('layers_touched', 0)} anti-aliased)"),
        ("vertices displaced", f"{s['vertices_displaced']:,} of {s['vertices']:,} (max |delta| {s['max_delta']:.3f} mm)"),
        ("lines", f"{s['lines_in']:,} in, {s['lines_out']:,} out ({s['lines_out'] / max(1, s['lines_in']):.2f}x)"),
        ("extrusion", f"{s['e_in']:.2f} mm in, {s.get('e_out', 0):.2f} mm out"),
    ]
    if "time_in_s" in s:
        rows.append(("print time", f"{_hms(s['time_in_s'])} in, {_hms(s['time_out_s'])} out "
                                   f"({s['time_ratio']:.3f}x, estimated)"))
    for key, label in (("subpaths", "subpaths"), ("cycles_broken", "cycles broken"),
                       ("seams_before", "seams before"), ("seams_after", "seams after")):
        if key in s:
            rows.append((label, f"{s[key]:,}"))
    if "t_order_p50" in s:
        rows.append(("ordering per layer", f"p50 {s['t_order_p50'] * 1e3:.0f} ms, p99 {s['t_order_p99'] * 1e3:.0f} ms, "
                                           f"max {s['t_order_max'] * 1e3:.0f} ms"))
    for key, label in (("ploughs", "ploughs"), ("drags", "drags")):
        if key in s:
            rows.append((label, f"{s[key]:,} ({s[key + '_per_10k']:.1f} per 10k samples, deepest "
                                f"{s['plough_max' if key == 'ploughs' else 'drag_max']:.3f} mm)"))
    rows.append(("time", f"{seconds:.2f} s (parse {s.get('t_parse', 0):.2f}, mesh {s.get('t_mesh', 0):.2f}, "
                         f"anti-alias {s.get('t_antialias', 0):.2f}, order {s.get('t_order', 0):.2f}, "
                         f"write {s.get('t_write', 0):.2f}, check {s.get('t_check', 0):.2f}; {s.get('backend', '?')} ray casting)"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def _hms(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"
