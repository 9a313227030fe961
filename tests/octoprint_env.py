"""Run a real, headless `octoprint serve` for tests and benchmarks.

A temporary basedir with a config.yaml that turns off the first-run wizard, online checks,
tracking and the plugins that would phone home; a user made with `octoprint user add`; an API
key generated through the bundled Application Keys plugin (log in, then its `generate`
command), which is how a user gets a key in OctoPrint 1.11.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from typing import Any, Callable, Dict, List, Optional

import yaml

USER, PASSWORD = "tester", "sublayer-test"
# Bundled plugins that reach out to the internet or are slow to start; none is needed here.
_DISABLED = [
    "softwareupdate", "announcements", "tracking", "errortracking", "discovery",
    "achievements", "backup", "firmware_check", "file_check", "pi_support",
    "pluginmanager", "health_check",
]


def octoprint_available() -> Optional[str]:
    """None when OctoPrint can be started from this interpreter, else the reason why not."""
    try:
        import octoprint  # noqa: F401
        import requests  # noqa: F401
    except ImportError as e:
        return f"octoprint not installed in {sys.executable}: {e}"
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sha1(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha1(f.read()).hexdigest()


def wait_for(predicate: Callable[[], Any], timeout: float, interval: float = 0.05, what: str = "") -> Any:
    """Poll predicate until it returns something truthy; raise TimeoutError naming `what`."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout} s waiting for {what or predicate}")
        time.sleep(interval)


class OctoPrintServer:
    def __init__(
        self,
        basedir: str,
        plugin_settings: Optional[Dict[str, Any]] = None,
        additional_ports: Optional[List[str]] = None,
        port: Optional[int] = None,
    ) -> None:
        self.basedir = basedir
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.plugin_settings = plugin_settings or {}
        self.additional_ports = additional_ports or []
        self.process: Optional[subprocess.Popen] = None
        self.api_key: Optional[str] = None
        self._log = None

    # ~~ set-up

    def _cli(self, *args: str) -> List[str]:
        return [sys.executable, "-m", "octoprint", "--basedir", self.basedir, *args]

    def write_config(self) -> None:
        os.makedirs(self.basedir, exist_ok=True)
        config = {
            "server": {
                "firstRun": False,
                "onlineCheck": {"enabled": False},
                "pluginBlacklist": {"enabled": False},
                "seenWizards": {"corewizard": 4},
            },
            "plugins": {
                "_disabled": list(_DISABLED),
                "tracking": {"enabled": False},
                "virtual_printer": {"enabled": True},
                "sublayer": self.plugin_settings,
            },
            "serial": {"additionalPorts": self.additional_ports, "autoconnect": False},
        }
        with open(os.path.join(self.basedir, "config.yaml"), "w") as f:
            yaml.safe_dump(config, f)

    def add_user(self) -> None:
        subprocess.run(
            self._cli("user", "add", "--password", PASSWORD, "--admin", USER),
            check=True, capture_output=True, timeout=60,
        )

    def start(self, timeout: float = 60.0) -> "OctoPrintServer":
        import requests

        self.write_config()
        self.add_user()
        self._log = open(os.path.join(self.basedir, "serve.log"), "wb")
        self.process = subprocess.Popen(
            self._cli("serve", "--iknowwhatimdoing", "--host", "127.0.0.1", "--port", str(self.port)),
            stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True,
        )

        def online() -> bool:
            if self.process.poll() is not None:
                raise RuntimeError(f"octoprint serve exited with {self.process.returncode}: {self.log_tail()}")
            try:
                return requests.get(self.url + "/online.txt", timeout=1).status_code == 200
            except requests.RequestException:
                return False

        wait_for(online, timeout, 0.1, "OctoPrint /online.txt")
        self.api_key = self._generate_api_key()
        return self

    def _generate_api_key(self) -> str:
        import requests

        session = requests.Session()
        session.get(self.url + "/", timeout=10)
        response = session.post(
            self.url + "/api/login",
            json={"user": USER, "pass": PASSWORD, "remember": False},
            headers={"X-CSRF-Token": self._csrf(session)}, timeout=10,
        )
        response.raise_for_status()
        response = session.post(
            self.url + "/api/plugin/appkeys",
            json={"command": "generate", "app": "sublayer-tests"},
            headers={"X-CSRF-Token": self._csrf(session)}, timeout=10,
        )
        response.raise_for_status()
        return response.json()["api_key"]

    @staticmethod
    def _csrf(session: Any) -> str:
        for name, value in session.cookies.items():
            if name.startswith("csrf_token"):
                return value
        raise RuntimeError("OctoPrint set no csrf_token cookie")

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait(5)
        if self._log is not None:
            self._log.close()
            self._log = None

    def log_tail(self, size: int = 4000) -> str:
        try:
            with open(os.path.join(self.basedir, "serve.log"), "rb") as f:
                data = f.read()
            octo = os.path.join(self.basedir, "logs", "octoprint.log")
            if os.path.exists(octo):
                with open(octo, "rb") as f:
                    data += b"\n--- octoprint.log ---\n" + f.read()
            return data[-size:].decode("utf-8", "replace")
        except OSError:
            return ""

    def plugin_log(self) -> str:
        path = os.path.join(self.basedir, "logs", "octoprint.log")
        if not os.path.exists(path):
            return ""
        with open(path, encoding="utf-8", errors="replace") as f:
            return "".join(line for line in f if "octoprint_sublayer" in line or "sublayer" in line)

    # ~~ REST

    def _headers(self) -> Dict[str, str]:
        return {"X-Api-Key": self.api_key or ""}

    def get(self, path: str, **kwargs: Any) -> Any:
        import requests

        return requests.get(self.url + path, headers=self._headers(), timeout=kwargs.pop("timeout", 10), **kwargs)

    def post(self, path: str, **kwargs: Any) -> Any:
        import requests

        return requests.post(self.url + path, headers=self._headers(), timeout=kwargs.pop("timeout", 10), **kwargs)

    def delete(self, path: str) -> Any:
        import requests

        return requests.delete(self.url + path, headers=self._headers(), timeout=10)

    def upload(self, source: str, name: Optional[str] = None, **form: str) -> Dict[str, Any]:
        """Upload a file to local storage through POST /api/files/local; returns the JSON answer."""
        name = name or os.path.basename(source)
        with open(source, "rb") as f:
            response = self.post(
                "/api/files/local", files={"file": (name, f, "application/octet-stream")}, data=form, timeout=60
            )
        response.raise_for_status()
        return response.json()

    def file_info(self, path: str) -> Optional[Dict[str, Any]]:
        response = self.get(f"/api/files/local/{path}")
        return response.json() if response.status_code == 200 else None

    def disk_path(self, path: str) -> str:
        return os.path.join(self.basedir, "uploads", path)

    def plugin_status(self) -> Dict[str, Any]:
        response = self.get("/api/plugin/sublayer")
        response.raise_for_status()
        return response.json()

    def plugin_command(self, command: str, **data: Any) -> Any:
        return self.post("/api/plugin/sublayer", json={"command": command, **data})


