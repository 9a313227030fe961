"""`sublayer evaluate --mesh MESH A.gcode [B.gcode ...] --report DIR`: compare files side by side."""
from __future__ import annotations

import argparse
import json
import sys
import time

from .cmd_process import add_common, load_config


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="compare G-code files: print time, surface error, ploughs/drags")
    p.add_argument("gcode", nargs="+", help="G-code files to compare (the first is the reference for time ratios)")
    p.add_argument("--mesh", required=True, help="the mesh they were sliced from (STL, OBJ, PLY, 3MF)")
    p.add_argument("--report", metavar="DIR", help="write index.html and PNG error maps into DIR")
    p.add_argument("--transform", default="auto",
                   help="mesh placement, decided once from the first file: auto (default), none "
                        "(mesh already in bed coordinates), or X,Y,Z offset in mm")
    p.add_argument("--backend", default="auto", choices=["auto", "numpy", "embree"], help="ray casting backend")
    p.add_argument("--json", metavar="FILE", help="write the figures as JSON to FILE")
    p.add_argument("--no-interference", action="store_true",
                   help="skip the plough/drag check (the slowest part on large jobs)")
    add_common(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sublayer.core.evaluate import evaluate_files

    cfg = load_config(args)
    t0 = time.perf_counter()
    res = evaluate_files(args.mesh, args.gcode, args.report, cfg, transform=args.transform,
                         backend=args.backend, interference=not args.no_interference,
                         width=args.nozzle_width)
    for w in res.get("warnings", []) + [w for f in res["files"] for w in f["warnings"]]:
        print(f"sublayer: warning: {w}", file=sys.stderr)
    print(res["table"])
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({k: v for k, v in res.items() if k != "table"}, fh, indent=1, sort_keys=True)
    if res["report"]:
        print(f"report: {res['report']}")
    print(f"evaluated {len(res['files'])} file(s) in {time.perf_counter() - t0:.2f} s", file=sys.stderr)
    return 0
