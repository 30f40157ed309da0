"""What the service benchmark and the soak share: a ``csr serve`` on loopback, its load, its timing.

- :func:`start_server` starts ``csr serve`` (the simulated robot by default settings: prototype
  preset, dual loop) in a temporary data dir and waits until the loop runs past its tension ramp;
- :class:`Load` is the web side's load: WebSocket clients streaming telemetry (each frame's
  publication-to-receipt latency kept) and a REST client at a set rate (reads, and now and then
  a small joint move so that the recorder has motion to record);
- :func:`bare_loop` is the limit on this machine: a bare Python loop at ``SCHED_FIFO`` priority
  that does nothing but keep its period (sleeping to each tick, as the service's loop does),
  with or without CPU hogs beside it;
- :func:`phase_figures` reads what a phase did from ``/api/state/timing`` and ``/api/state``.

Figures are medians and tails of one run on a shared machine; compare them side by side.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import websockets

REPO = Path(__file__).resolve().parents[1]

BARE_LOOP = r"""
import gc, json, os, sys, time
rate, seconds, priority, spin = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
wake_us, poll = int(sys.argv[5]), sys.argv[6] == "poll"
if wake_us >= 0 or poll:   # the hold on idle CPUs the service's loop process takes, as it takes it
    from drivers.realtime import RealtimeReport, keep_cpus_awake
    held = keep_cpus_awake(RealtimeReport(), wake_us if wake_us >= 0 else None, poll=poll)
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    policy = f"SCHED_FIFO {priority}"
except OSError as exc:
    policy = f"normal ({exc})"
gc.disable()
period = 1.0 / rate
stamps = [0.0] * int(seconds * rate)
clock = time.monotonic
next_tick = clock()
for k in range(len(stamps)):
    next_tick += period
    delay = next_tick - spin - clock()
    if delay > 0:
        time.sleep(delay)
    while clock() < next_tick:
        pass
    stamps[k] = clock()
    if stamps[k] - next_tick > period:
        next_tick = stamps[k]
print(json.dumps({"policy": policy, "stamps": stamps}))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def period_errors(stamps: np.ndarray, period: float) -> np.ndarray:
    """|t[k+1] - t[k] - period| of consecutive tick times (s)."""
    return np.abs(np.diff(np.asarray(stamps, dtype=float)) - period)


@contextmanager
def cpu_hogs(count: int):
    """``count`` busy processes at normal priority (what a heavy job does to a core)."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def chromium_launcher(directory: Path, chromium: str, nice: int) -> Path:
    """A launcher script in ``directory`` that starts ``chromium`` at ``nice`` without
    ``CAP_SYS_NICE`` (``setpriv``, where installed), as an operator's browser runs: as root,
    Chromium raises its GPU process, which renders the 3D view in software here, to nice -8,
    above the web side. For Playwright's ``executable_path``."""
    launcher = Path(directory) / "chromium"
    drop = "setpriv --bounding-set=-sys_nice --inh-caps=-sys_nice " if shutil.which("setpriv") else ""
    launcher.write_text(f'#!/bin/sh\nexec {drop}nice -n {nice} {chromium} "$@"\n')
    launcher.chmod(0o755)
    return launcher


def processes_cpu_s(name: str) -> float:
    """CPU time (user + system, s) used so far by the live processes whose name (``comm``)
    contains ``name`` (e.g. every process of Chromium: browser, renderers, GPU; they rewrite
    their command lines, so those are not read)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if name not in (proc / "comm").read_text():
                continue
            fields = (proc / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        total += (int(fields[11]) + int(fields[12])) / tick          # utime, stime (fields 14, 15)
    return total


def bare_loop(rate_hz: float, seconds: float, priority: int = 80, hogs: int = 0, spin: float = 0.0,
              wake_latency_us: int | None = None, idle_pollers: bool = False) -> dict:
    """The bare ``SCHED_FIFO`` loop's period error (s): p50, p99, max, and its scheduling policy.
    It sleeps until ``spin`` s before each tick, then waits on the clock (the service's loop:
    ``LoopConfig.spin_s``, 0 by default: it only sleeps). ``wake_latency_us``: it holds that CPU
    wake-up limit while it runs, as the service's loop process does (``cpu_wake_latency_us``;
    None: the kernel's choice), and ``idle_pollers`` its pollers (``Settings.idle_pollers``)."""
    wake = -1 if wake_latency_us is None else wake_latency_us
    with cpu_hogs(hogs):
        out = subprocess.run([sys.executable, "-c", BARE_LOOP, str(rate_hz), str(seconds), str(priority), str(spin),
                              str(wake), "poll" if idle_pollers else "-"],
                             capture_output=True, text=True, check=True, timeout=seconds + 60, cwd=REPO)
    data = json.loads(out.stdout)
    err = period_errors(data["stamps"], 1.0 / rate_hz)
    return {"policy": data["policy"], "ticks": len(err), "error_p50": float(np.median(err)),
            "error_p99": float(np.percentile(err, 99)), "error_max": float(err.max()),
            "late": int(np.count_nonzero(err > 1.0 / rate_hz))}


