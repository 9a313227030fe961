"""The OctoPrint plugin in-process, against OctoPrint's real settings, plugin manager, event bus
and file manager in a temporary basedir: hooks, association rules, the worker, the marker,
and the error path.
"""
from __future__ import annotations

import hashlib
import io
import os
import threading

import pytest
from hypothesis import given, settings as hsettings, strategies as st

octoprint = pytest.importorskip("octoprint") if not os.environ.get("CI") else __import__("octoprint")

import octoprint.events  # noqa: E402
import octoprint.filemanager  # noqa: E402
import octoprint.filemanager.analysis  # noqa: E402
import octoprint.filemanager.storage  # noqa: E402
import octoprint.plugin  # noqa: E402
import octoprint.printer.profile  # noqa: E402
import octoprint.printer.standard  # noqa: E402
import octoprint.settings  # noqa: E402
import octoprint.slicing  # noqa: E402
from octoprint.filemanager.util import StreamWrapper  # noqa: E402

from octoprint_sublayer import association, config  # noqa: E402
from octoprint_sublayer.worker import Worker  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GCODE = os.path.join(ROOT, "fixtures", "gcode")
MESHES = os.path.join(ROOT, "fixtures", "meshes")
WEDGE_GCODE = os.path.join(GCODE, "wedge10_h0.6_prusa_rel.gcode")
WEDGE_MESH = os.path.join(MESHES, "wedge10.stl")
LABELS_GCODE = os.path.join(GCODE, "two_wedges_h0.6_prusa_labels.gcode")


def sha1(data: bytes) -> str:
    return hashlib.sha1(data).hexdigest()


# ---------------------------------------------------------------- pure rules


def test_core_defaults_match_the_documented_config():
    from sublayer.core.config import defaults

    documented = defaults()
    for section, values in config.CORE_DEFAULTS.items():
        for key, value in values.items():
            assert documented[section][key] == value, f"{section}.{key}"


def test_core_config_hands_over_only_changed_values_with_their_types():
    data = config.settings_defaults()
    assert config.core_config(data) == {}
    data["nozzle"]["width"] = "0.4"  # the browser posts strings
    data["order"]["time_budget"] = "50"
    data["antialias"]["overlap_reduction"] = False
    data["antialias"]["resample"] = ""  # an emptied field keeps the default
    result = config.core_config(data)
    assert result == {"nozzle": {"width": 0.4}, "order": {"time_budget": 50},
                      "antialias": {"overlap_reduction": False}}
    assert isinstance(result["order"]["time_budget"], int)
    data["nozzle"]["width"] = "wide"
    with pytest.raises(ValueError, match="nozzle.width"):
        config.core_config(data)


def test_output_naming():
    assert config.output_path("a/b/part.gcode", "suffix") == "a/b/part.aa.gcode"
    assert config.output_path("part.gco", "suffix") == "part.aa.gco"
    assert config.output_path("part.gcode", "replace") == "part.gcode"
    with pytest.raises(ValueError, match="output_naming"):
        config.output_path("part.gcode", "rename")


def test_object_names_from_a_prusaslicer_file_with_labels():
    with open(LABELS_GCODE, "rb") as f:
        names = association.object_names(f.read())
    assert names == ["two_wedges.stl"]


def test_object_names_from_each_labelling_style():
    head = (
        b'M486 S0 A"Shape Box id:0 copy 0"\n'
        b"EXCLUDE_OBJECT_DEFINE NAME=wedge.stl_id_0_copy_0 CENTER=1,2 POLYGON=[[0,0]]\n"
        b"; printing object lid.obj id:1 copy 0\n"
        b"G1 X1 ; M486 AIgnored inside a comment\n"
    )
    assert association.object_names(head) == ["Shape Box", "wedge.stl", "lid.obj"]


