"""`sublayer send FILE --port PORT`: print a file to a printer or to the daemon's link."""
from __future__ import annotations

import argparse
import sys

from sublayer.core.errors import SublayerError

from .progress import Progress
from .sender import SendError, commands, send


def register(sub) -> None:
    p = sub.add_parser("send", help="print a G-code file to a serial port (a printer or the daemon's link)")
    p.add_argument("gcode")
    p.add_argument("--port", required=True, help="serial port or pty link, e.g. /run/sublayer/printer")
    p.add_argument("--baudrate", type=int, default=250000)
    p.add_argument("--timeout", type=float, default=30.0, help="seconds without an answer before giving up")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        with open(args.gcode, encoding="utf-8", errors="replace") as fh:
            lines = commands(fh.read().split("\n"))
    except OSError as exc:
        raise SublayerError(f"{args.gcode}: {exc.strerror or exc}") from None
    bar = Progress("sending")
    try:
        stats = send(args.port, lines, args.baudrate, args.timeout, lambda i, n: bar.update(i / n))
    except (SendError, OSError) as exc:
        bar.close()
        raise SublayerError(f"{args.port}: {exc}") from None
    bar.close()
    print(f"sent {stats['sent']:,} lines ({stats['resends']} resends)", file=sys.stderr)
    return 0
