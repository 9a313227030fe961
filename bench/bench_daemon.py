"""Daemon benchmarks: pass-through throughput against a direct pty pair in the same run,
M112 latency with a full buffer, and the daemon's memory with a 225k-triangle mesh loaded.

Host, daemon and printer are three processes on real ptys, as in production. The printer
answers `ok` at once (a trivial instant-ok board), so the figure is the daemon's own ceiling.
Next to direct (host on the board's pty) and the daemon, a bare Python relay (`bare_relay`, the
least a checking hop does) runs in the same rounds: what any Python process in the middle costs
on this machine. The CPU time per line of the process in the middle is read from /proc, a figure
that other jobs' load moves much less than lines/s.

    .venv/bin/python bench/bench_daemon.py [--lines 20000] [--trials 10] [--rounds 3]
    .venv/bin/python bench/bench_daemon.py --only-throughput
"""
from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import termios
import time
import tty

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
from peers.harness import daemon_config, strip  # noqa: E402
from peers.host import numbered  # noqa: E402

BENCHY = "/work/shared/meshes/3DBenchy.stl"


# ---- peers ---------------------------------------------------------------------------------
def instant_printer(link: str, hold_after: int, m112_q) -> None:
    """ok per line at once; with hold_after > 0 it stops answering after that many lines, and
    on M112 reports the arrival time, then resets (`start`) to be used again."""
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    if os.path.lexists(link):
        os.unlink(link)
    os.symlink(path, link)
    buf, count = b"", 0
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:
            time.sleep(0.01)
            continue
        buf += data
        *lines, buf = buf.split(b"\n")
        oks = 0
        for line in lines:
            if b"M112" in line:
                m112_q.put(time.monotonic())
                time.sleep(0.05)
                count = 0
                os.write(master, b"start\n")
                continue
            if b"M110" in line:
                count = 0
                oks += 1
                continue
            count += 1
            if not hold_after or count <= hold_after:
                oks += 1
        if oks:
            os.write(master, b"ok\n" * oks)


def virtual_printer(link: str) -> None:
    """OctoPrint's Virtual Printer behind the tests' pty bridge, in its own process."""
    from peers.virtual_printer import VirtualPrinterPeer
    VirtualPrinterPeer(link)
    while True:
        time.sleep(3600)


def run_daemon_process(cfg: dict, engine: bool, mesh: str | None, ready) -> None:
    from sublayer.daemon.assembler import IdentityEngine
    from sublayer.daemon.service import Daemon

    async def main() -> None:
        d = Daemon(cfg, engine_factory=IdentityEngine if engine else None)
        await d.start()
        if mesh:
            with open(mesh, "rb") as f:
                await d.set_mesh(os.path.basename(mesh), f.read(), "auto")
        while d.printer.state != "operational":
            await asyncio.sleep(0.01)
        ready.set()
        await asyncio.Event().wait()

    asyncio.run(main())


