"""G-code model: text lines in, per-line numpy arrays out, and compact number formatting.

Parsing is the only stage that walks lines one by one (the machine state is sequential); every
later stage works on the arrays. Source lines are kept verbatim so that whatever the engine does
not change is written back byte-identical.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import cached_property
from typing import Iterable, Sequence

import numpy as np

from . import gcode_scan
from .errors import GcodeError
from .spatial import ranges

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
    plane_xy: bool = True   # arcs in XY (G17); G18/G19 put them in another plane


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
    def moved_xy(self) -> np.ndarray:
        """(n,) bool: the line moves the nozzle in XY."""
        d = self.xyz[:, :2] - self.start_xyz[:, :2]
        return np.einsum("ij,ij->i", d, d) > 1e-12

    @cached_property
    def extruding(self) -> np.ndarray:
        """Moves that lay down material while moving in XY: the ones that make a layer."""
        return ((self.kind == MOVE) | (self.kind == ARC)) & (self.de > 1e-9) & self.moved_xy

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


def names_xy(line: str) -> bool:
    """The command names both X and Y: it moves to an XY of its own, wherever the head was."""
    code = code_part(line)
    return "X" in code and "Y" in code


def _role_key(label: str) -> str:
    return label.strip().lower()


_COMMENT = re.compile(r";[^\n]*")
_BULK_MIN = 200   # below this many lines the per-line parser beats the vectorised set-up (measured)


def parse(text: str | Sequence[str], name: str = "<gcode>", start: State | None = None,
          strict: bool = False) -> Program:
    """Parse G-code text (or a list of lines) into a Program.

    With strict=True, input that is not G-code at all (binary data, no command in the file) is
    an error; a filter of a live stream uses strict=False and lets everything through.

    Whole files go through the vectorised parser; a single line (the live stream feeds one at a
    time) through a scalar path; text the vectorised parser does not model (N..*checksum
    wrappers, parenthesis comments, non-ASCII code) through the per-line reference. All three
    give identical Programs.
    """
    joined = None
    if isinstance(text, str):
        lines, crlf = split_lines(text)
        joined = text
    else:
        lines = list(text)
        crlf = bool(lines) and lines[0].endswith("\r")
    if strict:
        _check_is_gcode(lines, name)
    n = len(lines)
    if n == 1:
        return _parse_one(lines[0], crlf, name, start)
    if n >= _BULK_MIN:
        if joined is None:
            joined = "\n".join(lines)
            if joined.count("\n") != n - 1:      # a "line" with a newline inside
                joined = None
        if joined is not None:
            prog = _parse_bulk(lines, joined, crlf, name, start)
            if prog is not None:
                return prog
    return _parse_lines(lines, crlf, name, start)


def _parse_reference(text: str | Sequence[str], name: str = "<gcode>", start: State | None = None,
                     strict: bool = False) -> Program:
    """The per-line parser on any input: the semantics the faster paths reproduce."""
    if isinstance(text, str):
        lines, crlf = split_lines(text)
    else:
        lines = list(text)
        crlf = bool(lines) and lines[0].endswith("\r")
    if strict:
        _check_is_gcode(lines, name)
    return _parse_lines(lines, crlf, name, start)


def _copy_state(st: State | None) -> State:
    if st is None:
        return State()
    out = object.__new__(State)     # dataclasses.replace costs ~10x more, per streamed line
    out.__dict__.update(st.__dict__)
    return out


class _Comments:
    """Roles, layer marks and header hints, from the comment part of each line in order."""

    def __init__(self, start_role: str) -> None:
        self.roles: list[str] = [""]
        self.index = {"": 0}
        if start_role not in self.index:
            self.index[start_role] = len(self.roles)
            self.roles.append(start_role)
        self.cur = self.index[start_role]
        self.hints: dict = {}
        self.marks: list[int] = []
        self.changes: list[tuple[int, int]] = []    # (line, role) where a ;TYPE: comment sets it

    def take(self, i: int, comment: str) -> None:
        if comment.startswith(";TYPE:") or comment.startswith("; TYPE:"):
            m = _TYPE.match(comment)
            if m:
                key = _role_key(m.group(1))
                if key not in self.index:
                    self.index[key] = len(self.roles)
                    self.roles.append(key)
                self.cur = self.index[key]
                self.changes.append((i, self.cur))
        elif comment.startswith(";LAYER_CHANGE") or comment.startswith(";LAYER:"):
            self.marks.append(i)
        elif comment.startswith("; ") and "=" in comment or comment.startswith(";Layer height"):
            m = _HEADER_NUM.match(comment)
            if m:
                self.hints.setdefault(m.group(1).lower().replace(" ", "_"), float(m.group(2)))
            else:
                m = _TIME.match(comment)
                if m:
                    self.hints.setdefault("estimated_time", m.group(1).strip())


# Arcs are followed in XY only: in another plane their lines are left alone.
_PLANE_WARNING = "arc plane other than XY (G18/G19): layers after it pass through unmodified, until G17"


class _Machine:
    """The machine state the per-line parser walks, one `step` per line."""

    __slots__ = ("name", "x", "y", "z", "e", "et", "f", "rel", "relxyz", "inch", "fw", "planexy",
                 "warned_g91", "warnings")

    def __init__(self, st: State, name: str) -> None:
        self.name = name
        self.x, self.y, self.z, self.e, self.et, self.f = st.x, st.y, st.z, st.e, st.e_total, st.f
        self.rel, self.relxyz, self.inch, self.fw = st.rel_e, st.rel_xyz, st.inch, st.fw_retracted
        self.planexy = st.plane_xy
        self.warned_g91 = False
        self.warnings: list[str] = []

    def state(self, role: str) -> State:
        return State(self.x, self.y, self.z, self.e, self.et, self.f, self.rel, self.relxyz,
                     self.inch, role, self.fw, self.planexy)

    def _set_xyz(self, words: dict, scale: float) -> None:
        if "X" in words:
            self.x = float(words["X"]) * scale
        if "Y" in words:
            self.y = float(words["Y"]) * scale
        if "Z" in words:
            self.z = float(words["Z"]) * scale

    def step(self, i: int, code: str) -> tuple[int, bool, bool, float]:
        """Apply the code part of line i; returns (kind, has E, has Z, extrusion)."""
        if not code or code.isspace():
            return OTHER, False, False, 0.0
        code = code_part(code)
        c0 = code[:1]
        k, has_e, has_z, de = OTHER, False, False, 0.0
        if c0 == "G":
            words = dict(_WORD.findall(code))
            g = words.get("G", "")
            try:
                gnum = float(g) if g else -1.0
            except ValueError:
                gnum = -1.0
            if gnum in (0.0, 1.0, 2.0, 3.0):
                k = MOVE if gnum < 2 else ARC
                scale = 25.4 if self.inch else 1.0
                if self.relxyz:
                    if not self.warned_g91:
                        self.warnings.append(f"{self.name}:{i + 1}: relative XYZ (G91) moves: layers with them pass through unmodified")
                        self.warned_g91 = True
                    self.x += float(words.get("X", 0)) * scale
                    self.y += float(words.get("Y", 0)) * scale
                    if "Z" in words:
                        self.z += float(words["Z"]) * scale
                else:
                    self._set_xyz(words, scale)
                has_z = "Z" in words
                if "E" in words:
                    has_e = True
                    v = float(words["E"]) * scale
                    de = v if self.rel else v - self.e
                    self.e = self.e + v if self.rel else v
                    self.et += de
                if "F" in words:
                    self.f = float(words["F"]) * scale
            elif gnum == 92.0:
                k = SETPOS
                scale = 25.4 if self.inch else 1.0
                self._set_xyz(words, scale)
                if "E" in words:
                    self.e = float(words["E"]) * scale
                    has_e = True
            elif gnum == 90.0:
                # Marlin: G90/G91 switch E too; M82/M83 afterwards override E alone.
                self.relxyz = False
                self.rel = False
            elif gnum == 91.0:
                self.relxyz = True
                self.rel = True
            elif gnum == 10.0 and "P" not in words and "L" not in words:
                k = FW_RETRACT
                self.fw = True
            elif gnum == 11.0:
                k = FW_UNRETRACT
                self.fw = False
            elif gnum == 20.0:
                self.inch = True
                self.warnings.append(f"{self.name}:{i + 1}: inch units (G20): layers after it pass through unmodified")
            elif gnum == 21.0:
                self.inch = False
            elif gnum == 17.0:
                self.planexy = True
            elif gnum in (18.0, 19.0):
                self.planexy = False
                self.warnings.append(f"{self.name}:{i + 1}: {_PLANE_WARNING}")
            elif gnum == 28.0:
                k = HOME
                # Homing puts axes at their endstops: a position we can only know as "lost"
                # for X/Y; slicers always move explicitly afterwards.
                axes = [a for a in "XYZ" if a in words] or ["X", "Y", "Z"]
                if "Z" in axes:
                    self.z = 0.0
                if "X" in axes:
                    self.x = 0.0
                if "Y" in axes:
                    self.y = 0.0
        elif c0 == "M":
            if code.startswith("M82") and not code[3:4].isdigit():
                self.rel = False
            elif code.startswith("M83") and not code[3:4].isdigit():
                self.rel = True
        return k, has_e, has_z, de


def _parse_lines(lines: list[str], crlf: bool, name: str, start: State | None) -> Program:
    """The reference: one line at a time through the machine."""
    st = _copy_state(start)
    first = _copy_state(st)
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
    com = _Comments(st.role)
    m = _Machine(st, name)
    for i, raw in enumerate(lines):
        semi = raw.find(";")
        if semi >= 0:
            com.take(i, raw[semi:])
        kind[i], has_e[i], has_z[i], de[i] = m.step(i, raw if semi < 0 else raw[:semi])
        xyz[i, 0], xyz[i, 1], xyz[i, 2] = m.x, m.y, m.z
        e_file[i] = m.e
        f[i] = m.f
        rel_e[i] = m.rel
        role[i] = com.cur
        unsafe[i] = m.relxyz or m.inch or not m.planexy
    return Program(name, lines, kind, xyz, de, e_file, f, has_e, has_z, rel_e, unsafe, role,
                   com.roles, first, m.state(com.roles[com.cur]), com.hints,
                   np.asarray(com.marks, np.int64), m.warnings, crlf)


def _parse_one(line: str, crlf: bool, name: str, start: State | None) -> Program:
    """One line (the live stream's case): the machine once, then the arrays of length one as
    views of three small buffers (array creation, not parsing, dominates at this size)."""
    st = _copy_state(start)
    first = _copy_state(st)
    com = _Comments(st.role)
    m = _Machine(st, name)
    semi = line.find(";")
    if semi >= 0:
        com.take(0, line[semi:])
    k, he, hz, d = m.step(0, line if semi < 0 else line[:semi])
    num = np.array([m.x, m.y, m.z, d, m.e, m.f, st.x, st.y, st.z])
    flags = np.array([he, hz, m.rel, m.relxyz or m.inch or not m.planexy])
    prog = Program(name, [line], np.array([k], np.int8), num[0:3].reshape(1, 3), num[3:4], num[4:5],
                   num[5:6], flags[0:1], flags[1:2], flags[2:3], flags[3:4],
                   np.array([com.cur], np.int16), com.roles, first, m.state(com.roles[com.cur]),
                   com.hints, np.asarray(com.marks, np.int64), m.warnings, crlf)
    # The stream asks every line whether it extrudes: answer from the scalars (Program's
    # cached properties read these; with plain properties the entries are simply unused).
    dx, dy = m.x - st.x, m.y - st.y
    prog.__dict__["start_xyz"] = num[6:9].reshape(1, 3)
    prog.__dict__["extruding"] = np.array([k in (MOVE, ARC) and d > 1e-9 and dx * dx + dy * dy > 1e-12])
    return prog


def _comment_lines(text: str) -> np.ndarray:
    """Lines that hold a ';' (byte offsets differ from str offsets, newlines count the same)."""
    b = np.frombuffer(text.encode("utf-8", "surrogatepass"), np.uint8)
    semis = np.flatnonzero(b == 59)
    if not len(semis):
        return semis
    return np.unique(np.searchsorted(np.flatnonzero(b == 10), semis))


def _parse_bulk(lines: list[str], text: str, crlf: bool, name: str, start: State | None) -> Program | None:
    """The whole file at once: words by one vectorised scan, machine state by forward fill and
    in-order sums over the lines that change it. None when the text needs the per-line parser."""
    code = _COMMENT.sub("", text)
    if "*" in code or "(" in code:         # checksums, (comments): code_part's business
        return None
    sc = gcode_scan.scan(code.upper())
    n = len(lines)
    if sc is None or sc.n_lines != n or np.any(sc.first == 78):   # 78: "N" line numbers
        return None
    st = _copy_state(start)
    first = _copy_state(st)
    w = gcode_scan.last_words(sc, "GXYZEFPL")
    g = np.where((sc.first == 71) & w["G"][0], w["G"][1], -1.0)
    move, arc = (g == 0) | (g == 1), (g == 2) | (g == 3)
    mv = move | arc
    setpos, home = g == 92, g == 28
    g90, g91, g20, g21 = g == 90, g == 91, g == 20, g == 21
    g17, g18_19 = g == 17, (g == 18) | (g == 19)
    fw_r = (g == 10) & ~w["P"][0] & ~w["L"][0]
    fw_u = g == 11
    b, fp = sc.buf, sc.first_pos
    m8 = (sc.first == 77) & (b[fp + 1] == 56) & ~((b[fp + 3] >= 48) & (b[fp + 3] <= 57))
    m82, m83 = m8 & (b[fp + 2] == 50), m8 & (b[fp + 2] == 51)

    ffill, accumulate = gcode_scan.ffill, gcode_scan.accumulate
    inch = ffill(n, g20 | g21, g20, st.inch)               # modes in force after each line
    relxyz = ffill(n, g90 | g91, g91, st.rel_xyz)
    off_plane = ffill(n, g17 | g18_19, g18_19, not st.plane_xy)
    rel = ffill(n, g90 | g91 | m82 | m83, g91 | m83, st.rel_e)
    scale = np.where(inch, 25.4, 1.0)
    rel_mv, abs_mv = mv & relxyz, mv & ~relxyz
    home_all = home & ~(w["X"][0] | w["Y"][0] | w["Z"][0])
    axes = []
    for c, v0 in (("X", st.x), ("Y", st.y), ("Z", st.z)):
        has, val = w[c]
        homed = home & (has | home_all)
        sets = ((abs_mv | setpos) & has) | homed
        incs = rel_mv & has if c == "Z" else rel_mv      # G91 adds X0/Y0 when absent, like the loop
        axes.append(accumulate(n, sets, incs, np.where(homed, 0.0, val * scale), v0))
    has_e_word, e_val = w["E"]
    ev = e_val * scale
    e_mv = mv & has_e_word
    e_rel, e_abs = e_mv & rel, e_mv & ~rel
    e_file = accumulate(n, e_abs | (setpos & has_e_word), e_rel, ev, st.e)
    e_prev = np.concatenate([[st.e], e_file[:-1]])
    de = np.where(e_rel, ev, np.where(e_abs, ev - e_prev, 0.0))
    et = float(np.cumsum(np.concatenate([[st.e_total], de[e_mv]]))[-1])
    f = ffill(n, mv & w["F"][0], w["F"][1] * scale, st.f)

    kind = np.zeros(n, np.int8)
    for mask, k in ((move, MOVE), (arc, ARC), (setpos, SETPOS), (fw_r, FW_RETRACT),
                    (fw_u, FW_UNRETRACT), (home, HOME)):
        kind[mask] = k
    fw_at = np.flatnonzero(fw_r | fw_u)
    fw = bool(fw_r[fw_at[-1]]) if len(fw_at) else st.fw_retracted

    com = _Comments(st.role)
    for i in _comment_lines(text).tolist():
        raw = lines[i]
        com.take(i, raw[raw.find(";"):])
    role_set = np.zeros(n, bool)
    role_val = np.zeros(n, np.int16)
    if com.changes:
        at, ids = zip(*com.changes)
        role_set[list(at)] = True
        role_val[list(at)] = ids
    role = ffill(n, role_set, role_val, np.int16(com.index[st.role]))

    warnings = [(int(i), f"{name}:{i + 1}: inch units (G20): layers after it pass through unmodified")
                for i in np.flatnonzero(g20)]
    warnings += [(int(i), f"{name}:{i + 1}: {_PLANE_WARNING}") for i in np.flatnonzero(g18_19)]
    g91_at = np.flatnonzero(rel_mv)
    if len(g91_at):
        i = int(g91_at[0])
        warnings.append((i, f"{name}:{i + 1}: relative XYZ (G91) moves: layers with them pass through unmodified"))
    x, y, z = axes
    end = State(float(x[-1]), float(y[-1]), float(z[-1]), float(e_file[-1]), et, float(f[-1]),
                bool(rel[-1]), bool(relxyz[-1]), bool(inch[-1]), com.roles[com.cur], fw, not bool(off_plane[-1]))
    return Program(name, lines, kind, np.column_stack(axes), de, e_file, f, has_e_word & (e_mv | setpos),
                   mv & w["Z"][0], rel, relxyz | inch | off_plane, role, com.roles, first, end, com.hints,
                   np.asarray(com.marks, np.int64), [m for _, m in sorted(warnings)], crlf)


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
    f = f"%.{digits}f"    # str % on Python floats: 3x faster than np.char.mod, same text
    return [s.rstrip("0").rstrip(".") if "." in s else s for s in [f % x for x in r.tolist()]]


class MoveText:
    """G1 lines for the moves along polylines: polyline k runs through xyz[off[k]] ..
    xyz[off[k + 1] - 1] and each later vertex is one move, with its E word and an F word where
    the feed changes. Every vertex's words are formatted in one pass for the polylines in `use`
    (a layer's paths at once: formatting per path costs more in calls than in digits).

    Coordinates are written to 1 um, E to 0.00001 and F to 0.1 mm/min; unchanged axes are left
    out so the line count and the serial bytes stay close to the slicer's own.
    """

    def __init__(self, xyz: np.ndarray, e: np.ndarray, f: np.ndarray, off: np.ndarray,
                 use: np.ndarray | None = None, cmd: str = "G1") -> None:
        off = np.asarray(off, np.int64)
        ks = np.arange(len(off) - 1) if use is None else np.asarray(use, np.int64)
        cnt = off[ks + 1] - off[ks]
        # The used polylines' vertices, one run each; at[k]: where polyline k's run begins.
        # (at, off and fq as Python lists: lines() reads a few entries per polyline, and a
        # numpy scalar per lookup costs more than a short path.)
        at = np.full(len(off) - 1, -1, np.int64)
        at[ks] = cnt.cumsum() - cnt
        self.at, self.off = at.tolist(), off.tolist()
        rows = ranges(off[ks], cnt)
        self.e = np.asarray(e, float)[rows]
        q = np.round(np.asarray(xyz, float)[rows], 3)
        # Against the vertex before (within a run: a polyline's first vertex starts no move).
        changed = np.ones((len(q), 3), bool)
        changed[1:] = q[1:] != q[:-1]
        words = [fmt_array(q[:, i], 3) for i in range(3)]
        heads = []
        for cx, cy, cz, x, y, z in zip(changed[:, 0].tolist(), changed[:, 1].tolist(), changed[:, 2].tolist(),
                                       *words):
            h = cmd
            if cx:
                h += " X" + x
            if cy:
                h += " Y" + y
            if cz:
                h += " Z" + z
            heads.append(h + " E")
        self.heads = heads
        fq = np.round(np.asarray(f, float)[rows], 1)
        f_changed = np.ones(len(q), bool)
        f_changed[1:] = fq[1:] != fq[:-1]
        self.fq = fq.tolist()
        self.sf = fmt_array(fq, 1)
        self.f_words = [" F" + w if c else "" for w, c in zip(self.sf, f_changed.tolist())]
        self._se: list[str] | None = None

    def lines(self, k: int, prev_f: float, e_words: np.ndarray | None = None) -> list[str]:
        """The moves of polyline k, from its first vertex on (with the printer's feed prev_f
        before them). E words: the polyline's own (relative E), or e_words, one per move."""
        i0 = self.at[k] + 1
        i1 = i0 + self.off[k + 1] - self.off[k] - 1
        if i1 <= i0:
            return []
        if e_words is None:
            if self._se is None:
                self._se = fmt_array(self.e, 5)
            se = self._se[i0:i1]
        else:
            se = fmt_array(e_words, 5)
        out = [h + e + fw for h, e, fw in zip(self.heads[i0:i1], se, self.f_words[i0:i1])]
        # The first move's F word is decided by the printer's feed, not the vertex before.
        fw = " F" + self.sf[i0] if self.fq[i0] != round(prev_f, 1) else ""
        out[0] = self.heads[i0] + se[0] + fw
        return out


def join(lines: Iterable[str], crlf: bool = False) -> str:
    """The lines as text. With crlf, a line the writer made without its CR gets one; the empty
    remainder after a file's last newline (split_lines keeps it) stays empty, or a CRLF file
    would end in a stray CR."""
    if crlf:
        lines = list(lines)
        tail = [""] if lines and lines[-1] == "" else []
        body = lines[:-1] if tail else lines
        return "\n".join([l if l.endswith("\r") else l + "\r" for l in body] + tail)
    return "\n".join(lines)
