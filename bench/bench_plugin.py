"""OctoPrint plugin benchmark: upload-to-processed time through OctoPrint vs the core alone,
and OctoPrint's responsiveness (GET /api/version latency) while the plugin's worker runs.

    .venv/bin/python bench/bench_plugin.py [--runs N] [--gcode FILE --mesh FILE]

Default job: the Kitten, paper-sized (bench/out/kitten60_h0.4_n0.6_prusa.gcode with
bench/out/kitten60.stl, built by bench/make_jobs.py kitten when missing).
Through OctoPrint: a real `octoprint serve` (tests/octoprint_env.py); the mesh is uploaded
first, the clock starts when the G-code upload starts and stops when NAME.aa.gcode is listed
with its Sublayer metadata. Direct: sublayer.core.pipeline.process_file on the same files in
this process. Runs alternate (direct, OctoPrint, direct, ...) so both see the same machine load;
medians are compared as a ratio. Latency: a client requests /api/version every 20 ms while a
job is processed, and once with OctoPrint idle for the baseline.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))

from octoprint_env import OctoPrintServer, wait_for  # noqa: E402

OUT = os.path.join(ROOT, "bench", "out")
KITTEN_GCODE = os.path.join(OUT, "kitten60_h0.4_n0.6_prusa.gcode")
KITTEN_MESH = os.path.join(OUT, "kitten60.stl")


def ensure_kitten() -> None:
    if not (os.path.exists(KITTEN_GCODE) and os.path.exists(KITTEN_MESH)):
        subprocess.run([sys.executable, os.path.join(ROOT, "bench", "make_jobs.py"), "kitten"], check=True)


def direct(gcode: str, mesh: str) -> float:
    from sublayer.core.pipeline import process_file

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        process_file(gcode, mesh, os.path.join(tmp, "out.gcode"))
        return time.perf_counter() - t0


def through_octoprint(server: OctoPrintServer, gcode: str, mesh: str, tag: str) -> float:
    ext = os.path.splitext(mesh)[1]
    server.upload(mesh, name=f"{tag}{ext}")
    t0 = time.perf_counter()
    server.upload(gcode, name=f"{tag}.gcode")

    def ready():
        info = server.file_info(f"{tag}.aa.gcode")
        return info is not None and "sublayer" in info

    wait_for(ready, 600, 0.05, f"{tag}.aa.gcode")
    return time.perf_counter() - t0


class LatencyProbe:
    """GET /api/version every `interval` s in a thread; latencies in ms."""

    def __init__(self, server: OctoPrintServer, interval: float = 0.02) -> None:
        self.server, self.interval = server, interval
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import requests

        session = requests.Session()
        headers = {"X-Api-Key": self.server.api_key}
        while not self._stop.is_set():
            t0 = time.perf_counter()
            session.get(self.server.url + "/api/version", headers=headers, timeout=30).raise_for_status()
            self.samples.append(1000 * (time.perf_counter() - t0))
            self._stop.wait(self.interval)

    def __enter__(self) -> "LatencyProbe":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(30)


def pct(samples: list[float], q: float) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, int(round(q / 100 * (len(ordered) - 1))))]


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=2, help="runs of each kind (default 2)")
    parser.add_argument("--gcode", default=None)
    parser.add_argument("--mesh", default=None)
    args = parser.parse_args()
    if args.gcode is None:
        ensure_kitten()
    gcode, mesh = args.gcode or KITTEN_GCODE, args.mesh or KITTEN_MESH
    print(f"machine: {os.cpu_count()} cores, {cpu_model()}")
    print(f"job: {os.path.relpath(gcode, ROOT)} ({os.path.getsize(gcode) / 1e6:.2f} MB) "
          f"with {os.path.relpath(mesh, ROOT)}")

    basedir = tempfile.mkdtemp(prefix="bench-octoprint-")
    server = OctoPrintServer(basedir)
    t0 = time.perf_counter()
    server.start()
    print(f"octoprint serve ready in {time.perf_counter() - t0:.1f} s")
    try:
        direct(gcode, mesh)  # warm-up: imports, embree, page cache
        through_octoprint(server, gcode, mesh, "warmup")
        d, o = [], []
        for i in range(args.runs):
            d.append(direct(gcode, mesh))
            o.append(through_octoprint(server, gcode, mesh, f"run{i}"))
            print(f"run {i}: process_file {d[-1]:.2f} s, through OctoPrint {o[-1]:.2f} s")
        md, mo = statistics.median(d), statistics.median(o)
        print(f"upload-to-processed: process_file median {md:.2f} s, through OctoPrint median {mo:.2f} s, "
              f"ratio {mo / md:.2f}x (target <= 1.5x)")

        with LatencyProbe(server) as idle:
            time.sleep(3)
        with LatencyProbe(server) as busy:
            busy_s = through_octoprint(server, gcode, mesh, "probe")
        print(f"GET /api/version idle: n={len(idle.samples)} p50 {pct(idle.samples, 50):.1f} ms "
              f"p99 {pct(idle.samples, 99):.1f} ms max {max(idle.samples):.1f} ms")
        print(f"GET /api/version while processing ({busy_s:.1f} s): n={len(busy.samples)} "
              f"p50 {pct(busy.samples, 50):.1f} ms p99 {pct(busy.samples, 99):.1f} ms "
              f"max {max(busy.samples):.1f} ms (target p99 < 200 ms)")
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
