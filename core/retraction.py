"""How a file retracts, learnt layer by layer, the same way offline and live.

The writer needs the file's retraction (length, speeds, minimum travel) for travels it makes
itself. A live stream only has the layers so far, so both the offline command and the daemon
learn it from the layers up to the current one, and stop once enough retractions were seen:
the same file then gives the same output either way.
"""
from __future__ import annotations

from .gcode import parse
from .travel import Retraction, infer

ENOUGH = 20          # retractions seen before the settings are fixed
MAX_LINES = 20000    # or this many lines, whichever comes first


class RetractionLearner:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.current: Retraction | None = None
        self.fixed: Retraction | None = None

    def feed(self, lines: list[str]) -> None:
        """One more layer. The settings are fixed here, at a layer's end, never at a call to
        value(): a caller that asks on some layers only (live, a layer passed through is not
        asked for) learns the same as one that asks on all."""
        if self.fixed is not None:
            return
        self.lines.extend(lines)
        seen = parse(self.lines)
        self.current = infer(seen)
        if int((seen.de < -1e-6).sum()) >= ENOUGH or len(self.lines) > MAX_LINES:
            self.fixed, self.lines = self.current, []

    def value(self) -> Retraction:
        if self.fixed is not None:
            return self.fixed
        if self.current is None:
            self.current = infer(parse(self.lines))
        return self.current
