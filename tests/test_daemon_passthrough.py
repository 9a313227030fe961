"""Pass-through integrity through the daemon with real peers on real ptys.

Printer: OctoPrint's Virtual Printer behind a pty bridge. Hosts: an OctoPrint-like pyserial
client and Printrun's printcore. What the printer accepted must equal what the host sent, in
order, under resends and checksum errors injected on both sides.
"""
from __future__ import annotations

import asyncio
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peers import harness  # noqa: E402
from peers.host import SerialHost, printcore_print  # noqa: E402
from peers.virtual_printer import VirtualPrinterPeer  # noqa: E402

pytestmark = pytest.mark.timeout(60)


def _no_heating_waits(lines: list[str]) -> list[str]:
    # the Virtual Printer really waits for M109/M190; the protocol is what is under test
    return [l.replace("M109", "M104").replace("M190", "M140") for l in lines]


@pytest.fixture
def lines() -> list[str]:
    return _no_heating_waits(harness.job_lines(600))


async def test_virtual_printer_receives_exactly_the_host_stream(tmp_path, lines):
    cfg = harness.daemon_config(tmp_path)
    # printer-side faults: two corrupted checksums (the printer detects them) and two refusals
    peer = VirtualPrinterPeer(cfg["printer"]["port"], corrupt=[40, 300], resend=[120, 450])
    try:
        async with harness.running_daemon(cfg) as d:
            host = SerialHost(cfg["host"]["link"])
            try:
                await asyncio.to_thread(host.hello)
                # host-side faults: corrupted checksums the daemon must refuse and get again
                await asyncio.to_thread(host.print_lines, lines, corrupt=[10, 200, 201, 555])
                await harness.until(lambda: d.printer.counters["acked"] >= len(harness.job_only(lines)),
                                    10, "all lines acked")
            finally:
                host.close()
            assert host.resends == 4
            assert d.host.errors == 4
            assert d.printer.counters["resends"] >= 4
            assert peer.injected == 4
    finally:
        peer.close()
    received = [r for r in peer.received if not r.startswith("M110")]
    assert harness.job_only(received) == harness.job_only(lines)
    assert sorted(r for r in received if r.split()[0] in harness.IMMEDIATE) == \
        sorted(l for l in lines if l.split()[0] in harness.IMMEDIATE)


async def test_printcore_through_daemon_to_virtual_printer(tmp_path, lines):
    cfg = harness.daemon_config(tmp_path)
    peer = VirtualPrinterPeer(cfg["printer"]["port"], corrupt=[77])
    try:
        async with harness.running_daemon(cfg) as d:
            await asyncio.to_thread(printcore_print, cfg["host"]["link"], lines)
            await harness.until(lambda: d.assembler.buffered == 0 and not d.printer._inflight, 10, "drained")
    finally:
        peer.close()
    received = [r for r in peer.received if not r.startswith("M110")]
    # printcore's own M105 polls come on top of the file's lines
    assert harness.job_only(received) == harness.job_only(lines)


async def test_immediate_answers_are_relayed(tmp_path):
    cfg = harness.daemon_config(tmp_path)
    peer = VirtualPrinterPeer(cfg["printer"]["port"])
    try:
        async with harness.running_daemon(cfg) as d:
            host = SerialHost(cfg["host"]["link"])
            try:
                await asyncio.to_thread(host.hello)
                ok = await asyncio.to_thread(host.command, "M105")
                assert "T:" in ok
                await asyncio.to_thread(host.command, "M115")
                assert any("FIRMWARE_NAME" in m for m in host.messages)
                ok = await asyncio.to_thread(host.command, "M114")
                assert "X:" in ok   # this printer puts the position on the ok line
                # blank and comment-only lines get no ok; the next command gets exactly one
                host.ser.write(b"\n; just a comment\n   \nG1 X1\n")
                await asyncio.to_thread(host.wait_ok)
                await asyncio.sleep(0.1)
                assert host.ser.in_waiting == 0
            finally:
                host.close()
            assert d.printer.temperatures.get("T")
    finally:
        peer.close()
