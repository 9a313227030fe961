"""The Daemon: host pty, layer assembler and printer port wired on one asyncio loop.

Data flows one way: HostSide -> Assembler -> PrinterSide, with immediate commands going from
HostSide straight to PrinterSide and printer output relayed back to HostSide. The Daemon is the
handler both sides call; it owns job state (active, paused, aborted) and what the API reads.

Public surface for the API (daemon/api.py) and the CLI:
    Daemon(config, mesh_path=None, transform="auto", printer=None, engine_factory=None)
    await Daemon.start() / await Daemon.stop()
    Daemon.config                    the merged configuration dict
    Daemon.bus                       events.EventBus: "status" (<= 4/s), "layer", "log"
    Daemon.snapshot() -> dict        host, printer, job, counters, last_layer, log
    await Daemon.set_mesh(name, data, transform) -> dict   (raises core.mesh.MeshError)
    Daemon.clear_mesh() -> dict
    await Daemon.job_action("cancel" | "pause" | "resume" | "flush") -> dict
    Daemon.layer_detail(n) -> dict | None   (before/after lines of the last ~20 layers)
    async run_daemon(config, mesh_path, transform, printer) -> int   (the CLI entry)
"""
from __future__ import annotations

import asyncio
import os
import logging
import signal
import time
from collections import OrderedDict, deque
from typing import Callable, Optional

from sublayer.core import config as config_mod, stream

from . import lineproto, sdnotify
from .assembler import Assembler, LayerEngine
from .events import EventBus
from .hostside import HostSide
from .printerside import PrinterSide
from .ptylink import LinkError, open_pty

log = logging.getLogger("sublayer.daemon")

EMERGENCY_PARSER = frozenset({"M108", "M410", "M876"})   # Marlin acts on these in its rx interrupt
MOTION = frozenset({"G0", "G1", "G2", "G3", "G5"})
JOB_IDLE = 10.0        # s of quiet with nothing buffered after which a job counts as finished
STATUS_PERIOD = 0.25   # s between "status" events (at most 4/s)
DETAIL_KEEP = 20       # layers whose before/after lines are kept for layer_detail()


class _LogRing(logging.Handler):
    """Keeps the last records for snapshot() and publishes warnings and errors on the bus."""

    def __init__(self, bus: EventBus, keep: int = 50) -> None:
        super().__init__(logging.INFO)
        self.records: deque = deque(maxlen=keep)
        self.bus = bus

    def emit(self, record: logging.LogRecord) -> None:
        entry = {"time": record.created, "level": record.levelname.lower(), "message": record.getMessage()}
        self.records.append(entry)
        if record.levelno >= logging.WARNING:
            try:
                self.bus.publish("log", **entry)
            except RuntimeError:   # published from a worker thread: skip the event, keep the record
                pass


def _engine_factory_for(mesh, transform: str, config: dict) -> Callable[[], LayerEngine]:
    """The core engine for a loaded mesh: a fresh StreamEngine per job over one prepared caster."""
    return lambda: stream.make_engine(mesh, transform, config)


def _load_and_prepare(name: str, data: bytes, transform: str):
    """Off the loop: parse the mesh, check the transform, build the ray caster once."""
    from sublayer.core.mesh import load_mesh, parse_transform
    parse_transform(transform)
    mesh, warnings = load_mesh(name, data=data)
    stream.prepare(mesh)
    return mesh, warnings


PAUSE_SLACK = 32   # host lines accepted beyond the buffer bound while paused


