"""The engine a live stream uses: layers as they arrive, the same per-layer code as offline.

The daemon's assembler calls `feed(line)` for every host command (comments already stripped by
the host), and `process(k)` / `passthrough(k)` in a worker thread once layer k is complete. The
layer boundary is core.layers' rule (an extruding move at a new Z starts a layer), so a file
streamed through the daemon and the same file run through `sublayer process` are cut at the
same lines and give the same output.

Placement: with `transform` auto the mesh's XY offset is found from the first layers of the
object (their extrusion extents against the mesh's cross-sections at the same heights); until
then, and whenever the fit check fails, layers pass through unmodified. A wrong guess would be
a ruined print; a pass-through is only a missed improvement.
"""
from __future__ import annotations

import logging
import threading
import weakref
from dataclasses import dataclass, field

import numpy as np

from . import emit
from .antialias import Params
from .config import defaults
from .errors import SublayerError
from .gcode import Program, State, parse
from .layers import starts_layer
from .pipeline import OBJECT_EXCLUDE, Engine, params_for
from .retraction import RetractionLearner

log = logging.getLogger("sublayer.stream")

REGISTER_LAYERS = 3      # object layers looked at to find the mesh's XY offset
RETRACTIONS_TO_LEARN = 20 # retractions seen before the file's retraction settings are fixed


class ShiftedCaster:
    """A caster over the unplaced mesh, queried in bed coordinates: the placement is found
    after the caster is built, so queries move instead of the mesh."""

    def __init__(self, caster, offset: np.ndarray) -> None:
        self.caster, self.offset = caster, np.asarray(offset, float)
        self.backend = getattr(caster, "backend", "?")

    def nearest(self, xy, z, dz_lo, dz_hi):
        return self.caster.nearest(np.asarray(xy) - self.offset[:2], np.asarray(z) - self.offset[2], dz_lo, dz_hi)


@dataclass
class Prepared:
    """What is built once per mesh: the caster over the mesh resting on the bed (z min = 0)."""

    mesh: object
    caster: object
    z_shift: float


_prepared: "weakref.WeakKeyDictionary[object, Prepared]" = weakref.WeakKeyDictionary()
_prep_lock = threading.Lock()


def prepare(mesh, backend: str = "auto") -> Prepared:
    with _prep_lock:
        got = _prepared.get(mesh)
        if got is None:
            from .raycast import Caster
            z_shift = -float(mesh.vertices[:, 2].min())
            v = mesh.vertices + np.array([0.0, 0.0, z_shift])
            got = Prepared(mesh, Caster(v, mesh.faces, backend=backend), z_shift)
            _prepared[mesh] = got
    return got


@dataclass
class _Layer:
    lines: list[str]
    start: State
    z: float | None
    h: float


