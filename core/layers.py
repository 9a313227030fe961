"""Layers from the Z of extruding moves.

Comments are only hints: OctoPrint strips them before a live stream reaches us, so a layer is a
run of extruding moves at one Z. Travels (Z-hops included) never make a layer. A layer starts
at its first extruding move and owns every line up to the next layer's first extruding move, so
the retraction, Z change and travel out of a layer belong to it. That rule needs no look-back,
which is what a live stream can afford: the daemon cuts at the same lines (core.stream).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .gcode import Program

Z_EPS = 1e-4


@dataclass
class Layers:
    start: np.ndarray      # (L,) first line of each layer
    stop: np.ndarray       # (L,) one past its last line (the last layer runs to the end)
    z: np.ndarray          # (L,) Z of the layer's extrusions (the nozzle height), mm
    h: np.ndarray          # (L,) thickness, mm; nan where it cannot be known (Z went down)
    extrusions: np.ndarray  # (L,) extruding moves in the layer
    spiral: bool           # continuous-Z (spiral vase) print: not layered at all

    def __len__(self) -> int:
        return len(self.z)


def split(program: Program, first_layer_height: float | None = None) -> Layers:
    ext = np.nonzero(program.extruding)[0]
    n = len(program)
    if len(ext) == 0:
        return Layers(np.zeros(1, np.int64), np.array([n]), np.array([np.nan]), np.array([np.nan]),
                      np.zeros(1, np.int64), False)
    ez = program.xyz[ext, 2]
    new = np.concatenate([[True], np.abs(np.diff(ez)) > Z_EPS])
    first_ext = ext[new]
    last_ext = ext[np.concatenate([new[1:], [True]])]
    z = ez[new]
    start = np.concatenate([[0], first_ext[1:]])
    stop = np.concatenate([first_ext[1:], [n]])
    counts = np.diff(np.concatenate([np.nonzero(new)[0], [len(ext)]]))
    h = np.empty(len(z))
    h[0] = first_layer_height if first_layer_height else z[0]
    h[1:] = np.diff(z)
    h[h <= Z_EPS] = np.nan
    spiral = _is_spiral(z, counts)
    del last_ext
    return Layers(start.astype(np.int64), stop.astype(np.int64), z, h, counts, spiral)


def starts_layer(z_layer: float | None, z: float) -> bool:
    """An extruding move at z starts a new layer when the current one is at z_layer."""
    return z_layer is not None and abs(z - z_layer) > Z_EPS


def _is_spiral(z: np.ndarray, counts: np.ndarray) -> bool:
    """Spiral vase: Z rises on nearly every extruding move, so "layers" of one or two moves
    with a tiny Z step make up most of the print."""
    if len(z) < 50:
        return False
    tiny = (counts <= 2) & (np.concatenate([[np.inf], np.diff(z)]) < 0.05)
    return tiny.mean() > 0.3
