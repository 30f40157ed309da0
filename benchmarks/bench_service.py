"""Benchmark of the service: the control loop's timing under telemetry and REST load.

Run: ``.venv/bin/python -m benchmarks.bench_service [--seconds 10] [--clients 20]``.

Starts ``csr serve`` (default settings: the simulated robot in real time, the loop at its
default rate, the viser scene; a temporary data dir) and measures, over ``--seconds`` each:

1. idle: no clients;
2. load: ``--clients`` WebSocket clients streaming telemetry at the default 50 Hz while REST
   requests arrive (``--rest-rate`` per second, GET /api/state and /api/jobs and a command);

the loop's period error |period - nominal| (p50, p99, max: from ``GET /api/state/timing``,
the time between consecutive ticks as they publish) and the latency from a tick to a client
receiving it (the frame's ``wall_time`` stamp against the client's clock: same machine).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import websockets

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(data_dir: Path, env: dict) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    cmd = [sys.executable, "-c", "import sys; from backend.cli import main; sys.exit(main(sys.argv[1:]))",
           "serve", "--port", str(port), "--data-dir", str(data_dir), "--viser-port", str(_free_port()),
           "--no-foxglove"]
    proc = subprocess.Popen(cmd, cwd=REPO, env={**os.environ, **env}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/api/health", timeout=1).json().get("tick"):
                return proc, url
        except (httpx.HTTPError, ValueError):
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("csr serve did not start")


def timing(url: str, seconds: float) -> dict:
    t = httpx.get(url + "/api/state/timing", params={"seconds": seconds}, timeout=10).json()
    stats = httpx.get(url + "/api/state", timeout=10).json()["snapshot"]["stats"]
    return {**t, "loop_jitter_p99": stats["jitter_p99"], "compute_p99": stats["compute_p99"]}


async def _client(url: str, latencies: list, stop: asyncio.Event) -> int:
    n = 0
    async with websockets.connect(url.replace("http", "ws") + "/api/telemetry", max_size=2**22) as ws:
        while not stop.is_set():
            try:
                text = await asyncio.wait_for(ws.recv(), timeout=0.5)
            except asyncio.TimeoutError:
                continue
            received = time.time()
            start = text.find('"wall_time":') + 12
            wall = float(text[start:text.find(",", start)])
            latencies.append(received - wall)
            n += 1
    return n


async def _rest(url: str, rate: float, stop: asyncio.Event, headers: dict) -> int:
    n = 0
    async with httpx.AsyncClient(base_url=url, timeout=10) as client:
        paths = ["/api/state", "/api/jobs", "/api/state", "/api/gains"]
        while not stop.is_set():
            if n % 10 == 9:
                await client.post("/api/commands/hold", headers=headers)
            else:
                await client.get(paths[n % len(paths)])
            n += 1
            await asyncio.sleep(1.0 / rate)
    return n


async def load_phase(url: str, clients: int, rest_rate: float, seconds: float, headers: dict):
    latencies: list[float] = []
    stop = asyncio.Event()
    tasks = [asyncio.create_task(_client(url, latencies, stop)) for _ in range(clients)]
    if rest_rate > 0:
        tasks.append(asyncio.create_task(_rest(url, rest_rate, stop, headers)))
    await asyncio.sleep(1.0)                      # connections up
    latencies.clear()
    await asyncio.sleep(seconds)
    result = await asyncio.to_thread(timing, url, seconds)
    stop.set()
    counts = await asyncio.gather(*tasks)
    return result, np.asarray(latencies), counts


def _row(name: str, t: dict) -> str:
    return (f"{name:<34} period error p50 {t['error_p50'] * 1e3:6.3f} ms  p99 {t['error_p99'] * 1e3:6.3f} ms  "
            f"max {t['error_max'] * 1e3:6.2f} ms   ({t['ticks']} ticks, overruns so far {t['overruns']}, "
            f"tick compute p99 {t['compute_p99'] * 1e3:.2f} ms)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--rest-rate", type=float, default=50.0, help="REST requests per second")
    ap.add_argument("--preset", default=None, help="simulator preset (default: the service's)")
    ap.add_argument("--switch-interval", type=float, default=None,
                    help="the server's Python thread switch interval, s (default: the service's 0.5 ms)")
    args = ap.parse_args()
    env = {} if args.preset is None else {"CSR_SIM_PRESET": args.preset}
    if args.switch_interval is not None:
        env["CSR_SWITCH_INTERVAL_S"] = str(args.switch_interval)
    with tempfile.TemporaryDirectory() as tmp:
        proc, url = start_server(Path(tmp) / "var", env)
        try:
            token = (Path(tmp) / "var" / "token").read_text().strip()
            lease = httpx.post(url + "/api/auth/lease", json={"operator": "bench"},
                               headers={"Authorization": f"Bearer {token}"}).json()["lease_id"]
            headers = {"Authorization": f"Bearer {token}", "X-CSR-Lease": lease}
            time.sleep(3.0)                                    # past the start-up tension ramp
            rate = httpx.get(url + "/api/robot").json()["loop_rate_hz"]
            print(f"service benchmark: loop at {rate:g} Hz, {args.seconds:g} s per phase, "
                  f"{os.cpu_count()} CPUs")
            time.sleep(args.seconds)
            idle = timing(url, args.seconds)
            print(_row("no clients", idle))
            one, lat1, _ = asyncio.run(load_phase(url, 1, 0.0, args.seconds, headers))
            print(_row("1 WebSocket client", one))
            loaded, lat, counts = asyncio.run(load_phase(url, args.clients, args.rest_rate, args.seconds, headers))
            print(_row(f"{args.clients} WebSocket clients + REST", loaded))
            frames = counts[:args.clients]
            rest = counts[args.clients] if len(counts) > args.clients else 0
            print(f"{'':34} frames per client {np.mean(frames) / (args.seconds + 1):.1f}/s, "
                  f"REST {rest / (args.seconds + 1):.0f} requests/s")
            for name, l in (("tick -> client, 1 client", lat1), (f"tick -> client, {args.clients} clients", lat)):
                print(f"{name:<34} latency median {np.median(l) * 1e3:6.2f} ms  p99 "
                      f"{np.percentile(l, 99) * 1e3:6.2f} ms  max {l.max() * 1e3:6.2f} ms  ({len(l)} frames)")
            snap = httpx.get(url + "/api/state").json()["snapshot"]
            print(f"loop state at the end: {snap['state']}")
        finally:
            proc.terminate()
            proc.wait(20)


if __name__ == "__main__":
    main()