def test_find_mesh_rules_in_order():
    meshes = ["part.stl", "part.obj", "other.stl", "sub/part.stl", "plate/lid.stl", "plate/base.stl"]
    # same base name, same folder; STL preferred over OBJ
    assert association.find_mesh("part.gcode", meshes) == "part.stl"
    assert association.find_mesh("sub/part.gcode", meshes) == "sub/part.stl"
    # a mesh in another folder never pairs
    assert association.find_mesh("elsewhere/part.gcode", meshes) is None
    # slicer-style output name
    assert association.find_mesh("other_0.2mm_PLA_MK3S_12m.gcode", meshes) == "other.stl"
    assert association.find_mesh("otherwise.gcode", meshes) is None
    # object labels, only when they name exactly one mesh
    assert association.find_mesh("plate/job.gcode", meshes, ["lid.stl"]) == "plate/lid.stl"
    assert association.find_mesh("plate/job.gcode", meshes, ["lid", "base"]) is None
    # the user's choice wins over everything, but only if it exists
    assert association.find_mesh("part.gcode", meshes, chosen="other.stl") == "other.stl"
    assert association.find_mesh("part.gcode", meshes, chosen="gone.stl") is None


_name = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789", min_size=1, max_size=12)


@hsettings(max_examples=200, deadline=None)
@given(stem=_name, ext=st.sampled_from(association.MESH_EXTENSIONS), other=_name,
       tail=st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789.", min_size=1, max_size=20),
       sep=st.sampled_from("_-. "))
def test_find_mesh_properties(stem, ext, other, tail, sep):
    mesh = f"{stem}.{ext}"
    assert association.find_mesh(f"{stem}.gcode", [mesh, f"{other}x.{ext}"]) == mesh
    assert association.find_mesh(f"{stem}{sep}{tail}.gcode", [mesh]) == mesh
    # never a mesh from another folder, whatever the names
    assert association.find_mesh(f"{stem}.gcode", [f"d/{mesh}"]) is None
    # a processed file's name still pairs, which is why the marker check comes first
    assert association.find_mesh(f"{stem}.aa.gcode", [mesh]) == mesh


def test_marker_is_recognised_only_at_the_head():
    assert association.is_processed(association.MARKER + b" source=a mesh=b\nG1 X1\n")
    assert not association.is_processed(b"G1 X1\n" * 2000 + association.MARKER)


def test_worker_runs_in_order_and_skips_duplicate_keys():
    worker = Worker("test-worker")
    release = threading.Event()
    ran = []
    try:
        assert worker.submit("a", lambda: (release.wait(5), ran.append("a")))
        assert worker.submit("b", lambda: ran.append("b"))
        assert not worker.submit("b", lambda: ran.append("b again"))
        assert not worker.submit("a", lambda: ran.append("a again"))  # still running
        assert worker.submit(None, lambda: 1 / 0)  # a failing task does not stop the thread
        assert worker.submit(None, lambda: ran.append("c"))
        release.set()
        assert worker.join(10)
        assert ran == ["a", "b", "c"]
        assert worker.idle()
    finally:
        worker.stop()


# ---------------------------------------------------------------- a real OctoPrint, in-process


