"""Distance from the model's surface to the printed surface, sampled on the mesh.

Samples are area-uniform on the mesh (seeded), each with its face's outward normal and slope
(angle from horizontal, 0 = flat top, 90 = wall).

Which samples a top-surface model can judge: the printed height field says, at each XY, how
high the topmost bead is. It describes the model's surface only where that surface is the
topmost one at its XY. So a sample counts when it is *visible from above*: a vertical ray
going up from it (started a hair outside along the normal) leaves the mesh without meeting
another surface. That excludes every down-facing sample (there is always material above an
underside), top-facing surfaces hidden under an overhang (a chin, the floor inside a cup
under its handle), and the bottom. Walls pass the test; they are judged by the normal
distance only, since a vertical distance means nothing on a wall.

Per sample:
- vertical error = z of the printed top at the sample's XY - z of the sample (signed:
  positive = too much material). Defined for visible top-facing samples up to 45 degrees
  (steeper, a bead edge half a width off the model reads as w/2 tan(slope) vertically and
  the normal error is the meaningful one) whose XY a bead covers; an uncovered XY (the print's edge falls short of the model's) is reported as lost
  coverage, not as an error.
- normal error = signed distance along the outward normal from the sample to the printed
  surface (where the height field crosses the normal line nearest to the sample), within
  +-`reach` mm; further counts as +-`reach`. Defined for every visible sample, walls included.

Bands: slope 0-5, 5-15, 15-30, 30-45 degrees and "top" (every visible top-facing sample), each
with vertical and normal statistics; "mesh" is every visible sample, walls included (its
vertical statistics cover only its part up to 45 degrees; `coverage` says how much).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .surface import EMPTY, HeightField

BANDS: tuple[tuple[str, float, float], ...] = (
    ("0-5", 0.0, 5.0),
    ("5-15", 5.0, 15.0),
    ("15-30", 15.0, 30.0),
    ("30-45", 30.0, 45.0),
)
TOP_MAX_SLOPE = 89.0   # degrees: steeper than this is a wall, not top-facing
VERTICAL_MAX_SLOPE = 45.0  # degrees: steeper, a bead edge w/2 off reads as w/2 tan(slope) vertically
_FLOOR = -1.0          # mm, stand-in height of an uncovered cell for the normal-line search


@dataclass
class Samples:
    points: np.ndarray    # (n,3) mm
    normals: np.ndarray   # (n,3) unit, outward
    slope: np.ndarray     # (n,) degrees from horizontal for top-facing, >90 down-facing
    visible: np.ndarray   # (n,) bool: nothing of the mesh above (see module docstring)
    area: float           # mm^2, total mesh area

    def __len__(self) -> int:
        return len(self.points)

    @property
    def top(self) -> np.ndarray:
        return self.visible & (self.slope < TOP_MAX_SLOPE)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 1,
                   caster=None) -> Samples:
    """n points uniformly by area on the mesh; visibility from above via `caster`
    (core.raycast.Caster over the same mesh; None = every up-facing or wall sample visible)."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(p1 - p0, p2 - p0)
    area2 = np.linalg.norm(cross, axis=1)
    total = float(area2.sum())
    if not total > 0 or n <= 0:
        z = np.zeros((0, 3))
        return Samples(z, z, np.zeros(0), np.zeros(0, bool), total / 2)
    rng = np.random.default_rng(seed)
    face = np.minimum(np.searchsorted(np.cumsum(area2), rng.random(n) * total, side="right"), len(f) - 1)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    w0, w1, w2 = 1 - r1, r1 * (1 - r2), r1 * r2
    pts = p0[face] * w0[:, None] + p1[face] * w1[:, None] + p2[face] * w2[:, None]
    nrm = cross[face] / np.maximum(area2[face], 1e-300)[:, None]
    slope = np.degrees(np.arccos(np.clip(nrm[:, 2], -1.0, 1.0)))
    visible = slope <= 90.0 + 1e-6
    if caster is not None and visible.any():
        visible &= ~_covered_above(pts, nrm, caster)
    return Samples(pts, nrm, slope, visible, total / 2)


def _covered_above(pts: np.ndarray, nrm: np.ndarray, caster) -> np.ndarray:
    """True where a vertical ray up from just outside the surface meets the mesh again."""
    eps = 1e-3
    start = pts + nrm * eps
    dz, _, hit = caster.nearest(start[:, :2], start[:, 2], eps, 1e6)
    return hit


