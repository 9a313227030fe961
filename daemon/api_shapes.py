"""The daemon's internal records in the API's published shapes (daemon/openapi.yaml).

The daemon keeps what is cheap for it: a layer's record with `index`, `time_ms`,
`estimated_print_s`, `status` and the engine's `stats`; and a layer's before/after as the G-code
lines themselves. The API publishes LayerStats (n, processing_time, print_time, passed, ...) and
LayerDetail (paths of [x, y, z] with per-vertex delta). Converting here keeps the serial path
free of work only a browser wants, and done lazily, only for layers someone looks at.
Records already in the published shape pass through unchanged.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any, Mapping, Optional

import numpy as np

from sublayer.core import gcode


# The engine's own statistic names (core.antialias, core.order, core.stream) -> LayerStats.
ENGINE_NAMES = {"displaced": "vertices_displaced", "max_delta": "max_abs_delta", "t_order": "ordering_time",
                "seams_after": "seams", "h": "height"}


def layer_stats(info: Optional[Mapping]) -> Optional[dict]:
    if not info:
        return None
    out = {k: v for k, v in info.items() if k not in ("before", "after", "stats")}
    stats = info.get("stats")
    if isinstance(stats, Mapping):
        for k, v in stats.items():
            if k == "passed" and isinstance(v, str):      # the engine skipped the layer: why
                out.setdefault("reason", v)
                out["passed"] = True
                continue
            out.setdefault(k, v)
            if k in ENGINE_NAMES:
                out.setdefault(ENGINE_NAMES[k], v)
    if out.get("reason") is None and isinstance(out.get("passed"), str):
        out["reason"], out["passed"] = out["passed"], True
    if "n" not in out and "index" in info:
        out["n"] = info["index"]
    out.setdefault("passed", info.get("status") == "passed")
    if "processing_time" not in out and isinstance(info.get("time_ms"), (int, float)):
        out["processing_time"] = info["time_ms"] / 1000.0
    if "print_time" not in out and isinstance(info.get("estimated_print_s"), (int, float)):
        out["print_time"] = info["estimated_print_s"]
    return out


def _temperature(reading: Any) -> Any:
    if isinstance(reading, (list, tuple)):
        return {"actual": reading[0] if reading else None, "target": reading[1] if len(reading) > 1 else None}
    return reading


def status(snap: Mapping) -> dict:
    out = dict(snap)
    job = dict(out.get("job") or {})
    if isinstance(job.get("mesh"), str):
        job["mesh"] = {"name": job["mesh"]}
    out["job"] = job
    printer = dict(out.get("printer") or {})
    temps = printer.get("temperatures")
    if isinstance(temps, Mapping):
        printer["temperatures"] = {str(k): _temperature(v) for k, v in temps.items()}
    out["printer"] = printer
    out["last_layer"] = layer_stats(out.get("last_layer"))
    return out


def _is_paths(value: Any) -> bool:
    return isinstance(value, list) and (not value or isinstance(value[0], (list, tuple)))


def _unknown_start() -> gcode.State:
    nan = float("nan")
    return gcode.State(x=nan, y=nan, z=nan)


def _parse(lines: list, start: gcode.State) -> gcode.Program:
    """Parse a layer alone, whose E mode was set long before it: guessed from the E values
    (relative E read as absolute flips sign from move to move; absolute E only grows)."""
    prog = gcode.parse(list(lines), start=replace(start, rel_e=False))
    with_e = ((prog.kind == gcode.MOVE) | (prog.kind == gcode.ARC)) & prog.has_e
    if with_e.any() and np.mean(prog.de[with_e] > 0) < 0.8:
        prog = gcode.parse(list(lines), start=replace(start, rel_e=True))
    return prog


def _paths(lines: list, start: gcode.State) -> list[np.ndarray]:
    """Runs of extruding moves as (k, 3) polylines. Where the layer starts is the end of the
    previous layer's lines when the daemon still has them, else unknown (NaN)."""
    prog = _parse(lines, start)
    start, end = prog.start_xyz, prog.xyz
    moved = np.einsum("ij,ij->i", end[:, :2] - start[:, :2], end[:, :2] - start[:, :2]) > 1e-12
    ext = ((prog.kind == gcode.MOVE) | (prog.kind == gcode.ARC)) & prog.has_e & (prog.de > 0) & moved
    idx = np.flatnonzero(ext)
    if not len(idx):
        return []
    breaks = np.flatnonzero(np.diff(idx) > 1) + 1
    paths = []
    for run in np.split(idx, breaks):
        pts = np.vstack([start[run[0]][None, :], end[run]])
        paths.append(pts[np.isfinite(pts[:, :2]).all(axis=1)])
    return [p for p in paths if len(p) >= 2]


def _nominal_z(raw: Mapping, before: list[np.ndarray], after: list[np.ndarray]) -> float:
    """The flat layer's Z: the record's own, else the median extrusion Z of the slicer's lines.
    A layer whose Z was set in the previous layer's lines (Cura) has none: 0 until told."""
    if isinstance(raw.get("z"), (int, float)):
        return float(raw["z"])
    for paths in (before, after):
        zs = np.concatenate([p[:, 2] for p in paths]) if paths else np.zeros(0)
        zs = zs[np.isfinite(zs)]
        if len(zs):
            return float(np.median(zs))
    return 0.0


def layer_detail(raw: Optional[Mapping], n: int, prev: Optional[Mapping] = None) -> Optional[dict]:
    """LayerDetail of layer n from the daemon's record; `prev` is layer n-1's record, if kept."""
    if raw is None:
        return None
    if _is_paths(raw.get("after")) and "delta" in raw:
        return {"n": n, **raw}

    def start(key: str) -> gcode.State:
        lines = (prev or {}).get(key)
        return _parse(lines, _unknown_start()).end if lines and not _is_paths(lines) else _unknown_start()

    before = _paths(raw.get("before") or [], start("before"))
    after = _paths(raw.get("after") or [], start("after"))
    z = _nominal_z(raw, before, after)
    for p in before + after:
        p[~np.isfinite(p[:, 2]), 2] = z
    stats = layer_stats(raw) or {}
    return {
        "n": n, "z": z, "passed": bool(stats.get("passed", raw.get("status") == "passed")),
        "before": [np.round(p, 3).tolist() for p in before],
        "after": [np.round(p, 3).tolist() for p in after],
        "delta": [np.round(p[:, 2] - z, 4).tolist() for p in after],
        "stats": stats,
    }