class Host:
    """A ping-pong host on raw fds: as fast as a host can be, so the daemon is what is measured."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd)
        attrs = termios.tcgetattr(self.fd)
        attrs[6][termios.VMIN], attrs[6][termios.VTIME] = 1, 0
        termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        self.buf = b""

    def wait_ok(self, timeout: float | None = None) -> bool:
        import select
        while True:
            i = self.buf.find(b"ok")
            nl = self.buf.find(b"\n", i) if i >= 0 else -1
            if nl >= 0:
                self.buf = self.buf[nl + 1:]
                return True
            if timeout is not None and not select.select([self.fd], [], [], timeout)[0]:
                return False
            self.buf += os.read(self.fd, 4096)

    def run(self, lines: list[str], window: int = 1) -> float:
        """Send every line; at most `window` lines without their ok (1 = ping-pong)."""
        os.write(self.fd, numbered(0, "M110 N0"))
        self.wait_ok()
        data = [numbered(n, cmd) for n, cmd in enumerate(lines, 1)]
        t0 = time.perf_counter()
        sent = acked = 0
        while acked < len(data):
            if sent < len(data) and sent - acked < window:
                k = min(window - (sent - acked), len(data) - sent)
                os.write(self.fd, b"".join(data[sent:sent + k]))
                sent += k
            self.buf += os.read(self.fd, 65536)
            k = self.buf.count(b"ok")
            if k:
                acked += k
                self.buf = self.buf[self.buf.rindex(b"ok") + 2:]
        return len(lines) / (time.perf_counter() - t0)

    def close(self) -> None:
        os.close(self.fd)


# ---- measurements --------------------------------------------------------------------------
def job(n: int) -> list[str]:
    with open(os.path.join(ROOT, "fixtures", "gcode", "dome_h0.2_prusa_rel.gcode")) as f:
        lines = [l for l in strip(f.read()) if not l.startswith(("M109", "M190", "M112"))]
    return (lines * (n // len(lines) + 1))[:n]


def start_printer(tmp: str, hold_after: int = 0):
    q = mp.Queue()
    p = mp.Process(target=instant_printer, args=(os.path.join(tmp, "printer"), hold_after, q), daemon=True)
    p.start()
    while not os.path.lexists(os.path.join(tmp, "printer")):
        time.sleep(0.01)
    return p, q


def start_daemon(tmp: str, engine: bool = False, mesh: str | None = None, rx_buffer: int = 0):
    cfg = daemon_config(tmp, printer={"rx_buffer": rx_buffer})
    ready = mp.Event()
    p = mp.Process(target=run_daemon_process, args=(cfg, engine, mesh, ready), daemon=True)
    p.start()
    if not ready.wait(120):
        raise RuntimeError("daemon did not come up")
    return p, cfg["host"]["link"]


def vm(pid: int, key: str) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1]) / 1024
    return float("nan")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (from /proc), robust to other jobs' load."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class BareRelay:
    """The least a checking hop must do, as a reference for what a Python process in the middle
    costs on this machine: verify each host line's checksum, renumber it for the board, one line
    in flight to the board and one waiting, an ok to the host when there is room. Not a usable
    daemon (no resends, immediates, M112, back-pressure beyond one line)."""

    def __init__(self, write_host, write_board) -> None:
        from collections import deque
        from sublayer.daemon.lineproto import checksum
        self.checksum, self.write_host, self.write_board = checksum, write_host, write_board
        self.queue: deque = deque()
        self.busy, self.n, self.owed, self.inbuf = True, 1, 0, b""

    def pump(self) -> None:
        if not self.busy and self.queue:
            body = b"N%d %s" % (self.n, self.queue.popleft())
            self.n += 1
            self.write_board(b"%s*%d\n" % (body, self.checksum(body)))
            self.busy = True

    def on_host(self, data: bytes) -> None:
        lines = (self.inbuf + data).split(b"\n")
        self.inbuf = lines.pop()
        oks = 0
        for line in lines:
            star = line.rfind(b"*")
            if star < 0 or int(line[star + 1:]) != self.checksum(line[:star]):
                continue   # the bench's host never sends a bad line
            if line.startswith(b"N0 M110"):
                oks += 1
                continue
            self.queue.append(line[line.find(b" ") + 1:star])
            if len(self.queue) <= 1:
                oks += 1
            else:
                self.owed += 1
        self.pump()
        if oks:
            self.write_host(b"ok\n" * oks)

    def on_board(self, data: bytes) -> None:
        if data.count(b"ok"):
            self.busy = False
            self.pump()
            if self.owed and len(self.queue) <= 1:
                self.owed -= 1
                self.write_host(b"ok\n")


def bare_relay(board: str, link: str, ready) -> None:
    """BareRelay between a pty of its own (at `link`) and the board, on one asyncio loop."""
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    os.set_blocking(master, False)
    os.symlink(os.ttyname(slave), link)
    fd = os.open(board, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    tty.setraw(fd)
    relay = BareRelay(lambda d: os.write(master, d), lambda d: os.write(fd, d))
    os.write(fd, b"M110 N0\n")

    async def main() -> None:
        loop = asyncio.get_running_loop()
        loop.add_reader(master, lambda: relay.on_host(os.read(master, 65536)))
        loop.add_reader(fd, lambda: relay.on_board(os.read(fd, 4096)))
        ready.set()
        await asyncio.Event().wait()

    asyncio.run(main())


class _NoIO:
    """Stands in for the `os` module of hostside/printerside: reads come from queues, writes
    are counted, everything else is the real os."""

    def __init__(self) -> None:
        from collections import defaultdict, deque
        self.reads: dict = defaultdict(deque)
        self.written: dict = defaultdict(int)

    def read(self, fd: int, n: int) -> bytes:
        return self.reads[fd].popleft()

    def write(self, fd: int, data: bytes) -> int:
        self.written[fd] += bytes(data).count(b"\n")
        return len(data)

    def __getattr__(self, name: str):
        return getattr(os, name)


def python_per_line(n: int, window: int, rounds: int = 3) -> dict:
    """CPU us per line of the daemon's own pass-through code, and of BareRelay's, with the pty
    reads and writes replaced by in-memory queues: no syscalls, no event loop, no other process
    (best of `rounds`). The host sends `window` lines per read, the board answers each batch in
    one read. The figure to watch when changing the hot path: other jobs hardly move it."""
    from sublayer.daemon import hostside, printerside
    from sublayer.daemon.service import Daemon
    data = [numbered(k, c) for k, c in enumerate(job(n), 1)]
    chunks = [b"".join(data[i:i + window]) for i in range(0, len(data), window)]

    async def daemon_round(tmp: str) -> float:
        d = Daemon(daemon_config(tmp, printer={"rx_buffer": 1024 if window > 1 else 0}), printer="/nonexistent")
        await d.start()
        io = _NoIO()
        hostside.os = printerside.os = io
        try:
            p, h = d.printer, d.host
            p._fd, p.state = -2, "operational"   # as if the board had answered the hello
            t0 = time.process_time()
            for chunk in chunks:
                io.reads[h.link.master].append(chunk)
                h._on_readable()
                while p._inflight:
                    io.reads[-2].append(b"ok\n" * len(p._inflight))
                    p._on_readable()
            took = time.process_time() - t0
            assert io.written[-2] == len(data) and p.counters["acked"] == len(data)
            p._fd = None
        finally:
            hostside.os = printerside.os = os
            await d.stop()
        return took / len(data) * 1e6

    def relay_round() -> float:
        board: list = []
        relay = BareRelay(lambda d: None, board.append)
        relay.busy = False
        t0 = time.process_time()
        for chunk in chunks:
            relay.on_host(chunk)
            while board:
                board.clear()
                relay.on_board(b"ok\n")
        return (time.process_time() - t0) / len(data) * 1e6

    daemon_us = []
    for _ in range(rounds):
        with tempfile.TemporaryDirectory() as tmp:
            daemon_us.append(asyncio.run(daemon_round(tmp)))
    return {"daemon": min(daemon_us), "relay": min(relay_round() for _ in range(rounds))}


def start_relay(tmp: str):
    ready = mp.Event()
    link = os.path.join(tmp, "relay")
    p = mp.Process(target=bare_relay, args=(os.path.join(tmp, "printer"), link, ready), daemon=True)
    p.start()
    ready.wait(10)
    time.sleep(0.2)   # the board's ok to the relay's M110
    return p, link


THROUGHPUT_RUNS = (   # key, what sits between host and board, host window, printer.rx_buffer
    ("direct", None, 1, 0), ("daemon", "daemon", 1, 0), ("relay", "relay", 1, 0),
    ("direct_w8", None, 8, 0), ("daemon_w8", "daemon", 8, 128), ("daemon_w8_rx1k", "daemon", 8, 1024))


def throughput(n: int, rounds: int = 3) -> dict:
    """Lines/s of each run in THROUGHPUT_RUNS, and CPU s per line of the process in the middle.

    Every round runs each configuration once, in turn, with the same host and board processes'
    code, so a burst of load elsewhere on the machine hits all of them; each key gets a list of
    (lines/s, CPU us per line of the daemon or relay, or None for direct)."""
    lines = job(n)
    out: dict = {key: [] for key, *_ in THROUGHPUT_RUNS}
    with tempfile.TemporaryDirectory() as tmp:
        printer, _ = start_printer(tmp)
        for _ in range(rounds):
            for key, middle, window, rx in THROUGHPUT_RUNS:
                proc, path = None, os.path.join(tmp, "printer")
                sub = tempfile.mkdtemp(dir=tmp)
                if middle == "daemon":
                    os.symlink(os.path.join(tmp, "printer"), os.path.join(sub, "printer"))
                    proc, path = start_daemon(sub, rx_buffer=rx)
                elif middle == "relay":
                    os.symlink(os.path.join(tmp, "printer"), os.path.join(sub, "printer"))
                    proc, path = start_relay(sub)
                host = Host(path)
                c0 = cpu_seconds(proc.pid) if proc else 0.0
                rate = host.run(lines, window)
                cpu = (cpu_seconds(proc.pid) - c0) / n * 1e6 if proc else None
                out[key].append((rate, cpu))
                host.close()
                if proc:
                    proc.terminate()
                    proc.join()
        printer.terminate()
    return out


def vp_ratio(n: int) -> tuple[float, float]:
    """Ping-pong host to OctoPrint's Virtual Printer, direct and through the daemon, alternating."""
    lines = job(n)
    direct = via = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        link = os.path.join(tmp, "printer")
        vp = mp.Process(target=virtual_printer, args=(link,), daemon=True)
        vp.start()
        while not os.path.lexists(link):
            time.sleep(0.01)
        for _ in range(3):
            host = Host(link)
            direct = max(direct, host.run(lines))
            host.close()
            sub = tempfile.mkdtemp(dir=tmp)
            os.symlink(link, os.path.join(sub, "printer"))
            daemon, hlink = start_daemon(sub)
            host = Host(hlink)
            via = max(via, host.run(lines))
            host.close()
            daemon.terminate()
            daemon.join()
        vp.terminate()
    return direct, via


