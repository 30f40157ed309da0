"""Helpers of the backend tests: a real ``csr serve`` on a free loopback port, in a subprocess.

The server runs the simulated robot in real-time mode, with a small temporary data directory,
no viser and no Foxglove server (the tests that need them ask for them). Tests talk to it over
HTTP (httpx) and WebSocket (websockets), like the console and scripts do.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
from websockets.sync.client import connect

REPO = Path(__file__).resolve().parents[2]

# The simulated robot the service tests drive. The service is what is under test here, not the
# control quality (tests/control covers that): the ideal preset in open-loop mode keeps these
# tests independent of how the closed loops behave when the machine is heavily loaded.
SERVER_ENV = {"CSR_SIM_PRESET": "ideal", "CSR_CONTROL_MODE": "open", "CSR_MOTION_IDLE_S": "0.5"}


def processes() -> dict[int, tuple[int, int, bytes]]:
    """pid -> (parent pid, session id, command line with NUL separators) of every live process
    (zombies left out), from /proc."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            cmdline = (entry / "cmdline").read_bytes()
        except (OSError, IndexError):
            continue
        if fields[0] != "Z":
            out[int(entry.name)] = (int(fields[1]), int(fields[3]), cmdline)
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """``csr serve`` in a subprocess; ``url``, ``token``, ``data_dir``; ``stop()`` sends SIGTERM."""

    def __init__(self, data_dir: Path, *args: str, env: dict | None = None, port: int | None = None):
        self.data_dir = Path(data_dir)
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        full_env = {**os.environ, **SERVER_ENV, **(env or {})}
        full_env.pop("CSR_CONFIG", None)
        self.log_path = self.data_dir.parent / f"server-{self.port}.log"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "w")
        cmd = [sys.executable, "-m", "backend.cli", "serve", "--port", str(self.port), "--data-dir",
               str(self.data_dir), "--log-level", "warning", *args]
        if "--foxglove-port" not in args:
            cmd.append("--no-foxglove")
        if "--viser-port" not in args:
            cmd.append("--no-viser")
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=full_env, stdout=self._log, stderr=subprocess.STDOUT)
        self._wait_ready()
        self.token = (self.data_dir / "token").read_text().strip() if "CSR_TOKEN" not in full_env \
            else full_env["CSR_TOKEN"]

    def _wait_ready(self, timeout: float = 150.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"csr serve exited with {self.proc.returncode}:\n{self.log()}")
            try:
                r = httpx.get(self.url + "/api/health", timeout=1.0)
                h = r.json() if r.status_code == 200 else {}
                # up: ticking, and tensioned (or stopped: a test that needs it running resets it)
                if h.get("tick") and (not h.get("tensioning") or h.get("state") != "running"):
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.kill()
        raise RuntimeError(f"csr serve did not come up in {timeout} s:\n{self.log()}")

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def client(self, **kwargs) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=10.0, **kwargs)

    def auth(self) -> dict:
        return {"Authorization": f"Bearer {self.token}"}

    def operator(self, name: str = "tester", takeover: bool = True) -> dict:
        """Headers with the token and a fresh control lease for ``name``."""
        r = httpx.post(self.url + "/api/auth/lease", headers=self.auth(),
                       json={"operator": name, "takeover": takeover}, timeout=10.0)
        r.raise_for_status()
        return {**self.auth(), "X-CSR-Lease": r.json()["lease_id"]}

    def stop(self, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._log.close()


def telemetry(server, query: str = "", **kwargs):
    """A WebSocket on the server's ``/api/telemetry`` (``query``: e.g. ``"?rate=10"``)."""
    return connect(server.url.replace("http", "ws") + "/api/telemetry" + query, open_timeout=5, **kwargs)


def receive_for(ws, seconds: float) -> list[dict]:
    """The telemetry frames ``ws`` receives within ``seconds``, decoded."""
    frames = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            frames.append(json.loads(ws.recv(timeout=max(0.01, end - time.monotonic()))))
        except TimeoutError:
            break
    return frames


def wait_job(client: httpx.Client, job_id: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/api/jobs/{job_id}").json()
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish in {timeout} s: {job}")


def snapshot(client: httpx.Client) -> dict:
    return client.get("/api/state").json()["snapshot"]


def wait_running(client: httpx.Client, headers: dict, timeout: float = 10.0) -> dict:
    """Reset the loop if it is stopped and wait until it runs."""
    deadline = time.monotonic() + timeout
    snap = snapshot(client)
    while snap["state"] != "running":
        if time.monotonic() > deadline:
            raise AssertionError(f"the loop did not return to running: {snap['state']} {snap['trips']}")
        if snap["state"] in ("estop", "protective_stop"):
            client.post("/api/commands/reset", headers=headers)
        time.sleep(0.2)
        snap = snapshot(client)
    return snap
