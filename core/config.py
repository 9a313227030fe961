"""The configuration: defaults come from the documented config.yaml itself (shipped as
core/defaults.yaml, a link to it), so the documentation and the code cannot drift apart.

A user's file may omit any key; an unknown key or a value of the wrong type is an error that
names the key, because a typo in a printer config should never be silently ignored.
"""
from __future__ import annotations

import copy
import os
from functools import lru_cache
from importlib import resources
from typing import Any, Mapping

import yaml

from .errors import ConfigError

# Keys whose value must be > 0 (units in config.yaml).
_POSITIVE = {
    "nozzle.width", "nozzle.outer_diameter", "nozzle.side_angle", "antialias.resample",
    "antialias.min_feedrate", "printer.baudrate", "buffer.max_layers", "buffer.max_lines",
    "buffer.layer_deadline", "order.time_budget", "order.seam_distance", "evaluate.samples",
    "api.max_upload", "evaluate.max_error",
}
_FRACTIONS = {"antialias.slicing_plane"}


@lru_cache(maxsize=1)
def _defaults() -> dict:
    text = resources.files(__package__).joinpath("defaults.yaml").read_text()
    return yaml.safe_load(text)


def defaults() -> dict:
    """A fresh copy of the documented defaults."""
    return copy.deepcopy(_defaults())


def _check(key: str, default: Any, value: Any, source: str) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true or false, got {value!r}", source)
        return value
    if isinstance(default, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}", source)
        if key in _POSITIVE and value <= 0:
            raise ConfigError(key, f"must be > 0, got {value!r}", source)
        if key in _FRACTIONS and not 0 <= value <= 1:
            raise ConfigError(key, f"must be within 0..1, got {value!r}", source)
        return float(value) if isinstance(default, float) else value
    if isinstance(default, str):
        if value is None:        # "key:" with nothing after it: unset
            return ""
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise ConfigError(key, f"expected text, got {value!r}", source)
        return str(value)
    if isinstance(default, list):
        if not isinstance(value, list):
            raise ConfigError(key, f"expected a list, got {value!r}", source)
        return list(value)
    return value


def merge(user: Mapping | None, base: Mapping | None = None, source: str = "config") -> dict:
    """Overlay `user` on `base` (default: the documented defaults), validating every key."""
    out = copy.deepcopy(dict(base)) if base is not None else defaults()
    if user is None:
        return out
    if not isinstance(user, Mapping):
        raise ConfigError("(top)", "expected a mapping of sections", source)
    ref = _defaults()
    for section, values in user.items():
        if section not in ref:
            raise ConfigError(str(section), f"unknown section (known: {', '.join(ref)})", source)
        if not isinstance(values, Mapping):
            raise ConfigError(str(section), "expected a mapping of keys", source)
        for key, value in values.items():
            full = f"{section}.{key}"
            if key not in ref[section]:
                raise ConfigError(full, "unknown key", source)
            default = ref[section][key]
            if isinstance(default, Mapping):
                if not isinstance(value, Mapping):
                    raise ConfigError(full, "expected a mapping", source)
                for sub, subv in value.items():
                    if sub not in default:
                        raise ConfigError(f"{full}.{sub}", "unknown key", source)
                    out[section][key][sub] = _check(f"{full}.{sub}", default[sub], subv, source)
            else:
                out[section][key] = _check(full, default, value, source)
    return out


def load(path: str | os.PathLike | None) -> dict:
    """Read and validate a config file; None gives the defaults."""
    if path is None:
        return defaults()
    name = os.fspath(path)
    try:
        with open(name, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except OSError as exc:
        raise ConfigError("(file)", exc.strerror or str(exc), name) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "(file)"
        raise ConfigError(where, "not valid YAML", name) from None
    return merge(data or {}, source=name)


def set_dotted(config: dict, dotted: str, value: Any) -> dict:
    """Command-line override `section.key=value`, validated like the file."""
    section, _, key = dotted.partition(".")
    return merge({section: {key: value}}, base=config, source="command line")
