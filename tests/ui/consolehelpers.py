"""What the browser tests of the console do to the robot and the page: read the service's state,
wait for it, bring the robot home, take control, set joint sliders, save screenshots."""

from __future__ import annotations

import io
import time
import warnings

import httpx
import numpy as np

from uihelpers import TOKEN


def snapshot(server) -> dict:
    return httpx.get(server.url + "/api/state", timeout=5).json()["snapshot"]


def measured_deg(server) -> np.ndarray:
    return np.degrees(np.array(snapshot(server)["measured_angles"], dtype=float))


def wait_for(predicate, timeout: float, what: str, interval: float = 0.1):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what} (last: {last!r})")


def operator_headers(server) -> dict:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    lease = httpx.post(server.url + "/api/auth/lease", json={"operator": "ui-helper", "takeover": True},
                       headers=auth, timeout=5).json()
    return {**auth, "X-CSR-Lease": lease["lease_id"]}


def trip_context(server, trips: list) -> str:
    """What the motion recordings show around a slack trip: the tripped cable's tension and the
    loop's timing over the last second before it (for the warning; the recordings are 100 Hz)."""
    from backend.recording import SNAPSHOT_TOPIC, read_messages

    slack = [t for t in trips if t["code"] == "cable.slack"]
    recordings = sorted((server.data_dir / "recordings").glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    if not slack or not recordings:
        return ""
    cable = int(slack[0]["message"].split()[1][1:]) - 1
    snaps = [m for topic, _, m in read_messages(recordings[-1]) if topic == SNAPSHOT_TOPIC]
    before = [s for s in snaps if s["time"] <= slack[0]["time"] and s["time"] > slack[0]["time"] - 1.0]
    if not before:
        return f" (no snapshots before the trip in {recordings[-1].name})"
    tension = [round(s["measured_tensions"][cable], 1) for s in before[-20:]]
    stats = before[-1]["stats"]
    return (f" | C{cable + 1} over the last 0.2 s: {tension} N; period p99 {stats['period_p99'] * 1e3:.1f} ms, "
            f"max {stats['period_max'] * 1e3:.1f} ms, reference delay {stats['reference_delay'] * 1e3:.0f} ms")


def reset_until_running(server, client: httpx.Client, timeout: float = 20.0) -> None:
    """Reset the loop and wait until it runs again with its cables tensioned.

    A protective stop the machine causes during the re-tensioning (:func:`environment_trip`) is
    reset again, with a warning, at most twice; any other end is an ``AssertionError`` that names
    the state and the trips the loop is in.
    """
    for attempt in range(3):
        r = client.post("/api/commands/reset")
        assert r.status_code == 200, f"the reset was refused: {r.status_code} {r.text}"
        seen = {}

        def settled():
            s = snapshot(server)
            seen.update(state=s["state"], tensioning=s["tensioning"], trips=s["trips"])
            return s["state"] == "protective_stop" or (s["state"] == "running" and not s["tensioning"])
        wait_for(settled, timeout, "the loop to run again, its cables tensioned")
        if seen["state"] == "running":
            return
        if environment_trip(server) is None:
            break
        warnings.warn(f"protective stop during the reset's re-tensioning, reset again: {seen['trips']}")
    raise AssertionError(f"the loop did not run again after a reset: {seen}")


def ensure_running_at_home(server) -> None:
    """Reset a stopped loop and bring the arm straight (through the API, before a test starts).

    A protective stop on the way is reset and the move tried again (at most twice), with a
    warning: on this 2-core machine the simulated robot, paced to the wall clock, sometimes
    trips (a cable reads slack) while Chromium renders WebGL in software on both cores.
    """
    headers = operator_headers(server)
    with httpx.Client(base_url=server.url, headers=headers, timeout=10) as c:
        # a job an earlier attempt left running on the robot (a retract after a trip) is cancelled
        for job in c.get("/api/jobs", params={"state": "running"}).json()["jobs"]:
            c.post(f"/api/jobs/{job['id']}/cancel")
            wait_for(lambda: c.get(f"/api/jobs/{job['id']}").json()["state"] != "running", 10,
                     f"job {job['id']} to end")
        for attempt in range(3):
            s = snapshot(server)
            if s["state"] != "running":
                if attempt or s["trips"]:
                    warnings.warn(f"protective stop before a test, reset: {s['trips']}{trip_context(server, s['trips'])}")
                reset_until_running(server, c)
            r = c.post("/api/commands/joint-target", json={"angles": [[0.0, 0.0]] * 6})
            assert r.status_code == 200, f"the move home was refused: {r.text}"
            seen = {}

            def straight():
                s = snapshot(server)
                seen.update(state=s["state"], done=s["reference_done"], trips=s["trips"],
                            measured=np.degrees(s["measured_angles"]).round(2).tolist())
                return s["state"] != "running" or (
                    s["reference_done"] and np.abs(np.degrees(s["measured_angles"])).max() < 0.5)
            try:
                wait_for(straight, 20, "the arm to straighten")
            except AssertionError as exc:
                s = snapshot(server)
                seen.update(desired=np.degrees(s["desired_angles"]).round(2).tolist(),
                            teleop=c.get("/api/console/teleop").json(),
                            jobs=[(j["kind"], j["state"]) for j in c.get("/api/jobs?limit=3").json()["jobs"]])
                raise AssertionError(f"{exc}: {seen}") from None
            if seen["state"] == "running":
                break
        else:
            raise AssertionError(f"the arm could not be brought home: {seen}")
        c.delete("/api/auth/lease")


def environment_trip(server) -> list | None:
    """The trips of a protective stop this machine causes, not the console: on 2 loaded cores the
    simulated robot (paced to the wall clock) sometimes reads a slack cable or the loop runs late,
    and this virtual machine stops both CPUs for up to ~30 ms now and then (``bare_stalls`` in the
    README), after which the device's sensor frame is too old (``sensor.*.stale``)."""
    s = snapshot(server)
    machine = ("cable.slack", "loop.overrun", "sensor.angle.stale", "sensor.force.stale", "sensor.encoder.stale")
    if s["state"] == "protective_stop" and all(t["code"] in machine for t in s["trips"]):
        return s["trips"]
    return None


def retry_once_after_environment_trip(server, attempt, what: str):
    """Run ``attempt()``; if it fails because of :func:`environment_trip`, warn, reset, run it again."""
    try:
        return attempt()
    except AssertionError:
        trips = environment_trip(server)
        if trips is None:
            raise
    warnings.warn(f"{what}: protective stop caused by the machine's load, tried again: {trips}")
    ensure_running_at_home(server)
    return attempt()


def tip_of(snap: dict) -> np.ndarray:
    """World-frame tip (3,) m of the commanded pose of a snapshot."""
    from model.kinematics import pose_from_angles
    from model.params import RobotParams

    tip = pose_from_angles(np.array(snap["desired_angles"]), RobotParams()).joint_centers[-1]
    return tip + np.array([snap["table_desired"], 0.0, 0.0])


def take_control(page) -> None:
    """Take the control lease through the header button (taking it over if someone holds it)."""
    page.evaluate("window.csrConsole.refreshAuth()")
    time.sleep(0.3)
    if page.evaluate("document.body.classList.contains('has-lease')"):
        return
    page.once("dialog", lambda d: d.accept())
    page.wait_for_selector("#take-control:visible", timeout=10_000)
    page.click("#take-control")
    page.wait_for_function("document.body.classList.contains('has-lease')", timeout=10_000)


def shot(page, artifacts, name: str) -> None:
    page.screenshot(path=str(artifacts / f"{name}.png"))


def scene_canvas(page, artifacts, name: str) -> np.ndarray:
    """The 3D view's canvas as an (h, w, 3) int RGB array, saved as ``artifacts/<name>.png``.
    (The scene's frame renders WebGL in software at a low priority: on two loaded cores it can
    answer nothing for tens of seconds, hence the long timeout.)"""
    from PIL import Image

    canvas = page.frame_locator("#scene").locator("canvas").first
    image = np.asarray(Image.open(io.BytesIO(canvas.screenshot(timeout=90_000))).convert("RGB")).astype(int)
    Image.fromarray(image.astype(np.uint8)).save(artifacts / f"{name}.png")
    return image


def link_pixels(image: np.ndarray) -> int:
    """How many pixels of a canvas show an arm's blue links (``geometry.LINK_COLOUR``, lit)."""
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return int(((b > 120) & (b > r + 50) & (b > g + 20)).sum())


def set_joint(page, name: str, value_deg: float) -> None:
    page.fill(f"#j-{name}-num", f"{value_deg:g}")


def set_all_joints(page, **values_deg: float) -> np.ndarray:
    """Every target in the joints panel (``a2=8`` is alpha_2 = 8 deg; the rest 0); the (6, 2) targets."""
    target = np.zeros((6, 2))
    for i in range(6):
        for k, n in enumerate("ab"):
            value = values_deg.get(f"{n}{i + 1}", 0.0)
            target[i, k] = value
            set_joint(page, f"{n}{i + 1}", value)
    return target
