"""The daemon's HTTP API and dashboard: aiohttp routes on the daemon's own asyncio loop.

Handlers only read `daemon.snapshot()` / `daemon.layer_detail()` and call the daemon's few
actions; they never touch the serial path directly, so a busy browser cannot stall the printer.
The WebSocket fan-out (daemon/api_events.py) computes one snapshot per tick for all clients.

Nothing a request names reaches the file system: static assets are read once at start into a
name -> bytes table, and uploaded meshes are written under `<api.state_dir>/meshes/` with a
name reduced to `[A-Za-z0-9._-]`. See daemon/openapi.yaml for the contract.
"""
from __future__ import annotations

import asyncio
import contextlib
import copy
import json
import logging
import math
import os
import re
import secrets
import time
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Optional

from aiohttp import web

from sublayer.core.errors import SublayerError

from . import api_shapes, auth
from .api_events import EventHub
from .api_metrics import render_metrics

log = logging.getLogger("sublayer.api")

DEFAULTS = {"bind": "127.0.0.1", "port": 8765, "token": "", "public_reads": False,
            "max_upload": 64, "state_dir": "/var/lib/sublayer", "max_share": 0.03}
# Cheap, frequent reads whose total loop time is kept to api.max_share (LoopBudget). Uploads,
# job actions, layer geometry (already off the loop) and the long-lived WebSocket are not.
BUDGETED = ("/api/status", "/metrics", "/api/config", "/api/openapi.yaml", "/")
MESH_EXTS = ("stl", "obj", "ply", "3mf")
# Content types a mesh may arrive with when the name carries no extension.
CONTENT_TYPES = {
    "model/stl": "stl", "application/sla": "stl", "application/vnd.ms-pki.stl": "stl",
    "model/x.stl-binary": "stl", "model/x.stl-ascii": "stl", "model/obj": "obj",
    "model/3mf": "3mf", "application/vnd.ms-package.3dmanufacturing-3dmodel+xml": "3mf",
    "application/ply": "ply", "model/ply": "ply", "text/plain": None,
    "application/octet-stream": None, "": None,
    # what `curl --data-binary @part.stl` sends unless told otherwise
    "application/x-www-form-urlencoded": None,
}
JOB_ACTIONS = ("cancel", "pause", "resume", "flush")
SECRET_KEY = re.compile(r"(token|password|passwd|secret|api_?key)$", re.IGNORECASE)
MAX_JSON_BODY = 64 * 1024
PUBLIC_PATHS = ("/", "/api/openapi.yaml", "/favicon.ico")

DAEMON = web.AppKey("daemon", object)
SETTINGS = web.AppKey("settings", dict)
TOKEN = web.AppKey("token", str)
HUB = web.AppKey("hub", EventHub)
STATIC = web.AppKey("static", dict)
MESH_LOCK = web.AppKey("mesh_lock", asyncio.Lock)
LAYER_CACHE = web.AppKey("layer_cache", dict)
BUDGET = web.AppKey("budget", object)


class ApiStartError(SublayerError):
    """The API could not start (bad bind address, port in use); the message names the key."""


# ---------------------------------------------------------------- helpers

