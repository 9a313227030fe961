"""The dashboard in a real browser (Debian's chromium, driven by Playwright) against the real daemon.

The daemon runs with its built-in simulated printer (printer.port "virtual") and the dome
mesh, so layers are really anti-aliased; a host
streams a fixture print through the daemon's pty a layer at a time. The test loads the
dashboard, gives it the token, watches the layer counter advance and the layer canvas fill,
uploads a mesh through the form, restarts the API and sees the page reconnect by itself,
presses cancel, and saves screenshots to artifacts/.
"""
from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import threading
import time
from pathlib import Path

import pytest

from peers import harness
from peers.host import SerialHost
from sublayer.core.config import merge
from sublayer.daemon.api import start_api
from sublayer.daemon.service import Daemon

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(120)]

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
TOKEN = "e2e-token"
PRINT = ROOT / "fixtures" / "gcode" / "dome_h0.2_prusa_rel.gcode"   # 25 layers, raised from layer ~11
MESH = ROOT / "fixtures" / "meshes" / "dome.stl"
COLOURED = """() => { const c = document.getElementById('layer-canvas');
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let n = 0; for (let i = 0; i < d.length; i += 4)
    if (d[i + 3] > 0 && Math.abs(d[i] - d[i + 2]) > 60) n++;   // clearly red or blue
  return n > 100; }"""


def _need_chromium() -> None:
    if os.path.exists(CHROMIUM) and shutil.which(CHROMIUM):
        return
    if os.environ.get("CI"):
        pytest.fail(f"{CHROMIUM} missing: .ci/run must apt-get install chromium")
    pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)")


def _layers(path: Path) -> list[list[str]]:
    """The print as a host sends it (comments stripped), one list of lines per slicer layer."""
    layers: list[list[str]] = [[]]
    for raw in path.read_text().splitlines():
        if raw.startswith(";LAYER_CHANGE"):
            layers.append([])
        line = raw.split(";", 1)[0].strip()
        if line:
            layers[-1].append(line.replace("M109", "M104").replace("M190", "M140"))
    return [l for l in layers if l]


class Streamer(threading.Thread):
    """A host printing layer by layer with a pause between layers, so a person could watch."""

    def __init__(self, link: str, layers: list[list[str]], pause: float) -> None:
        super().__init__(daemon=True)
        self.link, self.layers, self.pause = link, layers, pause
        self.stop = threading.Event()
        self.sent_layers = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        host = SerialHost(self.link)
        try:
            host.hello()
            n = 1
            for layer in self.layers:
                if self.stop.is_set():
                    return
                n += host.print_lines(layer, start=n)
                host.command("M105")          # a host polls temperatures; the page shows them
                self.sent_layers += 1
                self.stop.wait(self.pause)
        except BaseException as exc:   # reported by the test, not lost in the thread
            self.error = exc
        finally:
            host.close()


@contextlib.asynccontextmanager
async def anti_aliasing_daemon(cfg: dict):
    """The real daemon as `sublayer serve --printer virtual --mesh dome.stl` runs it."""
    daemon = Daemon(cfg, mesh_path=str(MESH), transform="auto")
    await daemon.start()
    try:
        await harness.until(lambda: daemon.printer.state == "operational", 10, "printer operational")
        yield daemon
    finally:
        await daemon.stop()


async def _canvas_pixels(page, selector: str) -> int:
    return await page.evaluate(
        """(sel) => { const c = document.querySelector(sel);
             const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
             let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; }""", selector)


async def _layer_count(page) -> int:
    text = (await page.inner_text("#layer-counter")).split("/")[0].strip()
    return int(text) if text.isdigit() else -1