class Env:
    """OctoPrint's own singletons (settings, plugin manager, event bus) and a file manager."""

    def __init__(self, basedir: str) -> None:
        from octoprint import octoprint_plugin_inject_factory, settings_plugin_inject_factory

        self.basedir = basedir
        self.settings = octoprint.settings.settings(init=True, basedir=basedir)
        self.settings.set(["serial", "autoconnect"], False)
        self.events = octoprint.events.eventManager()
        self.pm = octoprint.plugin.plugin_manager(
            init=True,
            plugin_folders=[],
            plugin_entry_points=["octoprint.plugin"],
            plugin_disabled_list=["file_check", "firmware_check", "pi_support"],
        )
        self.pm.reload_plugins(startup=True, initialize_implementations=False)
        profiles = octoprint.printer.profile.PrinterProfileManager()
        queue = octoprint.filemanager.analysis.AnalysisQueue({})
        slicing = octoprint.slicing.SlicingManager(self.settings.getBaseFolder("slicingProfiles"), profiles)
        storage = octoprint.filemanager.storage.LocalFileStorage(self.settings.getBaseFolder("uploads"))
        self.fm = octoprint.filemanager.FileManager(queue, slicing, profiles, initial_storage_managers={"local": storage})
        self.printer = octoprint.printer.standard.Printer(self.fm, queue, profiles)
        components = {
            "plugin_manager": self.pm, "printer_profile_manager": profiles, "event_bus": self.events,
            "analysis_queue": queue, "slicing_manager": slicing, "file_manager": self.fm,
            "printer": self.printer, "app_session_manager": None, "plugin_lifecycle_manager": None,
            "user_manager": None, "preemptive_cache": None, "connectivity_checker": None,
            "environment_detector": None,
        }
        self.pm.implementation_inject_factories = [
            octoprint_plugin_inject_factory(self.settings, components),
            settings_plugin_inject_factory(self.settings),
        ]
        self.pm.initialize_implementations()
        self.plugin = self.pm.get_plugin_info("sublayer").implementation
        self.messages = []
        self.pm.register_message_receiver(self._receive)
        self.events.fire(octoprint.events.Events.STARTUP)

    def _receive(self, plugin, data, permissions=None):
        if plugin == "sublayer":
            self.messages.append(data)

    def add(self, source: str, name: str) -> str:
        with open(source, "rb") as f:
            return self.add_bytes(f.read(), name)

    def add_bytes(self, data: bytes, name: str) -> str:
        return self.fm.add_file("local", name, StreamWrapper(name, io.BytesIO(data)), allow_overwrite=True)

    def disk(self, path: str) -> str:
        return self.fm.path_on_disk("local", path)

    def read(self, path: str) -> bytes:
        with open(self.disk(path), "rb") as f:
            return f.read()

    def settle(self, timeout: float = 60.0) -> None:
        """Wait until events are delivered and the plugin's worker is idle."""
        done = threading.Event()
        self.events.subscribe("SublayerTestMark", lambda *a: done.set())
        self.events.fire("SublayerTestMark")
        assert done.wait(timeout)
        assert self.plugin._worker.join(timeout)
        done.clear()
        self.events.fire("SublayerTestMark")  # events the worker fired while processing
        assert done.wait(timeout)
        assert self.plugin._worker.join(timeout)

    def meta(self, path: str) -> dict:
        return (self.fm.get_metadata("local", path) or {}).get("sublayer") or {}

    def of_type(self, kind: str) -> list:
        return [m for m in self.messages if m.get("type") == kind]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    # OctoPrint keeps these as module-level singletons; give this module its own, then put back
    # whatever was there so other test modules start from the same state.
    saved = (octoprint.settings._instance, octoprint.plugin._instance, octoprint.events._instance)
    octoprint.settings._instance = octoprint.plugin._instance = octoprint.events._instance = None
    e = Env(str(tmp_path_factory.mktemp("octoprint")))
    try:
        yield e
    finally:
        e.plugin.on_shutdown()
        octoprint.settings._instance, octoprint.plugin._instance, octoprint.events._instance = saved


@pytest.fixture
def fresh(env):
    """Settings back to defaults, the upload folder and message log empty."""
    for entry in list(env.fm.list_files(locations="local", recursive=False)["local"]):
        env.fm.remove_file("local", entry)
    env.settings.remove(["plugins", "sublayer"])
    env.messages.clear()
    return env


def test_plugin_loads_from_its_entry_point_with_its_defaults(env):
    assert env.plugin is not None
    assert env.settings.get(["plugins", "sublayer", "mode"]) == "upload"
    assert env.settings.get(["plugins", "sublayer", "daemon", "url"]) == "http://127.0.0.1:8765"
    assert env.settings.get(["plugins", "sublayer", "nozzle", "width"]) == 0.8
    info = env.pm.get_plugin_info("sublayer")
    assert info.pythoncompat == ">=3.7,<4"
    assert info.version == "0.1.0"


