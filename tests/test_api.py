"""The HTTP API through aiohttp's test client: every route, its errors, token rules, upload
limit, path traversal. The daemon is the stand-in of test_api_standin.py (same contract)."""
from __future__ import annotations

import asyncio
import json
import math
import os
import re
import stat
from pathlib import Path

import aiohttp
import pytest
import yaml
from aiohttp import WSCloseCode, WSMsgType, web
from aiohttp.test_utils import TestClient, TestServer
from hypothesis import given, strategies as st

from sublayer.daemon import api as api_mod
from sublayer.daemon.api import ApiStartError, make_app, safe_mesh_name, start_api
from test_api_standin import StandInDaemon, standin_config

ROOT = Path(__file__).resolve().parents[1]
WEDGE = (ROOT / "fixtures" / "meshes" / "wedge10.stl").read_bytes()
TOKEN = "s3cret-token"
AUTH = {"X-Api-Key": TOKEN}


@pytest.fixture
async def make_client(tmp_path):
    clients = []

    async def make(layers: int = 5, **api):
        api.setdefault("token", TOKEN)
        daemon = StandInDaemon(standin_config(str(tmp_path / "state"), **api), layers=layers)
        client = TestClient(TestServer(make_app(daemon)))
        await client.start_server()
        clients.append(client)
        return client, daemon

    yield make
    for c in clients:
        await c.close()


@pytest.fixture
async def client(make_client):
    return await make_client()


async def _json(resp, status):
    assert resp.status == status, await resp.text()
    assert resp.content_type == "application/json"
    return await resp.json()


# ---------------------------------------------------------------- tokens

async def test_reads_need_token_unless_public(make_client):
    (c, _) = await make_client()
    body = await _json(await c.get("/api/status"), 401)
    assert body["error"] == "unauthorized" and "token" in body["message"]
    assert (await c.get("/api/status", headers={"X-Api-Key": "wrong"})).status == 403
    assert (await c.get("/api/status", headers=AUTH)).status == 200
    assert (await c.get("/api/status", headers={"Authorization": f"Bearer {TOKEN}"})).status == 200
    assert (await c.get("/api/status", headers={"Authorization": f"Basic {TOKEN}"})).status == 401
    assert (await c.get("/metrics")).status == 401
    assert (await c.get("/api/config")).status == 401
    assert (await c.get("/api/layers/0")).status == 401

    (pub, _) = await make_client(public_reads=True)
    assert (await pub.get("/api/status")).status == 200
    assert (await pub.get("/metrics")).status == 200
    # public reads never open the state-changing routes
    assert (await pub.post("/api/job", json={"action": "cancel"})).status == 401
    assert (await pub.delete("/api/mesh")).status == 401
    assert (await pub.put("/api/mesh?name=a.stl", data=WEDGE)).status == 401


async def test_token_query_only_for_websocket(client):
    c, _ = client
    assert (await c.get(f"/api/status?token={TOKEN}")).status == 401
    async with c.ws_connect(f"/api/events?token={TOKEN}") as ws:
        assert (await ws.receive_json(timeout=5))["type"] == "hello"


async def test_generated_token_stored_0600_and_reused(tmp_path):
    state = tmp_path / "var" / "sublayer"
    cfg = standin_config(str(state))
    app = make_app(StandInDaemon(cfg))
    token_file = state / "token"
    assert stat.S_IMODE(state.stat().st_mode) == 0o700
    assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
    token = token_file.read_text().strip()
    assert len(token) >= 32 and app[api_mod.TOKEN] == token
    assert make_app(StandInDaemon(cfg))[api_mod.TOKEN] == token     # survives a restart
    client = TestClient(TestServer(app))
    await client.start_server()
    try:
        assert (await client.get("/api/status", headers={"X-Api-Key": token})).status == 200
    finally:
        await client.close()


async def test_configured_token_writes_no_file(tmp_path):
    make_app(StandInDaemon(standin_config(str(tmp_path / "s"), token="abc")))
    assert not (tmp_path / "s" / "token").exists()


