"""Soak of the service: the loaded phase for minutes, with real work cycling on the robot.

Run: ``.venv/bin/python -m benchmarks.soak_service [--minutes 10]`` (loopback only).

``csr serve`` on the simulated prototype robot in dual loop (its default), under the load of
the service benchmark (20 WebSocket telemetry clients in 4 processes of their own, as browsers
are; 30 REST reads/s), while a cycle runs
through what operators do: a joint move (a job), a tip path executed (a job), a teleoperation
stream (20 Hz deadman updates of the tip for 4 s, then release), a joint target (a command).
The state is polled at 5 Hz: every protective stop, e-stop or overrun trip is counted (and reset,
so that one stop does not hide the next), and the recorder's drops are read at the end.

Targets: zero protective stops, zero overrun trips, zero recorder drops.
``tests/backend/test_soak.py`` runs a 60 s version.
"""

from __future__ import annotations

import argparse
import threading
import time

import httpx
import numpy as np

from benchmarks._service import Counters, Load, phase_figures, start_server

BENT = np.radians([[0.0, 0.0], [2.0, 0.0], [2.0, -2.0], [0.0, -2.0], [-2.0, 2.0], [2.0, 2.0]])


def _wait_job(server, job_id: str, timeout: float = 180.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = server.get(f"/api/jobs/{job_id}")
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.1)
    raise TimeoutError(f"job {job_id} did not finish in {timeout:g} s")