def test_extension_tree_hook_lets_meshes_be_uploaded(env):
    for ext in association.MESH_EXTENSIONS:
        assert octoprint.filemanager.valid_file_type(f"part.{ext}")
        assert octoprint.filemanager.get_file_type(f"part.{ext}") == ["model", ext]
    assert not octoprint.filemanager.valid_file_type("part.step")


def test_port_names_hook_offers_the_daemon_link_only_in_live_mode(fresh, tmp_path):
    link = tmp_path / "printer"
    fresh.settings.set(["plugins", "sublayer", "daemon", "link"], str(link))
    hooks = fresh.pm.get_hooks("octoprint.comm.transport.serial.additional_port_names")
    hook = hooks["sublayer"]
    fresh.settings.set(["plugins", "sublayer", "mode"], "live")
    assert hook([]) == []  # the daemon is not running: no link yet
    link.write_text("")
    assert hook(["/dev/ttyACM0"]) == [str(link)]
    assert hook([str(link)]) == []  # already listed through serial.additionalPorts
    fresh.settings.set(["plugins", "sublayer", "mode"], "upload")
    assert hook([]) == []


def test_upload_pair_is_processed_once_beside_the_untouched_original(fresh):
    mesh = fresh.add(WEDGE_MESH, "wedge10.stl")
    source = fresh.add(WEDGE_GCODE, "wedge10_h0.6_prusa_rel.gcode")
    original = fresh.read(source)
    fresh.settle()

    out = "wedge10_h0.6_prusa_rel.aa.gcode"
    assert fresh.fm.file_exists("local", out), fresh.messages
    result = fresh.read(out)
    assert result.startswith(association.MARKER)
    assert result != original
    assert fresh.read(source) == original  # the original is untouched
    meta = fresh.meta(out)
    assert meta["processed"] is True and meta["source"] == source and meta["mesh"] == mesh
    stats = meta["stats"]
    assert stats["vertices_displaced"] > 0 and stats["layers"] > 0
    assert stats["lines_out"] > 0 and stats["e_out"] > 0
    # What the user decides on: time and surface error, before and after.
    assert abs(stats["time_change_pct"]) < 50 and stats["time_out_s"] > 0
    assert stats["surface_error_out_mm"] < stats["surface_error_in_mm"]
    assert stats["surface_error_change_pct"] < 0
    assert fresh.meta(source)["output"] == out
    kinds = [m["type"] for m in fresh.messages]
    assert kinds[0] == "queued" and kinds[-1] == "done"
    assert any(m["type"] == "progress" and m["progress"] > 0 for m in fresh.messages)  # from the core
    assert fresh.of_type("done")[0]["path"] == out

    # Never twice: not the result, not the same source again, not a copy of the result.
    before = os.stat(fresh.disk(out)).st_mtime_ns
    fresh.messages.clear()
    fresh.add(WEDGE_GCODE, "wedge10_h0.6_prusa_rel.gcode")
    fresh.add_bytes(result, "wedge10_copy.gcode")
    fresh.add(WEDGE_MESH, "wedge10.stl")  # a mesh upload looks for waiting G-codes
    fresh.settle()
    assert fresh.of_type("queued") == []
    assert os.stat(fresh.disk(out)).st_mtime_ns == before


def test_mesh_uploaded_after_its_gcode_starts_processing(fresh):
    fresh.add(LABELS_GCODE, "plate.gcode")  # pairs by its object labels only
    fresh.settle()
    assert fresh.of_type("queued") == []
    assert fresh.of_type("waiting") == [{"type": "waiting", "path": "plate.gcode", "objects": ["two_wedges.stl"]}]
    assert fresh.plugin._waiting == {"plate.gcode": ["two_wedges.stl"]}
    fresh.add(os.path.join(MESHES, "two_wedges.stl"), "two_wedges.stl")
    fresh.settle()
    assert fresh.of_type("done"), fresh.messages
    assert fresh.fm.file_exists("local", "plate.aa.gcode")
    assert fresh.plugin._waiting == {}


