"""Cuts the accepted host stream into layers and owns the bounded buffer ahead of the printer.

Order guarantee: `pop()` yields every accepted line exactly once, in order, except that a
whole layer may be replaced by the engine's lines for it. Nothing else reorders or drops
lines, except `cancel()` (an explicit drop of what is buffered, counted).

Without an engine the assembler is a transparent pass-through holding at most one line: the
host's ok waits until the previous line went to the printer. With an engine, lines collect
into the current layer; when the engine says a layer is complete it is processed in a worker
thread with a deadline (config `buffer.layer_deadline` x the previous layer's estimated print
time). A layer not done in time, or whose engine raised, goes to the printer as the host sent
it, and the engine is told (`passthrough`) so its state stays in sync.

Engine calls: `feed` on the loop thread; `process`, `passthrough` and `close` in one worker
thread, so they never overlap each other.
"""
from __future__ import annotations

import asyncio
import concurrent.futures as cf
import logging
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Callable, Optional, Protocol

from .layercut import ZLayers
from .lineproto import strip_comment

log = logging.getLogger("sublayer.assembler")

PASS_AHEAD = 1         # lines waiting in pass-through: the host's next line overlaps the printer's ok
IDLE_CLOSE = 0.3       # s without host lines while the printer waits: close the open layer
MIN_DEADLINE = 0.05    # s; a layer always gets at least this long
FIRST_DEADLINE = 2.0   # s for the first processed layer, before any print time is known


class LayerEngine(Protocol):
    def feed(self, line: str) -> Optional[int]: ...
    def process(self, layer_index: int) -> tuple[list[str], dict]: ...
    def passthrough(self, layer_index: int) -> None: ...
    def close(self) -> Optional[int]: ...   # end of stream / idle: close the open layer, return its index


class IdentityEngine:
    """Layers by the Z rule, returned unchanged: the reference engine for tests and demos."""

    def __init__(self, delay: float = 0.0, slow_layers: frozenset[int] = frozenset(),
                 fail_layers: frozenset[int] = frozenset()) -> None:
        self.cut = ZLayers()
        self.layers: dict[int, list[str]] = {0: []}
        self.delay, self.slow_layers, self.fail_layers = delay, slow_layers, fail_layers
        self.passed: list[int] = []

    def feed(self, line: str) -> Optional[int]:
        closed = self.cut.feed(line)
        self.layers.setdefault(self.cut.index, []).append(line)
        if closed is not None:
            # the line that closed a layer belongs to the next one
            self.layers[closed] = self.layers.get(closed, [])
        return closed

    def close(self) -> Optional[int]:
        if not self.layers.get(self.cut.index):
            return None
        return self.cut.close()

    def process(self, layer_index: int) -> tuple[list[str], dict]:
        if layer_index in self.slow_layers:
            time.sleep(self.delay)
        if layer_index in self.fail_layers:
            raise RuntimeError(f"layer {layer_index} failed on purpose")
        lines = self.layers.pop(layer_index, [])
        return lines, {"lines": len(lines)}

    def passthrough(self, layer_index: int) -> None:
        self.layers.pop(layer_index, None)
        self.passed.append(layer_index)


@dataclass
class Segment:
    lines: deque
    index: Optional[int] = None          # layer index when the engine handles it
    original: list = field(default_factory=list)
    future: Optional[cf.Future] = None
    engine: object = None
    deadline: float = 0.0
    submitted: float = 0.0
    resolved: bool = True                # lines are final (pass-through or processed)
    timer: bool = False                  # a wake-up at the deadline is scheduled