def cleanup(basedir: str) -> None:
    shutil.rmtree(basedir, ignore_errors=True)


class DaemonInThread:
    """The real Sublayer daemon (service + HTTP API) on its own asyncio loop in a thread.

    config: a daemon config dict (printer, host, buffer sections); the API listens on api_port
    with `token`. The printer behind it is whatever listens at config["printer"]["port"].
    """

    def __init__(self, config: Dict[str, Any], api_port: int, token: str, state_dir: str) -> None:
        import copy

        from sublayer.core.config import merge

        # The daemon runs on the complete, validated config, as `sublayer serve` gives it.
        partial = copy.deepcopy(config)
        group = partial.get("host", {}).pop("group", "dialout")  # None: keep the pty's group
        self.config = merge(partial, source="test daemon config")
        self.config["host"]["group"] = group
        self.config["api"] = {"bind": "127.0.0.1", "port": api_port, "token": token,
                              "public_reads": False, "max_upload": 64, "state_dir": state_dir}
        self.url = f"http://127.0.0.1:{api_port}"
        self.token = token
        self.daemon = None
        self._loop = None
        self._thread = None
        self._stopped = None

    def start(self, timeout: float = 10.0) -> "DaemonInThread":
        import asyncio
        import threading

        ready = threading.Event()
        failure: List[BaseException] = []

        async def main() -> None:
            from sublayer.daemon.api import start_api
            from sublayer.daemon.service import Daemon

            self._stopped = asyncio.Event()
            try:
                self.daemon = Daemon(self.config)
                await self.daemon.start()
                runner = await start_api(self.daemon, self.config)
            except BaseException as e:  # reported to the caller of start()
                failure.append(e)
                ready.set()
                return
            ready.set()
            try:
                await self._stopped.wait()
            finally:
                await runner.cleanup()
                await self.daemon.stop()

        def run() -> None:
            self._loop = asyncio.new_event_loop()
            self._loop.run_until_complete(main())
            self._loop.close()

        self._thread = threading.Thread(target=run, name="sublayer-daemon-test", daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise TimeoutError("daemon did not start")
        if failure:
            raise failure[0]
        return self

    def status(self) -> Dict[str, Any]:
        import requests

        response = requests.get(self.url + "/api/status", headers={"X-Api-Key": self.token}, timeout=5)
        response.raise_for_status()
        return response.json()

    def stop(self) -> None:
        if self._loop is not None and self._stopped is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stopped.set)
            self._thread.join(10)
