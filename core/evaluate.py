"""Compare G-code files for one mesh: layers, lines, print time, surface error, ploughs/drags.

`evaluate_programs` is the computation (Programs and a Mesh in, plain dicts out);
`evaluate_files` is the explicit load-and-write helper the CLI and `make demo` call.

Every file is judged against the same placed mesh and the same sample points: the mesh is
placed once, from the first file that fits it (auto placement centres it on that file's
extrusion), so a file printed in the wrong place shows a larger error instead of being
re-centred onto it.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np

from . import layers as layers_mod
from . import printtime, surface, surface_error
from .config import defaults
from .errors import SublayerError
from .gcode import Program, parse


@dataclass
class FileResult:
    name: str
    path: str
    layers: int
    lines: int
    time: float                     # s, this module's estimate
    time_slicer: float | None       # s, the slicer's own estimate when the file carries one
    bands: dict                     # band -> {"vertical": stats, "normal": stats, "samples": n}
    ploughs: int | None             # None: interference checker not available
    drags: int | None
    errors: surface_error.Errors
    heightfield: surface.HeightField
    width: float
    seconds: float
    warnings: list = field(default_factory=list)

    def summary(self, first_time: float | None = None) -> dict:
        """JSON-friendly figures (no arrays)."""
        return {
            "name": self.name, "path": self.path, "layers": self.layers, "lines": self.lines,
            "time": self.time, "time_slicer": self.time_slicer,
            "time_ratio": (self.time / first_time) if first_time else None,
            "bands": self.bands, "ploughs": self.ploughs, "drags": self.drags,
            "bead_width": self.width, "seconds": self.seconds, "warnings": list(self.warnings),
        }


def _interference(program: Program, config: dict) -> tuple[int | None, int | None, str | None]:
    """Ploughs and drags from core.interference.check_program, when that module exists."""
    try:
        from . import interference
    except ImportError:
        return None, None, None
    check = getattr(interference, "check_program", None)
    if check is None:
        return None, None, "core.interference has no check_program"
    from .pipeline import params_for
    res = check(program, params_for(program, config), float(config["order"]["plough_tolerance"]))
    get = (lambda k: res.get(k)) if isinstance(res, dict) else (lambda k: getattr(res, k, None))
    p, d = get("ploughs"), get("drags")
    return (int(p) if p is not None else None), (int(d) if d is not None else None), None


def evaluate_program(program: Program, mesh_bounds: np.ndarray, samples: surface_error.Samples,
                     config: dict, interference: bool = True, width: float | None = None) -> FileResult:
    """Figures for one program against already placed mesh samples. width: bead width in mm
    (None: the file's header, else config nozzle.width)."""
    t0 = time.perf_counter()
    ev = config["evaluate"]
    if not float(ev["reach"]) > 0:
        raise SublayerError(f"evaluate.reach: must be > 0 mm, got {ev['reach']!r}")
    lay = layers_mod.split(program)
    width = float(width) if width else surface.bead_width(program, config["nozzle"]["width"])
    lo, hi = np.asarray(mesh_bounds[0], float), np.asarray(mesh_bounds[1], float)
    margin = width + float(ev["reach"])
    hf = surface.printed_surface(program, lo[:2] - margin, hi[:2] + margin, width, float(ev["grid"]))
    err = surface_error.surface_error(samples, hf, reach=float(ev["reach"]))
    est = printtime.estimate(program, printtime.Limits.from_config(config))
    ploughs, drags, note = _interference(program, config) if interference else (None, None, None)
    warnings = list(program.warnings) + ([note] if note else [])
    # the slicer's layer markers when it wrote them: an anti-aliased file's extrusion Z varies
    # within a layer, so counting Z changes would count every raised run as a layer
    n_layers = len(program.layer_marks) or (int(len(lay)) if np.isfinite(lay.z).any() else 0)
    return FileResult(os.path.basename(program.name), program.name, n_layers, len(program.lines),
                      est.total, printtime.slicer_estimate(program), err.bands, ploughs, drags,
                      err, hf, width, time.perf_counter() - t0, warnings)


def _layers_for_fit(program: Program) -> layers_mod.Layers:
    """Layers for the mesh fit check. An anti-aliased file's extrusion Z varies inside a layer,
    which layers.split reads as hundreds of thin layers; the slicer's layer markers, when the
    file has them, give the real ones (at the median Z of their extrusion)."""
    lay = layers_mod.split(program)
    marks = np.asarray(program.layer_marks, np.int64)
    if len(marks) < 2 or len(lay) <= 2 * len(marks):
        return lay
    n = len(program)
    start = np.concatenate([[0], marks[1:]])
    stop = np.concatenate([marks[1:], [n]])
    ext = program.extruding
    z = np.full(len(start), np.nan)
    counts = np.zeros(len(start), np.int64)
    for k, (a, b) in enumerate(zip(start, stop)):
        e = np.nonzero(ext[a:b])[0]
        counts[k] = len(e)
        if len(e):
            z[k] = float(np.median(program.xyz[a + e, 2]))
    keep = counts > 0
    start, stop, z, counts = start[keep], stop[keep], z[keep], counts[keep]
    h = np.diff(np.concatenate([[0.0], z]))
    h[h <= layers_mod.Z_EPS] = np.nan
    return layers_mod.Layers(start, stop, z, h, counts, False)


@dataclass
class Evaluation:
    mesh_name: str
    samples: surface_error.Samples
    files: list[FileResult]
    placement: dict
    top: surface.HeightField | None = None     # the model's topmost surface, for top-view maps

    def summary(self) -> dict:
        first = self.files[0].time if self.files else None
        return _no_nan({"mesh": self.mesh_name, "placement": self.placement,
                "samples": int(len(self.samples)), "visible": int(self.samples.visible.sum()),
                "area": self.samples.area,
                "files": [f.summary(first) for f in self.files]})


def _no_nan(v):
    """NaN (a band with no samples) becomes None, so the summary is strict JSON."""
    if isinstance(v, float):
        return None if v != v else v
    if isinstance(v, dict):
        return {k: _no_nan(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_no_nan(x) for x in v]
    return v


def evaluate_programs(mesh, programs: list[Program], config: dict, transform: str = "auto",
                      backend: str = "auto", interference: bool = True,
                      width: float | None = None) -> Evaluation:
    """Place `mesh` (core.mesh.Mesh) once from the first program, sample it, judge every program."""
    from . import mesh as mesh_mod
    from .pipeline import params_for, place_for
    from .raycast import Caster
    if not programs:
        raise SublayerError("evaluate: no G-code files given")
    mode, _ = mesh_mod.parse_transform(transform)
    if mode in ("auto", "explicit"):
        # Place from the first file that fits (all files of one comparison come from the same
        # slicer job) and report the first file's error if none does.
        placed, first_error = None, None
        for prog in programs:
            try:
                placed = place_for(prog, _layers_for_fit(prog), mesh, transform,
                                   params_for(prog, config), prog.name)
                break
            except SublayerError as exc:
                first_error = first_error or exc
        if placed is None:
            raise first_error
    else:
        placed = mesh_mod.place(mesh, mode)
    ev = config["evaluate"]
    caster = Caster(placed.vertices, placed.faces, backend=backend)
    samples = surface_error.sample_surface(placed.vertices, placed.faces, int(ev["samples"]),
                                           int(ev["seed"]), caster)
    bounds = placed.bounds()
    results = [evaluate_program(p, bounds, samples, config, interference, width) for p in programs]
    pad = np.array([1.0, 1.0, 0.0])
    top = surface_error.mesh_top(caster, bounds[0] - pad, bounds[1] + pad)
    return Evaluation(mesh.name, samples, results,
                      {"mode": placed.mode, "offset": [float(v) for v in placed.offset]}, top)


def load_program(path: str) -> Program:
    from .pipeline import read_text
    return parse(read_text(path), name=path, strict=True)


def evaluate_files(mesh_path: str, gcode_paths: list[str], report_dir: str | None,
                   config: dict | None = None, transform: str = "auto", backend: str = "auto",
                   interference: bool = True, width: float | None = None) -> dict:
    """Evaluate G-code files against their mesh and (report_dir given) write the HTML report.

    interference=False skips the plough/drag check (core.interference), the slowest part on
    large jobs; the table then shows "-" for ploughs and drags.

    Returns Evaluation.summary() plus "report" (path of index.html, or None) and "table"
    (the side-by-side text table). Bad input raises SublayerError with a one-line message.
    """
    from . import mesh as mesh_mod
    from .report import text_table, write_report
    cfg = config if config is not None else defaults()
    t0 = time.perf_counter()
    mesh, mesh_warnings = mesh_mod.load_mesh(mesh_path)
    programs = [load_program(p) for p in gcode_paths]
    t1 = time.perf_counter()
    ev = evaluate_programs(mesh, programs, cfg, transform, backend, interference, width)
    t2 = time.perf_counter()
    out = ev.summary()
    out["warnings"] = list(mesh_warnings)
    out["report"] = write_report(report_dir, ev, cfg) if report_dir else None
    out["table"] = text_table(out)
    out["seconds"] = {"load": t1 - t0, "evaluate": t2 - t1, "report": time.perf_counter() - t2}
    return out
