"""The daemon's host face: drives the printer over its serial port like a careful host.

Every line goes out numbered with a checksum and stays in a resend history; `Resend:`/`rs`
rewinds to the asked line and everything after it (Marlin drops its whole receive buffer).
Flow control is ping-pong (one line in flight) unless `printer.rx_buffer` > 0, then character
counting keeps as many lines in flight as fit in the firmware's receive buffer.

Lines come from two places: `send_immediate` (host commands that bypass the layer buffer; their
`ok ...` answer is handed back for relaying) and a `source` callable that yields the next
buffered line or None. A board reset (`start`), a halt, or a vanished port is reported to the
handler, which aborts the job: a freshly reset board never gets the rest of a half job.
"""
from __future__ import annotations

import asyncio
import logging
import os
import re
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Optional, Protocol

import serial

from . import lineproto

log = logging.getLogger("sublayer.printer")

HELLO_RETRY = 2.0        # s between M110 hellos while the board boots
RESEND_OK_GRACE = 0.05   # s to wait after the first Resend: for the ok Marlin sends with it
HISTORY = 1024           # lines kept for resends
_RECOVERABLE = ("checksum", "line number", "expected line", "last line", "missing")
_HALTED = ("halted", "kill", "maxtemp", "mintemp", "thermal", "heating failed", "runaway", "stopped")
_TEMP = re.compile(r"\b([TBC]\d?):\s*(-?\d+(?:\.\d+)?)\s*(?:/\s*(-?\d+(?:\.\d+)?))?")
_RESEND = re.compile(r"^(?:resend|rs)[:\s]\s*N?:?\s*(\d+)", re.IGNORECASE)


class PrinterHandler(Protocol):
    def printer_output(self, line: str) -> None: ...            # relay to the host
    def printer_answer(self, line: str) -> None: ...            # the ok line answering an immediate
    def printer_lost(self, reason: str) -> None: ...            # reset / halt / port gone: abort job
    def printer_progress(self) -> None: ...                     # lines were acked: more may be pulled
    def printer_batch(self, begin: bool) -> None: ...           # around each batch of printer lines


@dataclass(slots=True)
class Entry:
    number: Optional[int]
    command: str
    tag: str      # "job" (buffered host line), "imm" (immediate, answer relayed), "hello", "probe"
    nbytes: int


def parse_temperatures(line: str) -> dict:
    return {m.group(1): [float(m.group(2)), float(m.group(3)) if m.group(3) else None]
            for m in _TEMP.finditer(line)}


