"""A plain host: print a G-code file to a serial port (a printer, or the daemon's link).

What OctoPrint does, in miniature: comments stripped, `N0 M110 N0` hello, every line numbered
with a checksum, one line in flight, resend on `Resend:`. `sublayer send` uses it, and so does
`make demo` to stream the bundled print through the daemon.
"""
from __future__ import annotations

import re
import time
from typing import Callable, Iterable

import serial

from .lineproto import format_line, strip_comment

_RESEND = re.compile(r"^(?:Resend|rs)\s*:?\s*N?\s*(\d+)", re.IGNORECASE)


class SendError(RuntimeError):
    pass


def commands(lines: Iterable[str]) -> list[str]:
    return [c for c in (strip_comment(l) for l in lines) if c]


def send(port: str, lines: list[str], baudrate: int = 250000, timeout: float = 30.0,
         progress: Callable[[int, int], None] | None = None, should_stop: Callable[[], bool] | None = None) -> dict:
    """Send `lines` (commands, no comments); returns counts. Raises SendError when the other
    side goes silent for `timeout` seconds or reports a fatal error."""
    with serial.Serial(port, baudrate, timeout=0.2, write_timeout=timeout) as ser:
        history: list[str] = ["M110 N0"]
        resends = 0
        ser.reset_input_buffer()
        _write(ser, 0, "M110 N0")
        _wait_ok(ser, timeout, lambda n: None)
        i = 0
        while i < len(lines):
            if should_stop is not None and should_stop():
                break
            n = i + 1
            if len(history) <= n:
                history.append(lines[i])
            _write(ser, n, lines[i])
            target = [None]
            _wait_ok(ser, timeout, lambda k: target.__setitem__(0, k))
            if target[0] is not None and target[0] <= n:
                resends += 1
                i = max(0, target[0] - 1)
                continue
            i += 1
            if progress is not None:
                progress(i, len(lines))
    return {"sent": i, "resends": resends}


def _write(ser: serial.Serial, n: int, command: str) -> None:
    ser.write(format_line(n, command))


def _wait_ok(ser: serial.Serial, timeout: float, on_resend: Callable[[int], None]) -> None:
    deadline = time.monotonic() + timeout
    while True:
        raw = ser.readline()
        if not raw:
            if time.monotonic() > deadline:
                raise SendError(f"no answer for {timeout:.0f} s")
            continue
        line = raw.decode("ascii", "replace").strip()
        low = line.lower()
        m = _RESEND.match(line)
        if m:
            on_resend(int(m.group(1)))
            continue
        if low.startswith("ok"):
            return
        if low.startswith("busy") or low.startswith("wait"):
            deadline = time.monotonic() + timeout
            continue
        if low.startswith("error:") and ("checksum" not in low and "line number" not in low):
            raise SendError(f"printer reported: {line}")
