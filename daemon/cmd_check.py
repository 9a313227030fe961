"""`sublayer check FILE.gcode`: replay a file with the nozzle model and count ploughs and drags.

A plough is an extrusion sample whose tip passes more than order.plough_tolerance below an
earlier bead within reach of the nozzle (flat tip of diameter nozzle.outer_diameter plus its
cone of nozzle.side_angle); a drag is the same for a travel sample. Works on any G-code, ours or
another tool's. Exit code 0, or 1 with --fail-on-plough when any is found.
"""
from __future__ import annotations

import argparse
import json

from sublayer.core.gcode import parse
from sublayer.core.interference import check_program
from sublayer.core.pipeline import params_for, read_text

from .cmd_process import add_common, load_config


def register(sub) -> None:
    p = sub.add_parser("check", help="count nozzle ploughs and travel drags in a G-code file")
    p.add_argument("gcode", help="G-code file to replay")
    p.add_argument("--tolerance", type=float, help="mm below a bead that counts (default: order.plough_tolerance)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--fail-on-plough", action="store_true", help="exit 1 when any plough or drag is found")
    add_common(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    program = parse(read_text(args.gcode), name=args.gcode, strict=True)
    overrides = {"w": args.nozzle_width} if args.nozzle_width else None
    params = params_for(program, cfg, overrides)
    tol = args.tolerance if args.tolerance is not None else float(cfg["order"]["plough_tolerance"])
    r = check_program(program, params, tol)
    r["file"] = args.gcode
    r["nozzle_width"] = params.w
    if args.json:
        print(json.dumps(r, indent=1, sort_keys=True))
    else:
        print(summary(r))
    return 1 if args.fail_on_plough and (r["ploughs"] or r["drags"]) else 0


def summary(r: dict) -> str:
    rows = [
        ("file", r["file"]),
        ("nozzle", f"w {r['nozzle_width']:.2f} mm, tolerance {r['tolerance']:.3f} mm"),
        ("ploughs", f"{r['ploughs']:,} of {r['ext_samples']:,} extrusion samples "
                    f"({r['ploughs_per_10k']:.1f} per 10k, deepest {r['plough_max']:.3f} mm)"),
        ("drags", f"{r['drags']:,} of {r['travel_samples']:,} travel samples "
                  f"({r['drags_per_10k']:.1f} per 10k, deepest {r['drag_max']:.3f} mm)"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)

