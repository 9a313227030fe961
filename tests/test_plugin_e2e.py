"""End to end: a real `octoprint serve` with the plugin installed from its entry point.

Files go in through OctoPrint's REST API exactly as a browser or a slicer uploads them; the
test reads the result back through the same API. OctoPrint is started once for the module.
In CI (CI=true) a missing OctoPrint fails the test instead of skipping it.
"""
from __future__ import annotations

import os
import time

import pytest

from octoprint_env import OctoPrintServer, free_port, octoprint_available, sha1, wait_for

pytestmark = pytest.mark.e2e

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GCODE = os.path.join(ROOT, "fixtures", "gcode")
MESHES = os.path.join(ROOT, "fixtures", "meshes")


def require(reason: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"CI must run the OctoPrint end-to-end test: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    reason = octoprint_available()
    if reason:
        require(reason)
    basedir = str(tmp_path_factory.mktemp("octoprint"))
    live = {"link": os.path.join(basedir, "link"), "printer": os.path.join(basedir, "printer"),
            "api_port": free_port(), "token": "e2e-daemon-token"}
    s = OctoPrintServer(basedir, plugin_settings={"daemon": {
        "url": f"http://127.0.0.1:{live['api_port']}", "token": live["token"], "link": live["link"]}})
    s.live = live
    try:
        s.start()
    except Exception as e:
        s.stop()
        pytest.fail(f"octoprint serve did not come up: {e}\n{s.log_tail()}")
    yield s
    s.stop()


def processed(server: OctoPrintServer, path: str, timeout: float = 30.0) -> dict:
    def ready():
        info = server.file_info(path)
        return info if info and "sublayer" in info else None

    try:
        return wait_for(ready, timeout, 0.1, f"{path} with Sublayer metadata")
    except TimeoutError:
        pytest.fail(f"{path} never appeared: {server.plugin_status()}\n{server.plugin_log()[-3000:]}")


def test_plugin_is_loaded_and_its_ui_is_served(server):
    status = server.plugin_status()
    assert status["version"] == "0.1.0" and status["mode"] == "upload"
    settings = server.get("/api/settings").json()["plugins"]["sublayer"]
    assert settings["output_naming"] == "suffix" and settings["nozzle"]["width"] == 0.8
    page = server.get("/").text  # renders every plugin template: a template error shows here
    assert 'id="sublayer_tab"' in page and "settings.plugins.sublayer.daemon.url" in page
    assert server.get("/plugin/sublayer/static/js/sublayer.js").status_code == 200
    # Without a key the plugin's API is closed.
    import requests

    assert requests.get(server.url + "/api/plugin/sublayer", timeout=10).status_code in (401, 403)


def test_uploaded_mesh_and_prusaslicer_gcode_give_the_processed_file(server):
    source = os.path.join(GCODE, "wedge10_h0.6_prusa_rel.gcode")
    t0 = time.monotonic()
    mesh = server.upload(os.path.join(MESHES, "wedge10.stl"))
    assert mesh["done"] is True
    server.upload(source)
    info = processed(server, "wedge10_h0.6_prusa_rel.aa.gcode")
    elapsed = time.monotonic() - t0

    meta = info["sublayer"]
    assert meta["processed"] is True
    assert meta["source"] == "wedge10_h0.6_prusa_rel.gcode" and meta["mesh"] == "wedge10.stl"
    assert meta["stats"]["vertices_displaced"] > 0 and meta["stats"]["layers"] > 1
    assert info["typePath"] == ["machinecode", "gcode"]
    assert server.file_info("wedge10.stl")["typePath"] == ["model", "stl"]
    # the original is byte for byte what was uploaded, and points at its result
    assert sha1(server.disk_path("wedge10_h0.6_prusa_rel.gcode")) == sha1(source)
    assert server.file_info("wedge10_h0.6_prusa_rel.gcode")["sublayer"]["output"] == (
        "wedge10_h0.6_prusa_rel.aa.gcode"
    )
    with open(server.disk_path("wedge10_h0.6_prusa_rel.aa.gcode"), "rb") as f:
        assert f.readline().startswith(b"; sublayer-processed")
    status = server.plugin_status()
    assert [r["type"] for r in status["results"]] == ["done"]
    assert status["results"][0]["wall_s"] < elapsed

    # Uploading the same source again does not process it twice.
    server.upload(source)
    time.sleep(1.0)
    assert [r["type"] for r in server.plugin_status()["results"]] == ["done"]


def test_a_pair_that_does_not_match_is_reported_and_the_original_kept(server):
    source = os.path.join(GCODE, "roof_h0.6_prusa_rel.gcode")
    server.upload(os.path.join(MESHES, "dome.stl"), name="roof_h0.6_prusa_rel.stl")
    server.upload(source)

    def error():
        return [r for r in server.plugin_status()["results"]
                if r["type"] == "error" and r["path"] == "roof_h0.6_prusa_rel.gcode"]

    errors = wait_for(error, 30, 0.1, "an error result for the roof")
    assert "does not match" in errors[0]["message"]
    assert server.file_info("roof_h0.6_prusa_rel.aa.gcode") is None
    assert sha1(server.disk_path("roof_h0.6_prusa_rel.gcode")) == sha1(source)
    assert "sublayer" not in server.file_info("roof_h0.6_prusa_rel.gcode")


def test_pair_chosen_through_the_api(server):
    server.upload(os.path.join(GCODE, "two_wedges_h0.6_prusa_labels.gcode"), name="plate.gcode")
    server.upload(os.path.join(MESHES, "roof.stl"), name="unrelated.stl")
    server.upload(os.path.join(MESHES, "two_wedges.stl"), name="model_v2.stl")
    assert server.plugin_command("process", path="plate.gcode", mesh="nothere.stl").status_code == 400
    assert server.plugin_command("process", path="nothere.gcode", mesh="model_v2.stl").status_code == 400
    response = server.plugin_command("associate", path="plate.gcode", mesh="model_v2.stl")
    assert response.status_code == 200, response.text
    assert response.json()["queued"] is True
    info = processed(server, "plate.aa.gcode")
    assert info["sublayer"]["mesh"] == "model_v2.stl"
    assert server.file_info("plate.gcode")["sublayer"]["chosen_mesh"] == "model_v2.stl"


def test_browser_shows_progress_result_and_settings(server):
    """OctoPrint's own UI in Debian's chromium: the tab, the progress bar, the notification."""
    import shutil

    chromium = "/usr/bin/chromium"
    if not shutil.which(chromium):
        require(f"{chromium} missing: .ci/run installs it with apt-get")
    from playwright.sync_api import sync_playwright

    from octoprint_env import PASSWORD, USER

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-gpu"])
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(server.url + "/")
            page.fill("#login-user", USER)
            page.fill("#login-password", PASSWORD)
            page.press("#login-password", "Enter")
            page.wait_for_function("window.OctoPrint && OctoPrint.coreui && OctoPrint.coreui.startedUp",
                                   timeout=60000)
            # With many tabs OctoPrint folds some into a menu; show ours directly.
            page.evaluate("$('a[href=\\'#tab_plugin_sublayer\\']').tab('show')")
            page.wait_for_selector("#sublayer_tab", state="visible")

            # The bar exists only while the file is processed, which can be over before a poll
            # of the page sees it: the page itself notes when one is shown.
            page.evaluate("""() => {
                window.__sublayerBarShown = false;
                const tab = document.querySelector('#sublayer_tab');
                const look = () => {
                    const bar = tab.querySelector('.sublayer-progress');
                    if (bar && bar.offsetParent !== null) window.__sublayerBarShown = true;
                };
                new MutationObserver(look).observe(tab, {subtree: true, childList: true, attributes: true});
            }""")
            server.upload(os.path.join(MESHES, "dome.stl"), name="dome_ui.stl")
            server.upload(os.path.join(GCODE, "dome_h0.6_prusa_rel.gcode"), name="dome_ui.gcode")
            page.wait_for_function("window.__sublayerBarShown === true", timeout=30000)
            page.wait_for_selector(".ui-pnotify:has-text('Anti-aliased dome_ui.gcode')", timeout=60000)
            assert "dome_ui.aa.gcode" in page.inner_text("#sublayer_tab .sublayer-results")
            page.wait_for_selector("#sublayer_tab .sublayer-progress", state="hidden")

            page.click("#navbar_show_settings")
            page.click("#settings_plugin_sublayer_link a")
            page.wait_for_selector("#settings_plugin_sublayer", state="visible")
            url = page.locator("#settings_plugin_sublayer input[data-bind*='daemon.url']")
            assert url.input_value() == f"http://127.0.0.1:{server.live['api_port']}"
            assert page.locator("#settings_plugin_sublayer select").first.input_value() == "upload"
            outer = "#settings_plugin_sublayer input[data-bind*='nozzle.outer_diameter']"
            page.fill(outer, "1.3")
            page.press(outer, "Tab")  # knockout's value binding updates on change
            page.click("#settings_dialog [data-test-id=settings-save]")
            saved = lambda: server.get("/api/settings").json()["plugins"]["sublayer"]["nozzle"]["outer_diameter"]  # noqa: E731
            wait_for(lambda: saved() == 1.3, 10, 0.1, "the setting saved from the dialog, as a number")
            assert errors == []
        finally:
            browser.close()


# ---------------------------------------------------------------- live: OctoPrint -> daemon -> Virtual Printer


def _extrusions(lines):
    return [l for l in lines if l.startswith("G1") and " E" in l and " E-" not in l]


def _z(line):
    for word in line.split("*")[0].split(";")[0].split():
        if word.startswith("Z"):
            return round(float(word[1:]), 3)
    return None


def _aa_extrusions(lines, source_z):
    """Extrusions the printer got at a height the slicer never wrote: anti-aliased ones."""
    return [l for l in _extrusions(lines) if _z(l) is not None and _z(l) not in source_z]


@pytest.fixture(scope="module")
def live(server, tmp_path_factory):
    """Two prints through the daemon (the wedge to the end; the dome paused, resumed and
    cancelled); what OctoPrint, the daemon and the Virtual Printer each saw."""
    import importlib.util

    if importlib.util.find_spec("sublayer.daemon.service") is None:
        require("the daemon (sublayer.daemon.service) is not installed")
    import sys

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from peers.virtual_printer import VirtualPrinterPeer

    from octoprint_env import DaemonInThread

    tmp = tmp_path_factory.mktemp("live")
    d = server.live
    peer = VirtualPrinterPeer(d["printer"])
    daemon = DaemonInThread(
        {"printer": {"port": d["printer"], "baudrate": 250000, "rx_buffer": 0, "timeout": 5,
                     "reconnect_interval": 0.1},
         "host": {"link": d["link"], "group": None},
         "buffer": {"max_layers": 2, "max_lines": 20000, "layer_deadline": 0.5,
                    "immediate": ["M112", "M108", "M410", "M105", "M114", "M115", "M119", "M27", "M155"],
                    "cancel_markers": []}},
        d["api_port"], d["token"], str(tmp / "state"),
    )
    record = {}

    def job(fixture: str, mesh: str, name: str) -> str:
        # The Virtual Printer really waits for heaters; the serial path is what is under test.
        with open(os.path.join(GCODE, fixture)) as f:
            text = f.read().replace("M109", "M104").replace("M190", "M140")
        (tmp / f"{name}.gcode").write_text(text)
        server.upload(os.path.join(MESHES, mesh), name=f"{name}.stl")
        server.upload(str(tmp / f"{name}.gcode"))
        return text

    def start(name: str) -> None:
        r = server.post(f"/api/files/local/{name}.gcode", json={"command": "select", "print": True})
        assert r.status_code == 204, r.text
        wait_for(lambda: (daemon.status()["job"]["mesh"] or {}).get("name") == f"{name}.stl",
                 10, 0.05, f"{name}.stl at the daemon")

    def state() -> str:
        return server.get("/api/connection").json()["current"]["state"]

    try:
        daemon.start()
        ports_before = server.get("/api/connection").json()["options"]["ports"]
        r = server.post("/api/settings", json={"plugins": {"sublayer": {"mode": "live"}}})
        assert r.status_code == 200, r.text
        record["ports"] = (ports_before, server.get("/api/connection").json()["options"]["ports"])
        wedge = job("wedge10_h0.6_prusa_rel.gcode", "wedge10.stl", "wedge_live")
        dome = job("dome_h0.2_prusa_rel.gcode", "dome.stl", "dome_live")
        record["uploads_processed"] = [r for r in server.plugin_status()["results"] if "_live" in r["path"]]

        r = server.post("/api/connection", json={"command": "connect", "port": d["link"], "baudrate": 250000})
        assert r.status_code == 204, r.text
        wait_for(lambda: state() == "Operational", 20, 0.1, "OctoPrint operational on the daemon's link")

        # Print 1, the wedge, to the end: what reaches the printer is anti-aliased.
        start("wedge_live")
        wait_for(lambda: state() == "Printing", 10, 0.05, "printing")
        wait_for(lambda: state() == "Operational", 60, 0.1, "the wedge printed")
        record["wedge"] = {"received": list(peer.received), "status": daemon.status(),
                           "source_z": {_z(l) for l in wedge.splitlines() if l.startswith("G1")} - {None}}

        # Print 2, the dome: the mesh follows the job; pause, resume and cancel reach the daemon.
        first = len(peer.received)
        start("dome_live")
        record["mesh"] = daemon.status()["job"]["mesh"]
        server.plugin_status()  # the first read starts a refresh of the daemon's status
        def proxied_with_mesh():
            # Each read returns the last status the plugin fetched and starts a refresh: poll
            # until one fetched after the mesh went to the daemon comes back.
            status = server.plugin_status()["daemon"].get("status")
            mesh = ((status or {}).get("job") or {}).get("mesh") or {}
            return status if mesh.get("name") == "dome_live.stl" else None

        record["proxied"] = wait_for(proxied_with_mesh, 10, 0.1, "the daemon's status through the plugin")
        wait_for(lambda: len(_extrusions(peer.received[first:])) > 50, 20, 0.02, "the dome at the printer")
        t_pause = time.monotonic()
        server.post("/api/job", json={"command": "pause", "action": "pause"})
        record["paused"] = wait_for(lambda: daemon.status()["job"]["paused"], 10, 0.02, "daemon paused")
        record["pause_seen_s"] = time.monotonic() - t_pause
        # OctoPrint takes a resume only once Paused (it waits for its M400/M114 to be answered,
        # up to its positionLogWait of 10 s); the daemon held the printer as it started pausing.
        wait_for(lambda: state() == "Paused", 20, 0.05, "OctoPrint paused")
        server.post("/api/job", json={"command": "pause", "action": "resume"})
        wait_for(lambda: not daemon.status()["job"]["paused"], 10, 0.05, "daemon resumed")
        record["resumed"] = True

        t0 = time.monotonic()
        r = server.post("/api/job", json={"command": "cancel"})
        assert r.status_code == 204, r.text
        messages = lambda: [e["message"] for e in daemon.status()["log"]]  # noqa: E731
        wait_for(lambda: any("job cancelled (API)" in m for m in messages()), 10, 0.02, "the daemon's cancel")
        record["cancel_seen_s"] = time.monotonic() - t0
        time.sleep(max(0.0, 1.0 - (time.monotonic() - t0)))
        record["extrusions_at_1s"] = len(_extrusions(peer.received[first:]))
        time.sleep(1.0)
        record["extrusions_at_2s"] = len(_extrusions(peer.received[first:]))
        record["total_extrusions"] = len(_extrusions(dome.splitlines()))

        # Print 3, a file the plugin already processed (its marker line), named so that it would
        # pair with wedge_live.stl: the daemon is told to pass it through, not to anti-alias again.
        wait_for(lambda: state() == "Operational", 20, 0.1, "OctoPrint operational after the cancel")
        (tmp / "wedge_live_done.gcode").write_text("; sublayer-processed source=x mesh=y\n" + wedge)
        server.upload(str(tmp / "wedge_live_done.gcode"))
        r = server.post("/api/files/local/wedge_live_done.gcode", json={"command": "select", "print": True})
        assert r.status_code == 204, r.text
        record["processed_mesh"] = wait_for(lambda: "cleared" if daemon.status()["job"]["mesh"] is None else None,
                                            10, 0.05, "the daemon's mesh cleared")
        server.post("/api/job", json={"command": "cancel"})
        wait_for(lambda: state() == "Operational", 20, 0.1, "OctoPrint operational after the second cancel")
        server.post("/api/connection", json={"command": "disconnect"})
    finally:
        server.post("/api/settings", json={"plugins": {"sublayer": {"mode": "upload"}}})
        daemon.stop()
        peer.close()
    return record


def test_live_mode_offers_the_daemon_link(server, live):
    before, after = live["ports"]
    assert server.live["link"] not in before
    assert server.live["link"] in after


def test_print_start_sends_the_mesh_and_pause_resume_reach_the_daemon(live):
    assert live["mesh"]["name"] == "dome_live.stl"
    assert live["paused"] and live["resumed"]
    # as OctoPrint starts pausing, not once it is Paused (which can be 10 s later with a full
    # layer buffer: that is when PrintPaused fires)
    print(f"pause seen by the daemon after {live['pause_seen_s']:.3f} s")
    assert live["pause_seen_s"] < 5
    assert live["proxied"]["job"]["mesh"]["name"] == "dome_live.stl"  # the tab's status source


def test_a_processed_file_is_not_anti_aliased_again_by_the_daemon(live):
    assert live["processed_mesh"] == "cleared"


def test_cancel_drops_the_daemon_buffer_and_stops_the_printer_within_a_second(live):
    print(f"cancel seen by the daemon after {live['cancel_seen_s']:.3f} s; extrusions at 1 s "
          f"{live['extrusions_at_1s']}, at 2 s {live['extrusions_at_2s']} of {live['total_extrusions']}")
    assert live["cancel_seen_s"] < 5
    assert live["extrusions_at_1s"] == live["extrusions_at_2s"], "the printer kept extruding after cancel"
    assert live["extrusions_at_2s"] < live["total_extrusions"]


def test_live_mode_does_not_process_uploads(live):
    assert live["uploads_processed"] == []


def test_printer_received_anti_aliased_lines(live):
    import importlib.util

    if importlib.util.find_spec("sublayer.core.stream") is None:
        pytest.xfail("the daemon's engine (sublayer.core.stream) has not landed: the daemon passes through")
    wedge = live["wedge"]
    log = [e["message"] for e in wedge["status"]["log"]]
    refused = [m for m in log if "does not match the print" in m]
    if refused:  # the live engine's own placement refused a pair the offline core accepts
        pytest.xfail(f"daemon passed the print through: {refused[0]}")
    assert wedge["status"]["counters"]["layers_processed"] > 0
    assert _aa_extrusions(wedge["received"], wedge["source_z"])


def test_the_mesh_is_placed_from_the_file_so_only_the_first_layer_passes(live):
    # The plugin finds the placement from the G-code on disk and sends it with the mesh: the
    # daemon does not pass layers through while it registers the mesh on the first layers.
    wedge = live["wedge"]["status"]
    assert wedge["counters"]["layers_processed"] > 0
    assert set(wedge["counters"]["passed_reasons"]) <= {"first layer"}
    assert len(wedge["job"]["transform"].split(",")) == 3
