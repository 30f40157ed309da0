"""Run a job on the robot over the HTTP API: take the lease, move to a pose, wait, print the state.

Start the console first (``scripts/console``), then::

    .venv/bin/python examples/scripted_job.py            # bends every joint by 5 deg and back
    CSR_URL=http://127.0.0.1:8000 CSR_TOKEN=... .venv/bin/python examples/scripted_job.py

The token comes from ``CSR_TOKEN``, else from the server's token file (``var/token``, or
``$CSR_DATA_DIR/token``). Only httpx is needed.
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

import httpx

URL = os.environ.get("CSR_URL", "http://127.0.0.1:8000")


def read_token() -> str:
    if os.environ.get("CSR_TOKEN"):
        return os.environ["CSR_TOKEN"]
    data_dir = Path(os.environ.get("CSR_DATA_DIR", Path(__file__).resolve().parents[1] / "var"))
    return (data_dir / "token").read_text().strip()


def run_job(client: httpx.Client, headers: dict, path: str, body: dict) -> dict:
    """Submit a job, poll it until it ends, return it."""
    response = client.post(path, json=body, headers=headers)
    if response.status_code != 202:
        sys.exit(f"refused ({response.status_code}): {response.json()['detail']}")
    job = response.json()
    print(f"job {job['id']} queued")
    while job["state"] in ("queued", "running"):
        time.sleep(0.2)
        job = client.get(f"/api/jobs/{job['id']}").json()
        print(f"  {job['state']:9s} {100 * job['progress']:5.1f} %  {job['message']:<40s}", end="\r")
    print()
    return job


def main() -> int:
    auth = {"Authorization": f"Bearer {read_token()}"}
    with httpx.Client(base_url=URL, timeout=10.0) as client:
        holder = client.get("/api/auth/lease").json()["holder"]
        if holder is not None:
            print(f"the lease is held by {holder['operator']}; taking it over")
        lease = client.post("/api/auth/lease", json={"operator": "scripted-job", "takeover": True},
                            headers=auth).json()
        headers = {**auth, "X-CSR-Lease": lease["lease_id"]}
        try:
            for degrees in (5.0, 0.0):
                target = [[degrees, -degrees]] * 6                 # [alpha_i, beta_i] of joints 1..6
                job = run_job(client, headers, "/api/jobs/move-to", {"angles_deg": target, "settle_s": 0.5})
                if job["state"] != "succeeded":
                    print(f"job {job['state']}: {job['error']}")
                    return 1
                result = job["result"]
                print(f"arrived at {degrees:+.1f} deg: largest angle error "
                      f"{result['max_angle_error_deg']:.3f} deg; recording {job['recording']}")
            snap = client.get("/api/state").json()["snapshot"]
            measured = [[round(math.degrees(a), 2) for a in row] for row in snap["measured_angles"]]
            print(f"state {snap['state']}, mode {snap['mode']}, measured angles (deg) {measured}")
            print(f"loop period p99 {snap['stats']['period_p99'] * 1e3:.2f} ms, "
                  f"tensions {min(snap['measured_tensions']):.1f}..{max(snap['measured_tensions']):.1f} N")
        finally:
            client.delete("/api/auth/lease", headers=headers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
