"""Marlin's line protocol as text: numbers, checksums, comments, command codes.

Pure functions over one line, shared by both faces of the daemon (hostside parses what the
host sends; printerside formats what it sends). No state lives here: the "last line number"
belongs to whichever side keeps it.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Iterable, Optional

# N<number> at the start, optional spaces, then the rest; Marlin allows a negative-free number,
# printcore sends "M110 N-1" (a parameter, not a line number), which stays in the command text.
_NUMBER = re.compile(rb"^\s*N(-?\d+)\s*")
_CODE = re.compile(r"^([GMTD])\s*(\d+)", re.IGNORECASE)
_PARAM_N = re.compile(r"\bN\s*(-?\d+)")
# M112 where a command starts (after an optional line number), like Marlin's emergency parser:
# it looks at the raw bytes before any checksum is checked, but never inside a command's text
# (so `M117 press M112` is no emergency stop).
_M112 = re.compile(rb"^\s*(?:N-?\d+\s*)?M112(?![0-9])")


def checksum(data: bytes) -> int:
    """XOR of every byte, Marlin's line checksum."""
    cs = 0
    for b in data:
        cs ^= b
    return cs


def format_line(number: int, command: str) -> bytes:
    """`N<n> <command>*<cs>\\n` as a host sends it to a printer."""
    body = f"N{number} {command}".encode("ascii", "replace")
    return b"%s*%d\n" % (body, checksum(body))


def strip_comment(text: str) -> str:
    """Drop `;` comments and surrounding blanks (Marlin ignores everything after `;`)."""
    cut = text.find(";")
    if cut >= 0:
        text = text[:cut]
    return text.strip()


@dataclass(frozen=True)
class HostLine:
    """One line as the host sent it, split into its protocol parts.

    status: "ok" (usable), "empty" (blank or comment only, unnumbered), "bad_checksum",
    "no_checksum" (a numbered line without `*`), "checksum_unnumbered" (a `*` without `N`),
    "bad_number" (`N` not followed by digits), "non_ascii".
    """

    raw: bytes
    status: str
    number: Optional[int]
    command: str


def parse_host_line(raw: bytes) -> HostLine:
    """Split one raw line (without its newline) into number, checksum verdict and command."""
    line = raw.strip(b"\r\n\x00 \t")
    star = line.rfind(b"*")
    body, cs_text = (line[:star], line[star + 1:].strip()) if star >= 0 else (line, None)
    number: Optional[int] = None
    m = _NUMBER.match(body)
    if m:
        number = int(m.group(1))
        rest = body[m.end():]
    elif body.lstrip()[:1] in (b"N", b"n"):
        return HostLine(raw, "bad_number", None, "")
    else:
        rest = body
    try:
        command = strip_comment(rest.decode("ascii"))
    except UnicodeDecodeError:
        return HostLine(raw, "non_ascii", number, "")
    if cs_text is not None:
        if number is None:
            return HostLine(raw, "checksum_unnumbered", None, command)
        if not cs_text.isdigit() or int(cs_text) != checksum(body):
            return HostLine(raw, "bad_checksum", number, command)
    elif number is not None:
        return HostLine(raw, "no_checksum", number, command)
    if number is None and not command:
        return HostLine(raw, "empty", None, "")
    return HostLine(raw, "ok", number, command)


def fast_command(raw: bytes, number: int) -> Optional[str]:
    """The command of `raw` when it is exactly `N<number> <command>*<checksum>` with a correct
    checksum, no comment and ASCII only (the form every host sends); else None, and the caller
    falls back to `parse_host_line`, which gives the same command for every line this accepts.

    The fast path of the firmware face: bytes checks only, no regex, no HostLine object."""
    prefix = b"N%d " % number
    if not raw.startswith(prefix):
        return None
    star = raw.rfind(b"*")
    cs_text = raw[star + 1:]
    if star < len(prefix) or not cs_text.isdigit() or len(cs_text) > 3:
        return None
    cmd = raw[len(prefix):star]
    if b";" in cmd or not cmd.isascii() or int(cs_text) != checksum(raw[:star]):
        return None
    return cmd.decode("ascii").strip()


_CODES: dict[str, str] = {}   # first word -> command code, for words that are exactly a code
_CODES_MAX = 4096             # bounded: a host sending endless distinct words cannot grow it


def command_code(command: str) -> str:
    """`G1`, `M105`, `T0`, ... upper-case without leading zeros; '' when there is none."""
    head = command.partition(" ")[0]
    code = _CODES.get(head)
    if code is not None:
        return code
    m = _CODE.match(command)
    if not m:
        return ""
    code = f"{m.group(1).upper()}{int(m.group(2))}"
    # The code depends on the first word alone when the match is that whole word
    # (`G 1 X5` or `G1X5` do not qualify and are matched every time).
    if m.end() == len(head) and len(_CODES) < _CODES_MAX:
        _CODES[head] = code
    return code


def n_param(command: str) -> Optional[int]:
    """The N parameter of a command such as `M110 N0` (None when absent)."""
    m = _PARAM_N.search(command, 2)
    return int(m.group(1)) if m else None


def has_m112(raw: bytes) -> bool:
    """True if this raw line (without its newline) is an emergency stop (checksum not checked)."""
    return _M112.match(raw) is not None


def immediate_set(codes: Iterable[str]) -> frozenset[str]:
    """Normalise the configured immediate-command list (`buffer.immediate`)."""
    out = set()
    for c in codes:
        code = command_code(str(c).strip())
        if not code:
            raise ValueError(f"buffer.immediate: {c!r} is not a G/M/T command code")
        out.add(code)
    return frozenset(out)
