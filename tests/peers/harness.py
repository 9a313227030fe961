"""Shared set-up for the daemon tests: config, a running Daemon, and G-code to print."""
from __future__ import annotations

import asyncio
import contextlib
import glob
import math
import os
import time
from typing import Callable, Optional

from sublayer.daemon.service import Daemon

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def daemon_config(tmp, **sections) -> dict:
    cfg = {
        "printer": {"port": os.path.join(str(tmp), "printer"), "baudrate": 250000, "rx_buffer": 0,
                    "timeout": 5, "reconnect_interval": 0.1},
        "host": {"link": os.path.join(str(tmp), "link"), "group": None},
        "buffer": {"max_layers": 2, "max_lines": 20000, "layer_deadline": 0.5,
                   "immediate": ["M112", "M108", "M410", "M105", "M114", "M115", "M119", "M27", "M155"],
                   "cancel_markers": []},
    }
    for name, values in sections.items():
        cfg.setdefault(name, {}).update(values)
    return cfg


@contextlib.asynccontextmanager
async def running_daemon(config: dict, engine_factory: Optional[Callable] = None, wait_ready: bool = True):
    d = Daemon(config, engine_factory=engine_factory)
    await d.start()
    try:
        if wait_ready:
            await until(lambda: d.printer.state == "operational", 5, "printer operational")
        yield d
    finally:
        await d.stop()


async def until(cond: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


def strip(text: str) -> list[str]:
    """What a host sends of a G-code file: comments stripped, blank lines dropped."""
    out = []
    for line in text.splitlines():
        line = line.split(";", 1)[0].strip()
        if line:
            out.append(line)
    return out


def synthetic_gcode(layers: int = 6, side: float = 20.0, h: float = 0.2) -> str:
    """A small PrusaSlicer-shaped print: start code, square perimeters + zig-zag infill per layer."""
    out = ["; synthetic", "M83", "M104 S200", "M140 S60", "G28", "G1 Z5 F5000", "M109 S200",
           "G92 E0", "G1 X10 Y10 F9000"]
    for k in range(layers):
        z = h * (k + 1)
        out += [";LAYER_CHANGE", f";Z:{z:.3f}", "G1 E-0.8 F2100", f"G1 Z{z + 0.4:.3f} F720",
                f"G1 X{50:.3f} Y{50:.3f} F9000", f"G1 Z{z:.3f} F720", "G1 E0.8 F2100", ";TYPE:Perimeter"]
        pts = [(50, 50), (50 + side, 50), (50 + side, 50 + side), (50, 50 + side), (50, 50)]
        for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
            out.append(f"G1 X{x1:.3f} Y{y1:.3f} E{0.04 * math.dist((x0, y0), (x1, y1)):.5f} F1800")
        for i in range(1, 20):
            y = 50 + i * side / 20
            xa, xb = (51, 50 + side - 1) if i % 2 else (50 + side - 1, 51)
            out += [f"G1 X{xa:.3f} Y{y:.3f} F9000", f"G1 X{xb:.3f} Y{y:.3f} E{0.04 * (side - 2):.5f} F2400"]
    out += ["G1 E-0.8 F2100", "M104 S0", "M140 S0", "M107", "G1 Z30 F720", "M84"]
    return "\n".join(out) + "\n"


def job_lines(max_lines: int = 3000) -> list[str]:
    """Real PrusaSlicer output from fixtures/gcode when present (first lines), else synthetic."""
    files = sorted(glob.glob(os.path.join(ROOT, "fixtures", "gcode", "*.gcode")), key=os.path.getsize)
    if files:
        with open(files[0], encoding="utf-8", errors="replace") as f:
            lines = strip(f.read())
        return lines[:max_lines]
    return strip(synthetic_gcode())[:max_lines]


IMMEDIATE = {"M112", "M108", "M410", "M105", "M114", "M115", "M119", "M27", "M155"}


def job_only(lines: list[str]) -> list[str]:
    """Lines the printer must receive in order (immediates jump the queue; M110 stays local)."""
    return [l for l in lines if l.split()[0] not in IMMEDIATE and not l.startswith("M110")]