def mesh_top(caster, lo: np.ndarray, hi: np.ndarray, max_cells: int = 500) -> HeightField:
    """The model's topmost surface on a grid over [lo, hi] (for dense top-view maps): a ray
    down from above the model at each cell centre; EMPTY where it misses."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    cell = float(max(hi[0] - lo[0], hi[1] - lo[1]) / max_cells)
    nx, ny = np.maximum(1, np.ceil((hi[:2] - lo[:2]) / cell)).astype(np.int64)
    cx = lo[0] + (np.arange(nx) + 0.5) * cell
    cy = lo[1] + (np.arange(ny) + 0.5) * cell
    xy = np.stack(np.meshgrid(cx, cy, indexing="ij"), -1).reshape(-1, 2)
    z0 = float(hi[2]) + 1.0
    dz, _, hit = caster.nearest(xy, np.full(len(xy), z0), -(z0 - float(lo[2]) + 1.0), 0.0)
    z = np.where(hit, z0 + np.nan_to_num(dz), EMPTY)
    return HeightField(lo[:2].copy(), cell, z.reshape(nx, ny))


@dataclass
class Errors:
    vertical: np.ndarray   # (n,) signed mm, nan where not measured
    normal: np.ndarray     # (n,) signed mm, nan where not measured
    samples: Samples
    bands: dict            # name -> statistics (see band_stats)


def vertical_error(samples: Samples, hf: HeightField) -> np.ndarray:
    top = hf.at(samples.points[:, :2])
    ok = samples.top & (samples.slope < VERTICAL_MAX_SLOPE) & np.isfinite(top)
    return np.where(ok, top - samples.points[:, 2], np.nan)


def normal_error(samples: Samples, hf: HeightField, reach: float = 1.0, step: float | None = None,
                 chunk: int = 20000) -> np.ndarray:
    """Signed distance along each visible sample's normal to the printed surface (see module)."""
    out = np.full(len(samples), np.nan)
    idx = np.nonzero(samples.visible)[0]
    if len(idx) == 0:
        return out
    dt = step if step is not None else hf.cell / 2
    t = np.arange(-reach, reach + dt / 2, dt)
    for s in range(0, len(idx), chunk):
        sel = idx[s:s + chunk]
        p = samples.points[sel]
        nv = samples.normals[sel]
        q = p[:, None, :] + t[None, :, None] * nv[:, None, :]              # (m, k, 3)
        h = hf.at(q[..., :2].reshape(-1, 2)).reshape(len(sel), len(t))
        own = np.isfinite(h)
        fval = np.where(own, h, _FLOOR) - q[..., 2]                          # > 0: inside the print
        pos = fval > 0
        change = pos[:, 1:] != pos[:, :-1]
        # crossing nearest to t = 0: midpoint distance of each change, masked where none
        mid = np.abs(0.5 * (t[1:] + t[:-1]))
        score = np.where(change, mid[None, :], np.inf)
        k = np.argmin(score, axis=1)
        has = np.isfinite(score[np.arange(len(sel)), k])
        f0 = fval[np.arange(len(sel)), k]
        f1 = fval[np.arange(len(sel)), k + 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(f0 != f1, f0 / (f0 - f1), 0.5)
        dist = t[k] + frac * dt
        # no crossing within reach: saturate on the side the print is, if there is print here
        k0 = int(np.argmin(np.abs(t)))
        sat = np.where(pos[:, k0], reach, -reach)
        any_print = own.any(axis=1)
        res = np.where(has, dist, np.where(any_print, sat, np.nan))
        out[sel] = res
    return out


def band_stats(err: np.ndarray, mask: np.ndarray) -> dict:
    """mean |e|, RMS, P95 |e|, max |e|, mean e (bias), count measured, coverage of the band."""
    e = err[mask]
    n_band = int(mask.sum())
    e = e[np.isfinite(e)]
    if len(e) == 0:
        nan = float("nan")
        return {"mean": nan, "rms": nan, "p95": nan, "max": nan, "bias": nan, "n": 0,
                "coverage": 0.0 if n_band else nan}
    a = np.abs(e)
    return {"mean": float(a.mean()), "rms": float(np.sqrt(np.mean(e * e))),
            "p95": float(np.percentile(a, 95)), "max": float(a.max()), "bias": float(e.mean()),
            "n": int(len(e)), "coverage": float(len(e) / n_band)}


def band_masks(samples: Samples) -> dict[str, np.ndarray]:
    top = samples.top
    masks = {name: top & (samples.slope >= lo) & (samples.slope < hi) for name, lo, hi in BANDS}
    masks["top"] = top
    masks["mesh"] = samples.visible
    return masks


def surface_error(samples: Samples, hf: HeightField, reach: float = 1.0) -> Errors:
    """Vertical and normal error of every sample and their statistics per band."""
    vert = vertical_error(samples, hf)
    nrm = normal_error(samples, hf, reach)
    bands = {}
    for name, m in band_masks(samples).items():
        bands[name] = {"vertical": band_stats(vert, m), "normal": band_stats(nrm, m),
                       "samples": int(m.sum())}
    return Errors(vert, nrm, samples, bands)


def staircase_mean_abs(h: float, s: float = 0.5) -> float:
    """Mean |vertical error| of flat layers of thickness h on a uniform slope.

    The slicer cuts the layer whose top is z_k at z_k - h + s h: the layer covers an XY where
    the surface z_m is above that plane. The topmost covering layer therefore has
    z_k - z_m in [-s h, (1 - s) h), and on a uniform slope z_m runs through that range evenly,
    so the error is uniform on it: mean |e| = (s^2 + (1 - s)^2) h / 2, h/4 at mid-layer.
    """
    return (s * s + (1 - s) * (1 - s)) * h / 2
