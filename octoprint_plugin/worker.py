"""One background thread that runs queued tasks in order, one at a time.

The plugin uses one for processing uploads (CPU-bound, so one at a time keeps OctoPrint's own
threads responsive on a Pi) and one for talking to the daemon (so an event handler never
waits on the network, and a cancel is sent after the mesh upload that preceded it).
A key already queued or running is not queued again.
"""
from __future__ import annotations

import logging
import queue
import threading
from typing import Any, Callable, Dict, Hashable, List, Optional

_STOP = object()


class Worker:
    def __init__(self, name: str, logger: Optional[logging.Logger] = None) -> None:
        self._queue: "queue.Queue[Any]" = queue.Queue()
        self._lock = threading.Lock()
        self._keys: List[Hashable] = []
        self._running: Optional[Hashable] = None
        self._logger = logger or logging.getLogger(__name__)
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, key: Hashable, task: Callable[[], Any]) -> bool:
        """Queue task unless a task with this key is queued or running; True if queued."""
        with self._lock:
            if key is not None and (key in self._keys or key == self._running):
                return False
            self._keys.append(key)
        self._queue.put((key, task))
        return True

    def status(self) -> Dict[str, Any]:
        with self._lock:
            return {"running": self._running, "queued": [k for k in self._keys]}

    def idle(self) -> bool:
        with self._lock:
            return self._running is None and not self._keys

    def join(self, timeout: Optional[float] = None) -> bool:
        """Wait until everything queued so far has run; True if the queue drained in time."""
        done = threading.Event()
        self._queue.put((None, done.set))
        with self._lock:
            self._keys.append(None)
        return done.wait(timeout)

    def stop(self, timeout: float = 5.0) -> None:
        self._queue.put(_STOP)
        self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            key, task = item
            with self._lock:
                self._keys.remove(key)
                self._running = key
            try:
                task()
            except Exception:
                # A task reports its own errors; this only keeps the thread alive for the next.
                self._logger.exception("task %r failed", key)
            finally:
                with self._lock:
                    self._running = None
