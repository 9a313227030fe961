"""Faults with real ptys: printer reset, port unplugged, host reconnect, M112, lost oks,
halts, malformed host input, and slow or failing layer processing. The daemon never crashes
and never sends the rest of a half job to a board that reset."""
from __future__ import annotations

import asyncio
import os
import sys
import time

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peers import harness  # noqa: E402
from peers.host import SerialHost, numbered  # noqa: E402
from peers.raw_printer import RawPrinter  # noqa: E402
from sublayer.daemon.assembler import IdentityEngine  # noqa: E402

pytestmark = pytest.mark.timeout(30)

JOB = harness.job_only(harness.strip(harness.synthetic_gcode(layers=8)))
SMALL = ["G1 X1 Y1 F3000", "G1 X2 Y2", "M106 S255", "G1 X3 Y3"]


async def _start_host(cfg) -> SerialHost:
    host = SerialHost(cfg["host"]["link"], timeout=5)
    await asyncio.to_thread(host.hello)
    return host


async def _interrupt_print(cfg, printer: RawPrinter, fault, at: int = 200):
    """Print JOB; call fault() once the printer has `at` lines; return (host, lines before fault)."""
    host = await _start_host(cfg)
    task = asyncio.create_task(asyncio.to_thread(host.print_lines, JOB))
    await harness.until(lambda: len(printer.received) >= at, 10, f"{at} lines printed")
    before = len(printer.received)
    fault()
    await task   # the host finishes its file; the daemon drops the rest (ok'd, never sent)
    return host, before


@pytest.mark.parametrize("fault", ["reset", "unplug"])
async def test_board_reset_or_unplug_aborts_the_job(tmp_path, fault):
    cfg = harness.daemon_config(tmp_path)
    with RawPrinter(cfg["printer"]["port"]) as printer:
        async with harness.running_daemon(cfg) as d:
            action = printer.reset if fault == "reset" else printer.vanish
            host, before = await _interrupt_print(cfg, printer, action)
            if fault == "unplug":
                await asyncio.sleep(0.3)
                printer.restore()
            await harness.until(lambda: d.printer.state == "operational", 5, "printer back")
            got = list(printer.received)
            # what reached the board is a prefix of the job (the in-flight line at most once more)
            assert got[:before] == JOB[:before]
            assert len(got) <= before + 1 and got == JOB[:len(got)]
            assert any(m.startswith("Error:sublayer:") and "aborted" in m for m in host.messages)
            assert d.job["aborted"]
            # a new job (after the host's M110) goes through, all of it
            await asyncio.to_thread(host.hello)
            await asyncio.to_thread(host.print_lines, SMALL)
            await harness.until(lambda: printer.received[-len(SMALL):] == SMALL, 5, "second job")
            assert printer.received[len(got):] == SMALL
            assert any(e["level"] == "error" for e in d.snapshot()["log"])
            host.close()


async def test_host_disconnects_and_reconnects_mid_print(tmp_path):
    cfg = harness.daemon_config(tmp_path)
    with RawPrinter(cfg["printer"]["port"]) as printer:
        async with harness.running_daemon(cfg):
            host = await _start_host(cfg)
            await asyncio.to_thread(host.print_lines, JOB[:150])
            host.close()                         # OctoPrint closes the port mid-print
            await asyncio.sleep(0.2)
            host = await _start_host(cfg)        # ... and opens it again
            await asyncio.to_thread(host.print_lines, JOB[150:])
            await harness.until(lambda: len(printer.received) >= len(JOB), 5, "whole job")
            host.close()
        assert printer.received == JOB


