"""G-code model: text lines in, per-line numpy arrays out, and compact number formatting.

Parsing is the only stage that walks lines one by one (the machine state is sequential); every
later stage works on the arrays. Source lines are kept verbatim so that whatever the engine does
not change is written back byte-identical.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Iterable, Sequence

import numpy as np

from .errors import GcodeError

# Line kinds.
OTHER, MOVE, ARC, SETPOS, FW_RETRACT, FW_UNRETRACT, HOME = range(7)

_WORD = re.compile(r"([A-Z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")
_LINE_NO = re.compile(r"^\s*N\d+\s*")
_TYPE = re.compile(r";\s*TYPE:\s*(.+?)\s*$")
_HEADER_NUM = re.compile(
    r"^;\s*(nozzle_diameter|layer_height|first_layer_height|extrusion_width|perimeter_extrusion_width|"
    r"infill_extrusion_width|solid_infill_extrusion_width|top_infill_extrusion_width|"
    r"external_perimeter_extrusion_width|Layer height|retract_length|retract_speed|"
    r"retract_before_travel|travel_speed)\s*[=:]\s*([-+]?[\d.]+)", re.I)
_TIME = re.compile(r"^;\s*estimated printing time(?: \(normal mode\))?\s*=\s*(.+)$", re.I)


@dataclass
class State:
    """Machine state between lines: what crosses a layer boundary, and nothing else."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    e: float = 0.0          # extruder position as the file counts it (absolute-mode value)
    e_total: float = 0.0    # virtual absolute extruder position: the sum of all deltas
    f: float = 0.0          # mm/min, sticky
    rel_e: bool = False
    rel_xyz: bool = False
    inch: bool = False
    role: str = ""
    fw_retracted: bool = False


@dataclass
class Program:
    """A run of G-code lines with their parsed moves as arrays (one row per line)."""

    name: str
    lines: list[str]                 # verbatim source lines, without "\n" (a "\r" stays)
    kind: np.ndarray                 # (n,) int8, one of the kinds above
    xyz: np.ndarray                  # (n,3) position after the line, mm, absolute
    de: np.ndarray                   # (n,) extrusion of the line (mm of filament), 0 when none
    e_file: np.ndarray               # (n,) extruder position as the file counts it, after the line
    f: np.ndarray                    # (n,) feed rate in force after the line, mm/min
    has_e: np.ndarray                # (n,) bool: the line has an E word
    has_z: np.ndarray                # (n,) bool: the line has a Z word
    rel_e: np.ndarray                # (n,) bool: relative extrusion in force on this line
    unsafe: np.ndarray               # (n,) bool: relative XYZ, inches or an unknown position: never modify around it
    role: np.ndarray                 # (n,) int16 index into roles ("" = unknown)
    roles: list[str]
    start: State                     # machine state before the first line
    end: State                       # machine state after the last line
    hints: dict = field(default_factory=dict)     # header values (nozzle_diameter, layer_height, ...)
    layer_marks: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # lines of ;LAYER_CHANGE / ;LAYER:
    warnings: list[str] = field(default_factory=list)
    crlf: bool = False

    def __len__(self) -> int:
        return len(self.lines)

    @cached_property
    def start_xyz(self) -> np.ndarray:
        """(n,3) position before each line."""
        prev = np.empty_like(self.xyz)
        if len(self.xyz):
            prev[0] = (self.start.x, self.start.y, self.start.z)
            prev[1:] = self.xyz[:-1]
        return prev

    @cached_property
    def extruding(self) -> np.ndarray:
        """Moves that lay down material while moving in XY: the ones that make a layer."""
        d = self.xyz[:, :2] - self.start_xyz[:, :2]
        moved = np.einsum("ij,ij->i", d, d) > 1e-12
        return ((self.kind == MOVE) | (self.kind == ARC)) & (self.de > 1e-9) & moved

    def role_names(self) -> np.ndarray:
        return np.asarray(self.roles, dtype=object)[self.role]


def split_lines(text: str) -> tuple[list[str], bool]:
    lines = text.split("\n")
    crlf = bool(lines) and lines[0].endswith("\r")
    return lines, crlf


def code_part(line: str) -> str:
    """The command without line number, checksum and comments, upper-cased."""
    i = line.find(";")
    code = line if i < 0 else line[:i]
    j = code.find("*")
    if j >= 0:
        code = code[:j]
    if "(" in code:
        code = re.sub(r"\([^)]*\)", "", code)
    code = code.strip()
    if code[:1] in ("N", "n"):
        code = _LINE_NO.sub("", code)
    return code.upper()


def _role_key(label: str) -> str:
    return label.strip().lower()


