"""The built-in simulated printer behind `sublayer serve --printer virtual`.

Our own small Marlin-like board on a pty, run on the daemon's loop: N/checksum checks with
`Error:` + `Resend:` + `ok`, M110, temperatures that approach their targets (M104/M140, M109/M190
wait), M105/M114/M115/M155 answers, M112 halts. Moves take their feed-rate time divided by
`speedup`; the ok for a move comes when the simulated planner has room, so a demo streams at a
visible pace. It records what it accepted (for the demo's summary).
"""
from __future__ import annotations

import asyncio
import math
import os
import re
import time
from typing import Optional

from . import lineproto
from .layercut import MotionTracker
from .ptylink import open_pty

PLANNER_LEAD = 0.25    # s (wall) of queued motion before the ok for the next move is held
HEAT_RATE = 5.0        # degrees C per simulated second
_S = re.compile(r"\bS\s*(-?\d+(?:\.\d+)?)")
_N = re.compile(rb"^N(\d+)\s*")


class SimPrinter:
    def __init__(self, speedup: float = 20.0, ambient: float = 21.0) -> None:
        self.speedup = max(1e-3, float(speedup))
        self.motion = MotionTracker()
        self.temps = {"T": [ambient, 0.0], "B": [ambient, 0.0]}
        self.last_n = 0
        self.halted = False
        self.received: list[str] = []
        self.errors = 0
        self.layers_z: set[float] = set()
        self.extruded = 0.0
        self.move_time = 0.0          # simulated seconds of motion
        self._t_free = 0.0            # wall time when the planner is empty
        self._t_out = 0.0             # wall time of the last scheduled answer (keeps order)
        self._autoreport = 0.0
        self._waiting: Optional[tuple[str, float]] = None   # heater and target of an M109/M190
        self._pending: list[bytes] = []
        self._inbuf = b""
        self._link = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task | None = None

    # ---- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        self._link = open_pty()
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self._link.master, self._on_readable)
        self._task = self._loop.create_task(self._tick())
        self._say("start\necho:Sublayer SimPrinter")

    @property
    def slave_path(self) -> str:
        return self._link.slave_path

    def stop(self) -> None:
        if self._loop and self._link:
            self._loop.remove_reader(self._link.master)
        if self._task:
            self._task.cancel()
        if self._link:
            self._link.close()

    def summary(self) -> dict:
        return {"lines": len(self.received), "layers": len(self.layers_z), "errors": self.errors,
                "extruded_mm": round(self.extruded, 2), "simulated_motion_s": round(self.move_time, 1),
                "temperatures": {k: v[0] for k, v in self.temps.items()}, "halted": self.halted}

    # ---- output --------------------------------------------------------------------------
    def _say(self, text: str) -> None:
        try:
            os.write(self._link.master, text.encode() + b"\n")
        except OSError:
            pass

    def _later(self, when: float, text: str) -> None:
        """Answer at wall time `when`, never before an earlier answer."""
        self._t_out = max(self._t_out, when)
        delay = self._t_out - time.monotonic()
        if delay <= 0:
            self._say(text)
        else:
            self._loop.call_later(delay, self._say, text)

    def _temp_text(self) -> str:
        return " ".join(f"{k}:{a:.1f} /{t:.1f}" for k, (a, t) in self.temps.items())

    async def _tick(self) -> None:
        last_report = time.monotonic()
        last = time.monotonic()
        while True:
            await asyncio.sleep(0.1)
            now = time.monotonic()
            step = HEAT_RATE * (now - last) * self.speedup
            last = now
            for actual_target in self.temps.values():
                a, t = actual_target
                goal = t if t > 0 else 21.0
                actual_target[0] = a + max(-step, min(step, goal - a))
            if self._waiting:
                heater, target = self._waiting
                if abs(self.temps[heater][0] - target) < 0.5:
                    self._waiting = None
                    self._later(now, "ok")
                    pending, self._pending = self._pending, []
                    for raw in pending:
                        self._line(raw)
            interval = self._autoreport or (1.0 if self._waiting else 0.0)
            if interval and now - last_report >= interval:
                last_report = now
                self._say(" " + self._temp_text())

    # ---- input ---------------------------------------------------------------------------
    def _on_readable(self) -> None:
        try:
            data = os.read(self._link.master, 4096)
        except OSError:
            return
        *lines, self._inbuf = (self._inbuf + data).split(b"\n")
        for raw in lines:
            if lineproto.has_m112(raw):
                self.halted = True
                self.received.append("M112")
                self._say("Error:Printer halted. kill() called!")
            elif self._waiting:
                self._pending.append(raw)   # the board is blocked in M109/M190
            else:
                self._line(raw)

    def _line(self, raw: bytes) -> None:
        raw = raw.strip()
        if not raw or self.halted:
            return
        m = _N.match(raw)
        if m:
            body, _, cs = raw.rpartition(b"*")
            n = int(m.group(1))
            command = body[m.end():].decode("ascii", "replace").strip()
            if not cs.strip().isdigit() or int(cs) != lineproto.checksum(body):
                return self._error("checksum mismatch")
            if n != self.last_n + 1 and not command.startswith("M110"):
                return self._error("Line Number is not Last Line Number+1")
            self.last_n = n
        else:
            command = lineproto.strip_comment(raw.decode("ascii", "replace"))
        if command:
            self._execute(command)

    def _error(self, what: str) -> None:
        self.errors += 1
        now = time.monotonic()
        self._later(now, f"Error:{what}, Last Line: {self.last_n}")
        self._later(now, f"Resend: {self.last_n + 1}")
        self._later(now, "ok")

    def _execute(self, command: str) -> None:
        code = lineproto.command_code(command)
        now = time.monotonic()
        if code == "M110":
            n = lineproto.n_param(command)
            self.last_n = n if n is not None else self.last_n
            return self._later(now, "ok")
        self.received.append(command)
        if code in ("G0", "G1", "G2", "G3"):
            return self._move(command, now)
        s = _S.search(command)
        value = float(s.group(1)) if s else 0.0
        if code in ("M104", "M109"):
            self.temps["T"][1] = value
        elif code in ("M140", "M190"):
            self.temps["B"][1] = value
        elif code == "M155":
            self._autoreport = value
        if code in ("M109", "M190") and value > 0:
            self._waiting = ("T" if code == "M109" else "B", value)
            return
        start = max(now, self._t_out)
        if code == "M105":
            self._later(start, "ok " + self._temp_text())
        elif code == "M114":
            x, y, z = self.motion.pos
            self._later(start, f"X:{x:.2f} Y:{y:.2f} Z:{z:.2f} E:{self.motion.e:.2f} Count X:0 Y:0 Z:0")
            self._later(start, "ok")
        elif code == "M115":
            self._later(start, "FIRMWARE_NAME:Sublayer SimPrinter PROTOCOL_VERSION:1.0 MACHINE_TYPE:virtual")
            self._later(start, "Cap:AUTOREPORT_TEMP:1")
            self._later(start, "ok")
        elif code in ("M400", "G4", "M84"):
            self._later(max(start, self._t_free), "ok")   # waits for the planner to empty
        else:
            self.motion.feed(command)
            self._later(start, "ok")

    def _move(self, command: str, now: float) -> None:
        e_before = self.motion.e
        extruding, duration = self.motion.feed(command)
        if extruding:
            self.layers_z.add(round(self.motion.pos[2], 3))
            self.extruded += self.motion.e - e_before
        if not math.isfinite(duration):
            duration = 0.0
        self.move_time += duration
        self._t_free = max(now, self._t_free) + duration / self.speedup
        self._later(max(now, self._t_free - PLANNER_LEAD), "ok")