def test_unwritable_state_dir_is_one_line_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(Exception, match=r"^api\.state_dir: .*") as err:
        make_app(StandInDaemon(standin_config(str(blocker / "sub"))))
    assert "\n" not in str(err.value)


def test_empty_token_file_is_refused(tmp_path):
    state = tmp_path / "s"
    state.mkdir(mode=0o700)
    (state / "token").write_text("\n")
    with pytest.raises(Exception, match="token file is empty"):
        make_app(StandInDaemon(standin_config(str(state))))


# ---------------------------------------------------------------- status, config, metrics

async def test_status_shape(client):
    c, d = client
    d.advance()
    body = await _json(await c.get("/api/status", headers=AUTH), 200)
    assert set(body) >= {"host", "printer", "job", "counters", "last_layer", "log", "api"}
    assert body["job"]["layer"] == 1 and body["last_layer"]["n"] == 1
    assert body["api"]["ws_clients"] == 0


async def test_non_finite_numbers_become_null(client):
    c, d = client
    d.snapshot = lambda: {"host": {}, "printer": {}, "job": {}, "counters": {"lines_per_s": math.nan,
                                                                         "x": [math.inf, 1.5]}}
    text = await (await c.get("/api/status", headers=AUTH)).text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text)["counters"] == {"lines_per_s": None, "x": [None, 1.5]}


async def test_config_has_no_secrets(client):
    c, d = client
    body = await _json(await c.get("/api/config", headers=AUTH), 200)
    assert body["printer"]["port"] == "virtual"
    assert "token" not in body["api"] and body["api"]["max_upload"] == 1
    assert "api_key" not in body["octoprint"]
    text = json.dumps(body)
    assert TOKEN not in text and "hunter2" not in text
    assert d.config["api"]["token"] == TOKEN          # the daemon's own config is untouched


async def test_metrics_prometheus_text(client):
    c, d = client
    d.advance()
    d.advance()
    resp = await c.get("/metrics", headers=AUTH)
    assert resp.status == 200 and resp.content_type == "text/plain"
    text = await resp.text()
    sample = re.compile(r'^[a-zA-Z_:][a-zA-Z0-9_:]*(\{([a-zA-Z_]+="[^"]*",?)*\})? -?[0-9.e+-]+$')
    values = {}
    for line in text.splitlines():
        if line.startswith("#"):
            assert re.match(r"^# (HELP|TYPE) sublayer_\w+ ", line), line
            continue
        assert sample.match(line), line
        name, value = line.rsplit(" ", 1)
        values[name] = float(value)
    assert values["sublayer_job_layer"] == 2
    assert values["sublayer_lines_sent_total"] == 180
    assert values['sublayer_temperature_celsius{sensor="T0",kind="actual"}'] == 209.8
    assert values['sublayer_layers_passed_total{reason="no_mesh"}'] == 1
    assert values["sublayer_mesh_loaded"] == 0
    # every TYPE is declared once, before its samples
    types = re.findall(r"^# TYPE (\S+) ", text, re.M)
    assert len(types) == len(set(types))


# ---------------------------------------------------------------- mesh upload

async def test_put_mesh_accepts_and_stores(client, tmp_path):
    c, d = client
    body = await _json(await c.put("/api/mesh?name=wedge.stl&transform=none", data=WEDGE, headers=AUTH), 200)
    assert body["name"] == "wedge.stl" and body["transform"] == "none" and body["bytes"] == len(WEDGE)
    stored = tmp_path / "state" / "meshes" / "wedge.stl"
    assert stored.read_bytes() == WEDGE
    assert stat.S_IMODE(stored.stat().st_mode) & 0o077 == 0
    status = await _json(await c.get("/api/status", headers=AUTH), 200)
    assert status["job"]["mesh"]["name"] == "wedge.stl"
    # no name: the content type tells the format, transform defaults to auto
    body = await _json(await c.put("/api/mesh", data=WEDGE, headers={**AUTH, "Content-Type": "model/stl"}), 200)
    assert body["name"] == "mesh.stl" and body["transform"] == "auto"


