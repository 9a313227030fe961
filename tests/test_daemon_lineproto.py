"""Marlin line protocol pieces: numbering, checksums, comments, M112 spotting, and the
firmware face's answers to any byte sequence (it never raises, never forwards a bad line)."""
from __future__ import annotations

import os

from hypothesis import given, settings, strategies as st

from sublayer.daemon import lineproto
from sublayer.daemon.hostside import HostSide
from sublayer.daemon.ptylink import open_pty

commands = st.text(st.characters(min_codepoint=33, max_codepoint=126, blacklist_characters=";*"),
                   min_size=1, max_size=60).map(lambda s: "G1 " + s)


@given(st.integers(0, 10**7), commands)
def test_formatted_lines_parse_back(n, command):
    line = lineproto.format_line(n, command).rstrip(b"\n")
    hl = lineproto.parse_host_line(line)
    assert (hl.status, hl.number, hl.command) == ("ok", n, command.strip())


@given(st.integers(0, 10**5), commands, st.data())
def test_any_single_byte_change_is_caught(n, command, data):
    line = bytearray(lineproto.format_line(n, command).rstrip(b"\n"))
    star = line.rindex(b"*")
    i = data.draw(st.integers(0, star - 1))
    new = data.draw(st.integers(32, 126).filter(lambda b: b != line[i]))
    line[i] = new
    hl = lineproto.parse_host_line(bytes(line))
    assert hl.status != "ok" or (hl.number, hl.command) != (n, command.strip())
    if hl.status == "ok":   # only possible when the change moved the checksum's '*'
        assert new == ord("*")


@given(st.binary(max_size=300))
def test_checksum_is_the_xor_of_all_bytes(data):
    expected = 0
    for b in data:
        expected ^= b
    assert lineproto.checksum(data) == expected


@given(st.binary(max_size=200))
def test_parse_never_raises(raw):
    hl = lineproto.parse_host_line(raw)
    assert hl.status in {"ok", "empty", "bad_checksum", "no_checksum", "checksum_unnumbered",
                         "bad_number", "non_ascii"}


def test_comments_and_codes():
    assert lineproto.strip_comment("G1 X1 ; move") == "G1 X1"
    assert lineproto.command_code("m105") == "M105" and lineproto.command_code("G01 X1") == "G1"
    assert lineproto.n_param("M110 N-1") == -1 and lineproto.n_param("M110") is None
    assert lineproto.parse_host_line(b"; only").status == "empty"


def test_m112_spotting():
    assert lineproto.has_m112(b"M112")
    assert lineproto.has_m112(lineproto.format_line(7, "M112").rstrip())
    assert lineproto.has_m112(b"N7 M112*99")          # bad checksum: still an emergency
    assert not lineproto.has_m112(b"M1120")
    assert not lineproto.has_m112(b"M117 press M112 to stop")


class Recorder:
    def __init__(self):
        self.commands, self.immediates, self.emergencies, self.resets = [], [], [], 0
        self.batches = 0

    def host_emergency(self, raw):
        self.emergencies.append(raw)

    def host_command(self, command, code):
        self.commands.append(command)
        return True

    def host_immediate(self, command):
        self.immediates.append(command)

    def host_reset(self):
        self.resets += 1

    def host_batch(self, begin):
        self.batches += begin


def _hostside():
    link = open_pty()
    rec = Recorder()
    return HostSide(link, lineproto.immediate_set(["M105", "M112"]), rec), rec, link


def _answers(link) -> list[str]:
    out = b""
    try:
        while True:
            out += os.read(link.keeper, 65536)
    except BlockingIOError:
        pass
    return out.decode().splitlines()


def test_marlin_answers():
    host, rec, link = _hostside()
    os.set_blocking(link.keeper, False)
    try:
        host.handle_line(lineproto.format_line(0, "M110 N0").rstrip())
        host.handle_line(lineproto.format_line(1, "G1 X1").rstrip())
        host.handle_line(lineproto.format_line(3, "G1 X3").rstrip())            # skipped 2
        host.handle_line(b"N2 G1 X2*0")                                          # bad checksum
        host.handle_line(b"N2 G1 X2")                                            # no checksum
        host.handle_line(b"")                                                    # nothing
        host.handle_line(lineproto.format_line(2, "G1 X2").rstrip())
        host.handle_line(b"M105")
        assert rec.commands == ["G1 X1", "G1 X2"] and rec.immediates == ["M105"] and rec.resets == 1
        assert _answers(link) == [
            "ok", "ok",
            "Error:Line Number is not Last Line Number+1, Last Line: 1", "Resend: 2", "ok",
            "Error:checksum mismatch, Last Line: 1", "Resend: 2", "ok",
            "Error:No Checksum with line number, Last Line: 1", "Resend: 2", "ok",
            "ok"]
        host.owed_oks = 0
    finally:
        link.close()


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=80), max_size=20))
def test_firmware_face_never_forwards_garbage(lines):
    host, rec, link = _hostside()
    os.set_blocking(link.keeper, False)
    try:
        for raw in lines:
            host.handle_line(raw)
            _answers(link)
        for c in rec.commands:
            assert c and c == c.strip() and ";" not in c and c.isascii()
    finally:
        link.close()