@pytest.mark.parametrize("engine", [False, True])
async def test_m112_with_a_full_buffer_goes_first(tmp_path, engine):
    cfg = harness.daemon_config(tmp_path, buffer={"max_layers": 2, "layer_deadline": 100})
    with RawPrinter(cfg["printer"]["port"]) as printer:
        async with harness.running_daemon(cfg, IdentityEngine if engine else None) as d:
            host = await _start_host(cfg)
            printer.hold.set()                   # the board stops answering: the buffer fills
            task = asyncio.create_task(asyncio.to_thread(host.print_lines, JOB))
            await harness.until(lambda: d.host.owed_oks > 0, 10, "host held")
            if engine:
                assert d.assembler.buffered > 50 and d.assembler.layers_buffered == 2
            raw_before = len(printer.raw)
            host.ser.write(b"M112\n")
            await harness.until(lambda: "M112" in printer.received, 2, "M112 at the printer")
            await task                            # the host is released, not left hanging
            await asyncio.sleep(0.2)
            assert printer.raw[raw_before:] == [b"M112"]   # nothing buffered after it, ever
            assert d.assembler.buffered == 0 and d.printer.state == "halted"
            assert any("M112" in m for m in host.messages)
            host.close()


async def test_lost_ok_is_recovered_by_an_m105_probe(tmp_path):
    cfg = harness.daemon_config(tmp_path, printer={"timeout": 0.3})
    with RawPrinter(cfg["printer"]["port"], drop_ok_at=[30]) as printer:
        async with harness.running_daemon(cfg) as d:
            host = await _start_host(cfg)
            await asyncio.to_thread(host.print_lines, JOB[:100])
            await harness.until(lambda: len([r for r in printer.received if r != "M105"]) >= 100, 5, "job")
            assert d.printer.counters["timeouts"] == 1
            host.close()
        assert [r for r in printer.received if r != "M105"] == JOB[:100]


async def test_character_counting_with_resends(tmp_path):
    cfg = harness.daemon_config(tmp_path, printer={"rx_buffer": 128})
    with RawPrinter(cfg["printer"]["port"], resend_at=[20, 21, 150, 300]) as printer:
        # with an engine the buffer holds whole layers, so the window really fills
        async with harness.running_daemon(cfg, IdentityEngine) as d:
            host = await _start_host(cfg)
            await asyncio.to_thread(host.print_lines, JOB)
            await harness.until(lambda: len(printer.received) >= len(JOB), 5, "job")
            await asyncio.sleep(0.1)
            assert d.printer.counters["resends"] >= 4
            assert d.printer.max_inflight > 2
            # character counting measures each line: the board's buffer never overflows
            assert 100 < d.printer.max_inflight_bytes <= 128
            host.close()
        assert printer.received == JOB


async def test_a_batch_with_a_bad_line_in_the_middle_is_refused_from_there(tmp_path):
    """Five lines in one write, the third corrupted: the printer gets 1-2, the host is asked for
    3 (once per refused line, as Marlin does), every line sent gets exactly one ok, and after the
    resend the printer has 1-5 once each, in order."""
    cfg = harness.daemon_config(tmp_path)
    with RawPrinter(cfg["printer"]["port"]) as printer:
        async with harness.running_daemon(cfg) as d:
            host = await _start_host(cfg)
            good = [numbered(n, c) for n, c in enumerate(SMALL + ["G1 X4 Y4"], 1)]
            host.ser.write(b"".join(good[:2] + [good[2].replace(b"*", b"1*", 1)] + good[3:]))
            answers = await asyncio.to_thread(_read_oks, host, 5)
            assert [a for a in answers if a.startswith("Resend")] == ["Resend: 3"] * 3
            await harness.until(lambda: len(printer.received) >= 2, 5, "lines 1-2")
            assert printer.received == SMALL[:2]
            host.ser.write(b"".join(good[2:]))
            assert len(await asyncio.to_thread(_read_oks, host, 3)) == 3
            await harness.until(lambda: len(printer.received) >= 5, 5, "all lines")
            await asyncio.sleep(0.1)
            assert printer.received == SMALL + ["G1 X4 Y4"] and d.host.owed_oks == 0
            host.close()


def _read_oks(host: SerialHost, n: int) -> list[str]:
    """Every answer up to the n-th ok."""
    out, oks = [], 0
    while oks < n:
        line = host.readline(time.monotonic() + 5)
        out.append(line)
        oks += line.startswith("ok")
    return out