@pytest.mark.parametrize("name, stored", [
    ("../../evil.stl", "evil.stl"),
    ("..\\..\\win.stl", "win.stl"),
    ("/etc/cron.d/x.stl", "x.stl"),
    ("....//....//token.stl", "token.stl"),
    ("%2e%2e%2fenc.stl", "_2e_2e_2fenc.stl"),   # already decoded once: kept literal, harmless
    ("..", None), (".stl", "stl.stl"), ("a b;rm -rf.stl", "a_b_rm_-rf.stl"),
    ("caf\u00e9\u0000.stl", "caf__.stl"),
])
async def test_upload_names_cannot_leave_the_state_dir(client, tmp_path, name, stored):
    c, _ = client
    before = set(_tree(tmp_path))
    resp = await c.put("/api/mesh", params={"name": name}, data=WEDGE,
                       headers={**AUTH, "Content-Type": "model/stl"})
    body = await _json(resp, 200)
    meshes = tmp_path / "state" / "meshes"
    if stored:
        assert body["name"] == stored
    assert (meshes / body["name"]).read_bytes() == WEDGE
    new = set(_tree(tmp_path)) - before
    assert all(p.startswith("state/meshes/") or p == "state/meshes" for p in new), new
    assert (tmp_path / "state" / "token").exists() is False   # configured token: no file made


def _tree(root: Path):
    return [str(p.relative_to(root)) for p in root.rglob("*")]


async def test_upload_limit(make_client):
    c, d = await make_client(max_upload=0.01)        # 10 KiB
    limit = int(0.01 * 1024 * 1024)
    body = await _json(await c.put("/api/mesh?name=big.stl", data=b"\0" * (limit + 1), headers=AUTH), 413)
    assert body["error"] == "too_large" and "api.max_upload" in body["message"]

    async def chunked():       # no Content-Length: the limit holds while streaming
        for _ in range(20):
            yield b"\0" * 1024
    body = await _json(await c.put("/api/mesh?name=big.stl", data=chunked(), headers=AUTH), 413)
    assert d.mesh is None
    # at the limit it is parsed (and refused as a mesh, not for size)
    assert (await c.put("/api/mesh?name=big.stl", data=b"\0" * limit, headers=AUTH)).status == 422


@pytest.mark.parametrize("params, ctype", [
    ({"name": "part.gcode"}, "application/octet-stream"),
    ({"name": "noext"}, "application/octet-stream"),
    ({"name": "part.stl"}, "text/html"),
    ({}, "application/octet-stream"),
    ({"name": "part.stl"}, "multipart/form-data; boundary=x"),
])
async def test_upload_unsupported_type(client, params, ctype):
    c, d = client
    body = await _json(await c.put("/api/mesh", params=params, data=WEDGE, headers={**AUTH, "Content-Type": ctype}), 415)
    assert body["error"] == "unsupported_type"
    assert d.mesh is None


async def test_bad_mesh_is_422_and_keeps_current(client, tmp_path):
    c, d = client
    await _json(await c.put("/api/mesh?name=good.stl", data=WEDGE, headers=AUTH), 200)
    for params, data in [({"name": "junk.stl"}, b"this is not a mesh at all" * 10),
                         ({"name": "junk.obj"}, b"v 0 0 0\n"),
                         ({"name": "empty.stl"}, b""),
                         ({"name": "good2.stl", "transform": "sideways"}, WEDGE)]:
        body = await _json(await c.put("/api/mesh", params=params, data=data, headers=AUTH), 422)
        assert body["error"] == "bad_mesh" and "\n" not in body["message"] and body["message"]
        assert d.mesh["name"] == "good.stl"
    assert sorted(os.listdir(tmp_path / "state" / "meshes")) == ["good.stl"]


async def test_too_long_parameters(client):
    c, _ = client
    assert (await c.put("/api/mesh", params={"name": "a" * 300 + ".stl"}, data=WEDGE, headers=AUTH)).status == 400
    assert (await c.put("/api/mesh", params={"name": "a.stl", "transform": "1" * 201}, data=WEDGE, headers=AUTH)).status == 400