def test_replace_mode_overwrites_the_gcode_and_does_not_loop(fresh):
    fresh.settings.set(["plugins", "sublayer", "output_naming"], "replace")
    fresh.add(WEDGE_MESH, "wedge10.stl")
    fresh.add(WEDGE_GCODE, "wedge10.gcode")
    fresh.settle()
    result = fresh.read("wedge10.gcode")
    assert result.startswith(association.MARKER)
    assert fresh.meta("wedge10.gcode")["processed"] is True
    assert len(fresh.of_type("queued")) == 1 and len(fresh.of_type("done")) == 1
    assert not fresh.fm.file_exists("local", "wedge10.aa.gcode")


def test_bad_mesh_ends_in_a_notification_and_leaves_the_original(fresh):
    fresh.add_bytes(b"solid nothing\nthis is not a mesh\n", "wedge10.stl")
    source = fresh.add(WEDGE_GCODE, "wedge10.gcode")
    original = fresh.read(source)
    fresh.settle()
    errors = fresh.of_type("error")
    assert len(errors) == 1, fresh.messages
    assert "wedge10.gcode" in errors[0]["message"] and "wedge10.stl" in errors[0]["message"]
    assert "\n" not in errors[0]["message"]
    assert fresh.read(source) == original
    assert not fresh.fm.file_exists("local", "wedge10.aa.gcode")
    assert fresh.meta(source) == {}
    assert os.listdir(fresh.plugin.get_plugin_data_folder()) == []  # no temporary left behind


def test_mesh_that_does_not_match_is_refused(fresh):
    # The dome is far larger than the wedge's G-code: the core must refuse the pair.
    fresh.add(os.path.join(MESHES, "dome.stl"), "wedge10.stl")
    source = fresh.add(WEDGE_GCODE, "wedge10.gcode")
    original = fresh.read(source)
    fresh.settle()
    assert fresh.of_type("done") == [], fresh.messages
    errors = fresh.of_type("error")
    assert len(errors) == 1 and "does not match" in errors[0]["message"]
    assert fresh.basedir not in errors[0]["message"]  # storage names, not paths on disk
    assert fresh.read(source) == original
    assert not fresh.fm.file_exists("local", "wedge10.aa.gcode")


def test_bad_setting_names_the_key(fresh):
    fresh.settings.set(["plugins", "sublayer", "nozzle", "outer_diameter"], -1)
    fresh.add(WEDGE_MESH, "wedge10.stl")
    fresh.add(WEDGE_GCODE, "wedge10.gcode")
    fresh.settle()
    errors = fresh.of_type("error")
    assert len(errors) == 1 and "nozzle.outer_diameter" in errors[0]["message"], fresh.messages
    assert not fresh.fm.file_exists("local", "wedge10.aa.gcode")


def _pair_added_unprocessed(fresh) -> None:
    """The wedge pair uploaded with auto-processing off, then auto-processing on again."""
    fresh.settings.set(["plugins", "sublayer", "auto_process"], False)
    fresh.add(WEDGE_MESH, "wedge10.stl")
    fresh.add(WEDGE_GCODE, "wedge10.gcode")
    fresh.settle()
    fresh.settings.set(["plugins", "sublayer", "auto_process"], True)


