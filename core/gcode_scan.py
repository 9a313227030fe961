"""Vectorised pieces of the G-code parser: words of a whole file at once, and sequential
registers (position, extruder) rebuilt from per-line events without a Python loop per line.

Everything here works on the code part of a file (comments removed, upper-cased, ASCII) as one
byte buffer. The results are bit-identical to the per-line parser in core.gcode: numbers are
converted the way float() converts them, and sums run in the file's order.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

_NL, _SP, _TAB, _CR = 10, 32, 9, 13
_DOT, _PLUS, _MINUS = 46, 43, 45
# Exact powers of ten (integers converted, not pow()): k <= 15 is all the fast path divides by.
_POW10 = np.array([float(10 ** k) for k in range(23)])
_MAX_DIGITS = 15    # a mantissa of 15 decimal digits is an exact float64 integer
_WIN = 17           # longest number the vectorised conversion takes, plus one
_NUMBER = re.compile(r"\d+\.?\d*|\.\d+")


@dataclass
class Scan:
    """Words of a code buffer: one entry per `letter number` pair, in file order."""

    n_lines: int
    first: np.ndarray       # (n_lines,) uint8: first non-blank byte of each line (10 = blank line)
    first_pos: np.ndarray   # (n_lines,) offset of that byte in `buf`
    buf: np.ndarray         # uint8 code buffer, padded with a newline and _WIN zero bytes
    letter: np.ndarray      # (W,) uint8 letter of each word
    line: np.ndarray        # (W,) line of each word
    value: np.ndarray       # (W,) float value, as float(text) gives it


def _skip(buf: np.ndarray, pos: np.ndarray, blank: np.ndarray) -> np.ndarray:
    """Move each position past blanks. Blank runs in G-code are short, so stepping the few
    positions that sit on a blank beats a pass over the whole buffer."""
    pos = pos.copy()
    on = np.flatnonzero(blank[buf[pos]])
    for _ in range(32):
        if not len(on):
            return pos
        pos[on] += 1
        on = on[blank[buf[pos[on]]]]
    solid = np.flatnonzero(~blank[buf])          # long runs: one pass over the buffer instead
    pos[on] = solid[np.searchsorted(solid, pos[on])]
    return pos


@lru_cache(maxsize=None)
def _weights(length: int, dot_col: int) -> tuple[np.ndarray, float]:
    """Place values of the characters of a number of this shape (0 for the dot), and the
    power of ten its mantissa is divided by."""
    cols = [j for j in range(length) if j != dot_col]
    weight = np.zeros(length)
    weight[cols] = _POW10[np.arange(len(cols))[::-1]]
    frac = length - dot_col - 1 if dot_col < length else 0
    return weight, float(_POW10[frac])


def scan(code: str) -> Scan | None:
    """Words of `code` (comment-free, upper-cased) the way core.gcode's per-line regex finds
    them: a letter, blanks, an optional sign and `digits[.digits]` or `.digits`.

    Returns None for text this scanner does not model (non-ASCII, control characters); the
    caller then parses line by line.
    """
    if not code.isascii():
        return None
    raw = code.encode("ascii")
    n_bytes = len(raw)
    buf = np.frombuffer(raw + b"\n" + b"\0" * _WIN, np.uint8)
    body = buf[:n_bytes]
    if np.any((body < _SP) & (body != _NL) & (body != _TAB) & (body != _CR)):
        return None
    blank = np.zeros(256, bool)
    blank[[_SP, _TAB, _CR]] = True
    nl_pos = np.flatnonzero(buf == _NL)
    n_lines = len(nl_pos)                       # the padding newline ends the last line
    line_start = np.empty(n_lines, np.int64)
    line_start[0] = 0
    line_start[1:] = nl_pos[:-1] + 1
    first_pos = _skip(buf, line_start, blank)
    first = buf[first_pos]

    # Numbers: runs of digits and dots ("tokens"); a word's number is the token right after
    # its letter (and blanks and sign), cut at a second dot as the regex would.
    digit = (buf - 48) < 10                      # uint8 arithmetic wraps below "0"
    numch = digit | (buf == _DOT)
    edge = np.flatnonzero(numch[1:] != numch[:-1]) + 1
    if numch[0]:
        edge = np.concatenate([[0], edge])
    end_of = np.zeros(len(buf), np.int32 if len(buf) < 2**31 else np.int64)   # token start -> its end
    end_of[edge[0::2]] = edge[1::2]            # the buffer ends in "\0": every token ends
    dots = np.concatenate([np.flatnonzero(buf == _DOT), [len(buf)] * 2])

    letters = np.flatnonzero((buf >= 65) & (buf <= 90))
    q = _skip(buf, letters + 1, blank)
    c = buf[q]
    sign = (c == _PLUS) | (c == _MINUS)
    s = q + sign
    cs = buf[s]
    ok = ((cs - 48) < 10) | ((cs == _DOT) & ((buf[s + 1] - 48) < 10))
    letters, s, neg = letters[ok], s[ok], (c == _MINUS)[ok]
    end = end_of[s]                             # s always starts a token
    length = end - s
    at = np.searchsorted(dots, s)               # first dot at or after each number
    has_dot = dots[at] < end
    dot_col = np.where(has_dot, dots[at] - s, _WIN)
    simple = (dots[at + 1] >= end) & (length - (dot_col < _WIN) <= _MAX_DIGITS) & (length < _WIN)

    value = np.empty(len(s))
    rows = np.lib.stride_tricks.sliding_window_view(buf, _WIN)
    key = (length * (_WIN + 1) + dot_col).astype(np.uint16)
    key[~simple] = np.iinfo(np.uint16).max
    order = np.argsort(key, kind="stable")       # radix sort on 16-bit keys
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    for a, b in zip([0, *bounds.tolist()], [*bounds.tolist(), len(order)]):
        grp = order[a:b]
        if not len(grp):
            continue
        L, dc = divmod(int(key[grp[0]]), _WIN + 1)
        if not simple[grp[0]]:
            for w in grp.tolist():              # rare: long numbers, "1.2.3"
                value[w] = float(_NUMBER.match(code, int(s[w])).group(0))
            continue
        # Mantissa as an exact integer (digits times powers of ten; sums stay below 2^53), then
        # one division by an exact power of ten: the correctly rounded float(text).
        weight, scale = _weights(L, dc)
        digits = rows[s[grp], :L].astype(np.float64)
        digits -= 48.0
        value[grp] = (digits @ weight) / scale
    value = np.where(neg, -value, value)
    line = np.searchsorted(nl_pos, letters)
    return Scan(n_lines, first, first_pos, buf, buf[letters], line, value)


def last_words(sc: Scan, letters: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per letter, per line: whether the line has the letter, and the value of its last such
    word (the per-line parser keeps words in a dict, so a repeated letter means the last one)."""
    order = np.argsort(sc.letter, kind="stable")     # radix sort; file order within a letter
    sorted_letters = sc.letter[order]
    out = {}
    for c in letters:
        a, b = np.searchsorted(sorted_letters, [ord(c), ord(c) + 1])
        ln = sc.line[order[a:b]]
        val = sc.value[order[a:b]]
        has = np.zeros(sc.n_lines, bool)
        got = np.zeros(sc.n_lines)
        if len(ln):
            keep = np.ones(len(ln), bool)
            keep[:-1] = ln[1:] != ln[:-1]
            has[ln[keep]] = True
            got[ln[keep]] = val[keep]
        out[c] = (has, got)
    return out


