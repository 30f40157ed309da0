"""The tune job (``csr tune`` as a compute-lane job) over the REST API of a real ``csr serve``:
bad requests are 422s naming the field; a tiny tune runs to done with its trials as progress
and history, writes a preset ``GET /api/gains`` lists and a report plot the API serves; a
cancelled tune ends cancelled and resumable, with no Ray process left behind, and the same name
resumes it; the Jobs panel's Tune form runs one in a browser and shows its progress and result.

A tiny tune: 3 trials of the short protocol on one as-built robot, 1 Ray worker (Ray starts in
about 5 s, a short trial takes 1-3 s)."""

from __future__ import annotations

import os
import sys
import time
import warnings
from pathlib import Path

import httpx
import pytest

from serverproc import processes, snapshot, wait_job, wait_running

TINY = {"trials": 3, "seeds": [1], "ideal": False, "short": True, "compare": False, "workers": 1}
UI = Path(__file__).resolve().parents[1] / "ui"


def nice_of(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])


def tune_child(server) -> int | None:
    """Pid of the ``csr tune`` the server runs (a session of its own), if one runs."""
    for pid, (ppid, _, cmdline) in processes().items():
        if ppid == server.proc.pid and b"tune" in cmdline.split(b"\0") and b"--json-progress" in cmdline:
            return pid
    return None


def ray_of(session: int) -> list[str]:
    """The processes of the tune's session (its Ray: gcs_server, raylet, workers) still alive."""
    return [f"{pid}: " + cmd.replace(b"\0", b" ")[:120].decode(errors="replace")
            for pid, (_, sid, cmd) in processes().items() if sid == session]


def follow(c: httpx.Client, job_id: str, timeout: float, until=None) -> tuple[dict, list[dict]]:
    """Poll the job until it ends (or ``until(job)``); the job and every running state seen."""
    seen = []
    deadline = time.monotonic() + timeout
    while True:
        job = c.get(f"/api/jobs/{job_id}").json()
        if job["state"] == "running":
            seen.append(job)
        if job["state"] in ("succeeded", "failed", "cancelled") or (until and until(job)):
            return job, seen
        assert time.monotonic() < deadline, f"tune job {job_id} not done in {timeout} s: {job}"
        time.sleep(0.2)


def test_the_command_line_and_the_report_plot_of_a_tune(tmp_path):
    from backend.jobs.kinds import tune_command, tune_report_png

    cmd = tune_command({"name": "n1", "trials": 4, "seeds": [1, 2], "loads": [0.0, 0.05], "ideal": False,
                        "short": True, "compare": False, "held_out": [], "sampler": "tpe", "seed": 7, "workers": 2})
    assert cmd[1:5] == ["-m", "backend.cli", "tune", "--json-progress"]
    assert {"--seeds=1,2", "--loads=0.0,0.05", "--held-out=", "--no-ideal", "--no-compare", "--short"} <= set(cmd)
    assert cmd[cmd.index("--workers") + 1] == str(min(2, os.cpu_count() or 1)) and cmd[cmd.index("--sampler") + 1] == "tpe"
    assert "--no-ideal" not in tune_command({"name": "n2"}) and "--short" not in tune_command({"name": "n2"})
    reports = tmp_path / "tuning" / "n1"
    reports.mkdir(parents=True)
    for file in ("report.png", "report-0kg.png", "report-0.05kg.png"):
        (reports / file).write_bytes(b"\x89PNG")
    assert tune_report_png(tmp_path, "n1", [0.0], None) == (reports / "report.png").resolve()
    assert tune_report_png(tmp_path, "n1", [0.0, 0.05], None).name == "report-0.05kg.png"      # the heaviest
    assert tune_report_png(tmp_path, "n1", [0.0, 0.05], 0.0).name == "report-0kg.png"
    assert tune_report_png(tmp_path, "n1", [0.0, 0.05], 0.1) is None
    for name in ("..", "../n1", "n1/..", "n1\n", "", "/etc"):
        assert tune_report_png(tmp_path, name, [0.0], None) is None, name