def _finite(obj: Any) -> Any:
    """JSON has no NaN/Infinity and browsers reject them: map them to null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _default(obj: Any) -> Any:
    # numpy scalars and arrays, sets, paths: whatever the daemon hands us stays serialisable.
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    return str(obj)


def dumps(obj: Any) -> str:
    try:
        return json.dumps(obj, default=_default, allow_nan=False, separators=(",", ":"))
    except ValueError:
        return json.dumps(_finite(json.loads(json.dumps(obj, default=_default))),
                          separators=(",", ":"))


def json_response(obj: Any, status: int = 200) -> web.Response:
    return web.Response(text=dumps(obj), status=status, content_type="application/json")


def error(status: int, code: str, message: str, headers: Optional[Mapping[str, str]] = None) -> web.Response:
    resp = json_response({"error": code, "message": message}, status)
    if headers:
        resp.headers.update(headers)
    return resp


def api_settings(config: Optional[Mapping]) -> dict:
    """The `api:` section with defaults for missing keys (the config loader normally fills them)."""
    section = (config or {}).get("api") or {}
    return {**DEFAULTS, **section}


def redact(config: Mapping) -> dict:
    """A copy of the config without secrets: api.token and any key that looks like a credential."""
    def walk(node: Any) -> Any:
        if isinstance(node, Mapping):
            return {k: walk(v) for k, v in node.items() if not SECRET_KEY.search(str(k))}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node
    return walk(copy.deepcopy(dict(config)))


def safe_mesh_name(raw: str, fallback_ext: Optional[str]) -> tuple[str, Optional[str]]:
    """(name, ext): the last path component, reduced to [A-Za-z0-9._-], never starting with '.'.

    ext is the mesh format, None when neither the name nor the content type tells it."""
    base = re.split(r"[\\/]", raw or "")[-1]
    base = re.sub(r"[^A-Za-z0-9._-]", "_", base).lstrip(".")[:100]
    stem, dot, ext = base.rpartition(".")
    if dot and ext.lower() in MESH_EXTS:
        ext = ext.lower()
        stem = stem.rstrip(".") or "mesh"
        return f"{stem}.{ext}", ext
    if dot and ext:           # an extension that is not a mesh format: say so, don't guess
        return base, None
    if fallback_ext is None:
        return base or "mesh", None
    return f"{base or 'mesh'}.{fallback_ext}", fallback_ext


def _write_atomic(directory: Path, name: str, data: bytes) -> Path:
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    target = (directory / name).resolve()
    if target.parent != directory.resolve():       # belt and braces after sanitising
        raise ValueError(f"refusing to write outside {directory}")
    tmp = directory / f".upload-{secrets.token_hex(8)}"
    try:
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "wb") as f:
            f.write(data)
        os.replace(tmp, target)      # readers never see a half-written mesh
    finally:
        tmp.unlink(missing_ok=True)
    return target


# ---------------------------------------------------------------- middleware

class LoopBudget:
    """Keeps the time budgeted handlers spend on the daemon's loop to `share` of wall time.

    The serial path shares this loop, and a ping-pong host waits a loop turn per line: ten
    clients polling flat out would cut host->printer throughput by ~90%. Budgeted requests run
    one at a time; their time is a debt that drains at `share` seconds per second, and once the
    debt passes `burst` the next request waits. Under abuse, scripts get slower answers; the
    printer keeps its pace. A few requests a second never wait.
    """

    # Loop time aiohttp spends on a request outside the handler (parsing, writing, the
    # connection's callbacks): bench_api.py measures 0.8 ms of daemon CPU per status request
    # in all on the 2-core x86 bench machine, of which the handler is ~0.1 ms.
    OVERHEAD = 0.0007

    def __init__(self, share: float, burst: float = 0.02) -> None:
        self.share, self.burst = max(1e-3, float(share)), burst
        self.debt = 0.0
        self.last = time.monotonic()
        self.lock = asyncio.Lock()
        self.waited = 0.0

    def _drain(self) -> None:
        now = time.monotonic()
        self.debt = max(0.0, self.debt - (now - self.last) * self.share)
        self.last = now

    @contextlib.asynccontextmanager
    async def use(self):
        async with self.lock:
            self._drain()
            if self.debt > self.burst:
                pause = (self.debt - self.burst) / self.share
                self.waited += pause
                await asyncio.sleep(pause)
                self._drain()
            # the loop thread's CPU time: waiting for the GIL (the engine's worker thread) or
            # for the socket is not work the serial path lost
            t0 = time.thread_time()
            try:
                yield
            finally:
                self.debt += time.thread_time() - t0 + self.OVERHEAD


@web.middleware
async def budget_middleware(request: web.Request, handler):
    if request.path in BUDGETED or request.path.startswith("/static/"):
        async with request.app[BUDGET].use():
            return await handler(request)
    return await handler(request)


def _needs_token(request: web.Request, public_reads: bool) -> bool:
    path = request.path
    if request.method in ("GET", "HEAD"):
        if path in PUBLIC_PATHS or path.startswith("/static/"):
            return False
        return not public_reads
    return request.method != "OPTIONS"


@web.middleware
async def error_middleware(request: web.Request, handler):
    try:
        return await handler(request)
    except web.HTTPException as exc:
        if exc.status < 400:
            raise
        headers = {k: v for k, v in exc.headers.items() if k.lower() in ("allow", "www-authenticate")}
        code = exc.reason.lower().replace(" ", "_")
        message = exc.text if exc.text and not exc.text.startswith(f"{exc.status}:") else exc.reason
        return error(exc.status, code, message, headers)
    except asyncio.CancelledError:
        raise
    except Exception:
        log.exception("API handler failed: %s %s", request.method, request.path)
        return error(500, "internal", "internal error; see the daemon log")


@web.middleware
async def auth_middleware(request: web.Request, handler):
    settings = request.app[SETTINGS]
    if request.match_info.http_exception is not None:
        return await handler(request)     # no such route / method: 404 or 405 says more than 401
    if _needs_token(request, bool(settings["public_reads"])):
        query = request.query if request.path == "/api/events" else None
        presented = auth.presented_token(request.headers, query)
        if presented is None:
            return error(401, "unauthorized",
                         "this request needs the API token (X-Api-Key or Authorization: Bearer)",
                         {"WWW-Authenticate": 'Bearer realm="sublayer"'})
        if not auth.token_matches(presented, request.app[TOKEN]):
            return error(403, "forbidden", "wrong API token")
    return await handler(request)


@web.middleware
async def headers_middleware(request: web.Request, handler):
    resp = await handler(request)
    # The dashboard loads nothing from elsewhere; say so, and keep it out of frames.
    resp.headers.setdefault("X-Content-Type-Options", "nosniff")
    resp.headers.setdefault("X-Frame-Options", "DENY")
    if request.path == "/" or request.path.startswith("/static/"):
        resp.headers.setdefault(
            "Content-Security-Policy",
            "default-src 'self'; connect-src 'self' ws: wss:; img-src 'self' data:; "
            "style-src 'self'; script-src 'self'; frame-ancestors 'none'")
    return resp


# ---------------------------------------------------------------- handlers

async def get_status(request: web.Request) -> web.Response:
    return json_response(request.app[HUB].status())


async def put_mesh(request: web.Request) -> web.Response:
    app = request.app
    settings = app[SETTINGS]
    raw_name = request.query.get("name", "")
    transform = request.query.get("transform", "") or "auto"
    if len(raw_name) > 255:
        return error(400, "bad_name", "name: longer than 255 characters")
    if len(transform) > 200:
        return error(400, "bad_transform", "transform: longer than 200 characters")
    ctype = request.content_type.lower() if request.headers.get("Content-Type") else ""
    if ctype.startswith("multipart/"):
        return error(415, "unsupported_type",
                     "send the mesh file itself as the request body, not a form")
    if ctype not in CONTENT_TYPES:
        return error(415, "unsupported_type",
                     f"Content-Type {ctype} is not a mesh; use application/octet-stream")
    name, ext = safe_mesh_name(raw_name, CONTENT_TYPES.get(ctype))
    if ext is None:
        return error(415, "unsupported_type",
                     f"cannot tell the mesh format of {name!r}: use a .stl, .obj, .ply or .3mf name")

    limit = int(float(settings["max_upload"]) * 1024 * 1024)
    too_large = error(413, "too_large", f"mesh larger than api.max_upload ({settings['max_upload']} MiB)")
    if request.content_length is not None and request.content_length > limit:
        return too_large
    chunks, size = [], 0
    async for chunk in request.content.iter_chunked(1 << 16):
        size += len(chunk)
        if size > limit:
            return too_large
        chunks.append(chunk)
    data = b"".join(chunks)
    if not data:
        return error(422, "bad_mesh", f"{name}: empty body, no mesh")

    daemon = app[DAEMON]
    async with app[MESH_LOCK]:    # one validation at a time: the last accepted upload wins
        try:
            info = await daemon.set_mesh(name, data, transform)
        except ValueError as exc:     # MeshError, and a bad transform, are ValueErrors
            message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            return error(422, "bad_mesh", message)
        stored = _write_atomic(Path(settings["state_dir"]) / "meshes", name, data)
    result = dict(info) if isinstance(info, Mapping) else {"result": info}
    result.setdefault("name", name)
    result.setdefault("transform", transform)
    result.setdefault("bytes", len(data))
    result["stored"] = f"meshes/{stored.name}"
    return json_response(result)


async def delete_mesh(request: web.Request) -> web.Response:
    daemon = request.app[DAEMON]
    async with request.app[MESH_LOCK]:
        result = daemon.clear_mesh()
        if asyncio.iscoroutine(result):
            result = await result
    return json_response({"mesh": None, **(result if isinstance(result, Mapping) else {})})


async def post_job(request: web.Request) -> web.Response:
    if request.content_length is not None and request.content_length > MAX_JSON_BODY:
        return error(413, "too_large", "request body too large")
    body = await request.content.read(MAX_JSON_BODY + 1)
    if len(body) > MAX_JSON_BODY:
        return error(413, "too_large", "request body too large")
    ctype = request.content_type.lower() if request.headers.get("Content-Type") else ""
    if ctype and ctype != "application/json":
        return error(415, "unsupported_type", "send JSON: {\"action\": \"cancel\"}")
    try:
        payload = json.loads(body.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return error(400, "bad_json", "body is not JSON; expected {\"action\": \"cancel|pause|resume|flush\"}")
    action = payload.get("action") if isinstance(payload, dict) else None
    if action not in JOB_ACTIONS:
        return error(400, "bad_action", f"action must be one of {', '.join(JOB_ACTIONS)}, got {action!r}"[:300])
    try:
        result = await request.app[DAEMON].job_action(action)
    except ValueError as exc:          # e.g. "not paused": the action does not fit the job's state
        return error(409, "conflict", str(exc).splitlines()[0] if str(exc) else "action refused")
    return json_response(result if isinstance(result, Mapping) else {"action": action, "result": result})


async def get_layer(request: web.Request) -> web.Response:
    raw = request.match_info["n"]
    if not re.fullmatch(r"\d{1,9}", raw):
        return error(400, "bad_layer", f"layer index must be a non-negative integer, got {raw[:40]!r}")
    n = int(raw)
    daemon = request.app[DAEMON]
    record = daemon.layer_detail(n)
    prev = daemon.layer_detail(n - 1) if n > 0 and record is not None else None
    cache = request.app[LAYER_CACHE]
    key = (n, id(record))
    detail = cache.get(key, (None, None))[1]
    if detail is None and record is not None:
        # G-code -> paths is ~10 ms per 1,000 lines: off the loop that feeds the printer
        detail = await asyncio.get_running_loop().run_in_executor(None, api_shapes.layer_detail, record, n, prev)
        cache[key] = (record, detail)     # holding the record keeps its id() unique
        while len(cache) > 8:
            cache.pop(next(iter(cache)))
    if detail is None:
        return error(404, "no_such_layer", f"layer {int(raw)} is not (or no longer) kept by the daemon")
    return json_response(detail)


async def get_config(request: web.Request) -> web.Response:
    return json_response(redact(request.app[DAEMON].config))


async def get_metrics(request: web.Request) -> web.Response:
    hub = request.app[HUB]
    text = render_metrics(hub.status(), hub.stats())
    return web.Response(text=text, content_type="text/plain", charset="utf-8",
                        headers={"X-Prometheus-Format": "0.0.4"})


async def get_events(request: web.Request) -> web.StreamResponse:
    ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=4096)
    if not ws.can_prepare(request).ok:
        return error(400, "not_websocket", "/api/events is a WebSocket; connect with ws://")
    await ws.prepare(request)
    await request.app[HUB].serve(ws)
    return ws


async def get_openapi(request: web.Request) -> web.Response:
    text = resources.files(__package__).joinpath("openapi.yaml").read_text()
    return web.Response(text=text, content_type="application/yaml")


def _static_table() -> dict[str, tuple[bytes, str]]:
    types = {".html": "text/html", ".css": "text/css", ".js": "application/javascript",
             ".svg": "image/svg+xml", ".png": "image/png", ".ico": "image/x-icon"}
    table = {}
    folder = resources.files(__package__).joinpath("static")
    for entry in folder.iterdir():
        suffix = os.path.splitext(entry.name)[1]
        if entry.is_file() and suffix in types:
            table[entry.name] = (entry.read_bytes(), types[suffix])
    return table


def _asset(app: web.Application, name: str) -> web.Response:
    found = app[STATIC].get(name)
    if found is None:
        return error(404, "not_found", "no such asset")
    body, ctype = found
    return web.Response(body=body, content_type=ctype, headers={"Cache-Control": "no-cache"})


async def get_index(request: web.Request) -> web.Response:
    return _asset(request.app, "index.html")


async def get_static(request: web.Request) -> web.Response:
    return _asset(request.app, request.match_info["name"])


# ---------------------------------------------------------------- app

def make_app(daemon: Any, config: Optional[Mapping] = None) -> web.Application:
    """The aiohttp application for `daemon` (config defaults to daemon.config).

    Resolves the token now (creating the state dir and token file if needed) so a bad
    api.state_dir fails at start, not on the first request."""
    settings = api_settings(config if config is not None else daemon.config)
    app = web.Application(middlewares=[budget_middleware, headers_middleware, error_middleware, auth_middleware],
                          client_max_size=MAX_JSON_BODY)
    app[DAEMON] = daemon
    app[SETTINGS] = settings
    auth.ensure_state_dir(str(settings["state_dir"]))
    app[TOKEN] = auth.load_token(settings)
    app[STATIC] = _static_table()
    app[MESH_LOCK] = asyncio.Lock()
    app[LAYER_CACHE] = {}
    app[BUDGET] = LoopBudget(float(settings["max_share"]))
    app[HUB] = EventHub(daemon, dumps=dumps)

    app.router.add_get("/", get_index)
    app.router.add_get("/static/{name}", get_static)
    app.router.add_get("/api/openapi.yaml", get_openapi)
    app.router.add_get("/api/status", get_status)
    app.router.add_put("/api/mesh", put_mesh)
    app.router.add_delete("/api/mesh", delete_mesh)
    app.router.add_post("/api/job", post_job)
    app.router.add_get("/api/layers/{n}", get_layer)
    app.router.add_get("/api/config", get_config)
    app.router.add_get("/metrics", get_metrics)
    app.router.add_get("/api/events", get_events)

    async def on_startup(app: web.Application) -> None:
        app[HUB].start()

    async def on_shutdown(app: web.Application) -> None:
        await app[HUB].close()

    app.on_startup.append(on_startup)
    app.on_shutdown.append(on_shutdown)
    return app


async def start_api(daemon: Any, config: Optional[Mapping] = None) -> web.AppRunner:
    """Serve the API on the running loop at api.bind:api.port; `await runner.cleanup()` stops it.

    With api.port 0 the OS picks a port: read it from `runner.addresses`."""
    app = make_app(daemon, config)
    settings = app[SETTINGS]
    runner = web.AppRunner(app, access_log=None, shutdown_timeout=2.0)
    await runner.setup()
    site = web.TCPSite(runner, settings["bind"], int(settings["port"]), reuse_address=True)
    try:
        await site.start()
    except OSError as exc:
        await runner.cleanup()
        raise ApiStartError(
            f"api.bind/api.port: cannot listen on {settings['bind']}:{settings['port']}: {exc.strerror}") from None
    log.info("API and dashboard on http://%s:%s/", settings["bind"], runner.addresses[0][1])
    return runner
