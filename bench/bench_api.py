"""API benchmark: status latency and WebSocket fan-out under load, and what that load costs the
host -> printer stream.

Four processes on real ptys, as in production: the instant-ok printer and the ping-pong host of
bench_daemon.py, the daemon with its API, and a load process with 10 WebSocket clients (the
dashboards) firing 1,000 GET /api/status from 10 concurrent connections. Each trial streams the
job without pause. Requests come in 0.5 s slices, on and off in turn, and the host's rate in the
"on" slices is compared with the "off" slices between them, so drift of the shared machine
cancels out; the WebSockets are compared with the quiet seconds before and after them. A control
with empty slices shows the measurement's own noise.

    .venv/bin/python bench/bench_api.py [--trials 3] [--max-share 0.03]
"""
from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from typing import Callable

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_daemon import Host, daemon_config, job, numbered, start_printer  # noqa: E402

TOKEN = "bench-token"
CLIENTS = 10
REQUESTS = 1000
SLICE = 0.5          # s, requests on / off in turn


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_daemon_with_api(cfg: dict, ready) -> None:
    from sublayer.daemon.api import start_api
    from sublayer.daemon.service import Daemon

    async def main() -> None:
        d = Daemon(cfg)
        await d.start()
        await start_api(d, cfg)
        while d.printer.state != "operational":
            await asyncio.sleep(0.01)
        ready.set()
        await asyncio.Event().wait()

    asyncio.run(main())


def run_load(port: int, go, done_q, n_ws: int, n_requests: int, sliced: bool = True) -> None:
    """n_ws WebSocket clients (dashboards) and n_requests GET /api/status over 10 connections."""
    import aiohttp

    async def main() -> None:
        base = f"http://127.0.0.1:{port}"
        headers = {"X-Api-Key": TOKEN}
        counts = [0] * max(n_ws, 1)
        await asyncio.get_running_loop().run_in_executor(None, go.wait)
        t_go = time.monotonic()
        latencies: list[float] = []
        async with aiohttp.ClientSession(headers=headers) as session:
            sockets = [await session.ws_connect(f"{base}/api/events") for _ in range(n_ws)]

            async def read(i: int, ws) -> None:
                async for _ in ws:
                    counts[i] += 1

            readers = [asyncio.ensure_future(read(i, ws)) for i, ws in enumerate(sockets)]
            t_ws0 = time.monotonic()

            # Requests come in slices, on and off in turn, so the stream's rate with and without
            # them is measured interleaved; a slice ends only when its requests have answered.
            on, state = asyncio.Event(), {"inflight": 0, "done": False}
            slices: dict[str, list] = {"on": [], "off": []}

            async def toggle(cycles: int) -> None:
                k = 0
                while not state["done"] and (not cycles or k < cycles):
                    t = time.monotonic()
                    on.set()
                    await asyncio.sleep(SLICE)
                    on.clear()
                    while state["inflight"]:
                        await asyncio.sleep(0.001)
                    slices["on"].append((t, time.monotonic()))
                    t = time.monotonic()
                    await asyncio.sleep(SLICE)
                    slices["off"].append((t, time.monotonic()))
                    k += 1

            async def worker() -> None:
                async with aiohttp.ClientSession(headers=headers) as own:
                    for _ in range(n_requests // CLIENTS):
                        await on.wait()
                        state["inflight"] += 1
                        t = time.perf_counter()
                        async with own.get(f"{base}/api/status") as r:
                            await r.read()
                            assert r.status == 200, r.status
                        latencies.append(time.perf_counter() - t)
                        state["inflight"] -= 1

            if n_requests and not sliced:
                on.set()
                await asyncio.gather(*(worker() for _ in range(CLIENTS)))
            elif n_requests:
                toggler = asyncio.ensure_future(toggle(0))
                await asyncio.gather(*(worker() for _ in range(CLIENTS)))
                state["done"] = True
                await toggler
            elif n_ws:                  # dashboards only: connected the whole window
                await asyncio.sleep(4.0)
            else:                       # the control: slices with nothing in them
                await toggle(6)
            t1 = time.monotonic()
            ws_rate = sum(counts) / max(n_ws, 1) / (t1 - t_ws0) if n_ws else 0.0
            for ws in sockets:
                await ws.close()
            for r in readers:
                r.cancel()
        done_q.put({"t0": t_go, "t1": t1, "lat": latencies, "ws_msgs_per_client_s": ws_rate, **slices})

    asyncio.run(main())


def stream(link: str, lines: list[str], done: Callable[[], bool]) -> list[float]:
    """Ping-pong the job (repeated) until done(); the monotonic time of every ok."""
    host = Host(link)
    try:
        os.write(host.fd, numbered(0, "M110 N0"))
        host.wait_ok()
        stamps: list[float] = []
        n = 0
        while not done():
            for cmd in lines[:500]:
                n += 1
                os.write(host.fd, numbered(n, cmd))
                host.wait_ok()
                stamps.append(time.monotonic())
            lines = lines[500:] + lines[:500]
        return stamps
    finally:
        host.close()


def rate(stamps: list[float], t0: float, t1: float) -> float:
    return sum(1 for t in stamps if t0 <= t <= t1) / (t1 - t0)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (utime and stime in /proc/<pid>/stat)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def idle_cost(pid: int, port: int, n_ws: int, n_requests: int) -> dict:
    """The daemon's own CPU for a load with no print streaming: robust to the machine's noise."""
    go, q = mp.Event(), mp.Queue()
    load = mp.Process(target=run_load, args=(port, go, q, n_ws, n_requests, False), daemon=True)
    load.start()
    time.sleep(1.0)
    c0 = cpu_seconds(pid)
    go.set()
    r = q.get(timeout=120)
    c1 = cpu_seconds(pid)
    load.join(10)
    return {"cpu": c1 - c0, "seconds": r["t1"] - r["t0"], **r}


def rate_in(stamps: list[float], windows: list[tuple[float, float]]) -> float:
    n = sum(1 for t in stamps for a, b in windows if a <= t <= b)
    return n / sum(b - a for a, b in windows)


def pct(values: list[float], q: float) -> float:
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q * (len(values) - 1))))]