async def test_delete_mesh(client):
    c, d = client
    await _json(await c.put("/api/mesh?name=w.stl", data=WEDGE, headers=AUTH), 200)
    assert (await _json(await c.delete("/api/mesh", headers=AUTH), 200))["mesh"] is None
    assert d.mesh is None
    assert (await c.delete("/api/mesh")).status == 401


@given(st.text(max_size=120))
def test_safe_mesh_name_property(raw):
    name, ext = safe_mesh_name(raw, "stl")
    assert re.fullmatch(r"[A-Za-z0-9_-][A-Za-z0-9._-]*", name)
    assert "/" not in name and "\\" not in name and not name.startswith(".")
    assert len(name) <= 105
    if ext is not None:
        assert name.endswith("." + ext)


# ---------------------------------------------------------------- job

async def test_job_actions(client):
    c, d = client
    for action in ("pause", "resume", "flush", "cancel"):
        body = await _json(await c.post("/api/job", json={"action": action}, headers=AUTH), 200)
        assert body["action"] == action
    assert d.actions == ["pause", "resume", "flush", "cancel"]


@pytest.mark.parametrize("data, ctype, status, code", [
    (b'{"action": "explode"}', "application/json", 400, "bad_action"),
    (b'{"action": ["cancel"]}', "application/json", 400, "bad_action"),
    (b'["cancel"]', "application/json", 400, "bad_action"),
    (b"{not json", "application/json", 400, "bad_json"),
    (b"\xff\xfe", "application/json", 400, "bad_json"),
    (b'{"action": "cancel"}', "text/plain", 415, "unsupported_type"),
    (b" " * (70 * 1024), "application/json", 413, "too_large"),
])
async def test_job_bad_requests(client, data, ctype, status, code):
    c, d = client
    body = await _json(await c.post("/api/job", data=data, headers={**AUTH, "Content-Type": ctype}), status)
    assert body["error"] == code
    assert d.actions == []


async def test_job_conflict_and_token(client):
    c, d = client
    body = await _json(await c.post("/api/job", json={"action": "resume"}, headers=AUTH), 409)
    assert body["message"] == "not paused"
    assert (await c.post("/api/job", json={"action": "cancel"})).status == 401
    assert (await c.post("/api/job", json={"action": "cancel"}, headers={"X-Api-Key": TOKEN + "x"})).status == 403
    assert d.actions == []


# ---------------------------------------------------------------- layers

async def test_layer_detail(client):
    c, d = client
    d.advance()
    d.advance()
    body = await _json(await c.get("/api/layers/2", headers=AUTH), 200)
    assert body["n"] == 2 and len(body["after"]) == len(body["delta"]) == len(body["before"])
    assert len(body["after"][0][0]) == 3 and len(body["delta"][0]) == len(body["after"][0])
    body = await _json(await c.get("/api/layers/3", headers=AUTH), 404)
    assert body["error"] == "no_such_layer"
    for bad in ("abc", "-1", "1.5", "1e3", "9" * 20, "%00"):
        assert (await c.get(f"/api/layers/{bad}", headers=AUTH)).status == 400, bad


# ---------------------------------------------------------------- static, openapi, errors

async def test_dashboard_and_assets_are_public(client):
    c, _ = client
    resp = await c.get("/")
    assert resp.status == 200 and resp.content_type == "text/html"
    html = await resp.text()
    assert "/static/app.js" in html and "http" not in html.replace("http-equiv", "")
    assert "default-src 'self'" in resp.headers["Content-Security-Policy"]
    js = await c.get("/static/app.js")
    assert js.status == 200 and js.content_type == "application/javascript"
    assert (await c.get("/static/app.css")).content_type == "text/css"
    assert (await c.get("/static/nope.js")).status == 404
    spec = await c.get("/api/openapi.yaml")
    assert spec.status == 200 and yaml.safe_load(await spec.text())["openapi"].startswith("3.")