def test_the_two_events_of_one_uploaded_pair_queue_it_once_even_at_the_same_time(fresh):
    import threading
    _pair_added_unprocessed(fresh)
    plugin = fresh.plugin
    submitted = []
    submit = plugin._worker.submit

    def record(key, fn):           # a job that failed at once is no longer "already queued"
        submitted.append(key)
        return submit(key, fn)

    plugin._worker.submit = record
    try:
        # Both FileAdded events of an upload, at once on their threads: one job.
        threads = [threading.Thread(target=plugin._on_gcode_added, args=("wedge10.gcode",)),
                   threading.Thread(target=plugin._on_mesh_added, args=("wedge10.stl",))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(10)
        fresh.settle()
        # The check and the record are one step: another look at the same pair is refused.
        assert not plugin.queue_processing("wedge10.gcode", "wedge10.stl", once=True)
    finally:
        plugin._worker.submit = submit
    assert submitted == ["wedge10.gcode"], fresh.messages
    assert len(fresh.of_type("done")) == 1
    # An explicit request processes the same pair again.
    assert plugin.queue_processing("wedge10.gcode", "wedge10.stl")
    fresh.settle()
    assert len(fresh.of_type("done")) == 2


def test_auto_process_off_and_live_mode_leave_uploads_alone(fresh):
    _pair_added_unprocessed(fresh)
    fresh.settings.set(["plugins", "sublayer", "mode"], "live")
    fresh.add(WEDGE_GCODE, "wedge10b.gcode")
    fresh.settle()
    assert fresh.messages == []
    # An explicit request still processes.
    assert fresh.plugin.queue_processing("wedge10.gcode", "wedge10.stl")
    fresh.settle()
    assert fresh.fm.file_exists("local", "wedge10.aa.gcode")


def test_live_events_do_nothing_unless_printing_through_the_daemon(fresh):
    # Printer closed: OctoPrint prints to no port, so the daemon must not be told anything.
    fresh.settings.set(["plugins", "sublayer", "mode"], "both")
    fresh.settings.set(["plugins", "sublayer", "daemon", "url"], "http://127.0.0.1:9")
    assert not fresh.plugin._through_daemon()
    for event in ("PrintStarted", "PrintCancelling", "PrintPaused", "PrintResumed"):
        fresh.plugin.on_event(event, {"path": "x.gcode", "origin": "local"})
    assert fresh.plugin._sender.join(10)
    assert fresh.messages == []


def test_settings_from_the_dialog_are_stored_with_their_types(fresh):
    fresh.plugin.on_settings_save({"nozzle": {"outer_diameter": "1.3", "width": "wide"},
                                   "order": {"enabled": False, "time_budget": "80"}})
    assert fresh.settings.get(["plugins", "sublayer", "nozzle", "outer_diameter"]) == 1.3
    assert fresh.settings.get(["plugins", "sublayer", "nozzle", "width"]) == 0.8  # refused, kept
    assert fresh.settings.get(["plugins", "sublayer", "order", "time_budget"]) == 80
    assert fresh.settings.get(["plugins", "sublayer", "order", "enabled"]) is False
    assert [m["type"] for m in fresh.messages] == ["error"]
    assert "nozzle.width" in fresh.messages[0]["message"]
    fresh.plugin.on_settings_save({"mode": "sometimes", "output_naming": "replace"})
    assert fresh.settings.get(["plugins", "sublayer", "mode"]) == "upload"
    assert fresh.settings.get(["plugins", "sublayer", "output_naming"]) == "replace"
    assert "setting mode" in fresh.messages[-1]["message"]


def test_daemon_client_errors_are_one_line_and_name_the_daemon():
    from octoprint_sublayer.daemon_client import DaemonClient, DaemonError

    with pytest.raises(DaemonError, match=r"daemon at http://127.0.0.1:9 unreachable"):
        DaemonClient("http://127.0.0.1:9", timeout=1).status()
    with pytest.raises(DaemonError, match="daemon.url"):
        DaemonClient("").status()
    with pytest.raises(ValueError, match="stop"):
        DaemonClient("http://127.0.0.1:9").job("stop")


def test_a_live_print_gets_the_placement_the_offline_command_finds(fresh):
    from sublayer.core.pipeline import find_placement

    g, m = os.path.join(GCODE, "wedge10_h0.6_prusa_rel.gcode"), os.path.join(MESHES, "wedge10.stl")
    placement = fresh.plugin._placement(g, m, "auto")
    assert placement == find_placement(g, m) and len(placement.split(",")) == 3
    # A transform set in the settings is sent as it is; a pair that does not belong together
    # (or a file that cannot be read) is left to the daemon's own placement and fit check.
    assert fresh.plugin._placement(g, m, "none") == "none"
    assert fresh.plugin._placement(os.path.join(GCODE, "dome_h0.6_prusa_rel.gcode"), m, "auto") == "auto"
    assert fresh.plugin._placement(os.path.join(GCODE, "missing.gcode"), m, "auto") == "auto"
    assert fresh.plugin._placement(None, m, "auto") == "auto"


def test_the_daemon_is_told_to_pause_as_octoprint_starts_pausing_and_only_once(fresh, monkeypatch):
    # OctoPrint's PrintPaused comes only once its M400/M114 are answered, and the daemon holds
    # the ok for that M400 while its buffer is full: the Pausing state is the moment to tell it.
    calls = []

    class Client:
        def job(self, action):
            calls.append(action)
            return {"action": action}

    class Printer:
        state = "PRINTING"

        def is_pausing(self):
            return self.state == "PAUSING"

        def is_paused(self):
            return self.state == "PAUSED"

    printer = Printer()
    monkeypatch.setattr(fresh.plugin, "_through_daemon", lambda: True)
    monkeypatch.setattr(fresh.plugin, "_daemon", lambda: Client())
    monkeypatch.setattr(fresh.plugin, "_printer", printer)

    def state(s):
        printer.state = s
        fresh.plugin.on_event("PrinterStateChanged", {"state_id": s})

    def event(name):
        fresh.plugin.on_event(name, {"path": "x.gcode", "origin": "local"})

    state("PRINTING")
    state("PAUSING")
    assert fresh.plugin._sender.join(10)
    assert calls == ["pause"]
    event("PrintPaused")                 # the same pause, announced again
    state("PAUSED")
    state("RESUMING")
    event("PrintResumed")
    state("PAUSED")
    event("PrintPaused")                 # a pause whose Pausing was not seen
    state("RESUMING")
    event("PrintResumed")
    state("PRINTING")
    event("PrintPaused")                 # late: the resume overtook it, the printer prints
    event("PrintCancelling")
    assert fresh.plugin._sender.join(10)
    assert calls == ["pause", "resume", "pause", "resume", "cancel"]


def test_a_mesh_arriving_while_its_gcode_is_being_written_leaves_it_to_the_gcodes_own_event(fresh):
    # The mesh's FileAdded can be handled while the G-code of the same name is still being
    # written (the two land together): queued then, the job could read a half-written file,
    # and the G-code's own FileAdded queued the same pair again (a bad setting reported twice,
    # seen in a fresh-clone CI run).
    fresh.settings.set(["plugins", "sublayer", "nozzle", "outer_diameter"], -1)   # fails fast
    fresh.add(WEDGE_MESH, "wedge10.stl")
    fresh.settle()
    fresh.messages.clear()
    with open(WEDGE_GCODE, "rb") as f:
        data = f.read()
    disk = os.path.join(os.path.dirname(fresh.disk("wedge10.stl")), "wedge10.gcode")
    with open(disk, "wb") as f:                       # on disk, its FileAdded not handled yet
        f.write(data[: len(data) // 2])
    fresh.plugin._on_mesh_added("wedge10.stl")
    fresh.settle()
    assert fresh.of_type("queued") == []
    with open(disk, "wb") as f:                       # the upload finishes, its event comes
        f.write(data)
    fresh.plugin.on_event("FileAdded", {"storage": "local", "path": "wedge10.gcode", "name": "wedge10.gcode",
                                        "type": ["machinecode", "gcode"]})
    fresh.plugin._on_mesh_added("wedge10.stl")        # a late look from the mesh's side
    fresh.settle()
    assert len(fresh.of_type("queued")) == 1 and len(fresh.of_type("error")) == 1, fresh.messages