class Daemon:
    def __init__(self, config: dict, mesh_path: Optional[str] = None, transform: str = "auto",
                 printer: Optional[str] = None,
                 engine_factory: Optional[Callable[[], LayerEngine]] = None) -> None:
        # A partial config (tests, the plugin) gets the documented defaults for the rest.
        self.config = config_mod.merge(config)
        self.bus = EventBus()
        self._ring = _LogRing(self.bus)
        pc, hc, bc = config.get("printer", {}), config.get("host", {}), config.get("buffer", {})
        self.port = printer or pc.get("port", "/dev/ttyACM0")
        self.link_path = hc.get("link", "/run/sublayer/printer")
        self.immediate = lineproto.immediate_set(bc.get("immediate", ["M112", "M108", "M105"]))
        self.cancel_markers = frozenset(bc.get("cancel_markers", []) or [])
        self.mesh_path, self.transform = mesh_path, transform
        self.mesh_name: Optional[str] = None
        self.mesh = None                 # the loaded core.mesh.Mesh, kept for the engine
        self._fixed_factory = engine_factory   # tests: an engine without a mesh
        self._mesh_factory: Optional[Callable[[], LayerEngine]] = None
        self.job = {"active": False, "paused": False, "aborted": False}
        self._pause_extra = 0
        self._m400_hold = False     # an M400 sent while paused, answered once the printer is idle
        self._host_batch = self._wake_due = False   # see host_batch()
        self.last_layer: Optional[dict] = None
        self._details: OrderedDict[int, dict] = OrderedDict()
        self._rate = (time.monotonic(), 0, 0.0)
        self.sim = None
        self.link = self.host = self.printer = self.assembler = None
        self._tasks: list[asyncio.Task] = []

    # ---- lifecycle -----------------------------------------------------------------------
    async def start(self) -> None:
        root = logging.getLogger("sublayer")
        root.addHandler(self._ring)
        if root.getEffectiveLevel() > logging.INFO:
            root.setLevel(logging.INFO)   # the dashboard's log shows job news, not only warnings
        pc, hc, bc = self.config.get("printer", {}), self.config.get("host", {}), self.config.get("buffer", {})
        if self.mesh_path:
            with open(self.mesh_path, "rb") as f:
                await self.set_mesh(os.path.basename(self.mesh_path), f.read(), self.transform)
        port = self.port
        if port == "virtual":
            from .simprinter import SimPrinter
            self.sim = SimPrinter(speedup=float(pc.get("virtual_speedup", 20)))
            self.sim.start()
            port = self.sim.slave_path
        self.link = open_pty(self.link_path, hc.get("group"))
        self.assembler = Assembler(int(bc.get("max_layers", 2)), int(bc.get("max_lines", 20000)),
                                   float(bc.get("layer_deadline", 0.5)), self._wake, self._on_layer,
                                   self._mesh_factory or self._fixed_factory)
        self.printer = PrinterSide(port, int(pc.get("baudrate", 250000)), self, self.assembler.pop,
                                   int(pc.get("rx_buffer", 0)), float(pc.get("timeout", 30)),
                                   float(pc.get("reconnect_interval", 2)))
        self.host = HostSide(self.link, self.immediate, self)
        self.assembler.start()
        self.printer.start()
        self.host.start()
        loop = asyncio.get_running_loop()
        self._tasks = [loop.create_task(self._status_loop())]
        log.info("serving %s -> printer %s (%s)", self.link.link or self.link.slave_path, self.port,
                 "engine" if self.assembler.engine else "pass-through")
        sdnotify.notify("READY=1")

    async def stop(self) -> None:
        sdnotify.notify("STOPPING=1")
        for t in self._tasks:
            t.cancel()
        for part in (self.host, self.printer, self.assembler, self.sim):
            if part is not None:
                part.stop()
        if self.link:
            self.link.close()
        logging.getLogger("sublayer").removeHandler(self._ring)

    async def _status_loop(self) -> None:
        wd = sdnotify.watchdog_interval()
        last_wd = 0.0
        while True:
            await asyncio.sleep(STATUS_PERIOD)
            now = time.monotonic()
            if wd and now - last_wd >= wd:   # from the loop itself: a stuck loop stops the pings
                sdnotify.notify("WATCHDOG=1")
                last_wd = now
            self._update_job(now)
            if self.bus.subscribers:
                snap = self.snapshot()
                snap.pop("log")
                self.bus.publish("status", **snap)

    def _update_job(self, now: float) -> None:
        t0, n0, _ = self._rate
        acked = self.printer.counters["acked"]
        if now - t0 >= 1.0:
            self._rate = (now, acked, (acked - n0) / (now - t0))
        quiet = now - max(self.host.last_rx, self.assembler.last_accept)
        if self.job["active"] and quiet > JOB_IDLE and not self.assembler.buffered:
            self.job["active"] = False
            log.info("job finished (%d lines sent)", self.printer.counters["sent"])

    # ---- HostHandler ---------------------------------------------------------------------
    def host_command(self, command: str, code: str) -> bool:
        if self.job["aborted"]:
            self.assembler.counters["dropped_after_abort"] += 1
            return True
        if command in self.cancel_markers:
            self._cancel(f"cancel marker {command!r}")
        if not self.job["active"] and code in MOTION:
            self.job["active"] = True
        ok = self.assembler.accept(command) or self._pause_slack(1) > 0
        if ok and code == "M400" and self.job["paused"] and self.printer.job_lines_in_flight():
            # M400 means "moves finished": answered at once, its ok can overtake the host's own
            # follow-up (OctoPrint queues its pause M114 as the M400 goes out, and with the ok
            # already in it waits 10 s for a position). Held until the printer has answered the
            # job lines it already had, as the printer itself would.
            self._m400_hold = True
            return False
        return ok

    def _pause_slack(self, wanted: int) -> int:
        """While paused, a host finishing its pause (its in-flight line, M400, M114, a pause
        script) gets oks beyond the buffer bound, up to PAUSE_SLACK lines: otherwise it would wait
        for the printer that the pause holds, and never reach Paused."""
        if not self.job["paused"]:
            return 0
        give = max(0, min(wanted, PAUSE_SLACK - self._pause_extra))
        self._pause_extra += give
        return give

    def host_immediate(self, command: str) -> None:
        code = lineproto.command_code(command)
        if self.printer.state != "operational":
            self._answer_locally(code)
        elif code in EMERGENCY_PARSER:
            self.printer.send_now(command)
        else:
            self.printer.send_immediate(command)

    def _answer_locally(self, code: str) -> None:
        if code == "M105":
            temps = " ".join(f"{k}:{v[0]:.1f} /{(v[1] or 0):.1f}" for k, v in self.printer.temperatures.items())
            self.host.send("ok " + (temps or "T:0.0 /0.0"))
        else:
            self.host.send("ok")
        self.host.answered()

    def host_emergency(self, raw: bytes) -> None:
        self.printer.emergency(raw)
        dropped = self.assembler.cancel()
        # the board is halted: what the host still sends of this job is dropped until its M110
        self.job.update(active=False, paused=False, aborted=True)
        self.printer.paused = False
        log.error("M112 from the host: sent to the printer; %d buffered line(s) dropped", dropped)
        self.host.send(f"echo:sublayer: M112 sent to the printer, {dropped} buffered line(s) dropped")
        self.host.release_oks()

    def host_reset(self) -> None:
        self.job["aborted"] = False
        self.assembler.new_job()

    def host_batch(self, begin: bool) -> None:
        # Lines of one host read are all taken before the printer is pumped: the lines it can
        # take now go out in one write, and the host's oks for them in one write after that.
        if begin:
            self._host_batch = True
        else:
            self._host_batch = False
            if self._wake_due:
                self._wake()

    # ---- PrinterHandler ------------------------------------------------------------------
    def printer_output(self, line: str) -> None:
        self.host.send(line)

    def printer_answer(self, line: str) -> None:
        self.host.send(line)
        self.host.answered()

    def printer_progress(self) -> None:
        self._release()

    def printer_batch(self, begin: bool) -> None:
        # what a batch of printer lines makes us tell the host goes out in one write
        if begin:
            self.host.cork()
        else:
            self.host.uncork()

    def printer_lost(self, reason: str) -> None:
        while self.host.waiting_answers:   # immediates the printer will never answer now
            self._answer_locally("")
        if self.job["active"] or self.assembler.buffered:
            dropped = self.assembler.cancel()
            self.job.update(active=False, paused=False, aborted=True)
            self.printer.paused = False
            log.error("%s: job aborted, %d buffered line(s) dropped", reason, dropped)
            self.host.send(f"Error:sublayer: {reason}; job aborted, {dropped} buffered line(s) dropped")
            self.host.release_oks()
        else:
            log.warning("%s", reason)
            self.host.send(f"echo:sublayer: {reason}")

    # ---- flow ----------------------------------------------------------------------------
    def _wake(self) -> None:
        if self._host_batch:
            self._wake_due = True
            return
        self._wake_due = False
        self.printer.pump()
        self._release()

    def _release(self) -> None:
        # As many withheld oks as lines fit, and at least one for every line that already left
        # the buffer (as Marlin oks a command once it is taken from its queue): a host with
        # several lines in flight is never left waiting for an ok after the buffer drained.
        if self._m400_hold:
            if self.job["paused"] and self.printer.job_lines_in_flight():
                return
            self._m400_hold = False
            if self.job["paused"] and self.host.owed_oks:
                self.host.release_oks(1)    # the M400's, given its slack share when it came
                return
        owed = self.host.owed_oks
        if owed:
            room = self.assembler.room()
            if room <= 0:
                room = self._pause_slack(owed)
            room = max(room, owed - self.assembler.buffered)
            if room > 0:
                self.host.release_oks(room)

    def _on_layer(self, info: dict) -> None:
        detail = {k: info[k] for k in ("index", "before", "after")}
        self._details[info["index"]] = detail
        while len(self._details) > DETAIL_KEEP:
            self._details.popitem(last=False)
        summary = {k: v for k, v in info.items() if k not in ("before", "after")}
        self.last_layer = summary
        if info["status"] == "passed":
            # Expected pass-throughs (the first layer, before the mesh is placed) are news, not
            # trouble; a late layer or an engine error is worth a warning.
            expected = info["reason"] in ("first layer", "placing the mesh", "no layer height")
            (log.info if expected else log.warning)("layer %d passed through unmodified (%s)",
                                                     info["index"], info["reason"])
        self.bus.publish("layer", **summary)

    def _cancel(self, why: str) -> int:
        dropped = self.assembler.cancel()
        self.job.update(active=False, paused=False)
        self.printer.paused = False
        log.warning("job cancelled (%s): %d buffered line(s) dropped", why, dropped)
        self.host.release_oks()
        self._wake()
        return dropped

    # ---- API surface ---------------------------------------------------------------------
    async def job_action(self, action: str) -> dict:
        if action == "cancel":
            return {"action": action, "dropped": self._cancel("API")}
        if action == "pause":
            self.printer.paused = self.job["paused"] = True
            self._pause_extra = 0
            log.info("job paused: %d line(s) held", self.assembler.buffered)
            self._release()   # the pausing host's in-flight line gets its ok, so the host reaches Paused
        elif action == "resume":
            self.printer.paused = self.job["paused"] = False
            log.info("job resumed")
            self._wake()
        elif action == "flush":
            return {"action": action, "layers_flushed": self.assembler.flush()}
        else:
            raise ValueError(f"unknown job action {action!r} (cancel, pause, resume, flush)")
        return {"action": action, "paused": self.job["paused"]}

    async def set_mesh(self, name: str, data: bytes, transform: str = "auto") -> dict:
        loop = asyncio.get_running_loop()   # load_mesh raises MeshError on a bad mesh
        mesh, warnings = await loop.run_in_executor(None, lambda: _load_and_prepare(name, data, transform))
        for w in warnings:
            log.warning("mesh %s: %s", name, w)
        factory = self._fixed_factory or _engine_factory_for(mesh, transform, self.config)
        self.mesh_name, self.transform, self.mesh = name, transform, mesh
        self._mesh_factory = factory
        if self.assembler is not None:
            self.assembler.set_engine_factory(factory)
        log.info("mesh %s loaded (%s)", name, "engine ready" if factory else "no engine: pass-through")
        return {"mesh": name, "transform": transform, "engine": factory is not None,
                "faces": int(len(getattr(mesh, "faces", []))), "warnings": list(warnings)}

    def clear_mesh(self) -> dict:
        self.mesh_name = self.mesh = None
        self._mesh_factory = None
        if self.assembler is not None:
            self.assembler.set_engine_factory(None)
        log.info("mesh cleared: pass-through")
        return {"mesh": None}

    def _layers_total(self) -> Optional[int]:
        """The engine's estimate from the placed mesh's height, once it has one."""
        engine = self.assembler.engine if self.assembler is not None else None
        status = getattr(engine, "status", None)
        return status().get("layers_estimate") if callable(status) else None

    def layer_detail(self, n: int) -> Optional[dict]:
        return self._details.get(n)

    def snapshot(self) -> dict:
        p, a, h = self.printer, self.assembler, self.host
        return {
            "host": {"connected": h.connected, "link": self.link.link or self.link.slave_path},
            "printer": {"connected": p.connected, "port": self.port, "baudrate": p.baudrate,
                        "state": p.state, "temperatures": dict(p.temperatures)},
            "job": {"active": self.job["active"], "paused": self.job["paused"],
                    "aborted": self.job["aborted"], "mesh": self.mesh_name,
                    "transform": self.transform if self.mesh_name else None,
                    "layer": (self.last_layer or {}).get("index", 0), "layers_total": self._layers_total(),
                    "lines_received": h.lines_received, "lines_sent": p.counters["sent"],
                    "lines_acked": p.counters["acked"], "buffer_lines": a.buffered,
                    "buffer_layers": a.layers_buffered},
            "counters": {"resends": p.counters["resends"], "errors": p.counters["errors"] + h.errors,
                         "layers_processed": a.counters["layers_processed"],
                         "layers_passed": a.counters["layers_passed"],
                         "passed_reasons": dict(a.passed_reasons), "lines_per_s": round(self._rate[2], 1),
                         "timeouts": p.counters["timeouts"], "reconnects": p.counters["reconnects"],
                         "resets": p.counters["resets"], "dropped": a.counters["dropped"]},
            "last_layer": self.last_layer,
            "log": list(self._ring.records),
        }


async def run_daemon(config: dict, mesh_path: Optional[str] = None, transform: str = "auto",
                     printer: Optional[str] = None) -> int:
    """Run until SIGTERM/SIGINT; returns the process exit code (0 clean, 2 bad setup)."""
    daemon = Daemon(config, mesh_path, transform, printer)
    try:
        await daemon.start()
    except (LinkError, OSError, ValueError) as exc:
        log.error("%s", exc)
        await daemon.stop()
        return 2
    runner = None
    try:
        from .api import start_api
        runner = await start_api(daemon, daemon.config)
        api = daemon.config["api"]
        log.info("API and dashboard on http://%s:%s/", api["bind"], api["port"])
    except OSError as exc:
        # The printer matters more than the dashboard: keep serving without it.
        log.error("API not started: %s", exc)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
        log.info("stopping")
        if runner is not None:
            await runner.cleanup()
        await daemon.stop()
    return 0