def m112_latency(trials: int) -> list[float]:
    lines = job(20000)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        printer, q = start_printer(tmp, hold_after=300)
        daemon, link = start_daemon(tmp, engine=True)
        host = Host(link)
        for _ in range(trials):
            os.write(host.fd, numbered(0, "M110 N0"))
            host.wait_ok()
            for n, cmd in enumerate(lines, 1):   # until the daemon holds the ok: buffer full
                os.write(host.fd, numbered(n, cmd))
                if not host.wait_ok(timeout=0.3):
                    break
            t0 = time.monotonic()
            os.write(host.fd, b"M112\n")
            out.append((q.get(timeout=5) - t0) * 1000)
            time.sleep(0.3)                       # the board resets; the daemon says hello again
            host.buf = b""
            termios.tcflush(host.fd, termios.TCIFLUSH)
        host.close()
        daemon.terminate()
        printer.terminate()
    return out


def memory(n: int) -> dict:
    lines = job(n)
    with tempfile.TemporaryDirectory() as tmp:
        printer, _ = start_printer(tmp)
        daemon, link = start_daemon(tmp, mesh=BENCHY if os.path.exists(BENCHY) else None)
        host = Host(link)
        host.run(lines)
        host.close()
        res = {"rss_mb": vm(daemon.pid, "VmRSS"), "peak_mb": vm(daemon.pid, "VmHWM")}
        daemon.terminate()
        printer.terminate()
    return res


