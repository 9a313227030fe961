"""Print hosts for the daemon's pty: a pyserial client that prints like OctoPrint, and printcore.

SerialHost: `N0 M110 N0` hello, ping-pong (one line in flight), N/checksum on every line,
rewinds on `Resend:`, `ok` sends the next line. It can corrupt chosen lines' checksums on
their first send to exercise the daemon's firmware face.
"""
from __future__ import annotations

import re
import time
from typing import Iterable, Optional

import serial

_RESEND = re.compile(r"^(?:resend|rs)[:\s]\s*N?:?\s*(\d+)", re.IGNORECASE)


def checksum(data: bytes) -> int:
    cs = 0
    for b in data:
        cs ^= b
    return cs


def numbered(n: int, command: str) -> bytes:
    body = f"N{n} {command}".encode()
    return body + b"*" + str(checksum(body)).encode() + b"\n"


class HostTimeout(AssertionError):
    pass


class SerialHost:
    def __init__(self, port: str, timeout: float = 10.0) -> None:
        self.ser = serial.Serial(port, 250000, timeout=0.05)
        self.timeout = timeout
        self.messages: list[str] = []    # every non-ok line the daemon said
        self.oks = 0
        self.resends = 0
        self._buf = b""

    def close(self) -> None:
        self.ser.close()

    def readline(self, deadline: float) -> str:
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line, self._buf = self._buf[:nl], self._buf[nl + 1:]
                return line.decode("ascii", "replace").strip()
            if time.monotonic() > deadline:
                raise HostTimeout(f"no answer from the daemon; last messages {self.messages[-5:]}")
            self._buf += self.ser.read(self.ser.in_waiting or 1)

    def wait_ok(self) -> str:
        """Lines up to the next ok; returns the ok line. busy: resets the timeout as in OctoPrint."""
        deadline = time.monotonic() + self.timeout
        while True:
            line = self.readline(deadline)
            if not line:
                continue
            if line.startswith("ok"):
                self.oks += 1
                return line
            self.messages.append(line)
            if "busy:" in line:
                deadline = time.monotonic() + self.timeout

    def command(self, command: str) -> str:
        """An unnumbered command (as a terminal would send it); returns its ok line."""
        self.ser.write(command.encode() + b"\n")
        return self.wait_ok()

    def hello(self) -> None:
        self.ser.write(numbered(0, "M110 N0"))
        self.wait_ok()

    def print_lines(self, lines: Iterable[str], corrupt: Iterable[int] = (), start: int = 1,
                    raw_extra: Optional[dict] = None) -> int:
        """Send lines numbered from `start`, ping-pong; returns the number of lines sent.

        corrupt: line numbers sent once with a wrong checksum. raw_extra: {line number: bytes}
        written unnumbered just before that line (malformed input, immediates).
        """
        lines = list(lines)
        corrupt, raw_extra = set(corrupt), dict(raw_extra or {})
        n, end = start, start + len(lines)
        while n < end:
            if n in raw_extra:
                self.ser.write(raw_extra.pop(n))
            data = numbered(n, lines[n - start])
            if n in corrupt:
                corrupt.discard(n)
                data = data.replace(b"*", b"*1", 1)
            self.ser.write(data)
            n = self._after_send(n)
        return len(lines)

    def print_window(self, lines: list[str], window: int, start: int = 1) -> None:
        """Keep up to `window` lines without their ok (a streaming host); no fault handling."""
        data = [numbered(n, c) for n, c in enumerate(lines, start)]
        sent = acked = 0
        deadline = time.monotonic() + self.timeout
        while acked < len(data):
            if sent < len(data) and sent - acked < window:
                k = min(window - (sent - acked), len(data) - sent)
                self.ser.write(b"".join(data[sent:sent + k]))
                sent += k
            line = self.readline(deadline)
            if line.startswith("ok"):
                acked += 1
                self.oks += 1
                deadline = time.monotonic() + self.timeout
            elif line:
                self.messages.append(line)

    def _after_send(self, n: int) -> int:
        """Read until the ok; a Resend: before it moves the pointer back."""
        deadline = time.monotonic() + self.timeout
        nxt = n + 1
        while True:
            line = self.readline(deadline)
            if not line:
                continue
            m = _RESEND.match(line)
            if m:
                self.resends += 1
                nxt = int(m.group(1))
                continue
            if line.startswith("ok"):
                self.oks += 1
                return nxt
            self.messages.append(line)
            if "busy:" in line:
                deadline = time.monotonic() + self.timeout


def printcore_print(port: str, lines: list[str], timeout: float = 30.0) -> list[str]:
    """Print with Printrun's printcore (an independent host); returns what it logged."""
    from printrun import gcoder
    from printrun.printcore import printcore

    got: list[str] = []
    p = printcore()
    p.recvcb = lambda line: got.append(line.strip())
    p.connect(port, 250000)
    deadline = time.monotonic() + timeout
    while not p.online:
        if time.monotonic() > deadline:
            p.disconnect()
            raise HostTimeout("printcore never came online")
        time.sleep(0.05)
    p.startprint(gcoder.LightGCode(lines))
    while p.printing:
        if time.monotonic() > deadline:
            p.disconnect()
            raise HostTimeout(f"printcore print did not finish; at line {p.queueindex}")
        time.sleep(0.05)
    p.disconnect()
    return got