def parse(text: str | Sequence[str], name: str = "<gcode>", start: State | None = None,
          strict: bool = False) -> Program:
    """Parse G-code text (or a list of lines) into a Program.

    With strict=True, input that is not G-code at all (binary data, no command in the file) is
    an error; a filter of a live stream uses strict=False and lets everything through.
    """
    if isinstance(text, str):
        lines, crlf = split_lines(text)
    else:
        lines = list(text)
        crlf = bool(lines) and lines[0].endswith("\r")
    if strict:
        _check_is_gcode(lines, name)
    st = replace(start) if start is not None else State()
    first = replace(st)
    n = len(lines)
    kind = np.zeros(n, np.int8)
    xyz = np.empty((n, 3))
    de = np.zeros(n)
    e_file = np.empty(n)
    f = np.empty(n)
    has_e = np.zeros(n, bool)
    has_z = np.zeros(n, bool)
    rel_e = np.zeros(n, bool)
    unsafe = np.zeros(n, bool)
    role = np.zeros(n, np.int16)
    roles: list[str] = [""]
    role_index = {"": 0}
    cur_role = role_index.setdefault(st.role, len(roles))
    if cur_role == len(roles):
        roles.append(st.role)
    hints: dict = {}
    marks: list[int] = []
    warnings: list[str] = []
    x, y, z, e, et, fr = st.x, st.y, st.z, st.e, st.e_total, st.f
    rel, relxyz, inch, lost = st.rel_e, st.rel_xyz, st.inch, False
    fw = st.fw_retracted
    warned_g91 = False

    for i, raw in enumerate(lines):
        semi = raw.find(";")
        if semi >= 0:
            comment = raw[semi:]
            if comment.startswith(";TYPE:") or comment.startswith("; TYPE:"):
                m = _TYPE.match(comment)
                if m:
                    key = _role_key(m.group(1))
                    if key not in role_index:
                        role_index[key] = len(roles)
                        roles.append(key)
                    cur_role = role_index[key]
            elif comment.startswith(";LAYER_CHANGE") or comment.startswith(";LAYER:"):
                marks.append(i)
            elif comment.startswith("; ") and "=" in comment or comment.startswith(";Layer height"):
                m = _HEADER_NUM.match(comment)
                if m:
                    hints.setdefault(m.group(1).lower().replace(" ", "_"), float(m.group(2)))
                else:
                    m = _TIME.match(comment)
                    if m:
                        hints.setdefault("estimated_time", m.group(1).strip())
        code = raw if semi < 0 else raw[:semi]
        k = OTHER
        if code and not code.isspace():
            code = code_part(code)
            c0 = code[:1]
            if c0 == "G":
                words = dict(_WORD.findall(code))
                g = words.get("G", "")
                try:
                    gnum = float(g) if g else -1.0
                except ValueError:
                    gnum = -1.0
                if gnum in (0.0, 1.0, 2.0, 3.0):
                    k = MOVE if gnum < 2 else ARC
                    scale = 25.4 if inch else 1.0
                    if relxyz:
                        if not warned_g91:
                            warnings.append(f"{name}:{i + 1}: relative XYZ (G91) moves: layers with them pass through unmodified")
                            warned_g91 = True
                        x += float(words.get("X", 0)) * scale
                        y += float(words.get("Y", 0)) * scale
                        if "Z" in words:
                            z += float(words["Z"]) * scale
                    else:
                        if "X" in words:
                            x = float(words["X"]) * scale
                        if "Y" in words:
                            y = float(words["Y"]) * scale
                        if "Z" in words:
                            z = float(words["Z"]) * scale
                    if "Z" in words:
                        has_z[i] = True
                    if "E" in words:
                        has_e[i] = True
                        v = float(words["E"]) * scale
                        d = v if rel else v - e
                        e = e + v if rel else v
                        de[i] = d
                        et += d
                    if "F" in words:
                        fr = float(words["F"]) * scale
                    unsafe[i] = relxyz or inch or lost
                elif gnum == 92.0:
                    k = SETPOS
                    scale = 25.4 if inch else 1.0
                    if "X" in words:
                        x = float(words["X"]) * scale
                    if "Y" in words:
                        y = float(words["Y"]) * scale
                    if "Z" in words:
                        z = float(words["Z"]) * scale
                    if "E" in words:
                        e = float(words["E"]) * scale
                        has_e[i] = True
                elif gnum == 90.0:
                    # Marlin: G90/G91 switch E too; M82/M83 afterwards override E alone.
                    relxyz = False
                    rel = False
                elif gnum == 91.0:
                    relxyz = True
                    rel = True
                elif gnum == 10.0 and "P" not in words and "L" not in words:
                    k = FW_RETRACT
                    fw = True
                elif gnum == 11.0:
                    k = FW_UNRETRACT
                    fw = False
                elif gnum == 20.0:
                    inch = True
                    warnings.append(f"{name}:{i + 1}: inch units (G20): layers after it pass through unmodified")
                elif gnum == 21.0:
                    inch = False
                elif gnum == 28.0:
                    k = HOME
                    # Homing puts axes at their endstops: a position we can only know as "lost"
                    # for X/Y; slicers always move explicitly afterwards.
                    axes = [a for a in "XYZ" if a in words] or ["X", "Y", "Z"]
                    if "Z" in axes:
                        z = 0.0
                    if "X" in axes:
                        x = 0.0
                    if "Y" in axes:
                        y = 0.0
            elif c0 == "M":
                if code.startswith("M82") and not code[3:4].isdigit():
                    rel = False
                elif code.startswith("M83") and not code[3:4].isdigit():
                    rel = True
        kind[i] = k
        xyz[i, 0], xyz[i, 1], xyz[i, 2] = x, y, z
        e_file[i] = e
        f[i] = fr
        rel_e[i] = rel
        role[i] = cur_role
        if relxyz or inch:
            unsafe[i] = True

    end = State(x, y, z, e, et, fr, rel, relxyz, inch, roles[cur_role], fw)
    return Program(name, lines, kind, xyz, de, e_file, f, has_e, has_z, rel_e, unsafe, role,
                   roles, first, end, hints, np.asarray(marks, np.int64), warnings, crlf)


