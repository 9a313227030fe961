"""`sublayer serve`: the live filter between the print host and the printer."""
from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys

from sublayer.core.errors import SublayerError

from .cmd_process import add_common, load_config


def register(sub) -> None:
    p = sub.add_parser("serve", help="run the live daemon between the print host and the printer")
    p.add_argument("--mesh", help="preload this mesh (STL, OBJ, PLY, 3MF); without one the daemon passes everything through")
    p.add_argument("--transform", default="auto", help="mesh placement: auto (default), none, or X,Y,Z offset in mm")
    p.add_argument("--printer", help='serial port of the printer, or "virtual" for the built-in simulated printer (default: printer.port)')
    p.add_argument("--baudrate", type=int, help="printer baud rate (default: printer.baudrate)")
    p.add_argument("--link", help="path of the pty link the host opens (default: host.link)")
    p.add_argument("--api-port", type=int, help="HTTP API and dashboard port (default: api.port)")
    p.add_argument("--state-dir", help="directory for the API token and uploaded meshes (default: api.state_dir)")
    p.add_argument("--log-level", default=os.environ.get("SUBLAYER_LOG", "info"),
                   choices=["debug", "info", "warning", "error"])
    add_common(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    if args.nozzle_width:
        cfg["nozzle"]["width"] = args.nozzle_width
    for key, value in (("printer.baudrate", args.baudrate), ("host.link", args.link),
                       ("api.port", args.api_port), ("api.state_dir", args.state_dir)):
        if value is not None:
            section, name = key.split(".")
            cfg[section][name] = value
    if args.mesh and not os.path.exists(args.mesh):
        raise SublayerError(f"{args.mesh}: no such mesh file")
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from .service import run_daemon
    return asyncio.run(run_daemon(cfg, args.mesh, args.transform, args.printer))