@dataclass
class Server:
    proc: subprocess.Popen
    url: str
    data_dir: Path
    token: str
    lease_headers: dict = field(default_factory=dict)

    def get(self, path: str, **params) -> dict:
        r = httpx.get(self.url + path, params=params or None, timeout=30)
        r.raise_for_status()
        return r.json()

    def post(self, path: str, body: dict | None = None) -> httpx.Response:
        return httpx.post(self.url + path, json=body, headers=self.lease_headers, timeout=30)

    def stop(self) -> int:
        self.proc.terminate()
        try:
            return self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(10)


@contextmanager
def start_server(env: dict | None = None, *args: str, timeout: float = 180.0):
    """``csr serve`` on a free loopback port with a temporary data dir; yields a :class:`Server`
    holding the lease (operator ``bench``), once the loop runs and has tensioned up."""
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp) / "var"
        port = free_port()
        cmd = [sys.executable, "-m", "backend.cli",
               "serve", "--port", str(port), "--data-dir", str(data_dir), "--no-foxglove", *args]
        log = open(Path(tmp) / "server.log", "w")
        proc = subprocess.Popen(cmd, cwd=REPO, env={**os.environ, **(env or {})}, stdout=log, stderr=subprocess.STDOUT)
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + timeout
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"csr serve exited ({proc.returncode}):\n{(Path(tmp) / 'server.log').read_text()}")
            try:
                h = httpx.get(url + "/api/health", timeout=2).json()
                if h.get("tick") and not h.get("tensioning"):
                    break
            except (httpx.HTTPError, ValueError):
                pass
            if time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError("csr serve did not start")
            time.sleep(0.2)
        token = (data_dir / "token").read_text().strip()
        auth = {"Authorization": f"Bearer {token}"}
        lease = httpx.post(url + "/api/auth/lease", json={"operator": "bench"}, headers=auth, timeout=30).json()
        server = Server(proc, url, data_dir, token, {**auth, "X-CSR-Lease": lease["lease_id"]})
        try:
            yield server
        finally:
            server.stop()
            log.close()


# =============================================================================== the web side's load
# One process of telemetry clients: argv url, count. Prints "received latency service_latency" (s)
# per frame, in batches every FLUSH_S: a write per frame would wake the benchmark's reader thread
# a thousand times a second and load the CPUs the service is measured on (a browser does no such
# thing). The receipt is timed when the frame arrives, whenever its line is written.
CLIENT_PROCESS = r"""
import asyncio, sys, time
import websockets

FLUSH_S = 0.1
lines = []

def after(text, key):
    start = text.find(key) + len(key)
    end = start
    while text[end] not in ",}":
        end += 1
    return float(text[start:end])

async def client(url):
    async with websockets.connect(url, max_size=2**22) as ws:
        while True:
            text = await ws.recv()
            received = time.time()
            published = after(text, '"wall_time":')
            sent = after(text, '"sent_time":')
            lines.append("%.6f %.6f %.6f\n" % (received, received - published, sent - published))

async def flush():
    while True:
        await asyncio.sleep(FLUSH_S)
        if lines:
            sys.stdout.write("".join(lines))
            sys.stdout.flush()
            lines.clear()

async def main():
    await asyncio.gather(flush(), *(client(sys.argv[1]) for _ in range(int(sys.argv[2]))))

try:
    asyncio.run(main())
except (KeyboardInterrupt, BrokenPipeError):
    pass
"""


