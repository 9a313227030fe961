"""The daemon's firmware face: speaks Marlin to the print host over the pty.

What the host sees is what a Marlin board would say: one `ok` per accepted command, checksum
and line-number errors with `Resend:`, M110 resetting the number, nothing for blank lines, and
`echo:busy: processing` while an `ok` is being withheld (so OctoPrint never times out).

Decisions are delegated to a `HostHandler` (the service): whether a command fits in the buffer
(ok now or later), what to do with immediate commands (their answer comes from the printer and
is passed back through `send`), and emergency stops spotted in the raw bytes.
"""
from __future__ import annotations

import asyncio
import errno
import logging
import os
import time
from typing import Protocol

from . import lineproto
from .ptylink import PtyLink

log = logging.getLogger("sublayer.host")

BUSY_INTERVAL = 2.0     # s, keep-alive period while an ok is held (Marlin's default)
MAX_OUTBUF = 64 * 1024  # bytes kept for a host that stopped reading; older output is dropped
MAX_LINE = 512          # bytes; longer host lines are answered with an error, never forwarded


class HostHandler(Protocol):
    def host_emergency(self, raw: bytes) -> None: ...
    def host_command(self, command: str, code: str) -> bool: ...   # True: room, ok now; False: hold the ok
    def host_immediate(self, command: str) -> None: ...  # answer later via HostSide.send
    def host_reset(self) -> None: ...                    # M110 (a new session or print start)
    def host_batch(self, begin: bool) -> None: ...       # around each batch of host lines (one read)


