"""End to end: a real `octoprint serve` with the plugin installed from its entry point.

Files go in through OctoPrint's REST API exactly as a browser or a slicer uploads them; the
test reads the result back through the same API. OctoPrint is started once for the module.
In CI (CI=true) a missing OctoPrint fails the test instead of skipping it.
"""
from __future__ import annotations

import os
import time

import pytest

from octoprint_env import OctoPrintServer, octoprint_available, sha1, wait_for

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
    s = OctoPrintServer(basedir)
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
