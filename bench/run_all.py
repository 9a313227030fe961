"""`make bench`: build the benchmark jobs if needed, then run every benchmark in turn.

Each script prints its figures; the ones that record write their section of bench/RESULTS.md.
The jobs need prusa-slicer (Debian package) and the meshes in ../shared/meshes.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCRIPTS = ["bench_raycast.py", "bench_core.py", "bench_order.py", "bench_evaluate.py",
           "bench_daemon.py", "bench_api.py", "bench_plugin.py"]


def main() -> int:
    if not (HERE / "out" / "kitten60.stl").exists():
        subprocess.run([sys.executable, str(HERE / "make_jobs.py")], check=True)
    failed = []
    for name in sys.argv[1:] or SCRIPTS:
        print(f"\n===== {name}", flush=True)
        if subprocess.run([sys.executable, str(HERE / name)]).returncode != 0:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