@dataclass
class StreamEngine:
    """Implements the daemon's LayerEngine protocol (feed/close/process/passthrough)."""

    mesh: object
    transform: str = "auto"
    config: dict = field(default_factory=defaults)
    backend: str = "auto"

    def __post_init__(self) -> None:
        from . import mesh as mesh_mod
        self.mode, self.offset = mesh_mod.parse_transform(self.transform)
        self.prep = prepare(self.mesh, self.backend)
        self.params: Params = params_for(None, self.config)
        self.state = State()            # source machine state after the last fed line
        self.open: list[str] = []
        self.open_start = State()
        self.index = 0
        self.z_open: float | None = None     # Z of the open layer's extrusions
        self.z_done: list[float] = []        # Z of closed layers, by index
        self.done: dict[int, _Layer] = {}
        self.printer = emit.PrinterState()
        self.below = None
        self.engine: Engine | None = None
        self.placement_error: str | None = None
        self._samples: list[tuple[float, np.ndarray, np.ndarray]] = []   # (z, xy min, xy max)
        self.stats_total = {"processed": 0, "passed": 0}
        self.retraction = RetractionLearner()
        # Z of the first layer: a host that pauses mid-layer can split it, and whatever is at
        # this height (skirt, brim, purge lines) is never anti-aliased nor used for placement.
        self.first_z: float | None = None
        if self.mode in ("none", "explicit", "3mf"):
            off = np.zeros(3) if self.offset is None else np.asarray(self.offset, float)
            if self.mode == "none" or self.mode == "3mf":
                off = np.array([0.0, 0.0, -self.prep.z_shift])
            self._set_offset(off)

    # ---- the cut ---------------------------------------------------------------------------
    def feed(self, line: str) -> int | None:
        prog = parse([line], start=self.state)
        closed = None
        if prog.extruding[0]:
            z = float(prog.xyz[0, 2])
            if starts_layer(self.z_open, z):
                closed = self._close(next_start=prog.start)   # `line` starts the next layer
            self.z_open = z
        self.state = prog.end
        self.open.append(line)
        return closed

    def close(self) -> int | None:
        """End of the stream (or the host went quiet): the open layer is complete."""
        if not self.open:
            return None
        k = self._close(next_start=self.state)
        self.z_open = None
        return k

    def _close(self, next_start: State) -> int:
        k = self.index
        z = self.z_open
        prev = self.z_done[-1] if self.z_done else None
        h = (z - prev) if (z is not None and prev is not None) else float("nan")
        self.done[k] = _Layer(self.open, self.open_start, z, h)
        if self.first_z is None and z is not None:
            self.first_z = z
        self.z_done.append(z if z is not None else (prev or 0.0))
        self.index += 1
        self.open = []
        self.open_start = next_start
        return k

    # ---- the work (worker thread) -------------------------------------------------------------
    def process(self, k: int) -> tuple[list[str], dict]:
        layer = self.done.pop(k)
        prog = parse(layer.lines, start=layer.start)
        self.retraction.feed(layer.lines)
        if self.engine is None and self.mode == "auto" and self.placement_error is None:
            self._register(prog, k, layer)
        reason = self._skip_reason(k, layer, prog)
        if reason:
            self._sync()
            self.stats_total["passed"] += 1
            return list(layer.lines), {"layer": k, "z": layer.z, "passed": reason}
        prog.hints["retraction"] = self.retraction.value()
        res, self.printer, self.below = self.engine.layer(prog, 0, len(prog), float(layer.z), float(layer.h),
                                                          self.printer, self.below)
        self.stats_total["processed"] += 1
        stats = dict(res.stats, layer=k, z=layer.z, h=layer.h)
        return res.lines, stats

    def passthrough(self, k: int) -> None:
        layer = self.done.pop(k, None)
        if layer is not None:
            prog = parse(layer.lines, start=layer.start)
            self.retraction.feed(layer.lines)
            if self.engine is None and self.mode == "auto" and self.placement_error is None:
                self._register(prog, k, layer)
        self._sync()

    def _sync(self) -> None:
        # A layer that went through as sent leaves the printer where the source says (its own
        # Z moves and G92s resync it); the overlap memory of the layer below is gone.
        self.printer = emit.PrinterState()
        self.below = None

    def _on_first_layer(self, k: int, layer: _Layer) -> bool:
        return k == 0 or (layer.z is not None and self.first_z is not None
                          and abs(layer.z - self.first_z) <= 1e-4)

    def _skip_reason(self, k: int, layer: _Layer, prog: Program) -> str | None:
        if self._on_first_layer(k, layer):
            return "first layer"
        if self.engine is None:
            return self.placement_error or "placing the mesh"
        if layer.z is None or not np.isfinite(layer.h) or layer.h <= 0:
            return "no layer height"
        if prog.unsafe.any():
            return "relative, inch or off-plane moves"
        return None

    # ---- placement ------------------------------------------------------------------------------
    def _register(self, prog: Program, k: int, layer: _Layer) -> None:
        """Collect object extrusion extents from layers 1.. and fix the XY offset from them."""
        if self._on_first_layer(k, layer) or layer.z is None:
            return
        ext = prog.extruding.copy()
        if len(prog.roles) > 1:
            bad = np.array([any(x in r for x in OBJECT_EXCLUDE) for r in prog.roles], bool)
            ext &= ~bad[prog.role]
        if not ext.any():
            return
        pts = np.vstack([prog.xyz[ext, :2], prog.start_xyz[ext, :2]])
        self._samples.append((float(layer.z), pts.min(axis=0), pts.max(axis=0)))
        if len(self._samples) < REGISTER_LAYERS:
            return
        from . import mesh as mesh_mod
        zs = np.array([s[0] for s in self._samples])
        lo = np.array([s[1] for s in self._samples])
        hi = np.array([s[2] for s in self._samples])
        mesh = self.prep.mesh
        mv = mesh.vertices + np.array([0.0, 0.0, self.prep.z_shift])
        # Slicers cut at mid-layer: the XY offset is where the mesh's sections at those
        # heights line up with the extrusion's extents.
        hs = np.diff(np.concatenate([[zs[0] - (zs[1] - zs[0])], zs]))
        slo, shi = mesh_mod.section_extents(mv, mesh.faces, zs - hs / 2)
        ok = np.isfinite(slo[:, 0])
        if not ok.any():
            self.placement_error = f"{mesh.name}: no cross-section at the first layers' heights"
            log.warning("%s; passing the print through", self.placement_error)
            return
        off_xy = np.median(((lo + hi) / 2 - (slo + shi) / 2)[ok], axis=0)
        offset = np.array([off_xy[0], off_xy[1], self.prep.z_shift])
        placed = mesh_mod.place(mesh, "explicit", offset=offset)
        try:
            # The same check as offline, on the layers seen so far.
            mesh_mod.check_fit(placed, zs, lo, hi, tol=1.0 + self.params.w, name=mesh.name,
                               gcode_name="the print", partial=True)
        except mesh_mod.MeshError as exc:
            self.placement_error = str(exc)
            log.warning("%s; passing the print through", self.placement_error)
            return
        self._set_offset(np.array([off_xy[0], off_xy[1], 0.0]))
        log.info("mesh placed at offset %.3f, %.3f from the first %d layers", off_xy[0], off_xy[1], len(zs))

    def _set_offset(self, offset: np.ndarray) -> None:
        # The prepared caster has the mesh on the bed; `offset` is in file coordinates for
        # none/explicit, so fold the bed shift in.
        if self.mode == "explicit":
            offset = offset + np.array([0.0, 0.0, -self.prep.z_shift])
        self.placed_offset = np.asarray(offset, float)
        caster = ShiftedCaster(self.prep.caster, self.placed_offset)
        self.engine = Engine(caster, self.params, dict(self.config["order"]))

    def status(self) -> dict:
        return {"placed": self.engine is not None, "placement_error": self.placement_error,
                "offset": None if self.engine is None else [float(v) for v in self.placed_offset],
                "layers_estimate": self._layers_estimate(), **self.stats_total}

    def _layers_estimate(self) -> int | None:
        """Layers in the whole print, from the mesh's height and the layer height so far."""
        zs = [z for z in self.z_done if z]
        if len(zs) < 3:
            return None
        h = float(np.median(np.diff(zs[-5:])))
        top = float(self.prep.mesh.vertices[:, 2].max() + self.prep.z_shift)
        if h <= 0:
            return None
        return max(self.index, int(round((top - zs[0]) / h)) + 1)


def make_engine(mesh, transform: str = "auto", config: dict | None = None) -> StreamEngine:
    """The daemon's engine factory: one StreamEngine per job over a mesh prepared once."""
    if mesh is None:
        raise SublayerError("no mesh loaded")
    return StreamEngine(mesh, transform, config if config is not None else defaults())