class HostSide:
    def __init__(self, link: PtyLink, immediate: frozenset[str], handler: HostHandler) -> None:
        self.link = link
        self.immediate = immediate
        self.handler = handler
        self.last_n = 0            # last accepted line number
        self.owed_oks = 0          # oks withheld because the buffer was full
        self.waiting_answers = 0   # immediate commands whose answer the printer still owes
        self.lines_received = 0    # accepted commands (immediate and buffered)
        self.errors = 0            # checksum / number / malformed lines
        self.last_rx = 0.0
        self._last_tx = 0.0
        self._inbuf = b""
        self._cork: bytearray | None = None
        self._outbuf = bytearray()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._busy_task: asyncio.Task | None = None
        self._writer_on = False

    # ---- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self.link.master, self._on_readable)
        self._busy_task = self._loop.create_task(self._keepalive())

    def stop(self) -> None:
        if self._loop:
            self._loop.remove_reader(self.link.master)
            if self._writer_on:
                self._loop.remove_writer(self.link.master)
        if self._busy_task:
            self._busy_task.cancel()

    def state(self) -> dict:
        return {"last_n": self.last_n, "owed_oks": self.owed_oks, "waiting_answers": self.waiting_answers,
                "lines_received": self.lines_received, "errors": self.errors,
                "outbuf": len(self._outbuf), "link": self.link.link or self.link.slave_path}

    @property
    def connected(self) -> bool:
        """A host counts as connected while it has spoken in the last minute."""
        return self.last_rx > 0 and time.monotonic() - self.last_rx < 60.0

    # ---- output --------------------------------------------------------------------------
    def send(self, text: str) -> None:
        """Send one line to the host (newline added)."""
        self._write(text.encode("ascii", "replace") + b"\n")

    def cork(self) -> None:
        """Collect output until uncork(): one write for a batch of answers."""
        if self._cork is None:
            self._cork = bytearray()

    def uncork(self) -> None:
        if self._cork is not None:
            data, self._cork = bytes(self._cork), None
            if data:
                self._write(data)

    def release_oks(self, n: int | None = None) -> int:
        """Send up to n withheld oks (all if None); returns how many were sent."""
        k = self.owed_oks if n is None else min(n, self.owed_oks)
        if k:
            self.owed_oks -= k
            self._write(b"ok\n" * k)
        return k

    def answered(self) -> None:
        """An immediate command's answer has been relayed."""
        self.waiting_answers = max(0, self.waiting_answers - 1)

    def _write(self, data: bytes) -> None:
        if self._cork is not None:   # _last_tx is set when the batch is written
            self._cork += data
            return
        self._last_tx = time.monotonic()
        if self._outbuf:
            self._outbuf += data
        else:
            try:
                n = os.write(self.link.master, data)
            except BlockingIOError:
                n = 0
            except OSError as exc:
                log.warning("host write failed: %s", exc.strerror)
                return
            if n < len(data):
                self._outbuf += data[n:]
        if len(self._outbuf) > MAX_OUTBUF:
            # Nobody reads the pty: keep only the newest output, whole lines.
            cut = self._outbuf.find(b"\n", len(self._outbuf) - MAX_OUTBUF) + 1
            del self._outbuf[:cut]
        if self._outbuf and not self._writer_on and self._loop:
            self._loop.add_writer(self.link.master, self._on_writable)
            self._writer_on = True

    def _on_writable(self) -> None:
        try:
            n = os.write(self.link.master, self._outbuf)
            del self._outbuf[:n]
        except BlockingIOError:
            return
        except OSError:
            self._outbuf.clear()
        if not self._outbuf and self._loop:
            self._loop.remove_writer(self.link.master)
            self._writer_on = False

    async def _keepalive(self) -> None:
        while True:
            await asyncio.sleep(BUSY_INTERVAL / 2)
            if (self.owed_oks or self.waiting_answers) and time.monotonic() - self._last_tx >= BUSY_INTERVAL:
                self.send("echo:busy: processing")

    # ---- input ---------------------------------------------------------------------------
    def _on_readable(self) -> None:
        try:
            data = os.read(self.link.master, 65536)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno != errno.EIO:
                log.warning("host read failed: %s", exc.strerror)
            return
        if data:
            self.feed(data)

    def feed(self, data: bytes) -> None:
        """Take bytes as read from the host: whole lines are handled, a partial one kept."""
        self.last_rx = time.monotonic()
        if self._inbuf:
            data = self._inbuf + data
        if b"\r" in data:
            data = data.replace(b"\r", b"\n")
        lines = data.split(b"\n")
        self._inbuf = lines.pop()
        if len(self._inbuf) > MAX_LINE:
            lines.append(self._inbuf)
            self._inbuf = b""
        if not lines:   # part of a line: nothing to answer yet
            return
        # Answers to this batch of lines go out in one write, after the handler has acted on
        # the whole batch (one write to the printer for all the lines it can take now).
        self.cork()
        fast, code_of = lineproto.fast_command, lineproto.command_code
        try:
            self.handler.host_batch(True)
            try:
                for raw in lines:
                    try:
                        if b"M112" not in raw and len(raw) <= MAX_LINE:
                            command = fast(raw, self.last_n + 1)
                            if command is not None:   # the usual well-formed next line
                                self.last_n += 1
                                self._accept(command, code_of(command))
                                continue
                        self.handle_line(raw)
                    except Exception:  # one bad line must never take the daemon down
                        log.exception("host line %r", raw[:80])
                        self.errors += 1
            finally:
                self.handler.host_batch(False)
        finally:
            self.uncork()

    def handle_line(self, raw: bytes) -> None:
        """One line by the full parser (feed() takes well-formed next lines on a fast path
        that gives the same result)."""
        if b"M112" in raw and lineproto.has_m112(raw):
            self.handler.host_emergency(raw)
            return
        if not raw.strip():
            return
        if len(raw) > MAX_LINE:
            self.errors += 1
            self.send(f"Error:line too long, Last Line: {self.last_n}")
            self._resend()
            return
        hl = lineproto.parse_host_line(raw)
        if hl.status == "empty":
            return
        if hl.status == "bad_number":
            return self._error("Line Number is not Last Line Number+1")
        code = lineproto.command_code(hl.command)
        if hl.number is not None and hl.number != self.last_n + 1 and code != "M110":
            return self._error("Line Number is not Last Line Number+1")
        if hl.status == "bad_checksum":
            return self._error("checksum mismatch")
        if hl.status == "no_checksum":
            return self._error("No Checksum with line number")
        if hl.status == "checksum_unnumbered":
            return self._error("No Line Number with checksum")
        if hl.status == "non_ascii":
            if hl.number is not None:
                return self._error("checksum mismatch")
            self.send("echo:Unknown command: (non-ASCII)")
            self.send("ok")
            return
        if hl.number is not None:
            self.last_n = hl.number
        self._accept(hl.command, code)

    def _accept(self, command: str, code: str) -> None:
        if code == "M110":
            n = lineproto.n_param(command)
            if n is not None:
                self.last_n = n
            self.handler.host_reset()
            self.send("ok")
            return
        if not command:
            self.send("ok")
            return
        self.lines_received += 1
        if code in self.immediate:
            self.waiting_answers += 1
            self.handler.host_immediate(command)
            return
        if self.handler.host_command(command, code) and not self.owed_oks:
            self._write(b"ok\n")
        else:
            self.owed_oks += 1

    def _error(self, what: str) -> None:
        self.errors += 1
        self.send(f"Error:{what}, Last Line: {self.last_n}")
        self._resend()

    def _resend(self) -> None:
        self.send(f"Resend: {self.last_n + 1}")
        self.send("ok")
