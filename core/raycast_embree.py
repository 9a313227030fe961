"""Vertical ray casting with Embree (embreex, the library behind trimesh.ray.ray_pyembree).

embreex is used directly rather than through trimesh's RayMeshIntersector because we need a
per-ray far distance (tfar): two bounded rays per query, one up and one down from z, give the
nearest hit of either facing inside the window, with no repeated casting through the mesh.
Embree works in float32, so the hit's face id is kept and its height is recomputed in float64
from the same triangle table the numpy backend uses; both backends then agree to ~1e-12 mm
wherever they pick the same triangle.
"""
from __future__ import annotations

import numpy as np

from .raycast_numpy import TriangleTable


class EmbreeCaster:
    backend = "embree"

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.table = TriangleTable(vertices, faces)
        # centre the float32 copy: halves the coordinates' magnitude and so the rounding
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        self.shift = (lo + hi) / 2
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._scene, vertices=(vertices - self.shift).astype(np.float32),
                     indices=faces.astype(np.int32))
        # rays start this far before the window and run this far past it (float32 slack);
        # the window itself is then enforced in float64
        self._pad = float(np.abs(hi - lo).max()) * 2.0**-20 + 1e-9

    def nearest(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, dz_lo: np.ndarray,
                dz_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Backend entry: float64 arrays of one length n (already validated by Caster)."""
        n = len(x)
        lo = np.broadcast_to(dz_lo, (n,))
        hi = np.broadcast_to(dz_hi, (n,))
        up_from = np.maximum(lo, 0.0)  # the up ray covers [max(lo, 0), hi]
        down_from = np.minimum(hi, 0.0)  # the down ray covers [lo, min(hi, 0)]
        start = np.concatenate([up_from, down_from])
        length = np.concatenate([hi - up_from, down_from - lo])
        sign = np.repeat([1.0, -1.0], n)
        q = np.flatnonzero(length >= 0)
        q = q[(lo <= hi)[q % n]]
        qn = q % n
        origins = np.column_stack([x[qn], y[qn], z[qn] + start[q] - sign[q] * self._pad]) - self.shift
        directions = np.zeros((len(q), 3), dtype=np.float32)
        directions[:, 2] = sign[q]
        far = (length[q] + 2 * self._pad).astype(np.float32)
        prim = self._scene.run(origins.astype(np.float32), directions, dists=far)
        row = np.where(prim >= 0, self.table.row_of_face[np.maximum(prim, 0)], -1)
        got = np.flatnonzero(row >= 0)
        qg, rg = qn[got], row[got]
        off = self.table.height(rg, self.table.edge_functions(rg, x[qg], y[qg])) - z[qg]
        ok = (off >= lo[qg]) & (off <= hi[qg])
        is_up = (sign[q[got]] > 0)[ok]
        qg, rg, off = qg[ok], rg[ok], off[ok]
        best = np.full(n, np.inf)
        dz = np.full(n, np.nan)
        nz = np.full(n, np.nan)
        # each query has at most one up and one down hit: the down one wins only when nearer
        for sel in (is_up, ~is_up):
            qs, os_, rs = qg[sel], off[sel], rg[sel]
            nearer = np.abs(os_) < best[qs]
            qs, os_, rs = qs[nearer], os_[nearer], rs[nearer]
            best[qs] = np.abs(os_)
            dz[qs] = os_
            nz[qs] = self.table.nz[rs]
        return dz, nz, ~np.isnan(dz)
