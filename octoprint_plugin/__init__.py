"""Sublayer for OctoPrint: anti-alias uploads with their mesh, and drive the live daemon.

The plugin is thin. It holds settings, reacts to OctoPrint's events, runs the core in one
worker thread for uploads (never inside the upload request), and calls the daemon's HTTP API
for prints that go through the daemon's host link. It does not interpret G-code: the only thing
it reads from a G-code file is the object labels, with a regular expression.

Events handled:
- FileAdded: a G-code with a mesh (or a mesh with waiting G-codes) is queued for processing;
- FileRemoved: forget a G-code waiting for its mesh;
- PrintStarted: send the job's mesh to the daemon (or clear it, for already processed files);
- PrinterStateChanged to Pausing (and PrintPaused, if that came first) / PrintResumed /
  PrintCancelling: tell the daemon (pause / resume / cancel) at once. Pause as OctoPrint starts
  pausing: OctoPrint's PrintPaused comes only once the M400 and M114 it sends are answered
  (with a full layer buffer that was up to its 10 s positionLogWait, the printer printing on);
  told at once, the daemon holds the printer within one buffered move and gives the pausing
  host's last lines their oks so it reaches Paused.
  The cancel goes as OctoPrint starts cancelling, before its cancel script, so the script is
  not dropped.
"""
from __future__ import annotations

import os
import threading
import time
from typing import Any, Dict, Iterator, List, Optional

import flask
import octoprint.plugin
from octoprint.access.permissions import Permissions
from octoprint.events import Events

from . import association, config
from .daemon_client import DaemonClient, DaemonError
from .processing import METADATA_KEY, AlreadyProcessed, Job, full_config, run_job
from .worker import Worker

__version__ = "0.1.0"

LOCAL = "local"
_PROGRESS_INTERVAL_S = 0.25
_LIVE_EVENTS = {
    Events.PRINT_CANCELLING: "cancel",
    Events.PRINT_PAUSED: "pause",
    Events.PRINT_RESUMED: "resume",
}
_PAUSING = "PAUSING"      # OctoPrint's state id while it pauses


def _walk(entries: Dict[str, Any]) -> Iterator[Dict[str, Any]]:
    for entry in entries.values():
        if entry.get("type") == "folder":
            yield from _walk(entry.get("children") or {})
        else:
            yield entry