class PrinterSide:
    def __init__(self, port: str, baudrate: int, handler: PrinterHandler,
                 source: Callable[[], Optional[str]], rx_buffer: int = 0,
                 timeout: float = 30.0, reconnect_interval: float = 2.0) -> None:
        self.port, self.baudrate, self.rx_buffer = port, baudrate, rx_buffer
        self.timeout, self.reconnect_interval = timeout, reconnect_interval
        self.handler, self.source = handler, source
        self.state = "disconnected"   # disconnected | connecting | operational | halted
        self.paused = False
        self.temperatures: dict = {}
        self.firmware = ""
        self.counters = {"sent": 0, "acked": 0, "resends": 0, "errors": 0, "timeouts": 0,
                         "reconnects": 0, "resets": 0}
        self._ser: serial.Serial | None = None
        self._fd: int | None = None
        self._next = 1
        self._history: dict[int, Entry] = {}
        self._inflight: deque[Entry] = deque()
        self._inflight_bytes = 0     # sum of nbytes in _inflight (character counting)
        self._rewind: deque[Entry] = deque()
        self._immediate: deque[str] = deque()
        self._swallow = 0
        self._stale = 0              # resend requests still expected from lines sent before a rewind
        self._rewound_to = -1
        self.max_inflight = 0
        self.max_inflight_bytes = 0   # most bytes in flight with more than one line (<= rx_buffer)
        self._ok_after_resend: Optional[bool] = None   # detected at the first resend
        self._resend_hold: Optional[asyncio.TimerHandle] = None
        self._inbuf = b""
        self._cork: list[bytes] | None = None
        self._batch = False          # inside a batch of printer lines: pump once, at its end
        self._pump_due = self._progress_due = False
        self._last_rx = 0.0
        self._last_hello = 0.0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task] = []

    # ---- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._tasks = [self._loop.create_task(self._supervise())]

    def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        self._close()

    def state_dict(self) -> dict:
        return {"state": self.state, "port": self.port, "baudrate": self.baudrate,
                "next": self._next, "inflight": len(self._inflight), "rewind": len(self._rewind),
                "immediate": len(self._immediate), "swallow": self._swallow,
                "ok_after_resend": self._ok_after_resend, "paused": self.paused, **self.counters}

    @property
    def connected(self) -> bool:
        return self.state in ("connecting", "operational", "halted")

    def _open(self) -> bool:
        try:
            ser = serial.Serial(self.port, self.baudrate, timeout=0, exclusive=True)
        except (serial.SerialException, OSError, ValueError):
            return False
        self._ser, self._fd = ser, ser.fileno()
        self._inbuf = b""
        self._loop.add_reader(self._fd, self._on_readable)
        self._set_state("connecting")
        self._hello()
        return True

    def _close(self) -> None:
        if self._fd is not None and self._loop:
            self._loop.remove_reader(self._fd)
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:
                pass
        self._ser = self._fd = None
        self._set_state("disconnected")

    def _set_state(self, state: str) -> None:
        if state != self.state:
            log.info("printer %s: %s -> %s", self.port, self.state, state)
            self.state = state

    def _forget(self) -> None:
        """Drop everything in flight: the board that had it is gone or reset."""
        self._inflight.clear()
        self._inflight_bytes = 0
        self._rewind.clear()
        self._immediate.clear()
        self._history.clear()
        self._swallow = 0
        self._stale = 0
        if self._resend_hold:
            self._resend_hold.cancel()
            self._resend_hold = None

    async def _supervise(self) -> None:
        """Reopen a vanished port; re-send the hello while the board boots; probe on silence."""
        while True:
            now = time.monotonic()
            if self.state == "disconnected":
                if self._open():
                    if self.counters["reconnects"] or self.counters["resets"]:
                        log.warning("printer %s connected again", self.port)
                    self.counters["reconnects"] += 1
                else:
                    await asyncio.sleep(self.reconnect_interval)
                    continue
            elif self.state == "connecting" and now - self._last_hello > HELLO_RETRY:
                self._hello()
            elif self.state == "operational" and self._inflight and now - self._last_rx > self.timeout:
                self._probe()
            await asyncio.sleep(0.2)

    # ---- sending -------------------------------------------------------------------------
    def _hello(self) -> None:
        self._forget()
        self._last_hello = self._last_rx = time.monotonic()
        self._next = 0
        self._send(Entry(None, "M110 N0", "hello", 0))

    def _probe(self) -> None:
        """No answer for printer.timeout: assume a lost ok, as OctoPrint does, and poll M105."""
        self.counters["timeouts"] += 1
        log.warning("printer silent for %.0f s with %d line(s) in flight; probing with M105",
                    self.timeout, len(self._inflight))
        self._inflight_bytes -= self._inflight.popleft().nbytes
        self._last_rx = time.monotonic()
        self._write(b"M105\n")
        self.pump()

    def job_lines_in_flight(self) -> bool:
        """The printer has not yet answered a job line sent to it."""
        return any(e.tag == "job" for e in self._inflight) or bool(self._rewind)

    def send_immediate(self, command: str) -> None:
        self._immediate.append(command)
        self.pump()

    def send_now(self, command: str) -> None:
        """Write an emergency-parser command (M108, M410, M876) at once, outside the window.

        Marlin acts on it in its receive interrupt even while a blocking command holds the
        queue; it still answers ok later, in order, so an unnumbered in-flight entry waits for it.
        """
        data = command.encode("ascii", "replace") + b"\n"
        self._inflight.append(Entry(None, command, "imm", len(data)))
        self._inflight_bytes += len(data)
        self._write(data)

    def emergency(self, raw: bytes = b"M112") -> None:
        """Write M112 at once, ahead of anything queued, and stop sending."""
        self._write(b"M112\n")
        self._forget()
        if self.connected:
            self._set_state("halted")

    def pump(self) -> None:
        """Send as many lines as the window allows: resends, then immediates, then the job.

        Lines sent in one pump go out in one write (fewer wake-ups of the board's reader).
        Within a batch of printer lines the pump runs once, at the batch's end."""
        if self._batch:
            self._pump_due = True
            return
        if self.state != "operational" or self._resend_hold is not None:
            return
        if self._inflight and self.rx_buffer <= 0:   # ping-pong, the line is out: nothing to do
            return
        self._cork = cork = []
        try:
            self._fill()
        finally:
            self._cork = None
            if cork:
                self._write(cork[0] if len(cork) == 1 else b"".join(cork))

    def _fill(self) -> None:
        inflight, rx = self._inflight, self.rx_buffer
        while True:
            if not inflight:
                room = None
            elif rx <= 0 or (room := rx - self._inflight_bytes) <= 0:
                return
            if self._rewind:
                e = self._rewind[0]
                data = lineproto.format_line(e.number, e.command)
                if room is not None and len(data) > room:
                    return
                self._rewind.popleft()
                self._put(e, data)
                continue
            # characters a line of n command characters takes: N<number> <cmd>*<cs>\n
            limit = None if room is None else room - len(str(self._next)) - 7
            if self._immediate:
                cmd, tag = self._immediate[0], "imm"
                if limit is not None and len(cmd) > limit:
                    return
                self._immediate.popleft()
            elif self.paused:
                return
            else:
                cmd, tag = self.source(limit), "job"
                if cmd is None:
                    return
            self._send(Entry(self._next, cmd, tag, 0))

    def _send(self, e: Entry) -> None:
        n = e.number = self._next
        self._next = n + 1
        data = lineproto.format_line(n, e.command)
        history = self._history
        history[n] = e
        if n >= HISTORY:
            history.pop(n - HISTORY, None)
        if e.tag == "job":
            self.counters["sent"] += 1
        self._put(e, data)

    def _put(self, e: Entry, data: bytes) -> None:
        e.nbytes = n = len(data)
        inflight = self._inflight
        inflight.append(e)
        self._inflight_bytes += n
        if len(inflight) > self.max_inflight:
            self.max_inflight = len(inflight)
        if len(inflight) > 1 and self._inflight_bytes > self.max_inflight_bytes:   # one line may be longer
            self.max_inflight_bytes = self._inflight_bytes
        if self._cork is not None:
            self._cork.append(data)
        else:
            self._write(data)

    def _write(self, data: bytes) -> None:
        if self._fd is None:
            return
        try:
            os.write(self._fd, data)
        except OSError as exc:
            self._vanished(f"write failed: {exc.strerror}")

    # ---- receiving -----------------------------------------------------------------------
    def _on_readable(self) -> None:
        try:
            data = os.read(self._fd, 4096)
        except OSError as exc:
            data = b""
            reason = f"read failed: {exc.strerror}"
        else:
            reason = "port closed"
        if not data:
            self._vanished(reason)
            return
        self._last_rx = time.monotonic()
        if data == b"ok\n" and not self._inbuf:   # the usual answer, alone: no batch needed
            try:
                self._on_ok("ok")
            except Exception:
                log.exception("printer line b'ok'")
            return
        lines = (self._inbuf + data).split(b"\n")
        self._inbuf = lines.pop()[-4096:]
        self.handler.printer_batch(True)
        self._batch = True
        try:
            self._lines(lines)
        finally:
            self._batch = False
            try:
                if self._pump_due:
                    self._pump_due = False
                    self.pump()
                if self._progress_due:
                    self._progress_due = False
                    self.handler.printer_progress()
            finally:
                self.handler.printer_batch(False)

    def _lines(self, lines: list[bytes]) -> None:
        for raw in lines:
            try:
                if raw[:2] == b"ok" and len(raw) <= 3:   # the common case, kept cheap
                    self._on_ok("ok")
                    continue
                text = raw.decode("ascii", "replace").strip().strip("\x00")
                if text:
                    self.handle_line(text)
            except Exception:   # a garbled answer must not stop the printer side
                log.exception("printer line %r", raw[:80])

    def _vanished(self, reason: str) -> None:
        was = self.state
        self._close()
        self._forget()
        log.warning("printer %s vanished (%s); reconnecting every %g s", self.port, reason,
                    self.reconnect_interval)
        if was != "disconnected":
            self.handler.printer_lost(f"printer port {self.port} vanished ({reason})")

    def handle_line(self, text: str) -> None:
        low = text.lower()
        if low.startswith("ok"):
            return self._on_ok(text)
        m = _RESEND.match(text)
        if m:
            return self._on_resend(int(m.group(1)))
        if low == "start":
            return self._on_start()
        if low.startswith(("echo:busy", "busy:")) or low == "wait":
            return
        if "t:" in low:
            self.temperatures.update(parse_temperatures(text))
        if low.startswith("firmware_name"):
            self.firmware = text
        if low.startswith("error"):
            self.counters["errors"] += 1
            if any(k in low for k in _RECOVERABLE):
                log.info("printer: %s", text)
                return
            if any(k in low for k in _HALTED):
                log.error("printer halted: %s", text)
                self._forget()
                self._set_state("halted")
                self.handler.printer_output(text)
                self.handler.printer_lost(f"printer halted: {text}")
                return
            log.warning("printer: %s", text)
        self.handler.printer_output(text)

    def _on_ok(self, text: str) -> None:
        if self._resend_hold is not None:       # the ok Marlin sends with a Resend:
            self._ok_after_resend = True
            self._resend_hold.cancel()
            self._resend_released()
            return
        if self._swallow:
            self._swallow -= 1
            return
        if not self._inflight:
            return
        self._stale = 0   # the printer is past every line sent before the last rewind
        e = self._inflight.popleft()
        self._inflight_bytes -= e.nbytes
        if "T:" in text:
            self.temperatures.update(parse_temperatures(text))
        if e.tag == "job":
            self.counters["acked"] += 1
        elif e.tag == "imm":
            self.handler.printer_answer(text)
        elif e.tag == "hello" and self.state == "connecting":
            self._set_state("operational")
        self.pump()
        if self._batch:
            self._progress_due = True
        else:
            self.handler.printer_progress()

    def _on_resend(self, n: int) -> None:
        """Rewind to line n, unless this request is a stale one.

        Lines already in flight behind a refused line are refused too (each with its own
        Resend: n), and they all arrive before the answer to our retransmission, because the
        printer reads in order. So after a rewind, up to `_stale` requests for the same line
        are echoes and are ignored; the first real ok ends that window.
        """
        self.counters["resends"] += 1
        if self.state == "connecting":
            self._hello()
            return
        echo = self._stale > 0 and n == self._rewound_to
        if echo:
            self._stale -= 1
        if echo or n >= self._next or n not in self._history:
            if not echo and n < self._next and self._history:
                log.error("printer asked for line %d, no longer in the history", n)
                self._forget()
                self.handler.printer_lost(f"printer asked to resend line {n}, which is gone")
            if self._ok_after_resend:
                self._swallow += 1
            return
        kept = deque(e for e in self._inflight if e.number is None or e.number < n)
        self._stale = max(0, sum(1 for e in self._inflight if e.number is not None and e.number >= n) - 1)
        self._rewound_to = n
        self._inflight = kept
        self._inflight_bytes = sum(e.nbytes for e in kept)
        self._rewind = deque(self._history[k] for k in range(n, self._next) if k in self._history)
        if self._ok_after_resend is None:
            self._resend_hold = self._loop.call_later(RESEND_OK_GRACE, self._resend_timeout)
            return
        if self._ok_after_resend:
            self._swallow += 1
        self.pump()

    def _resend_timeout(self) -> None:
        self._ok_after_resend = False
        self._resend_released()

    def _resend_released(self) -> None:
        self._resend_hold = None
        self.pump()

    def _on_start(self) -> None:
        self.counters["resets"] += 1
        was = self.state
        self._forget()
        self._set_state("connecting")
        self._hello()
        if was in ("operational", "halted"):
            log.warning("printer %s reset (start)", self.port)
            self.handler.printer_lost("printer reset (start)")
