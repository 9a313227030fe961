"""A stand-in for daemon.service.Daemon with the contract the API codes against.

Used for the precise API cases (exact errors, token rules) where the real daemon's timing would
only add noise; the browser test and the benchmark use the real daemon. Meshes are really parsed
by sublayer.core.mesh, so "not a mesh" is a real failure, not a flag.
"""
from __future__ import annotations

import copy
import time

import numpy as np

from sublayer.core.mesh import MeshError, load_mesh, parse_transform
from sublayer.daemon.events import EventBus


def standin_config(state_dir: str, **api) -> dict:
    return {
        "printer": {"port": "virtual", "baudrate": 250000},
        "buffer": {"max_layers": 2},
        "octoprint": {"api_key": "hunter2"},   # a secret that /api/config must not show
        "api": {"bind": "127.0.0.1", "port": 0, "token": "", "public_reads": False,
                "max_upload": 1, "state_dir": state_dir, **api},
    }


class StandInDaemon:
    def __init__(self, config: dict, layers: int = 5) -> None:
        self.config = config
        self.bus = EventBus()
        self.mesh: dict | None = None
        self.transform: str | None = None
        self.layer = 0
        self.layers_total = layers
        self.active = True
        self.paused = False
        self.actions: list[str] = []
        self.log: list[dict] = []
        self.calls = 0

    def snapshot(self) -> dict:
        self.calls += 1
        return {
            "host": {"connected": True, "link": "/tmp/standin/printer"},
            "printer": {"connected": True, "port": "virtual", "baudrate": 250000, "state": "printing",
                        "temperatures": {"T0": {"actual": 209.8, "target": 210.0},
                                         "B": {"actual": 60.1, "target": 60.0}}},
            "job": {"active": self.active, "paused": self.paused, "mesh": copy.deepcopy(self.mesh),
                    "transform": self.transform, "layer": self.layer,
                    "layers_total": self.layers_total, "lines_received": 100 * self.layer,
                    "lines_sent": 90 * self.layer, "lines_acked": 89 * self.layer,
                    "buffer_lines": 10, "buffer_layers": 1},
            "counters": {"resends": 1, "errors": 0, "layers_processed": self.layer,
                         "layers_passed": 1, "passed_reasons": {"no_mesh": 1},
                         "lines_per_s": 123.5},
            "last_layer": self.layer_stats(self.layer) if self.layer else None,
            "log": list(self.log[-50:]),
        }

    def layer_stats(self, n: int) -> dict:
        return {"n": n, "z": 0.3 * (n + 1), "passed": False, "reason": None,
                "processing_time": 0.01 * n, "print_time": 2.0, "ordering_time": 0.002,
                "vertices": 400, "vertices_displaced": 40 * n, "max_abs_delta": 0.15,
                "seams": n, "ploughs": 0}

    async def set_mesh(self, name: str, data: bytes, transform: str) -> dict:
        parse_transform(transform)
        mesh, warnings = load_mesh(name, data)
        self.mesh = {"name": name, "faces": int(len(mesh.faces)), "warnings": warnings}
        self.transform = transform
        self.bus.publish("status")
        return dict(self.mesh, transform=transform)

    def clear_mesh(self) -> None:
        self.mesh = None
        self.transform = None
        self.bus.publish("status")

    async def job_action(self, action: str) -> dict:
        if action not in ("cancel", "pause", "resume", "flush"):
            raise ValueError(f"unknown action {action!r}")
        if action == "resume" and not self.paused:
            raise ValueError("not paused")
        self.actions.append(action)
        self.paused = action == "pause"
        if action == "cancel":
            self.active = False
        self.bus.publish("status")
        return {"action": action, "ok": True}

    def layer_detail(self, n: int) -> dict | None:
        if not 0 <= n <= self.layer:
            return None
        t = np.linspace(0, 2 * np.pi, 40)
        z = 0.3 * (n + 1)
        ring = np.stack([100 + 20 * np.cos(t), 100 + 20 * np.sin(t), np.full_like(t, z)], axis=1)
        delta = 0.15 * np.sin(3 * t)
        after = ring.copy()
        after[:, 2] += delta
        return {"n": n, "z": z, "height": 0.3, "passed": False, "before": [ring.tolist()],
                "after": [after.tolist()], "delta": [delta.tolist()], "roles": ["perimeter"],
                "stats": self.layer_stats(n)}

    def advance(self) -> None:
        """One layer printed: what the real daemon publishes as a layer completes."""
        self.layer += 1
        self.bus.publish("layer", **self.layer_stats(self.layer))
        self.bus.publish("log", level="warning", message=f"layer {self.layer} late")
        self.log.append({"time": time.time(), "level": "warning", "message": f"layer {self.layer} late"})
        self.bus.publish("status")


__all__ = ["StandInDaemon", "standin_config", "MeshError"]