class Load:
    """WebSocket telemetry clients and a REST client, in an asyncio loop of their own thread.

    ``Load(server, clients=20, rest_rate=30)``; :meth:`start`, then :meth:`reset` at the start of a
    phase, :meth:`stop` at the end. ``latencies`` (s, tick publication to a client's receipt) and
    ``service_latencies`` (its part up to the service encoding the frame, ``sent_time``),
    ``frames`` and ``requests`` count what happened since the last reset; ``errors`` what failed."""

    def __init__(self, server: Server, clients: int = 20, rest_rate: float = 30.0, moves: bool = True,
                 client_processes: int = 0):
        """``client_processes``: run the telemetry clients in that many processes of their own (as
        browsers are), spread evenly; 0: in this process's asyncio loop with the REST client."""
        self.server = server
        self.clients = clients
        self.client_processes = client_processes
        self._procs: list[subprocess.Popen] = []
        self.rest_rate = rest_rate
        self.moves = moves
        self.latencies: list[float] = []
        self.service_latencies: list[float] = []   # s, tick publication to the service encoding its frame
        self.frames = 0
        self.requests = 0
        self.errors: list[str] = []
        self._reset_at = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = threading.Event()

    def start(self) -> "Load":
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), name="load", daemon=True)
        self._thread.start()
        self._started.wait(30)
        return self

    def reset(self) -> None:
        self._reset_at = time.time()          # the client processes' frames received before it are not counted
        self.latencies = []
        self.service_latencies = []
        self.frames = 0
        self.requests = 0

    def stop(self) -> None:
        self._stop.set()
        for proc in self._procs:
            proc.terminate()
        for proc in self._procs:
            proc.wait(10)
        if self._thread is not None:
            self._thread.join(30)

    def _start_client_processes(self) -> None:
        url = self.server.url.replace("http", "ws") + "/api/telemetry"
        k = self.client_processes
        counts = [self.clients // k + (1 if i < self.clients % k else 0) for i in range(k)]
        for n in counts:
            if not n:
                continue
            proc = subprocess.Popen([sys.executable, "-c", CLIENT_PROCESS, url, str(n)], stdout=subprocess.PIPE,
                                    text=True, bufsize=1)
            self._procs.append(proc)
            threading.Thread(target=self._read_client_process, args=(proc,), daemon=True).start()

    def _read_client_process(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            received, total, service = line.split()
            if float(received) < self._reset_at:
                continue
            self.latencies.append(float(total))
            self.service_latencies.append(float(service))
            self.frames += 1

    async def _main(self) -> None:
        if self.client_processes > 0:
            self._start_client_processes()
            tasks = []
        else:
            tasks = [asyncio.create_task(self._client()) for _ in range(self.clients)]
        if self.rest_rate > 0:
            tasks.append(asyncio.create_task(self._rest()))
        await asyncio.sleep(1.0)
        self._started.set()
        while not self._stop.is_set():
            await asyncio.sleep(0.1)
        await asyncio.gather(*tasks, return_exceptions=True)

    async def _client(self) -> None:
        url = self.server.url.replace("http", "ws") + "/api/telemetry"
        async with websockets.connect(url, max_size=2**22) as ws:
            while not self._stop.is_set():
                try:
                    text = await asyncio.wait_for(ws.recv(), timeout=0.5)
                except asyncio.TimeoutError:
                    continue
                received = time.time()
                published, sent = (_number_after(text, key) for key in ('"wall_time":', '"sent_time":'))
                self.latencies.append(received - published)
                self.service_latencies.append(sent - published)
                self.frames += 1

    async def _rest(self) -> None:
        s = self.server
        reads = ["/api/state", "/api/jobs", "/api/state", "/api/gains", "/api/state/timing", "/api/health"]
        poses = [np.zeros((6, 2)), np.radians([[0.0, 0.0]] * 2 + [[1.5, -1.0]] * 4)]
        n = 0
        async with httpx.AsyncClient(base_url=s.url, timeout=30) as client:
            next_t = time.monotonic()
            while not self._stop.is_set():
                try:
                    if self.moves and n % 60 == 59:              # a small joint move every 2 s at 30/s
                        r = await client.post("/api/commands/joint-target", headers=s.lease_headers,
                                              json={"angles": poses[(n // 60) % 2].tolist()})
                    else:
                        r = await client.get(reads[n % len(reads)])
                    if r.status_code >= 400:
                        self.errors.append(f"{r.request.url.path}: {r.status_code} {r.text[:200]}")
                except httpx.HTTPError as exc:
                    self.errors.append(f"{type(exc).__name__}: {exc}")
                n += 1
                self.requests += 1
                next_t += 1.0 / self.rest_rate
                await asyncio.sleep(max(next_t - time.monotonic(), 0.0))


# =============================================================================== what a phase did
@dataclass
class Counters:
    """The service's counters at a moment: overruns, recorder drops, trips seen."""

    overruns: int
    dropped: int
    recorded: int

    @classmethod
    def read(cls, server: Server) -> "Counters":
        st = server.get("/api/state")
        rec = st.get("recorder") or {"dropped": 0, "recorded": 0}
        return cls(st["snapshot"]["stats"]["overruns"], rec["dropped"], rec["recorded"])


def _number_after(text: str, key: str) -> float:
    """The number after ``key`` in a JSON text (up to the next ``,`` or ``}``)."""
    start = text.find(key) + len(key)
    end = start
    while text[end] not in ",}":
        end += 1
    return float(text[start:end])


def phase_figures(server: Server, seconds: float, before: Counters, latencies=None, service_latencies=None) -> dict:
    """The loop's timing over the last ``seconds`` and the counters' change since ``before``."""
    t = server.get("/api/state/timing", seconds=min(seconds, 60.0))
    after = Counters.read(server)
    out = {**t, "overruns_in_phase": after.overruns - before.overruns,
           "recorder_dropped": after.dropped - before.dropped, "recorded": after.recorded - before.recorded,
           "state": server.get("/api/state")["snapshot"]["state"]}
    if latencies is not None and len(latencies):
        lat = np.asarray(latencies)
        out.update(latency_p50=float(np.median(lat)), latency_p99=float(np.percentile(lat, 99)),
                   latency_max=float(lat.max()), frames=len(lat))
    if service_latencies is not None and len(service_latencies):
        out.update(service_latency_p99=float(np.percentile(np.asarray(service_latencies), 99)))
    return out


def start_experiment(server: Server) -> str:
    """An experiment job (the composite protocol, all three modes: a long computation in its subprocess)."""
    r = server.post("/api/jobs/experiment", {"protocol": "composite", "mode": "all"})
    r.raise_for_status()
    return r.json()["id"]
