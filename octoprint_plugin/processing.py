"""Process one G-code/mesh pair stored in OctoPrint and store the result beside it.

Runs in the plugin's worker thread. The core writes to a temporary file in the plugin's data
folder; only a complete result reaches OctoPrint's storage (through FileManager.add_file), so a
failure leaves the original and the file list untouched.
"""
from __future__ import annotations

import io
import os
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Optional

from .association import MARKER, is_processed, read_head

METADATA_KEY = "sublayer"
ProgressFn = Callable[[float], None]


class AlreadyProcessed(Exception):
    """The G-code is itself a result of the plugin."""


class ProcessingError(ValueError):
    """The core refused the pair; the message names the files as OctoPrint shows them."""


@dataclass
class Job:
    location: str  # OctoPrint storage, "local"
    gcode: str  # storage path of the slicer's file
    mesh: str  # storage path of the mesh
    output: str  # storage path of the result (== gcode when replacing)
    config: Dict[str, Any] = field(default_factory=dict)
    transform: str = "auto"


def _default_process() -> Callable[..., Dict[str, Any]]:
    # Imported on first use so OctoPrint loads the plugin even while the core is missing.
    from sublayer.core.pipeline import process_file

    return process_file


def full_config(overrides: Dict[str, Any]) -> Dict[str, Any]:
    """The core's complete, validated config: its documented defaults with the user's changes."""
    from sublayer.core.config import merge

    return merge(overrides or {}, source="OctoPrint settings")


def _scalar_stats(stats: Dict[str, Any]) -> Dict[str, Any]:
    """What fits in OctoPrint's metadata YAML: numbers, strings and booleans."""
    out: Dict[str, Any] = {}
    for key, value in (stats or {}).items():
        if isinstance(value, bool) or isinstance(value, (str, int)):
            out[key] = value
        elif isinstance(value, float):
            out[key] = round(value, 6)
        elif hasattr(value, "item"):  # numpy scalar
            out[key] = value.item()
    t_in, t_out = out.get("time_in_s"), out.get("time_out_s")
    if isinstance(t_in, (int, float)) and isinstance(t_out, (int, float)) and t_in > 0:
        out["time_change_pct"] = round(100.0 * (t_out - t_in) / t_in, 3)
    e_in, e_out = out.get("surface_error_in_mm"), out.get("surface_error_out_mm")
    if isinstance(e_in, (int, float)) and isinstance(e_out, (int, float)) and e_in > 0:
        out["surface_error_change_pct"] = round(100.0 * (e_out - e_in) / e_in, 3)
    return out


def _one_line(text: str) -> str:
    return text.replace("\n", " ").replace("\r", " ")


def marker_line(job: Job) -> bytes:
    return MARKER + f" source={_one_line(job.gcode)} mesh={_one_line(job.mesh)}\n".encode("utf-8")


def run_job(
    job: Job,
    file_manager: Any,
    tmp_dir: str,
    progress: Optional[ProgressFn] = None,
    process: Optional[Callable[..., Dict[str, Any]]] = None,
) -> Dict[str, Any]:
    """Process job; return the metadata stored on the result.

    Raises ProcessingError (one line, storage names) when the core refuses the pair or config.
    """
    from octoprint.filemanager.util import StreamWrapper

    process = process or _default_process()
    core_config = full_config(job.config)
    gcode_disk = file_manager.path_on_disk(job.location, job.gcode)
    mesh_disk = file_manager.path_on_disk(job.location, job.mesh)
    if is_processed(read_head(gcode_disk, 8192)):
        raise AlreadyProcessed(job.gcode)

    os.makedirs(tmp_dir, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="sublayer-", suffix=".gcode", dir=tmp_dir)
    os.close(fd)
    started = time.monotonic()
    try:
        try:
            stats = process(
                gcode_disk,
                mesh_disk,
                tmp,
                config=core_config,
                transform=job.transform,
                progress=progress,
                evaluate=True,
            )
        except ValueError as e:  # SublayerError: one line, naming the file on disk
            message = str(e).replace(gcode_disk, job.gcode).replace(mesh_disk, job.mesh)
            raise ProcessingError(message.splitlines()[0] if message else type(e).__name__) from None
        with open(tmp, "rb") as body:
            wrapper = StreamWrapper(
                job.output.rpartition("/")[2], io.BytesIO(marker_line(job)), body
            )
            added = file_manager.add_file(job.location, job.output, wrapper, allow_overwrite=True)
    finally:
        try:
            os.unlink(tmp)
        except OSError:
            pass

    metadata = {
        "processed": True,
        "source": job.gcode,
        "mesh": job.mesh,
        "transform": job.transform,
        "config": job.config,
        "wall_s": round(time.monotonic() - started, 3),
        "stats": _scalar_stats(stats),
    }
    file_manager.set_additional_metadata(job.location, added, METADATA_KEY, metadata, overwrite=True)
    if added != job.gcode:
        file_manager.set_additional_metadata(
            job.location,
            job.gcode,
            METADATA_KEY,
            {"output": added, "mesh": job.mesh},
            merge=True,
            overwrite=False,
        )
    return {"path": added, **metadata}