async def test_no_external_resources_in_dashboard():
    static = ROOT / "daemon" / "static"
    for f in static.iterdir():
        text = f.read_text()
        assert not re.search(r"(src|href)=\"(https?:)?//", text), f
        assert "cdn" not in text.lower(), f
        assert not re.search(r"@import|url\(\s*['\"]?https?:", text), f


async def _raw_get(client: TestClient, target: str) -> tuple[int, bytes]:
    """Send the request target byte for byte: the client library would normalise '..' away."""
    reader, writer = await asyncio.open_connection(client.host, client.port)
    writer.write(f"GET {target} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n".encode())
    await writer.drain()
    data = await reader.read()
    writer.close()
    status = int(data.split(b" ", 2)[1])
    return status, data


@pytest.mark.parametrize("target", [
    "/static/../api.py", "/static/..%2fapi.py", "/static/%2e%2e%2fapi.py", "/static/%2e%2e/%2e%2e/etc/passwd",
    "/static/..%5c..%5capi.py", "/static/....//api.py", "/static//etc/passwd", "/static/%2fetc%2fpasswd",
    "/../daemon/api.py", "/static/app.js%00.png", "/static/.", "/static/", "/api/layers/..%2f..%2ftoken",
    "/api/../../../etc/passwd",
])
async def test_path_traversal_requests(client, target):
    c, _ = client
    status, data = await _raw_get(c, target)
    assert status in (400, 401, 404), (target, status)
    assert b"import" not in data and b"root:" not in data and TOKEN.encode() not in data


async def test_unknown_route_and_method_are_json(client):
    c, _ = client
    body = await _json(await c.get("/api/nothing", headers=AUTH), 404)
    assert body["error"] == "not_found"
    resp = await c.post("/api/status", headers=AUTH)
    body = await _json(resp, 405)
    assert "GET" in resp.headers["Allow"]


async def test_openapi_lists_exactly_the_routes(client):
    c, _ = client
    spec = yaml.safe_load((ROOT / "daemon" / "openapi.yaml").read_text())
    documented = {(path, m.upper()) for path, ops in spec["paths"].items() for m in ops
                  if m in ("get", "put", "post", "delete", "patch")}
    served = set()
    for route in c.app.router.routes():
        if route.method in ("HEAD", "OPTIONS"):
            continue
        served.add((route.resource.canonical, route.method))
    assert served == documented
    for path, ops in spec["paths"].items():
        for m, op in ops.items():
            for p in op.get("parameters", []):
                if p["in"] == "path":
                    assert "{" + p["name"] + "}" in path


# ---------------------------------------------------------------- WebSocket

async def test_websocket_events(client):
    c, d = client
    async with c.ws_connect("/api/events", headers=AUTH) as ws:
        hello = await ws.receive_json(timeout=5)
        assert hello["type"] == "hello" and hello["status"]["job"]["layer"] == 0
        d.advance()
        kinds = {}
        while set(kinds) < {"layer", "log", "status"}:
            msg = await ws.receive_json(timeout=5)
            kinds.setdefault(msg["type"], msg)
        assert kinds["layer"]["n"] == 1 and kinds["layer"]["processing_time"] == 0.01
        assert kinds["log"]["level"] == "warning"
        assert kinds["status"]["status"]["job"]["layer"] == 1
        assert kinds["status"]["status"]["api"]["ws_clients"] == 1


async def test_websocket_status_is_coalesced(client):
    c, d = client
    async with c.ws_connect("/api/events", headers=AUTH) as ws:
        await ws.receive_json(timeout=5)
        d.calls = 0
        loop = asyncio.get_running_loop()
        end = loop.time() + 1.0
        statuses = 0
        while loop.time() < end:
            for _ in range(50):
                d.bus.publish("status")
            try:
                msg = await ws.receive_json(timeout=0.02)
                statuses += msg["type"] == "status"
            except asyncio.TimeoutError:
                pass
        # 2,500 status events in a second: a handful of snapshots, not thousands
        assert 1 <= statuses <= 6
        assert d.calls <= 7