def ffill(n: int, events: np.ndarray, values: np.ndarray, start) -> np.ndarray:
    """Value in force after each line: `values[i]` where `events[i]`, else the previous one."""
    idx = np.where(events, np.arange(1, n + 1), 0)
    np.maximum.accumulate(idx, out=idx)
    table = np.empty(n + 1, dtype=np.result_type(values, np.asarray(start)))
    table[0] = start
    table[1:] = values
    return table[idx]


def accumulate(n: int, sets: np.ndarray, incs: np.ndarray, values: np.ndarray, start: float) -> np.ndarray:
    """A register after each line, where lines either set it (`sets`) or add to it (`incs`).

    Additions run in file order from the last set, one after another as the per-line parser
    does, so the floats agree to the last bit (a plain cumsum difference would not).
    """
    ev = np.flatnonzero(sets | incs)
    out_ev = values[ev].astype(float)
    reset = sets[ev]
    inc_at = np.flatnonzero(~reset)
    if len(inc_at):
        starts = np.flatnonzero(reset)
        group = np.searchsorted(starts, inc_at, side="right")   # 0 = before the first set
        bounds = np.concatenate([[0], starts, [len(ev)]])
        for g in np.unique(group):
            a, b = int(bounds[g]), int(bounds[g + 1])
            if g == 0:
                out_ev[a:b] = np.cumsum(np.concatenate([[start], out_ev[a:b]]))[1:]
            else:
                out_ev[a:b] = np.cumsum(out_ev[a:b])
    mask = np.zeros(n, bool)
    mask[ev] = True
    full = np.zeros(n)
    full[ev] = out_ev
    return ffill(n, mask, full, start)
