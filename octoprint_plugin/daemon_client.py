"""A small blocking client for the daemon's HTTP API (daemon/openapi.yaml).

Standard library only, so the plugin adds no dependency to OctoPrint's environment. Every call
has a short timeout: the plugin calls it from its own sender thread, never from a request.
"""
from __future__ import annotations

import json
import os
import urllib.error
import urllib.parse
import urllib.request
from typing import Any, Dict, Optional

JOB_ACTIONS = ("cancel", "pause", "resume", "flush")


class DaemonError(RuntimeError):
    """The daemon could not be reached or refused the request (one-line message)."""


class DaemonClient:
    def __init__(self, url: str, token: str = "", timeout: float = 2.0) -> None:
        self.url = (url or "").rstrip("/")
        self.token = token or ""
        self.timeout = float(timeout)

    def _request(
        self,
        method: str,
        path: str,
        body: Optional[bytes] = None,
        content_type: Optional[str] = None,
    ) -> Dict[str, Any]:
        if not self.url:
            raise DaemonError("daemon URL is not set (setting daemon.url)")
        headers = {"Accept": "application/json"}
        if self.token:
            headers["X-Api-Key"] = self.token
        if content_type:
            headers["Content-Type"] = content_type
        request = urllib.request.Request(self.url + path, data=body, method=method, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=self.timeout) as response:
                raw = response.read()
        except urllib.error.HTTPError as e:
            detail = e.read(500).decode("utf-8", "replace").strip()
            try:
                detail = json.loads(detail).get("error", detail)
            except (ValueError, AttributeError):
                pass
            raise DaemonError(f"daemon {method} {path}: HTTP {e.code} {detail}".strip()) from None
        except (urllib.error.URLError, OSError) as e:
            reason = getattr(e, "reason", e)
            raise DaemonError(f"daemon at {self.url} unreachable: {reason}") from None
        try:
            return json.loads(raw) if raw else {}
        except ValueError:
            raise DaemonError(f"daemon {method} {path}: answer is not JSON") from None

    def status(self) -> Dict[str, Any]:
        return self._request("GET", "/api/status")

    def put_mesh(self, mesh_path: str, transform: str = "auto") -> Dict[str, Any]:
        name = os.path.basename(mesh_path)
        with open(mesh_path, "rb") as f:
            body = f.read()
        query = urllib.parse.urlencode({"name": name, "transform": transform or ""})
        return self._request("PUT", f"/api/mesh?{query}", body, "application/octet-stream")

    def delete_mesh(self) -> Dict[str, Any]:
        return self._request("DELETE", "/api/mesh")

    def job(self, action: str) -> Dict[str, Any]:
        if action not in JOB_ACTIONS:
            raise ValueError(f"job action {action!r} is not one of {JOB_ACTIONS}")
        body = json.dumps({"action": action}).encode()
        return self._request("POST", "/api/job", body, "application/json")