async def test_dashboard_in_chromium(tmp_path):
    _need_chromium()
    from playwright.async_api import async_playwright

    ARTIFACTS.mkdir(exist_ok=True)
    cfg = harness.daemon_config(tmp_path, api={
        "bind": "127.0.0.1", "port": 0, "token": TOKEN, "public_reads": False, "max_upload": 8,
        "state_dir": str(tmp_path / "state")})
    cfg["host"]["group"] = ""
    cfg = merge(cfg)                                        # the documented defaults for the rest
    cfg["printer"].update(port="virtual", virtual_speedup=40)   # the daemon's simulated printer
    streamer = None
    try:
        async with anti_aliasing_daemon(cfg) as daemon:
            runner = await start_api(daemon, cfg)
            port = runner.addresses[0][1]
            streamer = Streamer(cfg["host"]["link"], _layers(PRINT), pause=0.4)
            streamer.start()
            async with async_playwright() as pw:
                browser = await pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                page = await browser.new_page(viewport={"width": 1280, "height": 900})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.on("pageerror", lambda e: print("page error:", e))    # shown if a wait times out
                await page.goto(f"http://127.0.0.1:{port}/")

                # reads need the token here: the page asks once and keeps it
                await page.wait_for_selector("#token-input", state="visible", timeout=10_000)
                await page.fill("#token-input", TOKEN)
                await page.click("#token-save")
                await page.wait_for_function("() => document.getElementById('ws-state').textContent === 'live'",
                                             timeout=10_000)
                assert await page.evaluate("localStorage.getItem('sublayer.token')") == TOKEN

                # the layer counter advances as the print streams
                await page.wait_for_function(
                    "() => parseInt(document.getElementById('layer-counter').textContent) >= 2", timeout=30_000)
                first = await _layer_count(page)
                await page.wait_for_function(
                    f"() => parseInt(document.getElementById('layer-counter').textContent) > {first}", timeout=30_000)
                assert await _layer_count(page) > first >= 2

                # the current layer is drawn from above, and the charts have data
                await page.wait_for_function(
                    "() => document.getElementById('layer-title').textContent.includes('z ')", timeout=15_000)
                assert await _canvas_pixels(page, "#layer-canvas") > 2000
                # once the dome's top reaches the layers, moved paths show on the diverging scale
                await page.wait_for_function(COLOURED, timeout=60_000)
                assert await _canvas_pixels(page, "#chart-rate") > 200
                assert "°C" in await page.inner_text("#temps")

                # upload a mesh through the form
                await page.set_input_files("#mesh-file", str(MESH))
                await page.select_option("#mesh-transform", "auto")
                await page.click("#mesh-upload")
                await page.wait_for_function(
                    "() => document.getElementById('mesh-msg').textContent.includes('in use')", timeout=15_000)
                assert daemon.mesh_name == "dome.stl"
                assert (tmp_path / "state" / "meshes" / "dome.stl").read_bytes() == MESH.read_bytes()
                await page.wait_for_function(
                    "() => document.getElementById('job-mesh').textContent.startsWith('dome.stl')", timeout=5_000)
                await page.screenshot(path=str(ARTIFACTS / "dashboard.png"), full_page=True)

                # the API goes away and comes back on the same port: the page reconnects itself
                await runner.cleanup()
                await page.wait_for_function(
                    "() => document.getElementById('ws-state').textContent.startsWith('reconnecting')", timeout=10_000)
                cfg["api"]["port"] = port
                runner = await start_api(daemon, cfg)
                await page.wait_for_function("() => document.getElementById('ws-state').textContent === 'live'",
                                             timeout=20_000)

                # cancel: confirmed in a dialog, carried out by the daemon, shown in the log
                assert streamer.is_alive(), f"the print ended before cancel: {streamer.error!r}, {streamer.sent_layers} layers"
                page.once("dialog", lambda dialog: asyncio.ensure_future(dialog.accept()))
                await page.click("#btn-cancel")
                await page.wait_for_function(
                    "() => document.getElementById('job-msg').textContent === 'cancel: done'", timeout=10_000)
                streamer.stop.set()
                assert any("job cancelled (API)" in e["message"] for e in daemon.snapshot()["log"])
                await page.wait_for_function(
                    "() => document.getElementById('log').textContent.includes('job cancelled')", timeout=10_000)

                phone = await browser.new_page(viewport={"width": 390, "height": 844}, device_scale_factor=2)
                await phone.add_init_script(f"localStorage.setItem('sublayer.token', '{TOKEN}')")
                await phone.goto(f"http://127.0.0.1:{port}/")
                await phone.wait_for_function("() => document.getElementById('ws-state').textContent === 'live'",
                                              timeout=10_000)
                assert await phone.evaluate("document.documentElement.scrollWidth") <= 390
                await phone.wait_for_timeout(1500)
                await phone.screenshot(path=str(ARTIFACTS / "dashboard-phone.png"), full_page=True)
                await page.screenshot(path=str(ARTIFACTS / "dashboard-cancelled.png"), full_page=True)
                await browser.close()
                assert errors == []
            await runner.cleanup()
    finally:
        if streamer is not None:
            streamer.stop.set()
            streamer.join(15)
    assert streamer.error is None or isinstance(streamer.error, Exception) and streamer.stop.is_set()
    assert streamer.sent_layers >= first