class Assembler:
    def __init__(self, max_layers: int, max_lines: int, layer_deadline: float,
                 wake: Callable[[], None], on_layer: Callable[[dict], None],
                 engine_factory: Optional[Callable[[], LayerEngine]] = None) -> None:
        self.max_layers, self.max_lines, self.layer_deadline = max_layers, max_lines, layer_deadline
        self.wake, self.on_layer = wake, on_layer
        self.engine_factory = engine_factory
        self.engine: Optional[LayerEngine] = engine_factory() if engine_factory else None
        self.segments: deque[Segment] = deque()
        self.open: list[str] = []            # current, incomplete layer (engine mode)
        self.timing = ZLayers()              # print-time estimate per layer, for deadlines
        self.buffered = 0                    # lines accepted, not yet popped
        self.counters = Counter()
        self.passed_reasons: Counter = Counter()
        self.last_accept = 0.0
        self._pool = cf.ThreadPoolExecutor(1, thread_name_prefix="sublayer-engine")
        self._swap = False                   # a new engine factory waits for an empty buffer
        self._loop: asyncio.AbstractEventLoop | None = None
        self._timer: asyncio.TimerHandle | None = None

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()

    def stop(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    def state(self) -> dict:
        return {"engine": type(self.engine).__name__ if self.engine else None,
                "buffered": self.buffered, "segments": len(self.segments), "open": len(self.open),
                "layers": self.layers_buffered, **self.counters, "passed_reasons": dict(self.passed_reasons)}

    @property
    def layers_buffered(self) -> int:
        return sum(1 for s in self.segments if s.index is not None)

    def has_room(self) -> bool:
        return self.room() > 0

    def room(self) -> int:
        """How many more host lines fit before the buffer is full."""
        if self.engine is None:
            return PASS_AHEAD + 1 - self.buffered
        if self.layers_buffered >= self.max_layers:
            return 0
        return self.max_lines - self.buffered

    # ---- input ---------------------------------------------------------------------------
    def accept(self, line: str) -> bool:
        """Take one host command; returns whether there is room for another (ok now)."""
        if self._swap and self.buffered == 0 and not self.open:
            self.new_job()
        self.buffered += 1
        self.counters["accepted"] += 1
        self.last_accept = time.monotonic()
        if self.engine is None:
            segments = self.segments
            if segments and segments[-1].index is None:
                segments[-1].lines.append(line)
            else:
                self.segments.append(Segment(deque([line])))
            self.wake()
            return self.buffered <= PASS_AHEAD   # room() > 0, as below
        else:
            closed = self.engine.feed(line)
            self.timing.feed(line)
            if closed is not None:
                self._close_open(closed)
            self.open.append(line)
            if len(self.open) >= self.max_lines:   # no boundary in sight: never hold the host forever
                self._close_open(self.engine.close(), reason="too long")
            self._arm_idle()
        self.wake()
        return self.has_room()

    def _close_open(self, index: Optional[int], reason: str = "") -> None:
        lines, self.open = self.open, []
        if index is None:
            if lines:
                self.segments.append(Segment(deque(lines)))
            return
        seg = Segment(deque(), index=index, original=lines, engine=self.engine, resolved=False)
        now = time.monotonic()
        prev = self.timing.durations.get(self.timing.index - 1, 0.0)
        budget = max(MIN_DEADLINE, self.layer_deadline * prev) if prev > 0 else FIRST_DEADLINE
        seg.submitted, seg.deadline = now, now + budget
        if reason:
            self._resolve(seg, None, reason)
        else:
            seg.future = self._pool.submit(self.engine.process, index)
            seg.future.add_done_callback(lambda _f: self._loop.call_soon_threadsafe(self.wake))
        self.segments.append(seg)

    def _arm_idle(self) -> None:
        if self._timer is None and self._loop is not None:
            self._timer = self._loop.call_later(IDLE_CLOSE, self._idle)

    def _idle(self) -> None:
        """Host quiet and the printer has nothing left: close the open layer (end of print)."""
        self._timer = None
        if not self.open or self.engine is None:
            return
        if time.monotonic() - self.last_accept < IDLE_CLOSE or any(s.lines or not s.resolved for s in self.segments):
            self._arm_idle()
            return
        index = self.engine.close()
        self._close_open(index)
        self.wake()

    # ---- output --------------------------------------------------------------------------
    def pop(self, limit: Optional[int] = None) -> Optional[str]:
        """Next line for the printer, or None (nothing ready, the head layer is processing, or
        the next line is longer than `limit` characters: it stays first in line)."""
        segments = self.segments
        while segments:
            seg = segments[0]
            if not seg.resolved and not self._try_resolve(seg):
                return None
            lines = seg.lines
            if lines:
                if limit is not None and len(lines[0]) > limit:
                    return None
                line = lines.popleft()
                # a layer's original lines are released when its replacement has drained
                if seg.index is None:
                    self.buffered -= 1
                elif not lines:
                    self.buffered -= len(seg.original)
                    segments.popleft()
                return line
            if seg.index is None and len(segments) == 1:
                return None   # kept for the next line: pass-through makes no segment per line
            segments.popleft()
        return None

    def _try_resolve(self, seg: Segment) -> bool:
        if seg.future.done():
            try:
                lines, stats = seg.future.result()
            except Exception as exc:  # the engine failed: the layer goes through as sent
                log.warning("layer %s: engine raised %s: %s; passing it through", seg.index,
                            type(exc).__name__, exc)
                self._resolve(seg, None, f"error: {type(exc).__name__}")
                return True
            self._resolve(seg, (list(lines), stats or {}), "")
            return True
        now = time.monotonic()
        if now >= seg.deadline - 0.0005:
            log.warning("layer %s not processed within %.2f s; passing it through", seg.index,
                        seg.deadline - seg.submitted)
            self._resolve(seg, None, "deadline")
            return True
        if not seg.timer:
            seg.timer = True
            self._loop.call_later(seg.deadline - now, self.wake)
        return False

    def _resolve(self, seg: Segment, result: Optional[tuple[list, dict]], reason: str) -> None:
        seg.resolved = True
        took = time.monotonic() - seg.submitted
        info = {"index": seg.index, "lines_in": len(seg.original), "time_ms": round(took * 1000, 1),
                "estimated_print_s": round(self.timing.durations.get(seg.index, 0.0), 2)}
        if result is None:
            seg.lines = deque(seg.original)
            self.counters["layers_passed"] += 1
            self.passed_reasons[reason] += 1
            engine = seg.engine
            self._pool.submit(engine.passthrough, seg.index)
            info.update(status="passed", reason=reason, lines_out=len(seg.original), stats={},
                        before=seg.original, after=seg.original)
        else:
            # A comment-only line would get no ok from the printer (and stall ping-pong): send
            # commands only, as a host does.
            lines = [c for c in map(strip_comment, result[0]) if c]
            stats = result[1]
            seg.lines = deque(lines)
            engine_reason = stats.get("passed") if isinstance(stats, dict) else None
            if isinstance(engine_reason, str) and engine_reason:
                # the engine chose to leave this layer as sent (first layer, placing the mesh...)
                self.counters["layers_passed"] += 1
                self.passed_reasons[engine_reason] += 1
                info.update(status="passed", reason=engine_reason, lines_out=len(lines), stats=stats,
                            before=seg.original, after=lines)
            else:
                self.counters["layers_processed"] += 1
                info.update(status="processed", reason=None, lines_out=len(lines), stats=stats,
                            before=seg.original, after=lines)
        if not seg.lines:   # an empty replacement still releases the layer's buffer share
            self.buffered -= len(seg.original)
            seg.original = []
        self.on_layer(info)

    # ---- job control ---------------------------------------------------------------------
    def cancel(self) -> int:
        """Drop everything buffered (not yet popped); a fresh engine starts the next job."""
        dropped = self.buffered
        self.segments.clear()
        self.open = []
        self.buffered = 0
        self.counters["dropped"] += dropped
        self.new_job()
        return dropped

    def new_job(self) -> None:
        """Start a fresh engine if nothing is buffered (M110 at print start, after a cancel)."""
        if self.buffered == 0 and not self.open:
            self.engine = self.engine_factory() if self.engine_factory else None
            self.timing = ZLayers()
            self._swap = False

    def set_engine_factory(self, factory: Optional[Callable[[], LayerEngine]]) -> None:
        """Use a new engine (new mesh, or None) from the next point where nothing is buffered."""
        self.engine_factory = factory
        self._swap = True
        self.new_job()

    def flush(self) -> int:
        """Send what is buffered without waiting for the engine: pending layers pass through."""
        n = 0
        for seg in self.segments:
            if not seg.resolved:
                self._resolve(seg, None, "flush")
                n += 1
        if self.open and self.engine is not None:
            self._close_open(self.engine.close(), reason="flush")
            n += 1
        self.wake()
        return n
