"""The benchmarks' one timing wrapper."""
from __future__ import annotations

import time
from typing import Callable


def timed(fn: Callable, record: Callable[[float], None], clock: Callable[[], float] | None = None) -> Callable:
    """fn wrapped so that every call hands its duration to record. clock defaults to
    time.perf_counter, looked up at each call (bench_core swaps it for the CPU clock)."""
    def wrapper(*args, **kwargs):
        now = clock or time.perf_counter
        t0 = now()
        try:
            return fn(*args, **kwargs)
        finally:
            record(now() - t0)
    return wrapper
