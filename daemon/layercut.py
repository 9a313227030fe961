"""Layer boundaries in a comment-free stream: the one place the rule lives.

A print host strips comments, so `;LAYER_CHANGE` never reaches the daemon. A layer starts at
the first extruding move (G1 with positive extrusion and an XY displacement) whose Z differs
from the current layer's Z. Travel, Z-hop and retraction between layers therefore stay at the
end of the layer before. The tracker also estimates each layer's print time (path length over
feed rate), which sets the processing deadline of the next layer.
"""
from __future__ import annotations

import math
import re
from typing import Optional

_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")
Z_EPS = 1e-4   # mm; Z values closer than this are the same layer


class MotionTracker:
    """Position, E mode and feed rate of a G-code stream, one line at a time."""

    def __init__(self) -> None:
        self.pos = [0.0, 0.0, 0.0]
        self.e = 0.0
        self.f = 1800.0           # mm/min until the stream sets one
        self.absolute = True      # G90/G91
        self.e_absolute = True    # M82/M83 (G90/G91 set both, as in Marlin)

    def feed(self, line: str) -> tuple[bool, float]:
        """Apply one command; returns (extruding move, estimated duration in s)."""
        code = line[:4].upper()
        if not code or code[0] not in "GM":
            return False, 0.0
        head = line.split(None, 1)[0].upper()
        if head in ("G0", "G1", "G00", "G01"):
            return self._move(line)
        if head == "G90":
            self.absolute = self.e_absolute = True
        elif head == "G91":
            self.absolute = self.e_absolute = False
        elif head == "M82":
            self.e_absolute = True
        elif head == "M83":
            self.e_absolute = False
        elif head == "G92":
            for k, v in _WORD.findall(line[3:]):
                k = k.upper()
                if k in "XYZ":
                    self.pos["XYZ".index(k)] = float(v)
                elif k == "E":
                    self.e = float(v)
        elif head == "G28":
            self.pos = [0.0, 0.0, 0.0]
        return False, 0.0

    def _move(self, line: str) -> tuple[bool, float]:
        words = {k.upper(): float(v) for k, v in _WORD.findall(line[2:])}
        old = list(self.pos)
        for i, k in enumerate("XYZ"):
            if k in words:
                self.pos[i] = words[k] if self.absolute else self.pos[i] + words[k]
        de = 0.0
        if "E" in words:
            de = words["E"] - self.e if self.e_absolute else words["E"]
            self.e = words["E"] if self.e_absolute else self.e + words["E"]
        if "F" in words and words["F"] > 0:
            self.f = words["F"]
        dist = math.dist(old, self.pos)
        moved_xy = old[0] != self.pos[0] or old[1] != self.pos[1]
        return de > 0 and moved_xy, dist / (self.f / 60.0)


class ZLayers:
    """Cuts a stream into layers by the Z of extruding moves.

    `feed(line)` returns the index of the layer that `line` closes (the line starts the next
    one), else None. Layer 0 is everything before the first extruding move's layer ends.
    """

    def __init__(self) -> None:
        self.motion = MotionTracker()
        self.index = 0
        self.z: Optional[float] = None
        self.durations: dict[int, float] = {}   # estimated print time per layer, s

    def feed(self, line: str) -> Optional[int]:
        extruding, dt = self.motion.feed(line)
        closed = None
        if extruding:
            z = self.motion.pos[2]
            if self.z is None:
                self.z = z
            elif abs(z - self.z) > Z_EPS:
                closed = self.index
                self.index += 1
                self.z = z
        self.durations[self.index] = self.durations.get(self.index, 0.0) + dt
        if closed is not None:
            self.durations.pop(closed - 8, None)
        return closed

    def close(self) -> int:
        """End of stream: the current layer is complete; returns its index."""
        closed = self.index
        self.index += 1
        self.z = None
        return closed
