"""Layer boundaries in a comment-free stream: the one place the rule lives.

A print host strips comments, so `;LAYER_CHANGE` never reaches the daemon. A layer starts at
the first extruding move (G1 with positive extrusion and an XY displacement) whose Z differs
from the current layer's Z. Travel, Z-hop and retraction between layers therefore stay at the
end of the layer before. The tracker also estimates each layer's print time (path length over
feed rate), which sets the processing deadline of the next layer.
"""
from __future__ import annotations

import math
from typing import Optional

from sublayer.core.gcode import ARC, MOVE, State, parse
from sublayer.core.layers import starts_layer


class MotionTracker:
    """Position, E mode and feed rate of a G-code stream, one line at a time, by core.gcode's own
    rules (so the daemon, the simulated printer and the engine agree on every line)."""

    def __init__(self) -> None:
        self.state = State(f=1800.0)     # mm/min until the stream sets one

    @property
    def pos(self) -> list[float]:
        return [self.state.x, self.state.y, self.state.z]

    @property
    def e(self) -> float:
        """Total filament pushed so far (mm), whatever the E mode."""
        return self.state.e_total

    def feed(self, line: str) -> tuple[bool, float]:
        """Apply one command; returns (extruding move, estimated duration in s)."""
        prog = parse([line], start=self.state)
        self.state = prog.end
        if prog.kind[0] not in (MOVE, ARC):
            return False, 0.0
        dist = math.dist(prog.start_xyz[0], prog.xyz[0])
        feed = float(prog.f[0]) if prog.f[0] > 0 else 1800.0
        return bool(prog.extruding[0]), float(dist) / (feed / 60.0)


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
            elif starts_layer(self.z, z):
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
