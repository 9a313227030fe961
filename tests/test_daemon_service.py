"""The Daemon as the API and the CLI see it: the built-in virtual printer, job control
(cancel, pause, resume, flush, cancel markers), snapshot, events, layer detail, sd_notify."""
from __future__ import annotations

import asyncio
import os
import socket
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peers import harness  # noqa: E402
from peers.host import SerialHost  # noqa: E402
from peers.raw_printer import RawPrinter  # noqa: E402
from sublayer.daemon.assembler import IdentityEngine  # noqa: E402
from sublayer.daemon.service import Daemon, run_daemon  # noqa: E402

pytestmark = pytest.mark.timeout(30)

JOB = harness.job_only(harness.strip(harness.synthetic_gcode(layers=8)))


async def _host(cfg) -> SerialHost:
    host = SerialHost(cfg["host"]["link"], timeout=5)
    await asyncio.to_thread(host.hello)
    return host


async def test_builtin_virtual_printer_streams_a_job(tmp_path):
    cfg = harness.daemon_config(tmp_path, printer={"port": "virtual", "virtual_speedup": 2000})
    lines = ["M104 S200", "M109 S200"] + JOB + ["M400"]
    async with harness.running_daemon(cfg) as d:
        host = await _host(cfg)
        q = d.bus.subscribe()
        await asyncio.to_thread(host.print_lines, lines, corrupt=[5])
        ok = await asyncio.to_thread(host.command, "M105")
        assert "T:" in ok and "B:" in ok and "/0.0" in ok   # the job's end code turned the heaters off
        await harness.until(lambda: len([r for r in d.sim.received if r != "M105"]) >= len(lines), 10,
                            "virtual printer done")
        summary = d.sim.summary()
        host.close()
        kinds = set()
        while not q.empty():
            kinds.add(q.get_nowait()["type"])
        assert "status" in kinds
    assert [r for r in d.sim.received if r != "M105"] == lines
    assert summary["layers"] == 8 and summary["extruded_mm"] > 10 and summary["errors"] == 0


async def _buffered_job(tmp_path, **buffer):
    """A daemon with an engine, a printer that stopped answering, and a host held on a full buffer."""
    cfg = harness.daemon_config(tmp_path, buffer={"layer_deadline": 100, **buffer})
    printer = RawPrinter(cfg["printer"]["port"])
    return cfg, printer


async def test_cancel_drops_the_buffer_and_releases_the_host(tmp_path):
    cfg, printer = await _buffered_job(tmp_path)
    try:
        async with harness.running_daemon(cfg, IdentityEngine) as d:
            host = await _host(cfg)
            printer.hold.set()
            task = asyncio.create_task(asyncio.to_thread(host.print_lines, JOB[:300]))
            await harness.until(lambda: d.host.owed_oks > 0, 10, "host held")
            assert d.snapshot()["job"]["buffer_layers"] == 2
            sent_before = len(printer.received)
            result = await d.job_action("cancel")
            assert result["dropped"] > 50
            printer.release()
            await task
            await harness.until(lambda: not d.assembler.buffered and printer.received[-1] == JOB[299], 5,
                                "the lines sent after the cancel")
            # after the cancel the printer got only lines the host sent after it, never the dropped ones
            after = printer.received[sent_before:]
            assert after == JOB[300 - len(after):300]
            assert d.snapshot()["counters"]["dropped"] == result["dropped"]
            host.close()
    finally:
        printer.close()


async def test_cancel_marker_line_drops_what_is_buffered(tmp_path):
    cfg, printer = await _buffered_job(tmp_path, cancel_markers=["M117 cancelled"])
    try:
        async with harness.running_daemon(cfg, IdentityEngine) as d:
            host = await _host(cfg)
            await asyncio.to_thread(host.print_lines, JOB[:200])
            await asyncio.to_thread(host.print_lines, ["M117 cancelled", "M84"], start=201)
            await harness.until(lambda: printer.received[-1:] == ["M84"], 5, "cancel script")
            assert d.assembler.counters["dropped"] > 0
            assert printer.received[-2:] == ["M117 cancelled", "M84"]
            n = len(printer.received) - 2
            assert printer.received[:n] == JOB[:n] and n < 200
            host.close()
    finally:
        printer.close()


