"""Passes over a written layer's text that merge or drop the retraction moves the writer's
own travels leave next to each other (core.emit writes them one travel at a time)."""
from __future__ import annotations

import re


_Z_ONLY = re.compile(r"^G1 Z([-+]?(?:\d+\.?\d*|\.\d+))$")
_E_BARE = re.compile(r"^G1 (E[-+]?(?:\d+\.?\d*|\.\d+)(?: F(?:\d+\.?\d*|\.\d+))?)$")


def overlap_z_and_e(out: list[str], z_moves: list[int]) -> list[str]:
    """A retraction next to a Z move the writer added (the lift of a travel, or the return to
    the layer's Z before an unretract): one move for both. The Z move is the slow one and the
    filament's takes no longer, so the pair costs what the Z move alone does."""
    merged: dict[int, str] = {}
    gone: set[int] = set()
    for k in z_moves:
        z = _Z_ONLY.match(out[k].rstrip("\r"))
        if z is None or k in gone:
            continue
        for j in (k - 1, k + 1):     # the retraction before the lift, or the unretract after
            if 0 <= j < len(out) and j not in gone and j not in merged:
                e = _E_BARE.match(out[j].rstrip("\r"))
                if e is not None:
                    cr = "\r" if out[k].endswith("\r") else ""
                    merged[min(j, k)] = f"{out[k].rstrip(chr(13))} {e.group(1)}{cr}"
                    gone.add(max(j, k))
                    break
    if not merged:
        return out
    return [merged.get(k, line) for k, line in enumerate(out) if k not in gone]


_E_ONLY = re.compile(r"^G1\s+E\s*([-+]?(?:\d+\.?\d*|\.\d+))(?:\s+F\s*(\d+\.?\d*|\.\d+))?\s*(?:;.*)?$", re.I)
_IDLE = re.compile(r"^\s*(?:;.*)?$|^G1\s+F\s*[\d.]+\s*(?:;.*)?$|^M(?:73|117)\b", re.I)


# Only lines that begin "G1 E" or "G11" (any case) can be an unretract.
_E_HEADS = ("G1 E", "G11")


def lines_starting(out: list[str], heads: tuple[str, ...]) -> list[int]:
    """Indices of the lines whose upper-cased start is one of `heads`, in order: str.find on
    the joined, upper-cased text (in C) instead of a Python test per line; the few matches
    are counted back to their lines."""
    text = "\n" + "\n".join(out).upper()
    found = []
    for head in heads:
        key, line, at = "\n" + head, 0, 0
        k = text.find(key)
        while k >= 0:
            line += text.count("\n", at, k)
            at = k
            found.append(line)
            k = text.find(key, k + 1)
    return sorted(found) if len(heads) > 1 else found


def drop_idle_unretracts(out: list[str]) -> list[str]:
    """An unretract followed, with nothing moving in between, by a retraction of the same
    length (a source span's end, then the writer's travel to a reordered path) is no motion at
    all: both go, the filament stays retracted. Relative E only (the caller checks)."""
    drop: dict[int, str | None] = {}
    n = len(out)
    for i in lines_starting(out, _E_HEADS):
        line = out[i].rstrip("\r")
        m = _E_ONLY.match(line)
        fw = line.strip().upper() == "G11"
        if not fw and (m is None or float(m.group(1)) <= 0):
            continue
        j = i + 1
        while j < n and _IDLE.match(out[j].rstrip("\r")):
            j += 1
        if j >= n:
            continue
        nxt = out[j].rstrip("\r")
        if fw:
            if nxt.strip().upper() == "G10":
                drop[i], drop[j] = None, None
            continue
        r = _E_ONLY.match(nxt)
        if r is not None and abs(float(r.group(1)) + float(m.group(1))) < 1e-6:
            drop[i] = None
            # the retraction's feed stays in force for what follows
            drop[j] = f"G1 F{r.group(2)}" + ("\r" if out[j].endswith("\r") else "") if r.group(2) else None
    if not drop:
        return out
    # Rebuilt around the few lines that change.
    res: list[str] = []
    at = 0
    for k in sorted(drop):
        res.extend(out[at:k])
        if drop[k] is not None:
            res.append(drop[k])
        at = k + 1
    res.extend(out[at:])
    return res
