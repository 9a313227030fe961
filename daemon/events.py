"""A small in-process event bus: the daemon publishes, the API's WebSocket clients subscribe.

Subscribers get a bounded queue each; a slow subscriber loses its oldest events rather than
making the serial path wait, because the printer must never stall for a browser tab.
"""
from __future__ import annotations

import asyncio
import time
from typing import Any


class EventBus:
    def __init__(self, queue_size: int = 256) -> None:
        self._queues: set[asyncio.Queue] = set()
        self._queue_size = queue_size
        self.dropped = 0

    def publish(self, kind: str, **data: Any) -> None:
        """Never blocks; safe to call from the event loop thread only."""
        event = {"type": kind, "time": time.time(), **data}
        for q in list(self._queues):
            if q.full():
                try:
                    q.get_nowait()
                    self.dropped += 1
                except asyncio.QueueEmpty:
                    pass
            q.put_nowait(event)

    def subscribe(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(self._queue_size)
        self._queues.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        self._queues.discard(q)

    @property
    def subscribers(self) -> int:
        return len(self._queues)