async def test_pause_holds_and_resume_continues_in_order(tmp_path):
    cfg = harness.daemon_config(tmp_path)
    with RawPrinter(cfg["printer"]["port"]) as printer:
        async with harness.running_daemon(cfg, IdentityEngine) as d:
            host = await _host(cfg)
            await asyncio.to_thread(host.print_lines, JOB[:150])   # the last layer is still open
            await d.job_action("pause")
            await asyncio.sleep(0.1)   # a line already on the wire still arrives
            held_at = len(printer.received)
            await asyncio.sleep(0.5)   # the open layer closes on idle, but nothing is sent
            assert len(printer.received) == held_at < 150 and d.snapshot()["job"]["paused"]
            ok = await asyncio.to_thread(host.command, "M105")   # immediates still pass while paused
            assert "T:" in ok
            await d.job_action("resume")
            await asyncio.to_thread(host.print_lines, JOB[150:], start=151)
            await harness.until(lambda: len([r for r in printer.received if r != "M105"]) >= len(JOB), 5, "all")
            assert [r for r in printer.received if r != "M105"] == JOB
            assert d.layer_detail(2)["after"] == d.layer_detail(2)["before"]
            assert d.snapshot()["last_layer"]["status"] == "processed"
            with pytest.raises(ValueError):
                await d.job_action("explode")
            host.close()


async def test_an_m400_while_paused_is_answered_once_the_printer_has_answered_its_lines(tmp_path):
    # OctoPrint pauses with M400 then M114, queuing the M114 as the M400 goes out: an ok for
    # the M400 that overtakes that (the daemon has room for it at once) left OctoPrint waiting
    # its 10 s for a position. The ok comes as the printer's would: once its moves are done.
    from peers.host import numbered
    cfg = harness.daemon_config(tmp_path)
    with RawPrinter(cfg["printer"]["port"]) as printer:
        async with harness.running_daemon(cfg, IdentityEngine) as d:
            host = await _host(cfg)
            printer.hold.set()                      # the printer takes lines, answers none
            await asyncio.to_thread(host.print_lines, JOB[:70])     # a layer and a bit
            await harness.until(lambda: d.printer.job_lines_in_flight(), 5, "a job line at the printer")
            await d.job_action("pause")
            host.ser.write(numbered(71, "M400"))
            await asyncio.sleep(0.3)
            assert host.ser.in_waiting == 0          # no ok while the printer owes its answer
            printer.release()
            assert (await asyncio.to_thread(host.wait_ok)).startswith("ok")
            # idle printer: an M400 is answered at once
            host.ser.write(numbered(72, "M400"))
            assert (await asyncio.to_thread(host.wait_ok)).startswith("ok")
            await d.job_action("resume")
            host.close()


async def test_engine_replacement_reaches_the_printer_in_place(tmp_path):
    class Marking(IdentityEngine):
        def process(self, k):
            lines, stats = super().process(k)
            return [f"M117 layer {k}"] + lines, stats

    cfg = harness.daemon_config(tmp_path)
    with RawPrinter(cfg["printer"]["port"]) as printer:
        async with harness.running_daemon(cfg, Marking) as d:
            host = await _host(cfg)
            await asyncio.to_thread(host.print_lines, JOB)
            await harness.until(lambda: not d.assembler.buffered and len(printer.received) > len(JOB), 5, "done")
            host.close()
        marks = [i for i, r in enumerate(printer.received) if r.startswith("M117 layer")]
        assert len(marks) == 8 and marks[0] == 0   # layer 0 holds the start code and the first layer
        assert [r for r in printer.received if not r.startswith("M117 layer")] == JOB


async def test_sd_notify_ready_and_watchdog(tmp_path, monkeypatch):
    sock_path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", sock_path)
    monkeypatch.setenv("WATCHDOG_USEC", "400000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    cfg = harness.daemon_config(tmp_path, printer={"port": "virtual"})
    task = asyncio.create_task(run_daemon(cfg, None, "auto", None))
    got: list[str] = []
    loop = asyncio.get_running_loop()
    while "WATCHDOG=1" not in got:
        got.append((await asyncio.wait_for(loop.sock_recv(sock, 64), 5)).decode())
    os.kill(os.getpid(), __import__("signal").SIGTERM)
    assert await asyncio.wait_for(task, 5) == 0
    while True:
        try:
            got.append(sock.recv(64).decode())
        except BlockingIOError:
            break
    sock.close()
    assert got[0] == "READY=1" and "STOPPING=1" in got


async def test_bad_link_path_is_a_clear_error(tmp_path):
    (tmp_path / "file").write_text("x")
    cfg = harness.daemon_config(tmp_path, printer={"port": "virtual"}, host={"link": str(tmp_path / "file")})
    assert await run_daemon(cfg, None, "auto", None) == 2
    d = Daemon(cfg)
    with pytest.raises(Exception, match="host.link"):
        await d.start()
    await d.stop()