def _check_is_gcode(lines: list[str], name: str) -> None:
    """A file is G-code when its first commands look like commands. Klipper macros such as
    START_PRINT are allowed, so only a file with no G/M/T command near its start is refused."""
    seen = 0
    first_bad: tuple[int, str] | None = None
    for i, raw in enumerate(lines[:20000]):
        if "\x00" in raw:
            raise GcodeError(name, i + 1, "binary data: not a G-code file")
        code = code_part(raw.split(";", 1)[0])
        if not code:
            continue
        seen += 1
        if len(code) > 1 and code[0] in "GMT" and code[1].isdigit():
            return
        if first_bad is None:
            first_bad = (i + 1, raw.strip()[:40])
        if seen >= 200:
            break
    if first_bad is not None:
        raise GcodeError(name, first_bad[0], f"not G-code: {first_bad[1]!r}")
    raise GcodeError(name, None, "empty file: no G-code commands")


# ---- writing -------------------------------------------------------------------------------

def fmt(v: float, digits: int) -> str:
    """Compact decimal: no trailing zeros, no '-0', exact to `digits` decimals."""
    s = f"{v:.{digits}f}"
    if "." in s:
        s = s.rstrip("0").rstrip(".")
    if s in ("-0", ""):
        s = "0"
    return s


def fmt_array(v: np.ndarray, digits: int) -> list[str]:
    """Vectorised rounding, then compact text per value."""
    r = np.round(np.asarray(v, float), digits)
    r[r == 0] = 0.0  # no negative zero
    out = np.char.mod(f"%.{digits}f", r)
    return [s.rstrip("0").rstrip(".") if "." in s else s for s in out.tolist()]


def move_lines(xyz: np.ndarray, e: np.ndarray | None, f: np.ndarray | None,
               prev_xyz: Sequence[float], prev_f: float, cmd: str = "G1") -> list[str]:
    """G1 lines for moves to xyz[i], each with E e[i] (None = no E word) and F f[i] when it changes.

    Coordinates are written to 1 um, E to 0.00001 and F to 0.1 mm/min; unchanged axes are left
    out so the line count and the serial bytes stay close to the slicer's own.
    """
    n = len(xyz)
    if n == 0:
        return []
    q = np.round(np.asarray(xyz, float), 3)
    prevq = np.vstack([np.round(np.asarray(prev_xyz, float), 3)[None, :], q[:-1]])
    changed = q != prevq
    sx, sy, sz = fmt_array(q[:, 0], 3), fmt_array(q[:, 1], 3), fmt_array(q[:, 2], 3)
    se = fmt_array(e, 5) if e is not None else None
    if f is not None:
        fq = np.round(np.asarray(f, float), 1)
        prev_fq = np.concatenate([[round(prev_f, 1)], fq[:-1]])
        f_changed = fq != prev_fq
        sf = fmt_array(fq, 1)
    out = []
    for i in range(n):
        parts = [cmd]
        if changed[i, 0]:
            parts.append("X" + sx[i])
        if changed[i, 1]:
            parts.append("Y" + sy[i])
        if changed[i, 2]:
            parts.append("Z" + sz[i])
        if se is not None:
            parts.append("E" + se[i])
        if f is not None and f_changed[i]:
            parts.append("F" + sf[i])
        out.append(" ".join(parts))
    return out


def join(lines: Iterable[str], crlf: bool = False) -> str:
    if crlf:
        return "\n".join(l if l.endswith("\r") else l + "\r" for l in lines)
    return "\n".join(lines)
