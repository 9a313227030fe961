"""The plugin's settings: defaults, and the translation to the core's config dict.

The processing sections (nozzle, antialias, order) mirror config.yaml key for key, with the
same defaults, so a value means the same thing in OctoPrint's dialog and in `sublayer process
--config`. Only values the user changed are handed to the core: an untouched nozzle width must
not override the width the core reads from the G-code header.
"""
from __future__ import annotations

import copy
from typing import Any, Dict, List, Tuple

MODES = ("upload", "live", "both")
OUTPUT_NAMING = ("suffix", "replace")
OUTPUT_SUFFIX = ".aa"

# The sections handed to the core, with config.yaml's defaults (units there).
CORE_DEFAULTS: Dict[str, Dict[str, Any]] = {
    "nozzle": {
        "width": 0.8,  # mm
        "outer_diameter": 1.25,  # mm
        "side_angle": 45,  # degrees
    },
    "antialias": {
        "slicing_plane": 0.5,  # fraction of h
        "min_thickness": 0.5,  # fraction of h
        "max_thickness": 1.5,  # fraction of h
        "min_thickness_w": 0.05,  # fraction of w
        "max_thickness_w": 1.1,  # fraction of w
        "resample": 1.0,  # fraction of w
        "merge_tolerance": 0.005,  # mm
        "min_feedrate": 13,  # mm/s
        "overlap_reduction": True,
        "travel_clearance": 0.2,  # mm
    },
    "order": {
        "enabled": True,
        "time_budget": 100,  # ms per layer
        "seam_distance": 4.0,  # multiples of w
        "reverse_perimeters": False,
    },
}

PLUGIN_DEFAULTS: Dict[str, Any] = {
    "mode": "upload",  # upload | live | both
    "auto_process": True,  # process a G-code with a mesh as soon as both are uploaded
    "output_naming": "suffix",  # suffix: NAME.aa.gcode next to NAME.gcode; replace: overwrite NAME.gcode
    "transform": "auto",  # mesh placement handed to the core and the daemon
    "daemon": {
        "url": "http://127.0.0.1:8765",  # the daemon's HTTP API
        "token": "",  # X-Api-Key for the daemon's state-changing requests
        "link": "/run/sublayer/printer",  # the daemon's host link (pty symlink) OctoPrint connects to
        "timeout": 2.0,  # s per request to the daemon
    },
}


def settings_defaults() -> Dict[str, Any]:
    """Everything SettingsPlugin.get_settings_defaults returns (a fresh copy each call)."""
    result = copy.deepcopy(PLUGIN_DEFAULTS)
    result.update(copy.deepcopy(CORE_DEFAULTS))
    return result


def _coerce(value: Any, default: Any, key: str) -> Any:
    """Settings posted from the browser arrive as strings or numbers; give the core its types."""
    if isinstance(default, bool):
        if isinstance(value, str):
            return value.strip().lower() in ("1", "true", "yes", "on")
        return bool(value)
    if isinstance(default, (int, float)):
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"setting {key}: {value!r} is not a number") from None
        if isinstance(default, int) and number.is_integer():
            return int(number)
        return number
    return value


def normalise(data: Dict[str, Any]) -> Tuple[Dict[str, Any], List[str]]:
    """Settings as posted by the dialog (numbers arrive as strings) with the core's types.

    Returns the cleaned data and one message per value that was refused (and left out, so the
    stored value stays what it was).
    """
    clean = copy.deepcopy(data)
    errors: List[str] = []
    for key, allowed in (("mode", MODES), ("output_naming", OUTPUT_NAMING)):
        if key in clean and clean[key] not in allowed:
            errors.append(f"setting {key}: {clean.pop(key)!r} is not one of {', '.join(allowed)}")
    for section, defaults in CORE_DEFAULTS.items():
        given = clean.get(section)
        if not isinstance(given, dict):
            continue
        for key in list(given):
            if key not in defaults or given[key] is None or given[key] == "":
                continue
            try:
                given[key] = _coerce(given[key], defaults[key], f"{section}.{key}")
            except ValueError as e:
                errors.append(str(e))
                del given[key]
    return clean, errors


def core_config(settings: Dict[str, Any]) -> Dict[str, Any]:
    """The core's config dict from the plugin's settings: only the keys that differ from defaults."""
    result: Dict[str, Dict[str, Any]] = {}
    for section, defaults in CORE_DEFAULTS.items():
        given = settings.get(section) or {}
        for key, default in defaults.items():
            if key not in given or given[key] is None or given[key] == "":
                continue
            value = _coerce(given[key], default, f"{section}.{key}")
            if value != default:
                result.setdefault(section, {})[key] = value
    return result


def output_path(gcode_path: str, naming: str) -> str:
    """Storage path of the processed file: NAME.aa.gcode beside NAME.gcode, or NAME.gcode itself."""
    if naming == "replace":
        return gcode_path
    if naming != "suffix":
        raise ValueError(f"setting output_naming: {naming!r} is not one of {OUTPUT_NAMING}")
    folder, _, name = gcode_path.rpartition("/")
    stem, dot, ext = name.rpartition(".")
    if not dot:
        stem, ext = name, "gcode"
    out = f"{stem}{OUTPUT_SUFFIX}.{ext}"
    return f"{folder}/{out}" if folder else out
