"""With a mesh: what the printer receives through the daemon equals what `sublayer process`
writes for the lines the host sent (comments stripped, same engine), modulo N and checksums."""
from __future__ import annotations

import asyncio
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peers import harness  # noqa: E402
from peers.host import SerialHost  # noqa: E402
from peers.raw_printer import RawPrinter  # noqa: E402

stream = pytest.importorskip("sublayer.core.stream")
from sublayer.core import pipeline  # noqa: E402
from sublayer.core.config import defaults  # noqa: E402

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parent.parent


async def test_printer_gets_what_sublayer_process_writes(tmp_path):
    gfile, mfile = "wedge10_h0.6_prusa_rel.gcode", "wedge10.stl"
    gpath, mpath = ROOT / "fixtures" / "gcode" / gfile, ROOT / "fixtures" / "meshes" / mfile
    if not gpath.exists() or not mpath.exists():
        pytest.skip(f"fixture {gfile} / {mfile} missing")
    sent = harness.strip(gpath.read_text())            # what OctoPrint sends
    src = tmp_path / "in.gcode"
    src.write_text("\n".join(sent) + "\n")
    cfg_core = defaults()
    cfg_core["order"]["enabled"] = False
    offline = tmp_path / "out.gcode"
    stats = pipeline.process_file(str(src), str(mpath), str(offline), config=cfg_core, transform="none")
    assert stats["vertices_displaced"] > 0
    expected = harness.strip(offline.read_text())

    cfg = harness.daemon_config(tmp_path, buffer={"layer_deadline": 1000}, order={"enabled": False})
    with RawPrinter(cfg["printer"]["port"]) as printer:
        async with harness.running_daemon(cfg) as d:
            info = await d.set_mesh(mfile, mpath.read_bytes(), "none")
            assert info["engine"]
            host = SerialHost(cfg["host"]["link"], timeout=20)
            await asyncio.to_thread(host.hello)
            await asyncio.to_thread(host.print_lines, sent, corrupt=[50])
            await harness.until(lambda: not d.assembler.buffered and not d.printer._inflight
                                and len(printer.received) >= len(harness.job_only(expected)), 30, "job")
            snap = d.snapshot()
            host.close()
        assert snap["counters"]["layers_processed"] > 0
        assert set(snap["counters"]["passed_reasons"]) <= {"first layer"}
    got = harness.job_only(printer.received)   # immediates (M105...) jump the queue by design
    assert got == harness.job_only(expected)
    assert got != harness.job_only(sent)


async def test_mesh_is_replaced_cleared_and_validated(tmp_path):
    from sublayer.core.mesh import MeshError
    meshes = ROOT / "fixtures" / "meshes"
    cfg = harness.daemon_config(tmp_path)
    with RawPrinter(cfg["printer"]["port"]) as printer:
        async with harness.running_daemon(cfg) as d:
            assert d.assembler.engine is None                      # no mesh: pass-through
            await d.set_mesh("wedge10.stl", (meshes / "wedge10.stl").read_bytes(), "auto")
            first = d.assembler.engine
            await d.set_mesh("dome.stl", (meshes / "dome.stl").read_bytes(), "auto")
            assert d.assembler.engine is not first and d.snapshot()["job"]["mesh"] == "dome.stl"
            assert len(d.assembler.engine.mesh.faces) == len(d.mesh.faces)
            with pytest.raises(MeshError):
                await d.set_mesh("broken.stl", b"solid nothing\nendsolid\n", "auto")
            assert d.snapshot()["job"]["mesh"] == "dome.stl"       # a bad upload changes nothing
            d.clear_mesh()
            assert d.assembler.engine is None and d.snapshot()["job"]["mesh"] is None
