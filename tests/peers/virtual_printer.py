"""OctoPrint's own Virtual Printer, standalone, behind a pty: an independent printer peer.

The Virtual Printer is used as an installed package (never copied). Standalone it needs a
settings object whose missing keys are None, a plugin manager whose get_hooks returns {}, and a
bridge between its write()/readline() and a pty (its readline drops the newline). Faults are
injected in the bridge (corrupted checksums the printer itself detects, or resend requests the
bridge makes) rather than with its resend_ratio, which loses lines.
"""
from __future__ import annotations

import os
import re
import threading
from typing import Iterable

from octoprint.plugins.virtual_printer import VirtualPrinterPlugin
from octoprint.plugins.virtual_printer import virtual as vp_module

_N = re.compile(rb"^N(\d+)\s")


class _Settings:
    def __init__(self, values: dict) -> None:
        self.values = values

    def get(self, path, merged=False, **_):
        node = self.values
        for key in path:
            if not isinstance(node, dict) or key not in node:
                return None
            node = node[key]
        return node

    def get_int(self, path, **_):
        v = self.get(path)
        return None if v is None else int(v)

    def get_float(self, path, **_):
        v = self.get(path)
        return None if v is None else float(v)

    def get_boolean(self, path, **_):
        return bool(self.get(path))

    def global_get_basefolder(self, name, **_):
        import tempfile
        return tempfile.mkdtemp(prefix=f"vp-{name}-")


class _PluginManager:
    def get_hooks(self, *_a, **_k):
        return {}


class _ProfileManager:
    def get_current_or_default(self):
        return {"volume": {"width": 200, "depth": 200, "height": 200, "origin": "lowerleft",
                           "formFactor": "rectangular", "custom_box": False}, "heatedBed": True,
                "extruder": {"count": 1}}


vp_module.plugin_manager = lambda: _PluginManager()


class RecordingPrinter(vp_module.VirtualPrinter):
    """Records every command it accepted (after its own N/checksum checks); moves are instant."""

    def __init__(self, *a, **k) -> None:
        self.received: list[str] = []
        super().__init__(*a, **k)

    def _record(self, data: str) -> None:
        self.received.append(data.strip())

    def _gcode_G(self, code, data):
        self._record(data)
        return False

    def _gcode_M(self, code, data):
        self._record(data)
        return False

    def _gcode_T(self, code, data):
        self._record(data)
        return super()._gcode_T(code, data)

    def _performMove(self, line):   # instant moves keep the tests fast
        return None


def settings(**overrides) -> dict:
    values = VirtualPrinterPlugin().get_settings_defaults()
    values.update(simulated_errors=[], throttle=0, sendWait=False, rxBuffer=1024,
                  commandBuffer=16, simulateReset=True, enable_eeprom=False)
    values.update(overrides)
    return values


class VirtualPrinterPeer:
    """A Virtual Printer whose serial port is a pty slave linked at `link`.

    corrupt: line numbers whose first copy gets a wrong checksum (the printer asks to resend).
    resend: line numbers the bridge itself refuses once with Error + Resend + ok.
    """

    def __init__(self, link: str, corrupt: Iterable[int] = (), resend: Iterable[int] = (), **overrides) -> None:
        self.link = link
        self.corrupt, self.resend = set(corrupt), set(resend)
        self.vp = RecordingPrinter(_Settings(settings(**overrides)), _ProfileManager(), "/nonexistent",
                                   read_timeout=0.05)
        self.master, slave = os.openpty()
        import tty
        tty.setraw(slave)
        tty.setraw(self.master)
        self.slave_path = os.ttyname(slave)
        os.close(slave)
        if os.path.lexists(link):
            os.unlink(link)
        os.symlink(self.slave_path, link)
        self.raw: list[bytes] = []
        self.injected = 0
        self._stop = False
        self._threads = [threading.Thread(target=self._to_printer, daemon=True),
                         threading.Thread(target=self._to_host, daemon=True)]
        for t in self._threads:
            t.start()

    @property
    def received(self) -> list[str]:
        return self.vp.received

    def _to_printer(self) -> None:
        buf = b""
        while not self._stop:
            try:
                data = os.read(self.master, 4096)
            except OSError:
                if self._stop:
                    return
                import time
                time.sleep(0.01)   # no slave open yet (EIO): wait for the daemon
                continue
            buf += data
            *lines, buf = buf.split(b"\n")
            for line in lines:
                self.raw.append(line)
                self._forward(line)

    def _forward(self, line: bytes) -> None:
        m = _N.match(line)
        n = int(m.group(1)) if m else None
        if n in self.resend:
            self.resend.discard(n)
            self.injected += 1
            os.write(self.master, f"Error:Line Number is not Last Line Number+1, Last Line: {n - 1}\n"
                                  f"Resend: {n}\nok\n".encode())
            return
        if n in self.corrupt and b"*" in line:
            self.corrupt.discard(n)
            self.injected += 1
            body, cs = line.rsplit(b"*", 1)
            line = body + b"*" + str((int(cs) + 1) % 256).encode()
        self.vp.write(line + b"\n")

    def _to_host(self) -> None:
        while not self._stop:
            try:
                line = self.vp.readline()
            except Exception:
                return
            if not line:
                continue
            if not line.endswith(b"\n"):
                line += b"\n"
            try:
                os.write(self.master, line)
            except OSError:
                return

    def close(self) -> None:
        self._stop = True
        self.vp.close()
        try:
            os.close(self.master)
        except OSError:
            pass
        if os.path.islink(self.link):
            os.unlink(self.link)