class Cycle:
    """The operator work, step after step, in a thread; ``done`` counts each kind, ``failures``
    keeps what did not succeed (with the server's message)."""

    def __init__(self, server):
        self.server = server
        self.done = {"joint move": 0, "tip path": 0, "teleop stream": 0, "joint target": 0}
        self.failures: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cycle", daemon=True)

    def start(self) -> "Cycle":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(240)

    def _step(self, kind: str, fn) -> None:
        if self._stop.is_set():
            return
        try:
            problem = fn()
        except (httpx.HTTPError, TimeoutError) as exc:
            problem = f"{type(exc).__name__}: {exc}"
        if problem:
            self.failures.append(f"{kind}: {problem}")
        else:
            self.done[kind] += 1

    def _run(self) -> None:
        s = self.server
        robot = s.get("/api/robot")
        reach = sum(robot["link_lengths"])
        home_table = s.get("/api/state")["snapshot"]["table_desired"]
        while not self._stop.is_set():
            # straight, and the table back where it started: each tip path feeds it forward
            self._step("joint move", lambda: self._job("/api/jobs/move-to", {"angles": np.zeros((6, 2)).tolist(),
                                                                             "table": home_table, "settle_s": 0.3}))
            tip = reach + s.get("/api/state")["snapshot"]["table_desired"]
            path = {"action": "execute", "waypoints": [[tip + 0.01, 0.0, 0.0], [tip + 0.03, 0.01, 0.0]]}
            self._step("tip path", lambda: self._job("/api/jobs/tip-path", path))
            self._step("teleop stream", self._teleop)
            self._step("joint target", self._joint_target)

    def _job(self, path: str, body: dict) -> str | None:
        r = self.server.post(path, body)
        if r.status_code != 202:
            return f"{r.status_code} {r.text[:300]}"
        job = _wait_job(self.server, r.json()["id"])
        return None if job["state"] == "succeeded" else f"{job['state']}: {job.get('error') or job.get('message')}"

    def _teleop(self) -> str | None:
        s = self.server
        end = time.monotonic() + 4.0
        k = 0
        while time.monotonic() < end and not self._stop.is_set():
            sign = 1.0 if (k // 20) % 2 == 0 else -1.0
            r = s.post("/api/console/teleop", {"delta": [0.0, sign * 0.0005, 0.0]})
            if r.status_code != 200:
                return f"{r.status_code} {r.text[:300]}"
            k += 1
            time.sleep(0.05)
        httpx.delete(s.url + "/api/console/teleop", headers=s.lease_headers, timeout=30)
        time.sleep(0.5)
        return None

    def _joint_target(self) -> str | None:
        s = self.server
        for pose in (BENT, np.zeros((6, 2))):
            r = s.post("/api/commands/joint-target", {"angles": pose.tolist()})
            if r.status_code != 200:
                return f"{r.status_code} {r.text[:300]}"
            time.sleep(2.5)
        return None


def run(seconds: float, *, clients: int = 20, rest_rate: float = 30.0, client_processes: int = 4,
        report=print) -> dict:
    """Soak for ``seconds``; returns the figures (see the module docstring). The telemetry clients
    run in ``client_processes`` processes of their own, as browsers do (0: in this one, beside the
    work cycle, whose own load then shows in their latency)."""
    stops: list[str] = []
    with start_server() as server:
        load = Load(server, clients, rest_rate, moves=False, client_processes=client_processes).start()
        cycle = Cycle(server).start()
        before = Counters.read(server)
        started = time.monotonic()
        next_report = started + 60.0
        worst_p99 = 0.0
        try:
            while time.monotonic() - started < seconds:
                snap = server.get("/api/state")["snapshot"]
                if snap["state"] != "running":
                    stops.append(f"{time.monotonic() - started:7.1f} s {snap['state']}: "
                                 + "; ".join(f"{t['code']} ({t['message']})" for t in snap["trips"]))
                    report(f"  stop: {stops[-1]}")
                    server.post("/api/commands/reset")
                    time.sleep(2.0)
                if time.monotonic() > next_report:
                    t = server.get("/api/state/timing", seconds=60)
                    worst_p99 = max(worst_p99, t["error_p99"])
                    report(f"  {time.monotonic() - started:5.0f} s: period error p99 {t['error_p99'] * 1e3:.3f} ms "
                           f"(last minute), jobs {cycle.done}")
                    next_report += 60.0
                time.sleep(0.2)
        finally:
            cycle.stop()
            figures = phase_figures(server, min(seconds, 60.0), before, load.latencies, load.service_latencies)
            load.stop()
        after_all = server.get("/api/state/timing", seconds=min(seconds, 60.0))
        sensor_holds = server.get("/api/state")["snapshot"]["stats"].get("sensor_holds", 0)
    overrun_trips = [s for s in stops if "overrun" in s]
    return {"seconds": seconds, "stops": stops, "protective_stops": len(stops),
            "overrun_trips": len(overrun_trips), "recorder_dropped": figures["recorder_dropped"],
            "recorded": figures["recorded"], "overruns": figures["overruns_in_phase"],
            "period_error_p99_last_minute": after_all["error_p99"], "worst_minute_p99": max(worst_p99, after_all["error_p99"]),
            "latency_p50": figures.get("latency_p50"), "latency_p99": figures.get("latency_p99"),
            "service_latency_p99": figures.get("service_latency_p99"), "sensor_holds": sensor_holds,
            "cycle": cycle.done, "failures": cycle.failures,
            "rest_errors": load.errors}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--client-processes", type=int, default=4, help="processes the 20 WebSocket clients run in, "
                    "as browsers do (0: the soak's own, beside its work cycle)")
    args = ap.parse_args()
    print(f"soak: {args.minutes:g} min of 20 WebSocket clients (in {args.client_processes or 'the soak'} "
          f"processes) + 30 REST/s with jobs, moves and teleoperation")
    r = run(args.minutes * 60.0, client_processes=args.client_processes)
    print(f"protective stops {r['protective_stops']}, overrun trips {r['overrun_trips']}, recorder drops "
          f"{r['recorder_dropped']} ({r['recorded']} snapshots recorded), loop overruns {r['overruns']}, "
          f"ticks held on an old sensor frame {r['sensor_holds']}")
    print(f"period error p99: worst minute {r['worst_minute_p99'] * 1e3:.3f} ms; tick -> client latency p50 "
          f"{(r['latency_p50'] or 0) * 1e3:.1f} ms, p99 {(r['latency_p99'] or 0) * 1e3:.1f} ms (in the service "
          f"{(r['service_latency_p99'] or 0) * 1e3:.1f} ms)")
    print(f"work done: {r['cycle']}; failures: {r['failures'] or 'none'}; REST errors: {len(r['rest_errors'])}")
    for s in r["stops"]:
        print(f"  {s}")
    ok = not (r["protective_stops"] or r["overrun_trips"] or r["recorder_dropped"])
    print("targets (no stops, no overrun trips, no drops): " + ("met" if ok else "NOT met"))


if __name__ == "__main__":
    main()
