"""The comparison report: a side-by-side text table, PNG error maps and a self-contained HTML page.

Two maps per file, on one fixed scale 0..evaluate.max_error mm for every file so that files
can be compared by eye. Top view: a dense grid, |printed top - model's topmost surface| at each
XY (grey: model there, no bead). Side view: from the front (-Y), every mesh sample coloured by
its distance to the printed surface along the normal (core.surface_error), nearer samples over
farther ones; samples the printed-surface model cannot judge (undersides, hidden faces) grey.

The page has no external resources: inline CSS, images as files next to it (relative links).
Rendering uses matplotlib's Agg canvas directly (no pyplot), so it is safe in worker threads.
"""
from __future__ import annotations

import html
import io
import math
import os
import re

import numpy as np

from .errors import SublayerError

BAND_ORDER = ("0-5", "5-15", "15-30", "30-45", "top", "mesh")


def _fmt_time(s: float | None) -> str:
    if s is None or not math.isfinite(s):
        return "-"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else f"{m}m{sec:02d}s"


def _fmt_mm(v: float | None, digits: int = 3) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _fmt_int(v: int | None) -> str:
    return "-" if v is None else f"{v:,}"


def table_rows(summary: dict) -> tuple[list[str], list[tuple[str, list[str]]]]:
    """Header (file names) and rows (label, one cell per file) of the comparison table."""
    files = summary["files"]
    names = [f["name"] for f in files]
    rows: list[tuple[str, list[str]]] = [
        ("layers", [_fmt_int(f["layers"]) for f in files]),
        ("lines", [_fmt_int(f["lines"]) for f in files]),
        ("print time", [_fmt_time(f["time"]) for f in files]),
        ("slicer's estimate", [_fmt_time(f["time_slicer"]) for f in files]),
        ("time ratio to first", ["-" if f["time_ratio"] is None else f"{f['time_ratio']:.3f}" for f in files]),
    ]
    for band in BAND_ORDER:
        label = {"top": "all top-facing", "mesh": "whole mesh (visible)"}.get(band, f"{band} deg")
        stats = [f["bands"].get(band, {}) for f in files]
        if all(s.get("samples", 0) == 0 for s in stats):
            continue
        rows.append((f"{label}: vertical mean |e| mm", [_fmt_mm(s["vertical"]["mean"]) for s in stats]))
        rows.append((f"{label}: vertical P95 / max mm",
                     [f"{_fmt_mm(s['vertical']['p95'])} / {_fmt_mm(s['vertical']['max'])}" for s in stats]))
        rows.append((f"{label}: normal mean |e| / RMS mm",
                     [f"{_fmt_mm(s['normal']['mean'])} / {_fmt_mm(s['normal']['rms'])}" for s in stats]))
        rows.append((f"{label}: samples (covered %)",
                     [f"{s['samples']:,} ({_pct(s['vertical']['coverage'])})" for s in stats]))
    rows.append(("ploughs", [_fmt_int(f["ploughs"]) for f in files]))
    rows.append(("drags", [_fmt_int(f["drags"]) for f in files]))
    return names, rows


def _pct(v: float) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{100 * v:.0f}%"


def text_table(summary: dict, width: int = 22) -> str:
    """The side-by-side table for a terminal: one column per file."""
    names, rows = table_rows(summary)
    label_w = max(len(r[0]) for r in rows)
    cols = [n if len(n) <= width else n[: width - 1] + "~" for n in names]
    cw = [max(len(c), *(len(r[1][i]) for r in rows)) for i, c in enumerate(cols)]
    out = ["  ".join([" " * label_w] + [c.rjust(w) for c, w in zip(cols, cw)])]
    for label, cells in rows:
        out.append("  ".join([label.ljust(label_w)] + [c.rjust(w) for c, w in zip(cells, cw)]))
    return "\n".join(out)


def _figure():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.8), dpi=100)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.1, top=0.93)
    return fig, fig.add_subplot(1, 1, 1)


def _png(fig, sc, label: str) -> bytes:
    cb = fig.colorbar(sc, ax=fig.axes[0], shrink=0.85)
    cb.set_label(label)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def top_map(top, hf, max_error: float, title: str) -> bytes:
    """Dense top view: |printed top - model top| on a grid (the model's topmost surface seen
    from above); grey where the model is but no bead covers it."""
    nx, ny = top.z.shape
    cx = top.origin[0] + (np.arange(nx) + 0.5) * top.cell
    cy = top.origin[1] + (np.arange(ny) + 0.5) * top.cell
    xy = np.stack(np.meshgrid(cx, cy, indexing="ij"), -1).reshape(-1, 2)
    printed = hf.at(xy).reshape(nx, ny)
    model = np.isfinite(top.z)
    both = model & np.isfinite(printed)
    err = np.where(both, np.abs(printed - np.where(model, top.z, 0.0)), np.nan)
    fig, ax = _figure()
    extent = (top.origin[0], top.origin[0] + nx * top.cell, top.origin[1], top.origin[1] + ny * top.cell)
    bare = np.where(model & ~both, 1.0, np.nan)
    ax.imshow(bare.T, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=4, interpolation="nearest")
    im = ax.imshow(np.minimum(err, max_error).T, origin="lower", extent=extent, cmap="viridis",
                   vmin=0.0, vmax=max_error, interpolation="nearest")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(f"{title}: top view", fontsize=10)
    return _png(fig, im, "vertical distance to printed surface (mm)")


