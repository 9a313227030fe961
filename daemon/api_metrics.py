"""The daemon snapshot as Prometheus text (exposition format 0.0.4), for GET /metrics.

Counters end in _total, gauges do not; names are sublayer_*. A missing or non-numeric value is
left out rather than reported as 0, so a graph shows a gap instead of a lie.
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Optional

_JOB_GAUGES = [
    ("layer", "sublayer_job_layer", "Index of the layer being printed"),
    ("layers_total", "sublayer_job_layers", "Layers in the job, when known"),
    ("buffer_lines", "sublayer_buffer_lines", "Lines buffered ahead of the printer"),
    ("buffer_layers", "sublayer_buffer_layers", "Layers buffered ahead of the printer"),
]
_JOB_COUNTERS = [
    ("lines_received", "sublayer_lines_received_total", "Lines received from the host"),
    ("lines_sent", "sublayer_lines_sent_total", "Lines sent to the printer"),
    ("lines_acked", "sublayer_lines_acked_total", "Lines acknowledged by the printer"),
]
_COUNTERS = [
    ("resends", "sublayer_resends_total", "Resend requests"),
    ("errors", "sublayer_errors_total", "Errors reported"),
    ("layers_processed", "sublayer_layers_processed_total", "Layers anti-aliased"),
]
_LAST_LAYER = [
    ("processing_time", "sublayer_last_layer_processing_seconds", "Engine time of the last layer"),
    ("print_time", "sublayer_last_layer_print_seconds", "Estimated print time of the last layer"),
    ("max_abs_delta", "sublayer_last_layer_max_abs_delta_mm", "Largest |delta| in the last layer"),
    ("vertices_displaced", "sublayer_last_layer_vertices_displaced", "Vertices moved in the last layer"),
]


def _num(value: Any) -> Optional[float]:
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, (int, float)) and math.isfinite(value):
        return float(value)
    return None


def _label(value: Any) -> str:
    return str(value).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _fmt(value: float) -> str:
    return str(int(value)) if value.is_integer() and abs(value) < 1e15 else repr(value)


class _Writer:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def metric(self, name: str, kind: str, help_: str,
               samples: Iterable[tuple[Mapping[str, Any], Any]]) -> None:
        rows = [(labels, _num(v)) for labels, v in samples]
        rows = [(labels, v) for labels, v in rows if v is not None]
        if not rows:
            return
        self.lines.append(f"# HELP {name} {help_}")
        self.lines.append(f"# TYPE {name} {kind}")
        for labels, v in rows:
            tag = ",".join(f'{k}="{_label(x)}"' for k, x in labels.items())
            self.lines.append(f"{name}{{{tag}}} {_fmt(v)}" if tag else f"{name} {_fmt(v)}")

    def one(self, name: str, kind: str, help_: str, value: Any) -> None:
        self.metric(name, kind, help_, [({}, value)])


def _temperatures(temps: Any) -> list[tuple[dict, Any]]:
    rows = []
    for sensor, reading in (temps or {}).items() if isinstance(temps, Mapping) else []:
        if isinstance(reading, Mapping):
            pairs = [("actual", reading.get("actual")), ("target", reading.get("target"))]
        elif isinstance(reading, (list, tuple)):
            pairs = list(zip(("actual", "target"), reading))
        else:
            pairs = [("actual", reading)]
        rows += [({"sensor": sensor, "kind": kind}, v) for kind, v in pairs]
    return rows


def render_metrics(snapshot: Mapping, api_stats: Mapping) -> str:
    w = _Writer()
    host, printer = snapshot.get("host") or {}, snapshot.get("printer") or {}
    job, counters = snapshot.get("job") or {}, snapshot.get("counters") or {}
    w.one("sublayer_host_connected", "gauge", "1 if the print host has the pty open", host.get("connected"))
    w.one("sublayer_printer_connected", "gauge", "1 if the printer's serial port is open", printer.get("connected"))
    w.metric("sublayer_printer_state", "gauge", "Printer state (1 for the current one)",
             [({"state": printer["state"]}, 1)] if printer.get("state") else [])
    w.metric("sublayer_temperature_celsius", "gauge", "Temperatures reported by the printer",
             _temperatures(printer.get("temperatures")))
    w.one("sublayer_job_active", "gauge", "1 while a job is streaming", job.get("active"))
    w.one("sublayer_job_paused", "gauge", "1 while the job is paused", job.get("paused"))
    w.one("sublayer_mesh_loaded", "gauge", "1 if a mesh is loaded (anti-aliasing on)", job.get("mesh") is not None)
    for key, name, help_ in _JOB_GAUGES:
        w.one(name, "gauge", help_, job.get(key))
    for key, name, help_ in _JOB_COUNTERS:
        w.one(name, "counter", help_, job.get(key))
    for key, name, help_ in _COUNTERS:
        w.one(name, "counter", help_, counters.get(key))
    reasons = counters.get("passed_reasons") or {}
    w.metric("sublayer_layers_passed_total", "counter", "Layers sent unmodified, by reason",
             [({"reason": r}, n) for r, n in reasons.items()] if reasons
             else [({}, counters.get("layers_passed"))])
    w.one("sublayer_lines_per_second", "gauge", "Lines per second sent to the printer", counters.get("lines_per_s"))
    last = snapshot.get("last_layer") or {}
    for key, name, help_ in _LAST_LAYER:
        w.one(name, "gauge", help_, last.get(key))
    w.one("sublayer_api_websocket_clients", "gauge", "Connected dashboard WebSockets", api_stats.get("ws_clients"))
    w.one("sublayer_api_events_dropped_total", "counter", "Events dropped for slow subscribers",
          api_stats.get("events_dropped"))
    return "\n".join(w.lines) + "\n"