def test_bad_tune_requests_are_422s_naming_the_field(server, op):
    with server.client() as c:
        before = len(c.get("/api/jobs").json()["jobs"])
        for body, field, words in [({"held_out": [1, 21]}, "held_out", ["held_out", "seeds", "[1]"]),
                                   ({"name": "tuned"}, "name", ["built-in"]),
                                   ({"name": "paper"}, "name", ["built-in"]),
                                   ({"name": "../x"}, "name", ["pattern"]),
                                   ({"trials": 0}, "trials", []), ({"trials": 501}, "trials", []),
                                   ({"loads": [2]}, "loads", []), ({"loads": [0.1, 0.1]}, "loads", ["differ"]),
                                   ({"loads": []}, "loads", []), ({"seeds": []}, "seeds", []),
                                   ({"seeds": list(range(9))}, "seeds", []), ({"workers": 0}, "workers", []),
                                   ({"sampler": "grid"}, "sampler", []), ({"trials": "3"}, "trials", []),
                                   ({"bogus": 1}, "bogus", [])]:
            r = c.post("/api/jobs/tune", headers=op, json={**TINY, "name": "bad", **body})
            assert r.status_code == 422, (body, r.status_code, r.text)
            detail = r.json()["detail"]
            assert any(field in d["loc"] for d in detail), (body, detail)
            text = " ".join(d["msg"] for d in detail)
            assert all(w in text for w in words), (body, detail)
        assert c.post("/api/jobs/tune", json={**TINY, "name": "x"}).status_code == 401      # no token, no lease
        assert c.get("/api/jobs/0123456789ab/report.png").status_code == 404
        assert len(c.get("/api/jobs").json()["jobs"]) == before                            # nothing was queued


def test_a_tiny_tune_writes_a_preset_the_console_lists(server, op):
    with server.client() as c:
        before = wait_running(c, op)
        r = c.post("/api/jobs/tune", headers=op, json={**TINY, "name": "tiny"})
        assert r.status_code == 202, r.text
        job, seen = follow(c, r.json()["id"], timeout=150)
        assert job["state"] == "succeeded", job
        # the live robot was not involved: not commanded, not recorded (a robot job's recording)
        snap = snapshot(c)
        assert snap["desired_angles"] == before["desired_angles"] and job["recording"] is None
        if snap["state"] != "running":
            # on a loaded machine the simulated robot (normal priority) can miss its deadline once
            assert all(t["code"].endswith(".stale") for t in snap["trips"]), snap["trips"]
            warnings.warn(f"the loop stopped on a timing trip while the tune ran: {snap['trips'][0]['message']}")
            wait_running(c, op)
    # while it ran: trials finished of the total, the best so far and the history, in the result
    trials_seen = [j for j in seen if j["result"] and j["result"].get("history")]
    assert trials_seen, [j["message"] for j in seen]
    assert any("trial" in j["message"] and "of 3" in j["message"] for j in trials_seen), [j["message"] for j in seen]
    live = trials_seen[-1]["result"]
    assert live["running"] is True and live["trials"] == 3 and 1 <= live["finished"] <= 3
    assert 0.0 < trials_seen[-1]["progress"] < 1.0
    r = job["result"]
    assert r["running"] is False and r["finished"] == 3 and r["trials"] == 3
    assert [e["number"] for e in r["history"]] == [0, 1, 2], r["history"]
    assert all(e["state"] in ("complete", "pruned", "infeasible", "failed") for e in r["history"])
    assert r["history"][0]["state"] == "complete"           # trial 0: the start values, feasible
    assert r["best"]["0"]["value"] == min(e["value"] for e in r["history"] if e["state"] == "complete")
    assert r["preset"] == "tiny" and r["comparison"] == {} and r["table"] == ""
    preset = Path(r["preset_file"])
    assert preset == server.data_dir.resolve() / "gains" / "tiny.toml" and preset.is_file()
    assert (Path(r["report_dir"]) / "report.json").is_file()
    with server.client() as c:
        gains = c.get("/api/gains").json()
        assert "tiny" in gains["presets"], list(gains["presets"])
        assert gains["preset_info"]["tiny"]["source"].endswith("tiny.toml")
        png = c.get(r["report_png"])
        assert png.status_code == 200 and png.headers["content-type"] == "image/png"
        assert png.content.startswith(b"\x89PNG\r\n\x1a\n")
        assert c.get(r["report_png"] + "?load_kg=2").status_code == 422
        other = c.get("/api/jobs?kind=tune&limit=1").json()["jobs"][0]
        assert other["id"] == job["id"]