class SublayerPlugin(
    octoprint.plugin.StartupPlugin,
    octoprint.plugin.ShutdownPlugin,
    octoprint.plugin.SettingsPlugin,
    octoprint.plugin.TemplatePlugin,
    octoprint.plugin.AssetPlugin,
    octoprint.plugin.EventHandlerPlugin,
    octoprint.plugin.SimpleApiPlugin,
):
    def __init__(self) -> None:
        self._worker: Optional[Worker] = None
        self._sender: Optional[Worker] = None
        self._lock = threading.Lock()
        self._waiting: Dict[str, List[str]] = {}  # G-code path -> object names, no mesh yet
        self._tried: Dict[str, tuple] = {}  # G-code path -> the pair of files it was last queued with
        self._progress: Dict[str, float] = {}
        self._results: List[Dict[str, Any]] = []  # recent results and errors, newest last
        self._daemon_status: Dict[str, Any] = {"reachable": None}
        self._paused_sent = False  # the daemon was told to pause for the pause in progress
        # G-code files whose FileAdded was handled, with their size and time then: a mesh's
        # FileAdded handled while a G-code is still being written must leave it to its own.
        self._landed: Dict[str, tuple] = {}
        self._started = time.time()

    # ~~ lifecycle

    def initialize(self) -> None:
        self._worker = Worker("sublayer-process", self._logger)
        self._sender = Worker("sublayer-daemon", self._logger)

    def on_shutdown(self) -> None:
        for worker in (self._worker, self._sender):
            if worker is not None:
                worker.stop(timeout=2.0)

    # ~~ SettingsPlugin

    def get_settings_defaults(self) -> Dict[str, Any]:
        return config.settings_defaults()

    def get_settings_restricted_paths(self) -> Dict[str, Any]:
        # The daemon token is a credential: only admins see it in the settings API.
        return {"admin": [["daemon", "token"]]}

    def on_settings_save(self, data: Dict[str, Any]) -> Dict[str, Any]:
        data, errors = config.normalise(data)
        for message in errors:
            self._logger.warning("Settings: %s (kept the previous value)", message)
            self._send({"type": "error", "message": message + " (kept the previous value)"})
        return octoprint.plugin.SettingsPlugin.on_settings_save(self, data)

    def _mode(self) -> str:
        mode = self._settings.get(["mode"])
        return mode if mode in config.MODES else "upload"

    def _core_config(self) -> Dict[str, Any]:
        return config.core_config(self._settings.get_all_data())

    def _daemon(self) -> DaemonClient:
        return DaemonClient(
            self._settings.get(["daemon", "url"]),
            self._settings.get(["daemon", "token"]) or "",
            self._settings.get_float(["daemon", "timeout"]) or 2.0,
        )

    # ~~ TemplatePlugin / AssetPlugin

    def get_template_configs(self) -> List[Dict[str, Any]]:
        return [
            {"type": "settings", "custom_bindings": False},
            {"type": "tab", "name": "Sublayer", "custom_bindings": True},
        ]

    def is_template_autoescaped(self) -> bool:
        return True

    def get_template_vars(self) -> Dict[str, Any]:
        return {"mesh_extensions": list(association.MESH_EXTENSIONS)}

    def get_assets(self) -> Dict[str, List[str]]:
        return {"js": ["js/sublayer.js"], "css": ["css/sublayer.css"]}

    # ~~ hooks

    def extension_tree_hook(self, *args: Any, **kwargs: Any) -> Dict[str, Any]:
        """Let meshes be uploaded next to G-code files."""
        return {"model": {ext: [ext] for ext in association.MESH_EXTENSIONS}}

    def additional_port_names_hook(self, candidates: List[str], *args: Any, **kwargs: Any) -> List[str]:
        """Offer the daemon's host link in OctoPrint's port list while live mode is on."""
        if self._mode() == "upload":
            return []
        link = self._settings.get(["daemon", "link"])
        if link and os.path.exists(link) and link not in (candidates or []):
            return [link]
        return []

    # ~~ files

    def _files(self) -> List[Dict[str, Any]]:
        listing = self._file_manager.list_files(locations=LOCAL, recursive=True)
        return list(_walk(listing.get(LOCAL, {})))

    def _meta(self, path: str) -> Dict[str, Any]:
        metadata = self._file_manager.get_metadata(LOCAL, path) or {}
        return metadata.get(METADATA_KEY) or {}

    def _is_processed(self, path: str) -> bool:
        """A result of the plugin, or a source whose result is still in storage."""
        meta = self._meta(path)
        if meta.get("processed"):
            return True
        output = meta.get("output")
        if output and self._file_manager.file_exists(LOCAL, output):
            return True
        disk = self._file_manager.path_on_disk(LOCAL, path)
        return association.is_processed(association.read_head(disk, 8192))

    def _mesh_for(self, path: str, names: Optional[List[str]] = None) -> Optional[str]:
        files = self._files()
        meshes = [f["path"] for f in files if association.is_mesh(f["name"])]
        if names is None:
            disk = self._file_manager.path_on_disk(LOCAL, path)
            names = association.object_names(association.read_head(disk))
        return association.find_mesh(path, meshes, names, self._meta(path).get("chosen_mesh"))

    def _on_gcode_added(self, path: str) -> None:
        if self._is_processed(path):
            return
        disk = self._file_manager.path_on_disk(LOCAL, path)
        names = association.object_names(association.read_head(disk))
        mesh = self._mesh_for(path, names)
        if mesh is None:
            with self._lock:
                self._waiting[path] = names
            self._send({"type": "waiting", "path": path, "objects": names})
            return
        self.queue_processing(path, mesh, once=True)

    def _on_mesh_added(self, mesh: str) -> None:
        files = self._files()
        meshes = [f["path"] for f in files if association.is_mesh(f["name"])]
        gcodes = [f["path"] for f in files if association.is_gcode(f["name"])]
        candidates = association.gcodes_for_mesh(mesh, gcodes, meshes)
        with self._lock:
            waiting = dict(self._waiting)
        for path, names in waiting.items():
            if path not in candidates and association.find_mesh(path, meshes, names) == mesh:
                candidates.append(path)
        for path in candidates:
            if not self._has_landed(path):
                continue            # still being written: its own FileAdded pairs it
            chosen = self._meta(path).get("chosen_mesh")
            if chosen and chosen != mesh:
                continue
            if self._file_manager.file_exists(LOCAL, path) and not self._is_processed(path):
                self.queue_processing(path, mesh, once=True)

    def _file_stamp(self, path: str) -> tuple:
        """A file's time and size on disk (None, None when it is not there)."""
        try:
            st = os.stat(self._file_manager.path_on_disk(LOCAL, path))
            return st.st_mtime_ns, st.st_size
        except OSError:
            return None, None

    def _pair_stamp(self, gcode: str, mesh: str) -> tuple:
        """The pair as files on disk: a re-upload of either changes it."""
        return (mesh,) + self._file_stamp(gcode) + self._file_stamp(mesh)

    def _has_landed(self, path: str) -> bool:
        """The G-code's FileAdded was handled and the file is as it was then, or it was there,
        complete, before OctoPrint started."""
        now = self._file_stamp(path)
        with self._lock:
            seen = self._landed.get(path)
        if seen is not None:
            return seen == now
        return now[0] is not None and now[0] < self._started * 1e9

    def _output_for(self, path: str) -> str:
        naming = self._settings.get(["output_naming"])
        output = config.output_path(path, naming if naming in config.OUTPUT_NAMING else "suffix")
        if output == path and self._printing_file(path):
            # Never rewrite the file being printed: fall back to a new name.
            output = config.output_path(path, "suffix")
        return output

    def _printing_file(self, path: str) -> bool:
        if self._printer is None or not (self._printer.is_printing() or self._printer.is_paused()):
            return False
        job = self._printer.get_current_job() or {}
        current = (job.get("file") or {}).get("path")
        return current == path

    # ~~ processing

    def queue_processing(self, path: str, mesh: str, once: bool = False) -> bool:
        """Queue path (a local G-code) for processing with mesh; False if already queued, or,
        with once, if this very pair of files was queued before. The upload of a pair fires
        FileAdded for both files, in either order and on different threads: checking and
        recording the pair under one lock lets only the first of the two events through."""
        job = Job(
            location=LOCAL,
            gcode=path,
            mesh=mesh,
            output=self._output_for(path),
            config=self._core_config(),
            transform=self._settings.get(["transform"]) or "auto",
        )
        stamp = self._pair_stamp(path, mesh)
        with self._lock:
            if once and self._tried.get(path) == stamp:
                return False
            self._waiting.pop(path, None)
            self._tried[path] = stamp
        queued = self._worker.submit(path, lambda: self._run(job))
        if queued:
            self._logger.info("Queued %s with mesh %s -> %s", path, mesh, job.output)
            self._send({"type": "queued", "path": path, "mesh": mesh, "output": job.output})
        return queued

    def _run(self, job: Job) -> None:
        last = [0.0]

        def progress(fraction: float) -> None:
            now = time.monotonic()
            pct = max(0.0, min(100.0, 100.0 * float(fraction)))
            with self._lock:
                self._progress[job.gcode] = pct
            if now - last[0] >= _PROGRESS_INTERVAL_S:
                last[0] = now
                self._send({"type": "progress", "path": job.gcode, "progress": round(pct, 1)})

        with self._lock:
            self._progress[job.gcode] = 0.0
        self._send({"type": "progress", "path": job.gcode, "progress": 0.0})
        try:
            result = run_job(job, self._file_manager, self.get_plugin_data_folder(), progress)
        except AlreadyProcessed:
            self._logger.info("%s is already a Sublayer result, not processed again", job.gcode)
            return
        except (ValueError, OSError, ImportError) as e:
            # The core's SublayerError is a ValueError with a one-line message naming the problem.
            message = f"{job.gcode} with {job.mesh}: {e}"
            self._logger.warning("Processing failed: %s", message)
            self._remember({"type": "error", "path": job.gcode, "mesh": job.mesh, "message": str(e)})
            self._send({"type": "error", "path": job.gcode, "mesh": job.mesh, "message": message})
            return
        except Exception as e:
            self._logger.exception("Processing %s with %s failed", job.gcode, job.mesh)
            message = f"{job.gcode} with {job.mesh}: unexpected {type(e).__name__}: {e}"
            self._remember({"type": "error", "path": job.gcode, "mesh": job.mesh, "message": message})
            self._send({"type": "error", "path": job.gcode, "mesh": job.mesh, "message": message})
            return
        finally:
            with self._lock:
                self._progress.pop(job.gcode, None)
        done = {"type": "done", "path": result["path"], "source": job.gcode, "mesh": job.mesh,
                "stats": result["stats"], "wall_s": result["wall_s"]}
        self._logger.info("Processed %s -> %s in %.2f s", job.gcode, result["path"], result["wall_s"])
        self._remember(done)
        self._send(done)

    def _remember(self, entry: Dict[str, Any]) -> None:
        with self._lock:
            self._results.append({**entry, "time": time.time()})
            del self._results[:-20]

    def _send(self, data: Dict[str, Any]) -> None:
        if self._plugin_manager is not None:
            self._plugin_manager.send_plugin_message(self._identifier, data)

    # ~~ EventHandlerPlugin

    def on_event(self, event: str, payload: Optional[Dict[str, Any]]) -> None:
        payload = payload or {}
        if event == Events.FILE_ADDED:
            self._file_added(payload)
        elif event == Events.FILE_REMOVED:
            with self._lock:
                self._waiting.pop(payload.get("path"), None)
                self._landed.pop(payload.get("path"), None)
        elif event == Events.PRINT_STARTED:
            self._paused_sent = False
            self._print_started(payload)
        elif event == Events.PRINTER_STATE_CHANGED and payload.get("state_id") == _PAUSING:
            self._live_action("pause")
        elif event in _LIVE_EVENTS:
            self._live_action(_LIVE_EVENTS[event])

    def _live_action(self, action: str) -> None:
        # One pause per pause: the Pausing state and PrintPaused both announce it. PrintPaused
        # also comes after a resume that overtook the pause (OctoPrint fires it once its M114
        # is answered): only a printer still pausing or paused is paused.
        if action == "pause" and self._printer is not None and not (
                self._printer.is_pausing() or self._printer.is_paused()):
            return
        with self._lock:
            if action == "pause" and self._paused_sent:
                return
            self._paused_sent = action == "pause"
        self._job_action(action)

    def _file_added(self, payload: Dict[str, Any]) -> None:
        if payload.get("storage") != LOCAL or payload.get("operation", "add") != "add":
            return
        if self._mode() == "live" or not self._settings.get_boolean(["auto_process"]):
            return
        path, name = payload.get("path") or "", payload.get("name") or ""
        try:
            if association.is_gcode(name):
                with self._lock:
                    self._landed[path] = self._file_stamp(path)
                self._on_gcode_added(path)
            elif association.is_mesh(name):
                self._on_mesh_added(path)
        except OSError as e:
            self._logger.warning("Could not inspect %s: %s", path, e)

    # ~~ live mode

    def _through_daemon(self) -> bool:
        if self._mode() == "upload" or self._printer is None:
            return False
        link = self._settings.get(["daemon", "link"]) or ""
        port = self._printer.get_current_connection()[1]
        if not port or not link:
            return False
        return port == link or os.path.realpath(port) == os.path.realpath(link)

    def _print_started(self, payload: Dict[str, Any]) -> None:
        if not self._through_daemon():
            return
        path = payload.get("path") or ""
        mesh = None
        if payload.get("origin") == LOCAL and self._file_manager.file_exists(LOCAL, path):
            # A processed file must not be anti-aliased a second time on the way to the printer.
            if not self._meta(path).get("processed") and not association.is_processed(
                association.read_head(self._file_manager.path_on_disk(LOCAL, path), 8192)
            ):
                mesh = self._mesh_for(path)
        transform = self._settings.get(["transform"]) or "auto"
        mesh_disk = self._file_manager.path_on_disk(LOCAL, mesh) if mesh else None
        gcode_disk = self._file_manager.path_on_disk(LOCAL, path) if mesh else None
        self._sender.submit(None, lambda: self._send_mesh(path, mesh, mesh_disk, transform, gcode_disk))

    def _placement(self, gcode_disk: Optional[str], mesh_disk: str, transform: str) -> str:
        """The mesh's placement found from the whole file, as `sublayer process` finds it: the
        daemon then places it from the print's first line, not from its first layers (which it
        passes through meanwhile). 'auto' when it cannot be found: the daemon's own placement
        and fit check decide."""
        if transform != "auto" or not gcode_disk:
            return transform
        try:
            from sublayer.core.pipeline import find_placement
            return find_placement(gcode_disk, mesh_disk, full_config(self._core_config()))
        except Exception as e:  # noqa: BLE001 - any failure leaves the decision to the daemon
            self._logger.info("Placement of %s from the file: %s; the daemon places it", mesh_disk, e)
            return "auto"

    def _send_mesh(self, path: str, mesh: Optional[str], mesh_disk: Optional[str], transform: str,
                   gcode_disk: Optional[str] = None) -> None:
        client = self._daemon()
        try:
            if mesh_disk:
                client.put_mesh(mesh_disk, self._placement(gcode_disk, mesh_disk, transform))
                self._send({"type": "live", "path": path, "mesh": mesh})
            else:
                # Clear a mesh left from an earlier job: this print passes through unmodified.
                client.delete_mesh()
                self._send({"type": "live", "path": path, "mesh": None})
        except DaemonError as e:
            self._logger.warning("Live mode for %s: %s", path, e)
            self._send({"type": "error", "path": path, "mesh": mesh, "message": f"live mode: {e}"})

    def _job_action(self, action: str) -> None:
        if not self._through_daemon():
            return

        def post() -> None:
            try:
                self._daemon().job(action)
            except DaemonError as e:
                self._logger.warning("Daemon %s: %s", action, e)
                self._send({"type": "error", "message": f"daemon {action}: {e}"})

        self._sender.submit(None, post)

    def _refresh_daemon_status(self) -> None:
        try:
            status = self._daemon().status()
            self._daemon_status = {"reachable": True, "status": status, "time": time.time()}
        except DaemonError as e:
            self._daemon_status = {"reachable": False, "error": str(e), "time": time.time()}

    # ~~ SimpleApiPlugin

    def get_api_commands(self) -> Dict[str, List[str]]:
        return {"associate": ["path", "mesh"], "process": ["path"], "forget": ["path"]}

    def is_api_protected(self) -> bool:
        return True

    def on_api_get(self, request: Any) -> Any:
        if not Permissions.FILES_LIST.can():
            return flask.abort(403)
        if self._mode() != "upload":
            # Refreshed in the sender thread; a request never waits on the network.
            self._sender.submit("status", self._refresh_daemon_status)
        with self._lock:
            results = list(self._results)
            waiting = sorted(self._waiting)
            progress = dict(self._progress)
        return flask.jsonify(
            version=__version__,
            mode=self._mode(),
            worker=self._worker.status(),
            progress=progress,
            waiting=waiting,
            results=results,
            daemon=self._daemon_status,
            dashboard=self._settings.get(["daemon", "url"]),
        )

    def on_api_command(self, command: str, data: Dict[str, Any]) -> Any:
        if not Permissions.FILES_UPLOAD.can():
            return flask.abort(403)
        path = data.get("path") or ""
        if not association.is_gcode(path) or not self._file_manager.file_exists(LOCAL, path):
            return flask.abort(400, description=f"no G-code file {path!r} in local storage")
        if command == "forget":
            self._file_manager.remove_additional_metadata(LOCAL, path, METADATA_KEY)
            return flask.jsonify(path=path, mesh=None)
        mesh = data.get("mesh")
        if command == "associate" or mesh:
            if not association.is_mesh(mesh or "") or not self._file_manager.file_exists(LOCAL, mesh):
                return flask.abort(400, description=f"no mesh file {mesh!r} in local storage")
            self._file_manager.set_additional_metadata(
                LOCAL, path, METADATA_KEY, {"chosen_mesh": mesh}, merge=True, overwrite=False
            )
        if command == "associate" and not self._settings.get_boolean(["auto_process"]):
            return flask.jsonify(path=path, mesh=mesh, queued=False)
        mesh = mesh or self._mesh_for(path)
        if not mesh:
            return flask.abort(409, description=f"no mesh found for {path}: choose one")
        disk = self._file_manager.path_on_disk(LOCAL, path)
        if association.is_processed(association.read_head(disk, 8192)):
            return flask.abort(409, description=f"{path} is already a Sublayer result")
        queued = self.queue_processing(path, mesh)
        return flask.jsonify(path=path, mesh=mesh, queued=queued)


__plugin_name__ = "Sublayer"
__plugin_version__ = __version__
__plugin_description__ = (
    "Z anti-aliasing for FDM prints: processes uploaded G-code with its mesh, "
    "and drives the Sublayer daemon for live prints"
)
__plugin_author__ = "Sublayer contributors"
__plugin_license__ = "MIT"
__plugin_pythoncompat__ = ">=3.7,<4"
__plugin_implementation__ = SublayerPlugin()
__plugin_hooks__ = {
    "octoprint.filemanager.extension_tree": __plugin_implementation__.extension_tree_hook,
    "octoprint.comm.transport.serial.additional_port_names": __plugin_implementation__.additional_port_names_hook,
}