# ---- the fast path and batched reads ----------------------------------------------------------
lines_or_junk = st.one_of(
    st.builds(lambda n, c: lineproto.format_line(n, c).rstrip(b"\n"), st.integers(-3, 10**6), commands),
    st.builds(lambda n, c, tail: lineproto.format_line(n, c).rstrip(b"\n") + tail,
              st.integers(0, 99), commands, st.sampled_from([b" ", b"\x00", b"0", b";x", b"*1"])),
    st.builds(lambda n, c: b"N%d %s" % (n, c), st.integers(0, 99), st.binary(max_size=40)),
    st.binary(max_size=60))


@settings(max_examples=400)
@given(lines_or_junk, st.integers(-3, 10**6))
def test_fast_path_agrees_with_the_full_parser(raw, expected):
    fast = lineproto.fast_command(raw, expected)
    if fast is not None:   # whatever the fast path takes, the full parser takes identically
        hl = lineproto.parse_host_line(raw)
        assert (hl.status, hl.number, hl.command) == ("ok", expected, fast)


@given(st.integers(-3, 10**7), commands)
def test_fast_path_takes_every_line_a_host_formats(n, command):
    line = lineproto.format_line(n, command).rstrip(b"\n")
    assert lineproto.fast_command(line, n) == command.strip()
    assert lineproto.fast_command(line, n + 1) is None   # not the expected number: full parser


def test_command_codes_memo_is_exact():
    for cmd, code in [("G1 X1", "G1"), ("G1X5", "G1"), ("G 1 X5", "G1"), ("g01 X2", "G1"), ("M105", "M105"),
                      ("M1050", "M1050"), ("T0", "T0"), ("hello", ""), ("G", ""), ("G1\tX1", "G1")]:
        for _ in range(2):   # second time from the memo
            assert lineproto.command_code(cmd) == code, cmd


class CapturingHost(HostSide):
    """The firmware face with what it writes collected (bytes in order) instead of sent."""

    def __init__(self, *args):
        super().__init__(*args)
        self.written = bytearray()

    def _write(self, data: bytes) -> None:
        if self._cork is not None:
            self._cork += data
        else:
            self.written += data


def _capturing():
    link = open_pty()
    rec = Recorder()
    return CapturingHost(link, lineproto.immediate_set(["M105", "M112"]), rec), rec, link


def test_batched_read_with_a_bad_checksum_in_the_middle():
    host, rec, link = _capturing()
    try:
        good = [lineproto.format_line(n, f"G1 X{n}") for n in range(1, 6)]
        bad3 = good[2].replace(b"*", b"0*", 1)   # line 3 corrupted on the way
        host.feed(b"".join(good[:2] + [bad3] + good[3:]) + lineproto.format_line(6, "M105"))
        assert rec.batches == 1 and rec.commands == ["G1 X1", "G1 X2"] and rec.immediates == []
        assert host.written.decode().splitlines() == [
            "ok", "ok",
            "Error:checksum mismatch, Last Line: 2", "Resend: 3", "ok",
            "Error:Line Number is not Last Line Number+1, Last Line: 2", "Resend: 3", "ok",
            "Error:Line Number is not Last Line Number+1, Last Line: 2", "Resend: 3", "ok",
            "Error:Line Number is not Last Line Number+1, Last Line: 2", "Resend: 3", "ok"]
        host.written.clear()
        host.feed(b"".join(good[2:]))   # the host resends from 3
        assert rec.commands == [f"G1 X{n}" for n in range(1, 6)]
        assert host.written.decode().splitlines() == ["ok"] * 3
    finally:
        link.close()


host_streams = st.lists(st.one_of(
    st.tuples(st.just("good"), commands), st.tuples(st.just("corrupt"), commands),
    st.tuples(st.just("raw"), st.binary(max_size=50).filter(lambda b: b"\n" not in b and b"\r" not in b))),
    max_size=25)


@settings(max_examples=150, deadline=None)
@given(host_streams, st.data())
def test_any_chunking_of_the_host_stream_gives_the_same_answers(stream, data):
    """A host stream cut into reads anywhere (mid-line, many lines per read) is answered and
    forwarded exactly as the same stream read one line at a time."""
    body, n = [], 0
    for kind, value in stream:
        if kind == "raw":
            body.append(value + b"\n")
            continue
        n += 1
        line = lineproto.format_line(n, value)
        if kind == "corrupt":
            line = line.replace(b"*", b"7*", 1)
            n -= 1
        body.append(line)
    blob = b"".join(body)
    results = []
    for chunked in (False, True):
        host, rec, link = _capturing()
        try:
            if chunked:
                cuts = sorted(data.draw(st.lists(st.integers(0, len(blob)), max_size=12)))
                for a, b in zip([0] + cuts, cuts + [len(blob)]):
                    host.feed(blob[a:b])
            else:
                for line in body:
                    host.feed(line)
            results.append((rec.commands, rec.immediates, rec.emergencies, bytes(host.written)))
        finally:
            link.close()
    assert results[0] == results[1]