def test_a_cancelled_tune_stops_resumable_without_ray_left_and_resumes(server, op):
    with server.client() as c:
        r = c.post("/api/jobs/tune", headers=op, json={**TINY, "name": "cancelme", "trials": 200})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        job, _ = follow(c, job_id, timeout=90, until=lambda j: (j["result"] or {}).get("history"))
        assert job["state"] == "running", job
        child = tune_child(server)
        assert child is not None and ray_of(child), "the tune and its Ray are not running"
        assert any(b"raylet" in line.encode() or b"gcs_server" in line.encode() for line in ray_of(child))
        ray = [int(line.split(":")[0]) for line in ray_of(child)]
        assert all(nice_of(pid) > nice_of(server.proc.pid) for pid in ray), "the tune's Ray runs at normal priority"
        started = time.monotonic()
        assert c.post(f"/api/jobs/{job_id}/cancel", headers=op).status_code == 200
        job = wait_job(c, job_id, timeout=45)
        stopped = time.monotonic() - started
        assert job["state"] == "cancelled", job
        r = job["result"]
        assert r["resumable"] is True and r["exit_code"] == 130 and "resume" in r["resume"], r
        done = len(r["history"])
        time.sleep(3.0)
        left = ray_of(child)
        assert not left, f"left behind {stopped:.1f} s after the cancel: {left}"
        assert not any(b"raylet" in cmd or b"gcs_server" in cmd
                       for pid, (ppid, _, cmd) in processes().items() if ppid == server.proc.pid)
        assert not (server.data_dir / "gains" / "cancelme.toml").exists()   # nothing written
        # the same name resumes the stored study: its trials count, the next number follows them
        r = c.post("/api/jobs/tune", headers=op, json={**TINY, "name": "cancelme", "trials": done + 1})
        assert r.status_code == 202, r.text
        job, _ = follow(c, r.json()["id"], timeout=120)
        assert job["state"] == "succeeded", job
        history = job["result"]["history"]
        assert history and history[0]["number"] >= done, (done, history)
        assert (server.data_dir / "gains" / "cancelme.toml").is_file()


def test_the_jobs_panel_tune_form_shows_progress_and_the_result(server, op, tmp_path):
    sys.path.insert(0, str(UI))
    from consolehelpers import take_control, wait_for
    from uihelpers import ARTIFACTS, CHROMIUM, CHROMIUM_ARGS, skip_reason

    reason = skip_reason()
    if reason:
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            context = browser.new_context(viewport={"width": 1280, "height": 800})
            context.add_init_script(f"try {{ sessionStorage.setItem('csr.token', {server.token!r});"
                                    f"localStorage.setItem('csr.operator', 'tune-tester'); }} catch (e) {{}}")
            page = context.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(server.url + "/?wirecheck=1")                 # this server has no 3D scene
            page.wait_for_function("window.csrConsole && window.csrConsole.snap !== null", timeout=20_000)
            take_control(page)
            page.click(".tabs button[data-tab=jobs]")
            page.click("#tune-form summary")
            page.fill("#tune-name", "browser-tiny")
            page.fill("#tune-trials", "3")
            page.fill("#tune-seeds", "1")
            page.fill("#tune-loads", "0")
            page.uncheck("#tune-ideal")
            page.check("#tune-short")
            page.uncheck("#tune-compare")
            page.click("#tune-run")
            job = wait_for(lambda: next((j for j in httpx.get(server.url + "/api/jobs?kind=tune&limit=1", timeout=5)
                                         .json()["jobs"] if j["params"]["name"] == "browser-tiny"), None),
                           10, "the tune job")
            assert job["params"]["seeds"] == [1] and job["params"]["loads"] == [0.0] and job["params"]["short"]
            item = f"#job-list li[data-id='{job['id']}']"
            page.wait_for_selector(f"{item} .tune-live .tune-plot circle", timeout=120_000)
            status = page.inner_text(f"{item} .tune-status")
            assert "of 3" in status and "best" in status, status
            assert page.locator(f"{item} .tune-last").count() == 1
            page.screenshot(path=str(ARTIFACTS / "tune-running.png"))
            page.wait_for_selector(f"{item}[data-state=succeeded] .tune-done", timeout=120_000)
            done = page.inner_text(f"{item} .tune-done")
            assert "preset browser-tiny is now in the Control panel's list" in done, done
            assert page.locator(f"{item} .tune-plot polyline.best").count() == 1
            page.wait_for_function(f"document.querySelector(\"{item} img.tune-report\")?.naturalWidth > 100",
                                   timeout=10_000)
            page.screenshot(path=str(ARTIFACTS / "tune-done.png"), full_page=True)
            page.locator(f"{item}").screenshot(path=str(ARTIFACTS / "tune-done-job.png"))
            # a cancelled tune (the test before's, if it ran) says how to resume it
            cancelled = [j for j in httpx.get(server.url + "/api/jobs?kind=tune", timeout=5).json()["jobs"]
                         if j["state"] == "cancelled"]
            if cancelled:
                other = f"#job-list li[data-id='{cancelled[0]['id']}']"
                page.click(f"{other} button:has-text('Result')")
                page.wait_for_selector(f"{other} .job-result .tune-plot", timeout=10_000)
                assert "resume" in page.inner_text(f"{other} .job-result"), page.inner_text(other)
                page.locator(other).screenshot(path=str(ARTIFACTS / "tune-cancelled-job.png"))
            # the Control panel offers it
            page.click(".tabs button[data-tab=control]")
            page.wait_for_selector("#gain-preset option[value='browser-tiny']", state="attached", timeout=10_000)
            assert not errors, errors
        finally:
            browser.close()