def trial(port: int, link: str, lines: list[str], quiet: float, n_ws: int, n_requests: int) -> dict:
    """One stream: quiet, load, quiet. The load window is compared with the quiet windows on
    either side of it, so drift of the shared machine cancels out."""
    go, q = mp.Event(), mp.Queue()
    load = mp.Process(target=run_load, args=(port, go, q, n_ws, n_requests), daemon=True)
    load.start()
    time.sleep(1.0)                                    # its imports are done
    threading.Timer(quiet, go.set).start()
    box: dict = {}

    def finished() -> bool:
        if "r" not in box and not q.empty():
            box["r"] = q.get()
        return "r" in box and time.monotonic() > box["r"]["t1"] + quiet

    stamps = stream(link, lines, finished)
    load.join(10)
    r = box["r"]
    if r["on"]:
        return {**r, "quiet": rate_in(stamps, r["off"]), "loaded": rate_in(stamps, r["on"])}
    calm = rate_in(stamps, [(r["t0"] - quiet, r["t0"]), (r["t1"], r["t1"] + quiet)])
    return {**r, "quiet": calm, "loaded": rate(stamps, r["t0"], r["t1"])}


SCENARIOS = [("control: empty slices", 0, 0),
             (f"{CLIENTS} WebSocket clients", CLIENTS, 0),
             (f"{CLIENTS} WebSockets + {REQUESTS} GET /api/status", CLIENTS, REQUESTS)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--quiet", type=float, default=3.0, help="s of stream without load before and after it")
    ap.add_argument("--max-share", type=float, default=None, help="api.max_share (default: the API's)")
    args = ap.parse_args()
    lines = job(20000)
    results: dict[str, list[dict]] = {name: [] for name, _, _ in SCENARIOS}
    with tempfile.TemporaryDirectory() as tmp:
        printer, _ = start_printer(tmp)
        port = free_port()
        api = {"bind": "127.0.0.1", "port": port, "token": TOKEN, "state_dir": os.path.join(tmp, "state")}
        if args.max_share is not None:
            api["max_share"] = args.max_share
        cfg = daemon_config(tmp, api=api)
        ready = mp.Event()
        daemon = mp.Process(target=run_daemon_with_api, args=(cfg, ready), daemon=True)
        daemon.start()
        if not ready.wait(60):
            raise RuntimeError("daemon did not come up")
        idle = {name: idle_cost(daemon.pid, port, n_ws, n_req) for name, n_ws, n_req in SCENARIOS}
        for _ in range(args.trials):
            for name, n_ws, n_req in SCENARIOS:
                results[name].append(trial(port, cfg["host"]["link"], lines, args.quiet, n_ws, n_req))
        daemon.terminate()
        printer.terminate()

    share = args.max_share if args.max_share is not None else "default"
    base = idle[SCENARIOS[0][0]]["cpu"] / idle[SCENARIOS[0][0]]["seconds"]
    print("Daemon CPU with no print streaming (its own process, so other load on the machine does not count):")
    for name, n_ws, n_req in SCENARIOS:
        r = idle[name]
        line = f"  {name:44s} {100 * r['cpu'] / r['seconds']:5.1f}% of a core over {r['seconds']:.1f} s"
        if n_req:
            extra = r["cpu"] - base * r["seconds"] - (idle[SCENARIOS[1][0]]["cpu"] / idle[SCENARIOS[1][0]]["seconds"] - base) * r["seconds"]
            line += (f"; {1000 * extra / n_req:.2f} ms CPU per status request; p99 "
                     f"{pct(r['lat'], 0.99) * 1000:.1f} ms")
        print(line)
    print(f"API load vs host->printer throughput: daemon in pass-through with its API (api.max_share "
          f"{share}), ping-pong host, instant-ok printer; {args.trials} trials, median of ratios "
          f"rate under load / rate without, interleaved (target drop < 5%)")
    for name, _, n_req in SCENARIOS:
        rs = results[name]
        ratios = [r["loaded"] / r["quiet"] for r in rs]
        ratio = statistics.median(ratios)
        each = ", ".join(f"{x:.2f}" for x in ratios)
        print(f"  {name:44s} {statistics.median(r['quiet'] for r in rs):6.0f} -> "
              f"{statistics.median(r['loaded'] for r in rs):6.0f} lines/s   ratio {ratio:.3f}  "
              f"drop {100 * (1 - ratio):5.1f}%   (trials: {each})")
        if n_req:
            lat = [x for r in rs for x in r["lat"]]
            print(f"  {'':44s} status latency p50 {pct(lat, 0.5) * 1000:.1f} ms, p99 {pct(lat, 0.99) * 1000:.1f} ms, "
                  f"max {max(lat) * 1000:.1f} ms; {statistics.median(r['t1'] - r['t0'] for r in rs):.1f} s per "
                  f"{REQUESTS} requests")
        if rs[0]["ws_msgs_per_client_s"]:
            print(f"  {'':44s} WebSocket messages {statistics.median(r['ws_msgs_per_client_s'] for r in rs):.1f} "
                  f"per client per s (status coalesced to <= 4/s)")


if __name__ == "__main__":
    main()