def host_process(link: str, lines: list[str], window: int, out_q) -> None:
    host = Host(link)
    out_q.put(host.run(lines, window))
    host.close()


async def _kitten(gcode: str, mesh: str) -> dict:
    """Stream the Kitten job through the daemon with its mesh; per-layer processing vs print time.

    The daemon (loop + engine worker) is pinned to CPU 0; host and printer run in processes on
    the other core. Print time is the daemon's own estimate (path length / feed rate, no
    acceleration), which is shorter than the real print, so the ratio is conservative."""
    from sublayer.daemon.service import Daemon
    with open(gcode) as f:
        lines = strip(f.read())
    os.sched_setaffinity(0, {0})
    with tempfile.TemporaryDirectory() as tmp:
        printer, _ = start_printer(tmp)
        cfg = daemon_config(tmp, buffer={"layer_deadline": 1000, "max_layers": 2})
        d = Daemon(cfg)
        await d.start()
        while d.printer.state != "operational":
            await asyncio.sleep(0.01)
        with open(mesh, "rb") as f:
            await d.set_mesh(os.path.basename(mesh), f.read(), "auto")
        layers: list[dict] = []
        q = d.bus.subscribe()
        res_q = mp.Queue()
        hp = mp.Process(target=host_process, args=(d.link.link, lines, 1, res_q), daemon=True)
        hp.start()
        t0 = time.perf_counter()
        while hp.is_alive() or not q.empty():
            try:
                ev = await asyncio.wait_for(q.get(), 0.5)
            except asyncio.TimeoutError:
                continue
            if ev["type"] == "layer":
                layers.append(ev)
        wall = time.perf_counter() - t0
        rate = res_q.get(timeout=5)
        peak = vm(os.getpid(), "VmHWM")
        snap = d.snapshot()
        await d.stop()
        printer.terminate()
    done = [e for e in layers if e["status"] == "processed" and e["estimated_print_s"] > 0]
    ratios = [e["time_ms"] / 1000 / e["estimated_print_s"] for e in done]
    worst = max(range(len(done)), key=lambda i: ratios[i]) if done else None
    return {"lines": len(lines), "layers": len(layers), "processed": len(done), "rate": rate, "wall": wall,
            "passed": snap["counters"]["passed_reasons"], "peak_mb": peak,
            "worst": (done[worst]["index"], done[worst]["time_ms"], done[worst]["estimated_print_s"],
                      ratios[worst]) if done else None,
            "median_ratio": statistics.median(ratios) if ratios else float("nan"),
            "max_ms": max((e["time_ms"] for e in done), default=0.0)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--lines", type=int, default=20000)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=3, help="alternating throughput rounds")
    ap.add_argument("--only-throughput", action="store_true")
    ap.add_argument("--only-python", action="store_true", help="the load-robust Python-per-line figure only")
    ap.add_argument("--only-kitten", action="store_true")
    args = ap.parse_args()
    kitten = (os.path.join(ROOT, "bench", "out", "kitten60_h0.4_n0.6_prusa.gcode"),
              os.path.join(ROOT, "bench", "out", "kitten60.stl"))
    if args.only_kitten:
        return print_kitten(kitten)
    if args.only_throughput:
        return print_throughput(throughput(args.lines, args.rounds), args.lines, args.rounds)
    if args.only_python:
        return print_python(args.lines)
    print_throughput(throughput(args.lines, args.rounds), args.lines, args.rounds)
    print_python(args.lines)
    vd, vv = vp_ratio(args.lines // 2)
    print(f"ping-pong host to OctoPrint's Virtual Printer, {args.lines // 2} lines:")
    print(f"  direct                {vd:7.0f} lines/s")
    print(f"  through the daemon    {vv:7.0f} lines/s   ratio {vv / vd:.2f}   (target >= 0.8)")
    lat = m112_latency(args.trials)
    print(f"M112 with a full buffer (2 layers, ~{300} lines held), {len(lat)} trials: "
          f"median {statistics.median(lat):.2f} ms, max {max(lat):.2f} ms  (target < 20 ms)")
    mem = memory(5000)
    mesh = "3DBenchy 225k triangles" if os.path.exists(BENCHY) else "no mesh"
    print(f"daemon memory with {mesh} loaded, after 5000 lines: RSS {mem['rss_mb']:.0f} MB, "
          f"peak {mem['peak_mb']:.0f} MB  (target < 250 MB)")
    print_kitten(kitten)


def print_throughput(t: dict, n: int, rounds: int) -> None:
    def best(key: str) -> float:
        return max(r for r, _ in t[key])

    def spread(key: str) -> str:
        rates = sorted(r for r, _ in t[key])
        return f"{rates[0]:7.0f}-{rates[-1]:7.0f}"

    def cpu(key: str) -> str:
        c = sorted(c for _, c in t[key])
        return f"CPU {statistics.median(c):5.1f} us/line ({c[0]:.1f}-{c[-1]:.1f})"

    def paired(key: str, base: str) -> str:   # ratio within each round, as the runs alternate
        r = sorted(a[0] / b[0] for a, b in zip(t[key], t[base]))
        return f"{r[0]:.2f}-{r[-1]:.2f}"

    print(f"pass-through, {n} lines, instant-ok board, {rounds} alternating rounds (best, range of rounds):")
    rt = 1e6 / best("direct")
    print(f"  ping-pong host, direct pty pair        {best('direct'):8.0f} lines/s  [{spread('direct')}]  "
          f"round trip {rt:.1f} us")
    for key, label in (("daemon", "through the daemon"), ("relay", "through a bare Python relay")):
        print(f"  ping-pong host, {label:<22} {best(key):8.0f} lines/s  [{spread(key)}]  "
              f"ratio {best(key) / best('direct'):.2f} (rounds {paired(key, 'direct')})  {cpu(key)}")
    print(f"  8 lines in flight, direct pty pair     {best('direct_w8'):8.0f} lines/s  [{spread('direct_w8')}]")
    for key, rx in (("daemon_w8", 128), ("daemon_w8_rx1k", 1024)):
        print(f"  8 in flight through the daemon, rx {rx:<4} {best(key):8.0f} lines/s  [{spread(key)}]  "
              f"ratio {best(key) / best('direct_w8'):.2f}  {cpu(key)}")
    print("  (targets: >= 5000 lines/s and >= 0.8 of direct, ping-pong)")


def print_python(n: int) -> None:
    print(f"pass-through code alone (pty reads/writes replaced by queues, no loop), {n} lines, best of 3:")
    for window in (1, 8):
        r = python_per_line(n, window)
        print(f"  {window} line(s) per host read: daemon {r['daemon']:5.1f} us/line, bare relay "
              f"{r['relay']:4.1f} us/line")


def print_kitten(kitten: tuple[str, str]) -> None:
    if not all(os.path.exists(p) for p in kitten):
        print("Kitten job: bench/out/kitten60* missing (run bench/make_jobs.py kitten); skipped")
        return
    k = asyncio.run(_kitten(*kitten))
    print(f"Kitten job through the daemon with its mesh (auto placement), daemon on one core: "
          f"{k['lines']} lines, {k['layers']} layers ({k['processed']} processed, passed {k['passed']}), "
          f"host {k['rate']:.0f} lines/s, {k['wall']:.1f} s")
    if k["worst"]:
        i, ms, est, r = k["worst"]
        print(f"  per layer: processing / estimated print time median {k['median_ratio'] * 100:.2f} %, "
              f"worst layer {i}: {ms:.0f} ms for {est:.1f} s = {r * 100:.2f} %  (target < 10 %); "
              f"slowest layer {k['max_ms']:.0f} ms; daemon peak {k['peak_mb']:.0f} MB")


if __name__ == "__main__":
    main()
