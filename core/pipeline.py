"""The whole method on one program: layers, placement, anti-aliasing, ordering, writing.

`Engine` holds what is fixed for a job (mesh, caster, parameters) and processes one layer at a
time with explicit state in and out, so the offline command and the live daemon run the same
code: the daemon calls `Engine.layer` as layers arrive, `process_program` calls it in a loop.
"""
from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import antialias, emit, layers as layers_mod
from .antialias import Params, PathSet
from .config import defaults
from .errors import SublayerError
from .gcode import Program, join, parse
from .retraction import RetractionLearner
from .spatial import PointGrid

from .order import order_layer


OBJECT_EXCLUDE = ("skirt", "brim", "custom", "wipe", "purge", "prime")


def params_for(program: Program | None, config: dict, overrides: dict | None = None) -> Params:
    """Parameters from the config, the G-code's own header (nozzle), then explicit overrides."""
    p = Params.from_config(config)
    hints = program.hints if program is not None else {}
    changes = {}
    if "nozzle_diameter" in hints and hints["nozzle_diameter"] > 0:
        changes["w"] = float(hints["nozzle_diameter"])
    changes.update(overrides or {})
    if changes:
        from dataclasses import replace
        p = replace(p, **changes)
    return p


def object_mask(program: Program, lay: layers_mod.Layers) -> np.ndarray:
    """Extruding lines that belong to the object, not skirt, brim or purge lines.

    With role labels (PrusaSlicer, Cura) the labels decide. Without them (comments stripped),
    the first layer is left out: that is where skirts, brims and purge lines live.
    """
    ext = program.extruding.copy()
    if len(program.roles) > 1:
        bad = np.array([any(x in r for x in OBJECT_EXCLUDE) for r in program.roles], bool)
        ext &= ~bad[program.role]
        ext &= program.role != 0
    else:
        if len(lay) > 1:
            ext[: lay.stop[0]] = False
    return ext


@dataclass
class LayerResult:
    lines: list[str]
    stats: dict
    pathset: PathSet | None = None


@dataclass
class Engine:
    """A job's fixed parts: the caster over the placed mesh and the parameters."""

    caster: object
    params: Params
    order: dict = field(default_factory=lambda: defaults()["order"])

    def layer(self, program: Program, a: int, b: int, z: float, h: float, state: emit.PrinterState,
              below: PointGrid | None, reorder: bool = True) -> tuple[LayerResult, emit.PrinterState, PointGrid | None]:
        t0 = time.perf_counter()
        ps = antialias.displace(program, a, b, z, h, self.caster, self.params, below)
        t1 = time.perf_counter()
        stats = dict(ps.stats)
        if reorder and self.order.get("enabled", True) and ps.touched.any():
            plan, ostats = order_layer(program, a, b, ps, self.params, self.order)
            stats.update(ostats)
        else:
            plan = emit.in_place_plan(ps, a, b)
        t2 = time.perf_counter()
        lines, state = emit.write_layer(program, a, b, ps, plan, self.params, state)
        t3 = time.perf_counter()
        # What was printed: the ordering's subpaths (split, maybe lifted), else the layer's own.
        printed = plan.paths if plan.paths is not None else ps
        stats.update(t_antialias=t1 - t0, t_order=t2 - t1, t_write=t3 - t2,
                     lines_in=b - a, lines_out=len(lines), e_change=_e_change(program, ps, printed))
        xy, top = printed.raised_points(self.params.w / 2)
        below_next = PointGrid(xy, top - z, self.params.w / 2) if len(xy) else None
        return LayerResult(lines, stats, ps), state, below_next


