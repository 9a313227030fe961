"""Travels the writer adds itself: to a reordered path's start, or back onto the source's track.

Retraction is done the way the file does it, with settings inferred from the file (length and
speed of its retract and unretract moves, firmware G10/G11, Z-hop height, travel feed and the
shortest travel it retracts for), so a reordered layer strings and oozes like the slicer's own.
Travels rise over raised beads that are within reach of the nozzle, cone included.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .gcode import FW_RETRACT, MOVE, Program, fmt
from .interference import surface_height
from .spatial import PointGrid, sample_segments


@dataclass(frozen=True)
class Retraction:
    length: float = 0.0        # mm of filament per retraction; 0: the file does not retract
    speed: float = 2100.0      # mm/min of the retract move
    restart: float = 0.0       # mm of filament per unretract
    restart_speed: float = 2100.0
    min_travel: float = 2.0    # mm: shorter travels are not retracted
    travel_f: float = 9000.0   # mm/min
    hop: float = 0.0           # mm of Z lift the file uses on retracted travels
    firmware: bool = False     # G10/G11




def infer(program: Program) -> Retraction:
    """Retraction as the file does it, kept with the program: a live stream sets
    hints["retraction"] from the job so far, since one layer alone may not retract at all."""
    r = program.hints.get("retraction")
    if r is None:
        r = program.hints["retraction"] = _infer(program)
    return r


def _infer(program: Program) -> Retraction:
    p0, p1 = program.start_xyz, program.xyz
    moved = np.linalg.norm(p1[:, :2] - p0[:, :2], axis=1) > 1e-9
    move = (program.kind == MOVE) & ~program.unsafe
    e_only = move & ~moved & program.has_e
    ret = np.nonzero(e_only & (program.de < -1e-6))[0]
    unret = np.nonzero(e_only & (program.de > 1e-6))[0]
    fw = bool((program.kind == FW_RETRACT).any())
    trav = np.nonzero(move & moved & (program.de <= 1e-9))[0]
    travel_f = float(np.median(program.f[trav])) if len(trav) else 9000.0
    length = float(np.median(-program.de[ret])) if len(ret) else 0.0
    speed = float(np.median(program.f[ret])) if len(ret) else 2100.0
    restart = float(np.median(program.de[unret])) if len(unret) else length
    restart_speed = float(np.median(program.f[unret])) if len(unret) else speed
    # Which travels ran retracted: the last E event before them was a retraction.
    events = np.nonzero(e_only | (program.kind == FW_RETRACT) | (program.de > 1e-9))[0]
    hop, min_travel = 0.0, float(program.hints.get("retract_before_travel", 0.0) or 0.0)
    if len(trav) and len(events):
        k = np.searchsorted(events, trav) - 1
        ok = k >= 0
        last = events[np.maximum(k, 0)]
        retracted = ok & ((program.de[last] < -1e-6) | (program.kind[last] == FW_RETRACT))
        ln = np.linalg.norm(p1[trav, :2] - p0[trav, :2], axis=1)
        if not min_travel and retracted.any():
            min_travel = float(ln[retracted].min()) * 0.999
        # Z-hop: retracted travels above the Z of the extrusions before and after them (a
        # layer change is above the one before only).
        ext = np.nonzero(program.extruding)[0]
        if len(ext) and retracted.any():
            tr = trav[retracted]
            j = np.searchsorted(ext, tr) - 1
            good = (j >= 0) & (j + 1 < len(ext))
            tr, j = tr[good], j[good]
            dz = np.minimum(p0[tr, 2] - p1[ext[j], 2], p0[tr, 2] - p1[ext[j + 1], 2])
            lifted = dz[(dz > 1e-3) & (dz < 5.0)]
            if len(lifted) > 0.5 * max(1, len(dz)):
                hop = float(np.median(lifted))
    return Retraction(length, speed, restart, restart_speed, min_travel or 2.0, travel_f, hop, fw)


class Beads:
    """Raised beads a travel must clear: dense samples with their top Z and print position."""

    def __init__(self, xy: np.ndarray, top: np.ndarray, pos: np.ndarray, params, rise: float) -> None:
        self.params = params
        cot = 1.0 / math.tan(math.radians(params.alpha_deg))
        self.reach = (params.tau + params.w) / 2.0 + max(0.0, rise) * cot + params.w / 4
        self.top = np.asarray(top, float)
        self.pos = np.asarray(pos, np.int64)
        self.grid = PointGrid(xy, self.top, self.reach, rank=self.pos) if len(self.top) else None

    @classmethod
    def from_paths(cls, ps, pos_of_path: np.ndarray, params) -> "Beads":
        """The raised beads of a PathSet, sampled every w/2, each tagged with its path's plan
        position (beads of paths printed later do not exist yet for a travel)."""
        pts, top, path = ps.raised_samples(params.w / 2)
        rise = float(ps.delta.max()) if len(ps.delta) and len(pts) else 0.0
        return cls(pts, top, pos_of_path[path], params, rise)

    def need(self, starts: np.ndarray, ends: np.ndarray, before: np.ndarray | int) -> np.ndarray:
        """Lowest tip Z at which travels starts[i] -> ends[i] touch none of the beads printed
        before plan position before[i] (-inf where none is in reach); no clearance added."""
        out = np.full(len(starts), -np.inf)
        if self.grid is None or len(starts) == 0:
            return out
        pts, seg = sample_segments(np.asarray(starts, float), np.asarray(ends, float), self.params.w / 2)
        before = np.broadcast_to(np.asarray(before), (len(starts),))
        qi, bi, d = self.grid.within(pts, self.reach, below=before[seg])
        if len(qi) == 0:
            return out
        p = self.params
        z = self.top[bi] - surface_height(d, p.w, p.tau, p.alpha_deg)
        np.maximum.at(out, seg[qi], z)
        return out


# A travel may pass this close (mm) above what it must clear without being lifted: far below
# the checker's tolerance, and it saves two slow Z moves per short hop.
SKIM = 0.005


def lift_to(base_z: float, need_z: float, clearance: float) -> float:
    """Tip Z for a travel that would run at base_z: unchanged when nothing in reach is higher
    (within SKIM), else the clearance above what is."""
    if not math.isfinite(need_z) or need_z <= base_z + SKIM:
        return base_z
    return max(base_z, need_z + clearance)


def travel_lines(src_xyz: tuple, dst_xyz: tuple, need_z: float, rel_e: bool, e_abs: float | None,
                 r: Retraction, cur_f: float, floor_z: float = -math.inf,
                 clearance: float = 0.0) -> tuple[list[str], float]:
    """G-code for a travel from src_xyz to dst_xyz (tip Z) that clears need_z (Beads.need) by
    `clearance` when it must rise at all, never runs below floor_z (the layer's flat beads), and
    is retracted when the file would retract for that distance. A travel with nothing to clear
    is one straight move, Z included: Z-only moves are the slowest a printer makes. Returns
    the lines and the feed rate in force after them. In absolute E mode e_abs is the printer's
    E count, which the travel leaves unchanged (retract and unretract cancel)."""
    out: list[str] = []
    dist = math.hypot(dst_xyz[0] - src_xyz[0], dst_xyz[1] - src_xyz[1])
    f = cur_f
    retract = dist >= r.min_travel and (r.firmware or r.length > 0)
    if retract:
        f = _e_move(out, r.firmware, "G10", rel_e, -r.length, e_abs - r.length, r.speed, f)
    z = src_xyz[2]
    lo0, lo1 = max(z, floor_z), max(dst_xyz[2], floor_z)
    hop = retract and r.hop > 0
    straight = not hop and dist > 1e-6 and lift_to(min(lo0, lo1), need_z, clearance) <= min(lo0, lo1)
    if straight:
        up = lo0
    else:
        up = lift_to(max(lo0, lo1), need_z, clearance)
        if hop:
            up = max(up, z + r.hop)
    if up > z + 5e-4:
        out.append(f"G1 Z{fmt(up, 3)}")
        z = up
    if dist > 1e-6:
        zw = ""
        if straight and abs(lo1 - z) > 5e-4:
            zw = f" Z{fmt(lo1, 3)}"
            z = lo1
        out.append(f"G1 X{fmt(dst_xyz[0], 3)} Y{fmt(dst_xyz[1], 3)}{zw} F{fmt(r.travel_f, 1)}")
        f = r.travel_f
    if abs(z - dst_xyz[2]) > 5e-4:
        out.append(f"G1 Z{fmt(dst_xyz[2], 3)}")
    if retract:
        # In absolute mode, go back to e_abs itself: unretracting by the file's restart amount
        # would drift the count.
        f = _e_move(out, r.firmware, "G11", rel_e, r.restart, e_abs, r.restart_speed, f)
    return out, f


def _e_move(out: list[str], firmware: bool, fw_cmd: str, rel_e: bool, rel_amount: float,
            abs_value: float, speed: float, f: float) -> float:
    """A retraction or its undo, the way the file does them; returns the feed rate after it."""
    if firmware:
        out.append(fw_cmd)
        return f
    out.append(f"G1 E{fmt(rel_amount if rel_e else abs_value, 5)} F{fmt(speed, 1)}")
    return speed
