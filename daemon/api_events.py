"""WebSocket fan-out of the daemon's events to dashboard clients.

One hub task reads the daemon's EventBus once for all clients. "status" events only mark the
status dirty: a ticker sends one snapshot, serialised once, at most every `interval` seconds
(and every `idle` seconds regardless, so charts keep moving). Other events ("layer", "log")
go out as they come. Each client has its own bounded queue and writer task: a slow phone loses
its oldest messages (and is told how many) instead of holding up the others or the serial path.
"""
from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import time
from typing import Any, Callable

from aiohttp import WSCloseCode, WSMsgType, web

from . import api_shapes

log = logging.getLogger("sublayer.api")


class _Client:
    def __init__(self, ws: web.WebSocketResponse, size: int) -> None:
        self.ws = ws
        self.size = size
        self.queue: collections.deque[str] = collections.deque()
        self.wake = asyncio.Event()
        self.dropped = 0

    def push(self, text: str) -> None:
        if len(self.queue) >= self.size:
            self.queue.popleft()
            self.dropped += 1
        self.queue.append(text)
        self.wake.set()

    async def write(self) -> None:
        try:
            while not self.ws.closed:
                await self.wake.wait()
                self.wake.clear()
                if self.dropped:
                    count, self.dropped = self.dropped, 0
                    await self.ws.send_str(json.dumps({"type": "dropped", "count": count}))
                while self.queue and not self.ws.closed:
                    await self.ws.send_str(self.queue.popleft())
        except (ConnectionError, RuntimeError):
            pass   # the client went away; serve() notices and unregisters


class EventHub:
    def __init__(self, daemon: Any, interval: float = 0.25, idle: float = 1.0, client_queue: int = 64,
                 dumps: Callable[[Any], str] = json.dumps) -> None:
        self.daemon = daemon
        self.dumps = dumps
        self.interval = interval
        self.idle = idle
        self.client_queue = client_queue
        self.clients: set[_Client] = set()
        self.sent_status = 0
        self.sent_events = 0
        self._dirty = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self._closing = False

    # -- lifecycle
    def start(self) -> None:
        self._closing = False
        if not self._tasks:
            self._tasks = [asyncio.ensure_future(self._read_bus()), asyncio.ensure_future(self._tick())]

    async def close(self) -> None:
        for client in list(self.clients):
            # GOING_AWAY tells the dashboard the daemon is restarting: it reconnects.
            with contextlib.suppress(Exception):
                await client.ws.close(code=WSCloseCode.GOING_AWAY, message=b"daemon stopping")
        self._closing = True
        for task in self._tasks:
            task.cancel()
        # Python 3.11's wait_for can swallow a cancel that lands as its inner wait completes
        # (bpo-42130); the loops also check _closing, and shutdown never waits for them long.
        if self._tasks:
            await asyncio.wait(self._tasks, timeout=2.0)
        self._tasks = []

    # -- state
    def status(self) -> dict:
        snap = api_shapes.status(self.daemon.snapshot())
        snap["api"] = self.stats()
        return snap

    def stats(self) -> dict:
        bus = getattr(self.daemon, "bus", None)
        return {"ws_clients": len(self.clients), "events_dropped": getattr(bus, "dropped", 0),
                "ws_status_sent": self.sent_status, "ws_events_sent": self.sent_events}

    # -- clients
    async def serve(self, ws: web.WebSocketResponse) -> None:
        """Run one client until it disconnects. Messages from it are ignored."""
        client = _Client(ws, self.client_queue)
        self.clients.add(client)
        writer = asyncio.ensure_future(client.write())
        try:
            client.push(self.dumps({"type": "hello", "time": time.time(), "status": self.status()}))
            async for msg in ws:
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self.clients.discard(client)
            writer.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await writer

    def broadcast(self, text: str) -> None:
        for client in list(self.clients):
            client.push(text)

    # -- tasks
    async def _read_bus(self) -> None:
        bus = getattr(self.daemon, "bus", None)
        if bus is None:
            return
        queue = bus.subscribe()
        try:
            while True:
                event = await queue.get()
                if event.get("type") == "status":
                    self._dirty.set()
                elif self.clients:
                    if event.get("type") == "layer":
                        event = {**api_shapes.layer_stats(event), "type": "layer"}
                    self.sent_events += 1
                    self.broadcast(self.dumps(event))
        finally:
            bus.unsubscribe(queue)

    async def _tick(self) -> None:
        while not self._closing:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._dirty.wait(), self.idle)
            self._dirty.clear()
            if self.clients:
                try:
                    text = self.dumps({"type": "status", "time": time.time(), "status": self.status()})
                except Exception:   # a broken snapshot must not end the fan-out
                    log.exception("daemon.snapshot() failed")
                else:
                    self.sent_status += 1
                    self.broadcast(text)
            await asyncio.sleep(self.interval)
