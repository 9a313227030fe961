"""The vertical ray caster: nearest mesh surface above or below a point, within a window.

One interface, two backends chosen once at construction:
- "numpy" (core/raycast_numpy.py): a uniform XY grid with z slabs; runs anywhere (the Pi).
- "embree" (core/raycast_embree.py): embreex, x86_64/Windows wheels only.
"auto" takes embree when it imports and passes a one-ray self-check, else numpy.
"""
from __future__ import annotations

import functools

import numpy as np

from .errors import SublayerError
from .raycast_numpy import NumpyCaster

BACKENDS = ("auto", "numpy", "embree")


@functools.cache
def embree_available() -> bool:
    """True when embreex imports and answers one ray on a one-triangle scene correctly."""
    try:
        from .raycast_embree import EmbreeCaster

        probe = EmbreeCaster(np.array([[0.0, 0, 1], [1, 0, 1], [0, 1, 1]]), np.array([[0, 1, 2]]))
        got = probe.nearest(np.array([0.25]), np.array([0.25]), np.array([0.5]),
                            np.float64(-1.0), np.float64(1.0))[0]
        return bool(abs(got[0] - 0.5) < 1e-9)
    except Exception:  # any failure (missing wheel, bad lib, CPU) means "use numpy"
        return False


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise SublayerError(f"mesh: vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise SublayerError(f"mesh: faces must be integers of shape (F, 3), got {f.dtype} {f.shape}")
    if len(f) == 0:
        raise SublayerError("mesh: no triangles")
    if not np.isfinite(v).all():
        raise SublayerError("mesh: vertices contain nan or inf")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise SublayerError(f"mesh: face index out of range 0..{len(v) - 1}")
    return v, np.ascontiguousarray(f, dtype=np.int64)


class Caster:
    """Vertical ray caster over one mesh in bed coordinates (mm). Build once, query per layer."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, backend: str = "auto") -> None:
        if backend not in BACKENDS:
            raise SublayerError(f"raycast backend: {backend!r} is not one of {', '.join(BACKENDS)}")
        v, f = _check_mesh(vertices, faces)
        if backend == "auto":
            backend = "embree" if embree_available() else "numpy"
        if backend == "embree":
            try:
                from .raycast_embree import EmbreeCaster
            except ImportError as err:
                raise SublayerError(f"raycast backend: embree unavailable ({err}); use numpy") from None
            self._impl: NumpyCaster | EmbreeCaster = EmbreeCaster(v, f)
        else:
            self._impl = NumpyCaster(v, f)
        self.backend: str = self._impl.backend

    def nearest(self, xy: np.ndarray, z: np.ndarray, dz_lo: float | np.ndarray,
                dz_hi: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each query point (xy[i], z[i]) cast a vertical line and find the mesh intersection
        whose signed offset dz = z_hit - z[i] lies in [dz_lo, dz_hi] and has the smallest |dz|.
        Returns (dz (n,) float, nz (n,) float = z component of that triangle's unit normal,
        oriented outward per the face winding, hit (n,) bool). dz and nz are nan where not hit.

        Any facing counts: a down-facing surface nearer than a top-facing one is the answer.
        Vertical triangles (|nz| <= 1e-9) are never hit. A point on a shared edge or vertex hits
        at least one of the triangles there; exact ties in |dz| go to either.
        """
        p = np.asarray(xy, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2:
            raise SublayerError(f"raycast: xy must have shape (n, 2), got {p.shape}")
        n = len(p)
        zz = np.broadcast_to(np.asarray(z, dtype=np.float64), (n,))
        lo, hi = (np.asarray(w, dtype=np.float64) for w in (dz_lo, dz_hi))
        for name, w in (("dz_lo", lo), ("dz_hi", hi)):
            if w.ndim not in (0, 1) or (w.ndim == 1 and len(w) != n):
                raise SublayerError(f"raycast: {name} must be a number or shape ({n},), got {w.shape}")
        if n == 0:
            return np.empty(0), np.empty(0), np.zeros(0, dtype=bool)
        # a non-finite query coordinate hits nothing (nan compares false in every test)
        return self._impl.nearest(np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]),
                                  np.ascontiguousarray(zz), lo, hi)