def side_map(errors, max_error: float, title: str) -> bytes:
    """Side view from the front (-Y): every sample, nearer ones drawn over farther ones,
    coloured by |normal error|; grey where the model cannot be judged (undersides, hidden)."""
    s = errors.samples
    e = np.abs(errors.normal)
    judged = s.visible & np.isfinite(e)
    u, v, depth = s.points[:, 0], s.points[:, 2], -s.points[:, 1]
    fig, ax = _figure()
    size = float(np.clip(60000.0 / max(1, len(u)), 1.0, 12.0))
    order = np.argsort(depth, kind="stable")
    colours = np.where(judged, np.minimum(np.nan_to_num(e), max_error), np.nan)[order]
    from matplotlib import colormaps
    cmap = colormaps["viridis"].with_extremes(bad="#d0d0d0")
    sc = ax.scatter(u[order], v[order], c=colours, s=size, cmap=cmap, vmin=0.0, vmax=max_error,
                    linewidths=0, plotnonfinite=True)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_title(f"{title}: side view", fontsize=10)
    return _png(fig, sc, "distance to printed surface along the normal (mm)")


def error_maps(evaluation, index: int, max_error: float) -> tuple[bytes, bytes]:
    """(top view PNG, side view PNG) of one file on the fixed colour scale."""
    f = evaluation.files[index]
    return top_map(evaluation.top, f.heightfield, max_error, f.name), side_map(f.errors, max_error, f.name)


def _slug(name: str, used: set) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", os.path.splitext(name)[0]) or "file"
    slug, k = base, 1
    while slug in used:
        k += 1
        slug = f"{base}_{k}"
    used.add(slug)
    return slug


_CSS = """body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th:first-child,td:first-child{text-align:left}thead th{background:#f0f0f0}
.maps{display:flex;flex-wrap:wrap;gap:1em}.maps figure{margin:0}.maps img{max-width:100%;height:auto}
.note{color:#555;font-size:.9em;max-width:60em}"""


def render_html(summary: dict, images: list[tuple[str, str, str]], max_error: float) -> str:
    """The page: the table, then per file its (name, top PNG file, side PNG file)."""
    names, rows = table_rows(summary)
    esc = html.escape
    head = "".join(f"<th>{esc(n)}</th>" for n in names)
    body = "".join("<tr><td>" + esc(label) + "</td>" + "".join(f"<td>{esc(c)}</td>" for c in cells)
                   + "</tr>" for label, cells in rows)
    figs = []
    for name, top, side in images:
        figs.append(f"<h3>{esc(name)}</h3><div class=\"maps\">"
                    f"<figure><img src=\"{esc(top)}\" alt=\"{esc(name)} top view\"></figure>"
                    f"<figure><img src=\"{esc(side)}\" alt=\"{esc(name)} side view\"></figure></div>")
    samples = summary.get("samples", 0)
    note = (f"Mesh {esc(str(summary.get('mesh', '')))}: {samples:,} samples, "
            f"{summary.get('visible', 0):,} visible from above. Vertical error = printed top minus "
            f"model surface at the same XY (slopes up to 45 degrees); normal error = distance along the "
            f"model's normal. Colour scale 0 to {max_error:g} mm on every map; grey = not judged "
            f"(undersides and hidden faces). Print time from a motion-planner estimate with the file's "
            f"M201/M203/M204/M205 limits.")
    return ("<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>Sublayer evaluation</title>"
            f"<style>{_CSS}</style></head><body><h1>Sublayer evaluation</h1>"
            f"<p class=\"note\">{note}</p><table><thead><tr><th></th>{head}</tr></thead>"
            f"<tbody>{body}</tbody></table>{''.join(figs)}</body></html>\n")


def write_report(report_dir: str, evaluation, config: dict) -> str:
    """Write index.html and two PNGs per file into report_dir; return the page's path."""
    max_error = float(config["evaluate"]["max_error"])
    try:
        os.makedirs(report_dir, exist_ok=True)
    except OSError as exc:
        raise SublayerError(f"{report_dir}: {exc.strerror or exc}") from None
    summary = evaluation.summary()
    used: set = set()
    images = []
    for k, f in enumerate(evaluation.files):
        slug = _slug(f.name, used)
        top, side = error_maps(evaluation, k, max_error)
        names = (f"{slug}_top.png", f"{slug}_side.png")
        for fname, data in zip(names, (top, side)):
            with open(os.path.join(report_dir, fname), "wb") as fh:
                fh.write(data)
        images.append((f.name, *names))
    page = os.path.join(report_dir, "index.html")
    with open(page, "w", encoding="utf-8") as fh:
        fh.write(render_html(summary, images, max_error))
    return page


def evaluate_files(mesh_path: str, gcode_paths: list[str], report_dir: str | None,
                   config: dict | None = None, transform: str = "auto", backend: str = "auto",
                   interference: bool = True) -> dict:
    """Same as core.evaluate.evaluate_files (kept here so `make demo` can import it from either)."""
    from .evaluate import evaluate_files as run
    return run(mesh_path, gcode_paths, report_dir, config, transform, backend, interference)