async def test_websocket_needs_token_and_upgrade(client):
    c, _ = client
    with pytest.raises(aiohttp.WSServerHandshakeError) as err:
        await c.ws_connect("/api/events")
    assert err.value.status == 401
    with pytest.raises(aiohttp.WSServerHandshakeError) as err:
        await c.ws_connect("/api/events?token=nope")
    assert err.value.status == 403
    body = await _json(await c.get("/api/events", headers=AUTH), 400)
    assert body["error"] == "not_websocket"


async def test_slow_websocket_client_loses_oldest_not_others(client):
    c, d = client
    hub = c.app[api_mod.HUB]
    async with c.ws_connect("/api/events", headers=AUTH) as fast:
        await fast.receive_json(timeout=5)
        for i in range(500):            # far more than a client queue holds, all at once
            d.bus.publish("log", level="info", message=f"m{i}")
        seen = []
        while len(seen) < 500:
            msg = await fast.receive_json(timeout=5)
            if msg["type"] == "log":
                seen.append(msg["message"])
            elif msg["type"] == "dropped":
                seen += [None] * msg["count"]
            if seen and seen[-1] == "m499":
                break
        assert seen[-1] == "m499"
    assert hub.stats()["ws_clients"] == 0


async def test_shutdown_closes_websockets_going_away(tmp_path):
    daemon = StandInDaemon(standin_config(str(tmp_path / "s"), token=TOKEN))
    runner = await start_api(daemon, daemon.config)
    port = runner.addresses[0][1]
    async with aiohttp.ClientSession() as s:
        async with s.ws_connect(f"http://127.0.0.1:{port}/api/events", headers=AUTH) as ws:
            assert (await ws.receive_json(timeout=5))["type"] == "hello"
            closing = asyncio.ensure_future(runner.cleanup())
            msg = await ws.receive(timeout=5)
            assert msg.type in (WSMsgType.CLOSE, WSMsgType.CLOSED, WSMsgType.CLOSING)
            assert ws.close_code == WSCloseCode.GOING_AWAY
            await closing


# ---------------------------------------------------------------- start_api

async def test_start_api_binds_loopback_and_reports_busy_port(tmp_path):
    daemon = StandInDaemon(standin_config(str(tmp_path / "s"), token=TOKEN))
    runner = await start_api(daemon, daemon.config)
    try:
        host, port = runner.addresses[0][:2]
        assert host == "127.0.0.1"
        async with aiohttp.ClientSession() as s:
            async with s.get(f"http://127.0.0.1:{port}/api/status", headers=AUTH) as r:
                assert r.status == 200
        busy = standin_config(str(tmp_path / "s"), token=TOKEN, port=port, bind="127.0.0.1")
        with pytest.raises(ApiStartError, match=r"^api\.bind/api\.port: cannot listen on 127\.0\.0\.1:"):
            await start_api(StandInDaemon(busy), busy)
    finally:
        await runner.cleanup()


async def test_loop_budget_holds_back_a_flood_of_reads(make_client):
    c, _ = await make_client(max_share=0.01)
    budget = c.app[api_mod.BUDGET]
    for _ in range(3):                       # a few requests never wait
        assert (await c.get("/api/status", headers=AUTH)).status == 200
    assert budget.waited == 0
    budget.debt = budget.burst + 0.002        # as after a burst of requests: ~0.2 s to drain
    results = await asyncio.gather(*(c.get("/api/status", headers=AUTH) for _ in range(5)))
    assert [r.status for r in results] == [200] * 5
    assert budget.waited > 0
    # state-changing requests are never held back by the read budget
    waited = budget.waited
    assert (await c.post("/api/job", json={"action": "pause"}, headers=AUTH)).status == 200
    assert budget.waited == waited


def test_max_share_is_a_documented_key():
    from sublayer.core.config import defaults
    assert defaults()["api"]["max_share"] == api_mod.DEFAULTS["max_share"]
