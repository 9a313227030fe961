"""The `sublayer` command. Each subcommand lives in its own module, daemon/cmd_<name>.py, with
`register(subparsers)` that adds its parser and sets `func(args) -> int`.

Users get one-line errors and an exit code, never a traceback: SublayerError (bad input) exits 2,
an interrupted run 130. SUBLAYER_DEBUG=1 shows tracebacks for developers.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from sublayer.core.errors import SublayerError

COMMANDS = ("process", "check", "evaluate", "serve", "send")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sublayer", description="Z anti-aliasing for FDM G-code.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"sublayer.daemon.cmd_{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"sublayer.daemon.cmd_{name}":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except SublayerError as exc:
        if os.environ.get("SUBLAYER_DEBUG"):
            raise
        print(f"sublayer: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sublayer: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
