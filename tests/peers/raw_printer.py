"""A test-side printer with precise control: instant ok, Marlin's N/checksum rules, and faults.

It records every accepted command in order (`received`) and every raw line (`raw`). Faults:
`resend_at` (refuse a line once with Error + Resend + ok), `drop_ok_at` (accept a line but lose
its ok), `hold` (accept lines but send no ok, so the daemon's buffer fills), `reset()` (board
reset: `start`, numbering forgotten), `vanish()`/`restore()` (the port disappears and comes back
at the same path), `say()` (any output, e.g. an error). M112 halts it.
"""
from __future__ import annotations

import os
import re
import threading
import time
import tty
from typing import Iterable

_N = re.compile(rb"^N(-?\d+)\s*")


def _checksum(data: bytes) -> int:
    cs = 0
    for b in data:
        cs ^= b
    return cs


class RawPrinter:
    def __init__(self, link: str, resend_at: Iterable[int] = (), drop_ok_at: Iterable[int] = ()) -> None:
        self.link = link
        self.resend_at = set(resend_at)
        self.drop_ok_at = set(drop_ok_at)
        self.received: list[str] = []
        self.raw: list[bytes] = []
        self.hold = threading.Event()
        self.halted = False
        self.last_n = 0
        self.errors = 0
        self.held = 0     # oks not sent while hold was set
        self._lock = threading.Lock()
        self._open()

    # ---- port ----------------------------------------------------------------------------
    def _open(self) -> None:
        self.master, slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(slave)
        self.slave_path = os.ttyname(slave)
        os.close(slave)
        if os.path.lexists(self.link):
            os.unlink(self.link)
        os.symlink(self.slave_path, self.link)
        self._alive = True
        self._thread = threading.Thread(target=self._run, args=(self.master,), daemon=True)
        self._thread.start()

    def vanish(self) -> None:
        """Unplug: the port closes and its path disappears."""
        self._alive = False
        os.unlink(self.link)
        os.close(self.master)
        self._thread.join(2)

    def restore(self) -> None:
        """Plug back in: a fresh board at the same path."""
        self.last_n = 0
        self.halted = False
        self._open()

    def reset(self) -> None:
        """Board reset: numbering forgotten, `start` printed."""
        with self._lock:
            self.last_n = 0
            self.halted = False
            self._say(b"start\n")

    def __enter__(self) -> "RawPrinter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._alive:
            self._alive = False
            try:
                os.close(self.master)
            except OSError:
                pass
            if os.path.islink(self.link):
                os.unlink(self.link)

    def release(self) -> None:
        """End a hold: the withheld oks go out."""
        with self._lock:
            self.hold.clear()
            self._say(b"ok\n" * self.held)
            self.held = 0

    def say(self, text: str) -> None:
        with self._lock:
            self._say(text.encode() + b"\n")

    def _say(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except OSError:
            pass

    # ---- protocol ------------------------------------------------------------------------
    def _run(self, fd: int) -> None:
        buf = b""
        while self._alive:
            try:
                data = os.read(fd, 4096)
            except OSError:
                if not self._alive:
                    return
                time.sleep(0.01)   # nobody has the slave open yet
                continue
            buf += data
            *lines, buf = buf.split(b"\n")
            for line in lines:
                with self._lock:
                    self._line(line.strip())

    def _line(self, line: bytes) -> None:
        if not line:
            return
        self.raw.append(line)
        if b"M112" in line:
            self.received.append("M112")
            self.halted = True
            self._say(b"Error:Printer halted. kill() called!\n")
            return
        if self.halted:
            return
        m = _N.match(line)
        if m:
            n = int(m.group(1))
            body, _, cs = line.rpartition(b"*")
            if not cs.isdigit() or int(cs) != _checksum(body):
                return self._error(b"checksum mismatch")
            command = body[m.end():].decode().strip()
            if n != self.last_n + 1 and not command.startswith("M110"):
                return self._error(b"Line Number is not Last Line Number+1")
            if n in self.resend_at:
                self.resend_at.discard(n)
                return self._error(b"checksum mismatch")
            self.last_n = n
            if n in self.drop_ok_at:
                self.drop_ok_at.discard(n)
                self.received.append(body[m.end():].decode().strip())
                return
        else:
            command = line.decode().strip()
        if command.startswith("M110"):
            mm = re.search(r"N(-?\d+)", command[4:])
            self.last_n = int(mm.group(1)) if mm else self.last_n
            self._say(b"ok\n")
            return
        self.received.append(command)
        if self.hold.is_set():
            self.held += 1
        elif command.startswith("M105"):
            self._say(b"ok T:21.0 /0.0 B:20.5 /0.0\n")
        elif command.startswith("M115"):
            self._say(b"FIRMWARE_NAME:RawTestPrinter PROTOCOL_VERSION:1.0\nok\n")
        else:
            self._say(b"ok\n")

    def _error(self, what: bytes) -> None:
        self.errors += 1
        self._say(b"Error:" + what + b", Last Line: %d\nResend: %d\nok\n" % (self.last_n, self.last_n + 1))
