"""Nozzle interference: the geometry shared by the ordering and the checker.

The nozzle is a flat disc of radius tau/2 at the tip plus a cone of side angle alpha above it
(alpha from the horizontal, so the cone's surface rises tan(alpha) per mm outside the disc). A
printed bead is a strip of width w whose top is at the height it was laid at. The nozzle at tip
height z_t ploughs a bead when the bead's top, at its point nearest the tip, is higher than the
nozzle's lower surface above the bead's near edge:

    z_bead - (z_t + max(0, max(0, d - w/2) - tau/2) * tan(alpha)) > tolerance

with d the XY distance from the tip to the bead's centre line. Measuring at the bead's nearest
point (not every point of it) keeps the unavoidable tilt of a flat nozzle on a slope, which no
order can change, out of the count: what is left is the one thing ordering controls, a lower
bead laid next to an earlier, higher one. Two paths can interfere only closer than
eps = (tau + w)/2 + dh * cot(alpha) (paper, section 4.1; dh = h conservatively).

`check_program` replays a whole file in print order and counts ploughs (extrusion samples) and
drags (travel samples) per 10k samples. Beads are compared within a layer only: a layer's
vertices move by at most h/2, so a bead of the layer below is never above this layer's tip.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .spatial import SegmentGrid, ranges


def eps(w: float, tau: float, alpha_deg: float, dh: float) -> float:
    """Distance under which two paths interfere (paper, section 4.1)."""
    return (tau + w) / 2.0 + dh / math.tan(math.radians(alpha_deg))


def surface_height(d: np.ndarray, w: float, tau: float, alpha_deg: float) -> np.ndarray:
    """Height of the nozzle's lower surface above the tip over a bead whose centre line is at
    XY distance d (the bead's near edge is w/2 closer)."""
    r = np.maximum(0.0, np.asarray(d, float) - w / 2.0)
    return np.maximum(0.0, r - tau / 2.0) * math.tan(math.radians(alpha_deg))


def closest_pairs(q: np.ndarray, sa: np.ndarray, sb: np.ndarray, radius: float, step: float = 0.0,
                  skip: tuple[np.ndarray, np.ndarray] | None = None,
                  only: tuple[np.ndarray, np.ndarray] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every (query, segment) pair whose XY distance is <= radius.

    q (Q,2) points; segments sa[i] -> sb[i] (S,2). Returns query index, segment index, the
    distance and the parameter t in [0, 1] of the segment's closest point, sorted by query then
    segment. The segments go into a spatial.SegmentGrid (each candidate pair comes up once);
    `step` is accepted for older callers and not needed. skip, only: see SegmentGrid.closest.
    """
    q = np.asarray(q, float).reshape(-1, 2)
    if len(q) == 0 or len(sa) == 0:
        return (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    return SegmentGrid(sa, sb, radius).closest(q, skip=skip, only=only)


def xy_length(d: np.ndarray) -> np.ndarray:
    """np.linalg.norm(d, axis=1) of (n, 2) rows, to the bit (the same two squares and one
    sum), without its cost on strided columns."""
    x, y = d[:, 0], d[:, 1]
    return np.sqrt(x * x + y * y)


def local_nearest(qi: np.ndarray, si: np.ndarray, d: np.ndarray, t: np.ndarray,
                  prev_seg: np.ndarray, next_seg: np.ndarray, in_order: bool = False) -> np.ndarray:
    """Mask of the pairs that are a nearest point of their polyline, not merely of one segment.

    A pair clamped to a segment's end is dropped when the adjoining segment of the same
    polyline is paired with the same query at least as close: the polyline's nearest point is
    on that one, and comparing heights at the clamped end would measure the slope, not the
    neighbour. prev_seg/next_seg give the adjoining segment of each segment (-1: none).
    in_order: the caller vouches that the pairs are sorted by (query, segment), each once, and
    that adjoining segments are numbered along (prev i - 1, next i + 1): the check is skipped.
    """
    keep = np.ones(len(qi), bool)
    if len(qi) == 0:
        return keep
    S = len(prev_seg)
    key = qi.astype(np.int64) * S + si
    at0 = t <= 1e-9
    at1 = t >= 1 - 1e-9
    if in_order or (np.all(key[1:] > key[:-1]) and np.all((prev_seg == np.arange(S) - 1) | (prev_seg < 0)) and
                    np.all((next_seg == np.arange(S) + 1) | (next_seg < 0))):
        # Pairs sorted by (query, segment) and polylines numbered along: the adjoining
        # segment's pair with the same query, if there is one, is the next pair or the last.
        # adj[i]: pair i + 1 is pair i's with the next segment (so pair i's with the previous).
        adj = key[1:] == key[:-1] + 1
        keep[1:] = ~(at0[1:] & adj & (prev_seg[si[1:]] >= 0) & (d[:-1] < d[1:] - 1e-9))
        keep[:-1] &= ~(at1[:-1] & adj & (next_seg[si[:-1]] >= 0) & (d[1:] <= d[:-1] + 1e-9))
        return keep
    o = key.argsort()
    ks = key[o]

    def lookup(other: np.ndarray) -> np.ndarray:
        k2 = qi.astype(np.int64) * S + np.maximum(other, 0)
        j = np.minimum(ks.searchsorted(k2), len(ks) - 1)
        found = (ks[j] == k2) & (other >= 0)
        return np.where(found, d[o[j]], np.inf)

    keep &= ~(at0 & (lookup(prev_seg[si]) < d - 1e-9))
    keep &= ~(at1 & (lookup(next_seg[si]) <= d + 1e-9))
    return keep


# ---- the checker ---------------------------------------------------------------------------

def _moves(program):
    """Extrusion and travel rows of a program, in print order."""
    from .gcode import ARC, MOVE
    p0 = program.start_xyz
    p1 = program.xyz
    moved = xy_length(p1[:, :2] - p0[:, :2]) > 1e-9
    motion = ((program.kind == MOVE) | (program.kind == ARC)) & moved
    ext = motion & (program.de > 1e-9)
    return p0, p1, ext, motion & ~ext


def _samples(a: np.ndarray, b: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mid-points of pieces <= step along moves a -> b: points, move of each, parameter t."""
    ln = xy_length(b[:, :2] - a[:, :2])
    n = np.maximum(1, np.ceil(ln / step).astype(np.int64))
    row = np.arange(len(a)).repeat(n)
    t = (ranges(0, n) + 0.5) / n[row]
    return a[row] + (b - a)[row] * t[:, None], row, t


def check_moves(p0: np.ndarray, p1: np.ndarray, ext: np.ndarray, trav: np.ndarray, w: float,
                tau: float, alpha_deg: float, tol: float, chunk: int = 512, lookback: int = 20000, detail: bool = False,
                drags: bool = True, linear: list | None = None, query: np.ndarray | None = None,
                rise: float | None = None, batch: bool = True, fixed: np.ndarray | None = None,
                floor: float = 0.0, cap: float = np.inf) -> dict:
    """Ploughs and drags of moves p0[i] -> p1[i] ((n,3), rows in print order).

    Queries are processed in chunks of consecutive samples; each chunk is compared with the
    earlier beads whose top is above the chunk's lowest tip (lower beads can never be ploughed),
    which keeps the whole-file replay to a few vectorised queries; the counts, and the deepest
    pair among beads rising more than tol over the move's lowest tip (plough_max, drag_max),
    do not depend on the chunk size. Only the last `lookback` extrusion moves before a chunk
    are looked at: layers go up, so older beads are lower.
    drags=False skips the travel samples (travels then only separate strands). A `linear`
    list receives, per chunk, every extrusion pair compared: (query row, bead row, bead
    parameter, query parameter, distance, query sample). `query` (mask over rows) limits the
    extrusion samples looked at (every extrusion row stays a bead). `rise` fixes the largest
    bead-over-tip height the reach allows for (default: each chunk's own), for a caller that
    will change heights and needs every pair that could ever matter. With `rise`, the samples
    are paired in one batch where that gives the chunked pairs (batch=False: chunk by chunk).
    With detail=True the result also lists every violation as (query row, bead row, depth), and
    in `ploughs_t`/`drags_t` where on its move each one's sample is.
    fixed (mask over rows, with `rise`: rows whose heights will never change, the lift's source
    lines): an extrusion pair whose bead is fixed, along a strand of fixed beads, and at most
    `floor` above the lowest point of the query's move is left out of the pairs (and of
    `linear`): its depth can never exceed floor, as the bead stays and tips only rise. A fixed
    neighbour's pair at their shared end, no longer behind it in local_nearest, may come in
    instead: it is no higher, so it never exceeds floor either. The counts are then those of
    the pairs left.
    """
    res = {"ext_samples": 0, "travel_samples": 0, "ploughs": 0, "drags": 0, "plough_max": 0.0,
           "drag_max": 0.0}
    if not ext.any():
        return res
    beads = _Strands(p0, p1, ext, trav, w, tau, alpha_deg)
    ei = beads.ei
    qe = ei if query is None else ei[np.asarray(query, bool)[ei]]
    bead_hi = use = None
    if rise is not None and fixed is not None:
        bead_hi, use = beads.settle_bounds(qe, fixed, cap, floor)
    # With the reach fixed, one grid over every bead serves all the chunks.
    whole = None if rise is None else SegmentGrid(p0[ei, :2], p1[ei, :2], beads.reach(rise), use=use)
    passes = (("ext", qe), ("travel", trav.nonzero()[0])) if drags else (("ext", qe),)
    for name, rows in passes:
        if len(rows) == 0:
            continue
        s = beads.samples(rows, own=name == "ext")
        res[f"{name}_samples"] = int(len(s.q))
        level = bead_hi if name == "ext" else None
        if batch and whole is not None and len(ei) <= lookback and beads.btop.min() > s.q[:, 2].max() + tol:
            # Every bead is above every tip less tol (the lift's settle): all the samples at once.
            pairs = [beads.settle_pairs(s, whole, rise, level, floor)]
        else:
            pairs = beads.chunk_pairs(s, whole, rise, level, floor, tol, chunk, lookback)
        key = "ploughs" if name == "ext" else "drags"
        for c0, c1, qi, si, d, ts in pairs:
            beads.score(res, key, s, c0, c1, qi, si, d, ts, tol, linear, detail)
    return res


@dataclass
class _Samples:
    """Tips every step along some moves, as the checker replays them."""

    rows: np.ndarray                # the moves (rows of p0/p1)
    q: np.ndarray                   # (n, 3) the tips
    row_of: np.ndarray              # each tip's move, as an index into rows
    tq: np.ndarray                  # where on its move each tip is (0 .. 1)
    q_low: np.ndarray               # the lowest point of each tip's move
    line_of: np.ndarray             # rows[row_of]
    qseg_of: np.ndarray | None      # extrusion tips: the tip's own segment, as a bead
    arc_of: np.ndarray | None       # and how far along its strand the tip is (mm)


class _Strands:
    """The extrusion moves as beads along strands (runs not broken by a travel), numbered in
    print order, with what a replay asks of them: samples, candidate pairs and their scores."""

    def __init__(self, p0: np.ndarray, p1: np.ndarray, ext: np.ndarray, trav: np.ndarray, w: float,
                 tau: float, alpha_deg: float) -> None:
        self.p0, self.p1, self.w, self.tau, self.alpha_deg = p0, p1, w, tau, alpha_deg
        self.step = w / 2.0
        self.ei = ei = ext.nonzero()[0]
        self.path = trav.cumsum()[ei]             # the strand of each bead
        self.seg_len = xy_length(p1[ei, :2] - p0[ei, :2])
        self.s0 = np.concatenate([[0.0], self.seg_len.cumsum()[:-1]])
        self.btop = np.maximum(p0[ei, 2], p1[ei, 2])
        joined = np.concatenate([self.path[1:] == self.path[:-1], [False]])
        idx = np.arange(len(ei))
        self.next_seg = np.where(joined, idx + 1, -1)
        self.prev_seg = np.where(np.concatenate([[False], joined[:-1]]), idx - 1, -1)
        self.own_window = eps(w, tau, alpha_deg, 0.0)
        self.cot = 1.0 / math.tan(math.radians(alpha_deg))

    def reach(self, rise: float) -> float:
        """How far a tip can be from a bead rising `rise` over it and still touch it.

        A pair at a bead's end is measured from the end to its foot on the query's move, which
        lies within half a sample step of the sample that names it: samples are paired that
        much farther than the nozzle's reach, or such a pair is found or not by where the
        samples fall (and, chunk by chunk, by each chunk's reach)."""
        return (self.tau + self.w) / 2.0 + rise * self.cot + self.step / 2.0 + 1e-6

    def settle_bounds(self, qe: np.ndarray, fixed: np.ndarray, cap: float, floor: float) -> tuple:
        """(highest top per bead, mask of the beads worth a grid) for the lift's pairing.

        A fixed bead whose strand neighbours are fixed too: leaving its pairs out changes the
        local-nearest verdict only of its neighbours' pairs at the shared end (fixed beads, no
        higher there), never of a pair on a bead that can move."""
        p0, p1, prev_seg, next_seg = self.p0, self.p1, self.prev_seg, self.next_seg
        fx = np.asarray(fixed, bool)[self.ei]
        pure = fx & ((prev_seg < 0) | fx[np.maximum(prev_seg, 0)]) & ((next_seg < 0) | fx[np.maximum(next_seg, 0)])
        bead_hi = np.where(pure, self.btop, np.maximum(self.btop, cap))
        use = None
        if len(qe):
            # Such a bead no higher than that over the lowest tip has no pair with any sample:
            # it need not be in the grid at all.
            use = bead_hi - np.minimum(p0[qe, 2], p1[qe, 2]).min() > floor - 1e-9
        return bead_hi, use

    def samples(self, rows: np.ndarray, own: bool) -> _Samples:
        """The tips along moves `rows`; own: extrusions, whose own strand is not an earlier bead."""
        p0, p1 = self.p0, self.p1
        q, row_of, tq = _samples(p0[rows], p1[rows], self.step)
        # The lowest tip each sample's move reaches: a bead end is measured at its foot on the
        # move, which can lie below the sample itself on a sloped move.
        q_low = np.minimum(p0[rows, 2], p1[rows, 2])[row_of]
        line_of = rows[row_of]
        qseg_of = arc_of = None
        if own:
            # Each sample's own segment as a bead, and where along its strand the sample is:
            # once per sample, not once per pair.
            qseg_of = self.ei.searchsorted(line_of)
            arc_of = self.s0[qseg_of] + self.seg_len[qseg_of] * tq
        return _Samples(rows, q, row_of, tq, q_low, line_of, qseg_of, arc_of)

    def settle_pairs(self, s: _Samples, whole: SegmentGrid, rise: float, level: np.ndarray | None,
                     floor: float) -> tuple:
        """(0, n, query, bead, distance, t): the pairs of all the samples at once, each held to
        the beads its chunk would see: the same pairs as chunk_pairs, not a pass a chunk."""
        # A pair counts only on a bead printed before its sample, and local_nearest looks at the
        # next bead along: the first bead at or after the sample (its own segment) is the last
        # one wanted, as in every chunk (no later pair decides a verdict).
        own = s.qseg_of if s.qseg_of is not None else self.ei.searchsorted(s.line_of)
        below = own + 1
        if s.qseg_of is not None:
            # The sample's own strand less than own_window behind it (most of its pairs) is not
            # looked at: the one-bead test in score drops every pair there, and a pair one of
            # those hides in local_nearest is at their shared vertex, within the window too.
            back = self.s0.searchsorted(s.arc_of - self.own_window + 1e-6, "right")
            below = np.minimum(below, np.maximum(back, self.path.searchsorted(self.path[own])))
        qi, si, d, ts = whole.closest(s.q[:, :2], self.reach(rise),
                                      level=(s.q_low, None, level, floor - 1e-9) if level is not None else None,
                                      below=below)
        return 0, len(s.q), qi, si, d, ts

    def chunk_pairs(self, s: _Samples, whole: SegmentGrid | None, rise: float | None, level: np.ndarray | None,
                    floor: float, tol: float, chunk: int, lookback: int):
        """(c0, c1, query, bead, distance, t) of the pairs of samples [c0, c1), chunk by chunk,
        each against the earlier beads its tips could be under."""
        p0, p1, ei, btop = self.p0, self.p1, self.ei, self.btop
        q, q_low, line_of = s.q, s.q_low, s.line_of
        slo = np.minimum(p0[ei, :2], p1[ei, :2])
        shi = np.maximum(p0[ei, :2], p1[ei, :2])
        for c_start in range(0, len(q), chunk):
            c0, c1 = c_start, min(len(q), c_start + chunk)
            hi = int(ei.searchsorted(line_of[c1 - 1]))
            lo = max(0, int(ei.searchsorted(line_of[c0])) - lookback)
            while True:
                # Queries printed before every candidate bead cannot plough one: drop them (a
                # chunk across a layer change), and the beads their low tips let in.
                zmin = q_low[c0:c1].min()
                # (Less a hair: a depth a rounding over tol must find its bead here.)
                cand = lo + (btop[lo:hi] > zmin + tol - 1e-9).nonzero()[0]
                if len(cand) == 0:
                    break
                skip = int(line_of[c0:c1].searchsorted(ei[cand[0]], "right"))
                if skip == 0:
                    break
                c0 += skip
                if c0 >= c1:
                    cand = cand[:0]
                    break
            if len(cand) == 0:
                continue
            # A candidate's neighbours along its strand, however low, let local_nearest see
            # where the strand's nearest point really is (else the count depends on chunking).
            nb = np.concatenate([self.prev_seg[cand], self.next_seg[cand]])
            # (The last sample's own segment too: next to its sample's nearest point on the
            # strand, an earlier bead's clamped end is that segment's, not a neighbour's.)
            nb = nb[(nb >= 0) & (nb <= hi) & (nb < len(ei))]
            cand = np.union1d(cand, nb)
            cq = q[c0:c1]
            reach = self.reach(min(float(btop[cand].max() - zmin), 2.0) if rise is None else rise)
            # Beads whose box is beyond reach of the chunk's box have no pairs: leave them out
            # before the grid is built (the lookback holds thousands of rows).
            qlo = cq[:, :2].min(axis=0) - reach
            qhi = cq[:, :2].max(axis=0) + reach
            cand = cand[(slo[cand] <= qhi).all(axis=1) & (shi[cand] >= qlo).all(axis=1)]
            if len(cand) == 0:
                continue
            if whole is not None:
                mask = np.zeros(len(ei), bool)
                mask[cand] = True
                qi, si, d, ts = whole.closest(cq[:, :2], reach, segs=mask,
                                              level=(q_low[c0:c1], None, level, floor - 1e-9) if level is not None
                                              else None)
            else:
                qi, ci, d, ts = closest_pairs(cq[:, :2], p0[ei[cand], :2], p1[ei[cand], :2], reach, self.step)
                si = cand[ci]
            yield c0, c1, qi, si, d, ts

    def score(self, res: dict, key: str, s: _Samples, c0: int, c1: int, qi: np.ndarray, si: np.ndarray,
              d: np.ndarray, ts: np.ndarray, tol: float, linear: list | None, detail: bool) -> None:
        """Add to res the verdicts of the candidate pairs of samples [c0, c1)."""
        p0, p1, ei, prev_seg, next_seg = self.p0, self.p1, self.ei, self.prev_seg, self.next_seg
        w, tau, alpha_deg, step = self.w, self.tau, self.alpha_deg, self.step
        rows, row_of, tq = s.rows, s.row_of, s.tq
        cq = s.q[c0:c1]
        cl = s.line_of[c0:c1]
        keep = ei[si] < cl[qi]
        # Pairs come sorted by (query, bead) from the grid (the candidates are sorted), and a
        # strand's beads are numbered along it.
        keep &= local_nearest(qi, si, d, ts, prev_seg, next_seg, in_order=True)
        if s.qseg_of is not None:
            # The strand being laid and what it just laid are one bead, not an earlier one.
            qseg = s.qseg_of[c0 + qi]
            arc_q = s.arc_of[c0 + qi]
            arc_b = self.s0[si] + self.seg_len[si] * ts
            keep &= ~((self.path[si] == self.path[qseg]) & (arc_q - arc_b < self.own_window))
        keep = keep.nonzero()[0]
        qi, si, d, ts = qi[keep], si[keep], d[keep], ts[keep]
        zb = p0[ei[si], 2] + (p1[ei[si], 2] - p0[ei[si], 2]) * ts
        zt = cq[qi, 2].copy()
        uq = tq[c0 + qi].copy()             # where on the query's move its tip is
        # A bead's end seen obliquely: measure where the end is nearest to this move (the move's
        # own slope is not a plough), at the one sample nearest that foot.
        end = ((ts <= 1e-9) & (prev_seg[si] < 0)) | ((ts >= 1 - 1e-9) & (next_seg[si] < 0))
        if end.any():
            qe = end.nonzero()[0]
            r = rows[row_of[c0 + qi[qe]]]
            a, b = p0[r], p1[r]
            qpt = np.where((ts[qe] <= 1e-9)[:, None], p0[ei[si[qe]], :2], p1[ei[si[qe]], :2])
            ab = b[:, :2] - a[:, :2]
            l2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
            u = np.minimum(np.maximum(np.einsum("ij,ij->i", qpt - a[:, :2], ab) / l2, 0.0), 1.0)
            n_on = np.maximum(1, np.ceil(np.sqrt(l2) / step))
            mine = np.abs(u - tq[c0 + qi[qe]]) <= 0.5 / n_on + 1e-9
            if s.qseg_of is not None:
                # The foot must be this strand's nearest point, not a clamped joint.
                qr = ei.searchsorted(r)          # the query's own segment, as a bead
                mine &= ~((u >= 1 - 1e-9) & (next_seg[qr] >= 0)) & ~((u <= 1e-9) & (prev_seg[qr] >= 0))
            d[qe] = xy_length(a[:, :2] + ab * u[:, None] - qpt)
            zt[qe] = a[:, 2] + (b[:, 2] - a[:, 2]) * u
            uq[qe] = u
            drop = np.zeros(len(qi), bool)
            drop[qe[~mine]] = True
            kept = (~drop).nonzero()[0]
            qi, si, d, zb, zt = qi[kept], si[kept], d[kept], zb[kept], zt[kept]
            ts, uq = ts[kept], uq[kept]
        depth = zb - (zt + surface_height(d, w, tau, alpha_deg))
        if linear is not None and s.qseg_of is not None:
            # Every pair as it depends on heights: depth = zb(ts) - zt(uq) - surface(d), both
            # linear in the two ends' Z (for a lift that iterates without replaying).
            linear.append((rows[row_of[c0 + qi]], ei[si], ts, uq, d, c0 + qi))
        if detail:
            badp = depth > tol
            res.setdefault(f"{key}_pairs", []).extend(zip(rows[row_of[c0 + qi[badp]]].tolist(),
                                                   ei[si[badp]].tolist(), depth[badp].tolist()))
            # Where on its move each violating sample is (0: the move's start, 1: its end).
            res.setdefault(f"{key}_t", []).extend(tq[c0 + qi[badp]].tolist())
        worst = np.full(len(cq), -np.inf)
        if len(qi):
            # The pairs come sorted by query: the deepest of each run.
            head = np.concatenate([[0], (qi[1:] != qi[:-1]).nonzero()[0] + 1])
            worst[qi[head]] = np.maximum.reduceat(depth, head)
        res[key] += int((worst > tol).sum())
        # The deepest among the beads rising more than tol over the move's lowest tip: every
        # chunking compares those (which lower pairs a chunk looks at depends on its beads).
        elig = (self.btop[si] > s.q_low[c0 + qi] + tol - 1e-9).nonzero()[0]
        if len(elig):
            res[f"{key[:-1]}_max"] = max(res[f"{key[:-1]}_max"], float(depth[elig].max()))


def check_program(program, params, tol: float) -> dict:
    """Replay a program in print order: ploughs (extrusion samples whose tip is more than `tol`
    below an earlier bead in reach) and drags (the same for travel samples), with rates per 10k
    samples. `params` gives w, tau and alpha_deg (an antialias.Params)."""
    p0, p1, ext, trav = _moves(program)
    ok = ~program.unsafe
    r = check_moves(p0, p1, ext & ok, trav & ok, params.w, params.tau, params.alpha_deg, tol)
    r["plough_max"] = max(0.0, r["plough_max"])
    r["drag_max"] = max(0.0, r["drag_max"])
    r["ploughs_per_10k"] = 1e4 * r["ploughs"] / max(1, r["ext_samples"])
    r["drags_per_10k"] = 1e4 * r["drags"] / max(1, r["travel_samples"])
    r["tolerance"] = float(tol)
    return r