def _e_change(program: Program, ps: PathSet, printed: PathSet) -> float:
    """Extrusion added (or removed) by the rewritten paths of a layer, mm of filament: what the
    printed paths lay down against what the source lines of the touched paths did."""
    def runs_sum(values: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
        cs = np.concatenate([[0.0], np.cumsum(values)])
        return float((cs[hi] - cs[lo]).sum())
    tp, ts = np.nonzero(printed.touched)[0], np.nonzero(ps.touched)[0]
    return runs_sum(printed.e, printed.off[tp], printed.off[tp + 1]) - runs_sum(program.de, ps.line_start[ts], ps.line_stop[ts])


def make_engine(mesh_vertices: np.ndarray, mesh_faces: np.ndarray, params: Params, config: dict,
                backend: str = "auto") -> Engine:
    from .raycast import Caster
    return Engine(Caster(mesh_vertices, mesh_faces, backend=backend), params, dict(config["order"]))


def place_for(program: Program, lay: layers_mod.Layers, mesh, transform: str, params: Params,
              gcode_name: str):
    """Place the mesh in the G-code's frame and check that the two belong together."""
    from . import mesh as mesh_mod
    mode, offset = mesh_mod.parse_transform(transform)
    objm = object_mask(program, lay)
    if not objm.any():
        raise SublayerError(f"{gcode_name}: no object extrusion found to place the mesh on")
    object_xy = np.vstack([program.xyz[objm, :2], program.start_xyz[objm, :2]])
    placed = mesh_mod.place(mesh, mode, object_xy=object_xy, offset=offset)
    # Per-layer extrusion extents of the object, for the fit check.
    rows = np.nonzero(objm)[0]
    lid = np.searchsorted(lay.stop, rows, side="right")
    L = len(lay)
    mn = np.full((L, 2), np.inf)
    mx = np.full((L, 2), -np.inf)
    for pts in (program.xyz[rows, :2], program.start_xyz[rows, :2]):
        np.minimum.at(mn, lid, pts)
        np.maximum.at(mx, lid, pts)
    has = np.isfinite(mn[:, 0])
    mesh_mod.check_fit(placed, lay.z[has], mn[has], mx[has], tol=1.0 + params.w,
                       name=mesh.name, gcode_name=gcode_name)
    return placed


def process_program(program: Program, engine: Engine | None, reorder: bool = True,
                    progress: Callable[[float], None] | None = None) -> tuple[list[str], dict]:
    """Anti-alias a whole program. engine None = pass everything through (for comparisons)."""
    t0 = time.perf_counter()
    lay = layers_mod.split(program)
    stats: dict = {"layers": len(lay), "warnings": list(program.warnings)}
    out: list[str] = []
    if lay.spiral or engine is None:
        if lay.spiral:
            stats["warnings"].append(f"{program.name}: spiral vase (continuous Z): passed through unmodified")
        out = list(program.lines)
        stats.update(_summary(program, out, [], time.perf_counter() - t0))
        stats["e_out"] = stats["e_in"]
        return out, stats
    state = emit.PrinterState()
    below = None
    per_layer = []
    e_change = 0.0
    learner = RetractionLearner()
    # A file without the slicer's layer markers (Slic3r, or comments stripped) gets them: an
    # anti-aliased layer's extrusions are at many Z, and viewers and `evaluate` would count
    # each as a layer. Comments only: the printer never sees them.
    marks = len(program.layer_marks) == 0 and len(lay) > 1
    first_ext = int(np.argmax(program.extruding)) if program.extruding.any() else 0
    for k in range(len(lay)):
        a, b = int(lay.start[k]), int(lay.stop[k])
        learner.feed(program.lines[a:b])
        program.hints["retraction"] = learner.value() if k > 0 else None
        if marks:
            at = first_ext if k == 0 else a
            out.extend(program.lines[a:at])
            out.extend(emit.layer_marker(float(lay.z[k]), float(lay.h[k]), program.crlf))
            a = at
        if k == 0 or not np.isfinite(lay.h[k]) or program.unsafe[a:b].any():
            # Sent as the source has it: the printer ends where the source says (as live,
            # core.stream), and the overlap memory of the layer below is gone.
            out.extend(program.lines[a:b])
            state, below = emit.PrinterState(), None
        else:
            res, state, below = engine.layer(program, a, b, float(lay.z[k]), float(lay.h[k]), state,
                                             below, reorder)
            out.extend(res.lines)
            per_layer.append(res.stats)
            e_change += res.stats.get("e_change", 0.0)
        if progress is not None:
            progress((k + 1) / len(lay))
    stats.update(_summary(program, out, per_layer, time.perf_counter() - t0))
    stats["e_out"] = stats["e_in"] + e_change
    return out, stats


def _summary(program: Program, out: list[str], per_layer: list[dict], seconds: float) -> dict:
    s = {
        "lines_in": len(program.lines),
        "lines_out": len(out),
        "e_in": float(program.de[program.extruding].sum()),   # laid down by moves, retractions aside
        "vertices": int(sum(p.get("vertices", 0) for p in per_layer)),
        "vertices_displaced": int(sum(p.get("displaced", 0) for p in per_layer)),
        "max_delta": float(max((p.get("max_delta", 0.0) for p in per_layer), default=0.0)),
        "layers_touched": int(sum(1 for p in per_layer if p.get("touched", 0))),
        "seconds": seconds,
        "t_antialias": float(sum(p.get("t_antialias", 0) for p in per_layer)),
        "t_order": float(sum(p.get("t_order", 0) for p in per_layer)),
        "t_write": float(sum(p.get("t_write", 0) for p in per_layer)),
    }
    order_times = [p["t_order"] for p in per_layer if "t_order" in p]
    if order_times:
        s["t_order_p50"] = float(np.percentile(order_times, 50))
        s["t_order_p99"] = float(np.percentile(order_times, 99))
        s["t_order_max"] = float(np.max(order_times))
    if any("lift_max" in p for p in per_layer):
        s["lift_max"] = float(max(p.get("lift_max", 0.0) for p in per_layer))
    for key in ("subpaths", "cycles_broken", "seams_before", "seams_after", "lifted", "ploughs_left"):
        if any(key in p for p in per_layer):
            s[key] = int(sum(p.get(key, 0) for p in per_layer))
    return s


def print_times(program: Program, out_program: Program, config: dict) -> dict:
    """Estimated print time before and after, with the file's own machine limits."""
    from .printtime import Limits, estimate
    limits = Limits.from_config(config)
    t_in = estimate(program, limits).total
    t_out = estimate(out_program, limits).total
    return {"time_in_s": float(t_in), "time_out_s": float(t_out),
            "time_ratio": float(t_out / t_in) if t_in > 0 else 1.0}


def surface_errors(mesh, program: Program, out_program: Program, config: dict, transform: str,
                   backend: str) -> dict:
    """Mean vertical error of the printed top surface before and after, mm (all top-facing
    samples, and slopes under 15 degrees where the staircase is worst)."""
    from .evaluate import evaluate_programs
    t0 = time.perf_counter()
    ev = evaluate_programs(mesh, [program, out_program], config, transform=transform, backend=backend,
                           interference=False)
    out = {"t_evaluate": 0.0}
    for tag, res in zip(("in", "out"), ev.files):
        top = (res.bands.get("top") or {}).get("vertical") or {}
        low = [(res.bands.get(b) or {}).get("vertical") or {} for b in ("0-5", "5-15")]
        low = [v for v in low if v.get("n") and np.isfinite(v.get("mean", np.nan))]
        out[f"surface_error_{tag}_mm"] = top.get("mean")
        n = sum(v["n"] for v in low)
        out[f"surface_error_lt15_{tag}_mm"] = (sum(v.get("mean", 0) * v.get("n", 0) for v in low) / n) if n else None
    out["t_evaluate"] = time.perf_counter() - t0
    return out


def read_text(path: str) -> str:
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise SublayerError(f"{path}: {exc.strerror or exc}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        if b"\x00" in data[:65536]:
            raise SublayerError(f"{path}: binary data: not a G-code file") from None
        return data.decode("latin-1")


def write_atomic(path: str, text: str) -> None:
    """Write next to the target and rename: a failed run never leaves a partial output file."""
    d = os.path.dirname(os.path.abspath(path)) or "."
    fd, tmp = tempfile.mkstemp(prefix=".sublayer-", dir=d)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def find_placement(gcode_path: str, mesh_path: str, config: dict | None = None) -> str:
    """Where `sublayer process` would put the mesh for this G-code (transform auto, fit
    checked on every layer), as an explicit transform 'x,y,z' in mm: a live print given it is
    placed from its first line instead of from its first layers. Raises SublayerError (a
    one-line message) when the two do not belong together."""
    from . import mesh as mesh_mod
    cfg = config if config is not None else defaults()
    program = parse(read_text(gcode_path), name=gcode_path, strict=True)
    mesh, _ = mesh_mod.load_mesh(mesh_path)
    lay = layers_mod.split(program)
    placed = place_for(program, lay, mesh, "auto", params_for(program, cfg), gcode_path)
    return ",".join(f"{float(v):.4f}" for v in placed.offset)


def process_file(gcode_path: str, mesh_path: str, out_path: str, config: dict | None = None,
                 transform: str = "auto", progress: Callable[[float], None] | None = None,
                 reorder: bool = True, backend: str = "auto", overrides: dict | None = None,
                 check: bool = True, evaluate: bool = False) -> dict:
    """Anti-alias a G-code file against its mesh and write the result atomically.

    Raises SublayerError with a one-line message for bad input, including a mesh that does not
    belong to the G-code. Returns the statistics.
    """
    from . import mesh as mesh_mod
    cfg = config if config is not None else defaults()
    t0 = time.perf_counter()
    program = parse(read_text(gcode_path), name=gcode_path, strict=True)
    t_parse = time.perf_counter() - t0
    mesh, mesh_warnings = mesh_mod.load_mesh(mesh_path)
    lay = layers_mod.split(program)
    params = params_for(program, cfg, overrides)
    t1 = time.perf_counter()
    placed = place_for(program, lay, mesh, transform, params, gcode_path)
    engine = make_engine(placed.vertices, placed.faces, params, cfg, backend)
    t_mesh = time.perf_counter() - t1
    out, stats = process_program(program, engine, reorder=reorder, progress=progress)
    t2 = time.perf_counter()
    text = join(out, program.crlf)
    write_atomic(out_path, text)
    out_program = parse(out, name=out_path, start=program.start)
    stats.update(print_times(program, out_program, cfg))
    if check:
        # Replay the output with the nozzle's shape: ploughs and drags, the proof of the ordering.
        from .interference import check_program
        t3 = time.perf_counter()
        r = check_program(out_program, params, cfg["order"]["plough_tolerance"])
        stats.update({k: r[k] for k in ("ploughs", "drags", "ploughs_per_10k", "drags_per_10k",
                                        "plough_max", "drag_max")})
        stats["t_check"] = time.perf_counter() - t3
    if evaluate:
        stats.update(surface_errors(mesh, program, out_program, cfg, transform, backend))
    stats["t_write_file"] = time.perf_counter() - t2
    stats["t_parse"] = t_parse
    stats["t_mesh"] = t_mesh
    stats["seconds"] = time.perf_counter() - t0
    stats["warnings"] = mesh_warnings + stats["warnings"]
    stats["backend"] = engine.caster.backend
    stats["nozzle_width"] = params.w
    stats["transform"] = {"mode": placed.mode, "offset": [float(v) for v in placed.offset]}
    return stats