@pytest.mark.parametrize("engine", [False, True])
async def test_host_with_several_lines_in_flight_never_waits_forever(tmp_path, engine):
    cfg = harness.daemon_config(tmp_path, printer={"rx_buffer": 128}, buffer={"max_lines": 40})
    with RawPrinter(cfg["printer"]["port"]) as printer:
        async with harness.running_daemon(cfg, IdentityEngine if engine else None) as d:
            host = await _start_host(cfg)
            await asyncio.to_thread(host.print_window, JOB * 8, 8)
            await harness.until(lambda: len(printer.received) >= 8 * len(JOB), 10, "job")
            assert host.oks == 8 * len(JOB) + 1 and d.host.owed_oks == 0
            host.close()
        assert printer.received == JOB * 8


async def test_printer_halt_aborts_and_is_relayed(tmp_path):
    cfg = harness.daemon_config(tmp_path)
    with RawPrinter(cfg["printer"]["port"]) as printer:
        async with harness.running_daemon(cfg) as d:
            host, before = await _interrupt_print(cfg, printer, lambda: printer.say("Error:MAXTEMP triggered, system stopped! Heater_ID: 0"))
            assert d.printer.state == "halted" and d.job["aborted"]
            assert any("MAXTEMP" in m for m in host.messages)
            assert len(printer.received) <= before + 1
            host.close()


async def test_malformed_host_lines_never_reach_the_printer(tmp_path):
    cfg = harness.daemon_config(tmp_path)
    printer = RawPrinter(cfg["printer"]["port"])
    junk = {3: b"\xff\xfe garbage\n", 5: b"N\n", 7: b"*12\n", 9: b"N99 G1 X5\n", 11: b"Nx G1*7\n",
            13: b"G1 X" + b"9" * 2000 + b"\n", 15: b"\x00\x00\n", 17: b";only a comment\n"}
    try:
        async with harness.running_daemon(cfg) as d:
            host = await _start_host(cfg)
            await asyncio.to_thread(host.print_lines, JOB[:40], raw_extra=junk)
            await harness.until(lambda: len(printer.received) >= 40, 5, "job")
            await asyncio.sleep(0.1)
            assert d.host.errors >= 5
            assert any(m.startswith("Error:") for m in host.messages)
            host.close()
        assert printer.received == JOB[:40]
    finally:
        printer.close()


@pytest.mark.parametrize("kind", ["slow", "fail"])
async def test_late_or_failing_layer_passes_through(tmp_path, kind):
    cfg = harness.daemon_config(tmp_path, buffer={"layer_deadline": 0.005})
    printer = RawPrinter(cfg["printer"]["port"])
    engines = []

    def factory():
        e = IdentityEngine(delay=1.0, slow_layers=frozenset({3}) if kind == "slow" else frozenset(),
                           fail_layers=frozenset({3}) if kind == "fail" else frozenset())
        engines.append(e)
        return e

    try:
        async with harness.running_daemon(cfg, factory) as d:
            host = await _start_host(cfg)
            await asyncio.to_thread(host.print_lines, JOB)
            await harness.until(lambda: len(printer.received) >= len(JOB), 5, "job")
            snap = d.snapshot()
            if kind == "slow":
                # layers queued behind the stuck one miss their deadlines too: all go through as sent
                assert set(snap["counters"]["passed_reasons"]) == {"deadline"}
                assert snap["counters"]["layers_processed"] >= 3
                await harness.until(lambda: 3 in engines[-1].passed, 3, "engine told")
            else:
                assert snap["counters"]["passed_reasons"] == {"error: RuntimeError": 1}
                assert snap["counters"]["layers_processed"] >= 6
                await harness.until(lambda: engines[-1].passed == [3], 3, "engine told")
            assert d.layer_detail(3)["before"] == d.layer_detail(3)["after"]
            host.close()
        assert printer.received == JOB
    finally:
        printer.close()
