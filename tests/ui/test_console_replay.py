"""Replay mode in a real browser (headless Chromium) against a real ``csr serve``.

A joint move job over REST makes a recording; the console opens it in replay from the Jobs
panel. At a time set on the slider, the dashboard (a tension bar, an angle readout) and the 3D
scene's replayed tip (read on the server: the per-client nodes of this console's scene session,
``GET /api/console/replay``) match the recording's frame at that time (``GET .../replay/frames``),
while another view of the scene keeps the live arm; playing advances the time and logs the
recording's events as it passes them; the header's state chip stays live, and the e-stop still
stops the live robot. Leaving the replay brings the live dashboard and the live arm back.
``PUT /api/console/replay`` validates its body (422 naming the field) and acts on a scene session
of its own only. Screenshots: ``/tmp/replay-*.png`` and ``artifacts/ui/``.
"""

from __future__ import annotations

import asyncio
import threading
import time

import httpx
import numpy as np
import pytest

from consolehelpers import (ensure_running_at_home, link_pixels, operator_headers, reset_until_running,
                            retry_once_after_environment_trip, scene_canvas, shot, snapshot, wait_for)
from uihelpers import TOKEN

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

AUTH = {"Authorization": f"Bearer {TOKEN}"}
TARGET_DEG = [[15.0, 0.0], [0.0, 10.0], [0.0, 0.0], [-8.0, 0.0], [0.0, 0.0], [0.0, 0.0]]


# ============================================================================ helpers
class SceneListener:
    """A viser client on the service's scene proxy (as another browser's 3D view), collecting the
    scene messages it receives: the names of the nodes created for it alone (client-scoped)."""

    def __init__(self, url: str):
        self.url = url
        self.client_scoped: set[str] = set()
        self.messages = 0
        self._done = threading.Event()
        self._thread = threading.Thread(target=asyncio.run, args=(self._run(),), daemon=True)
        self._thread.start()

    async def _run(self) -> None:
        import msgspec
        import websockets
        import zstandard
        from viserwire import PROTOCOL, camera_message

        async with websockets.connect(self.url, subprotocols=[PROTOCOL], max_size=None, open_timeout=10) as ws:
            await ws.send(camera_message())
            while not self._done.is_set():
                try:
                    data = await asyncio.wait_for(ws.recv(), 0.1)
                except asyncio.TimeoutError:
                    continue
                # viser 1.1's frame: decompressed and compressed sizes, zstd msgpack, binary buffers
                size, packed = int.from_bytes(data[:8], "little"), int.from_bytes(data[8:16], "little")
                inner = msgspec.msgpack.decode(
                    zstandard.ZstdDecompressor().decompress(data[16:16 + packed], max_output_size=size))
                for m in inner["messages"]:
                    self.messages += 1
                    if isinstance(m, dict) and m.get("owner") and m.get("name"):
                        self.client_scoped.add(m["name"])

    def close(self) -> None:
        self._done.set()
        self._thread.join(5)


def scene_session(server) -> str:
    r = httpx.post(server.url + "/api/console/scene-session", headers=AUTH, json={}, timeout=5)
    assert r.status_code == 200, r.text
    return r.json()["session"]


def replay_state(server, session: str) -> dict:
    r = httpx.get(server.url + "/api/console/replay", params={"session": session}, headers=AUTH, timeout=5)
    assert r.status_code == 200, r.text
    return r.json()


def frame_at(server, name: str, t: float) -> dict:
    """The recording's frame the console shows at t: the last one at or before it, at 25 Hz (from a
    window past t: at a window's edge, the decimation picks the nearest snapshot inside it)."""
    r = httpx.get(f"{server.url}/api/recordings/{name}/replay/frames",
                  params={"start_s": max(0.0, t - 1.0), "end_s": t + 1.0, "rate_hz": 25}, timeout=10)
    assert r.status_code == 200, r.text
    frames = [f for f in r.json()["frames"] if f["t_s"] <= t + 1e-9]
    assert frames, f"no frame of {name} before {t} s"
    return frames[-1]


def set_slider(page, t: float) -> None:
    page.evaluate("""(t) => { const s = document.querySelector('#replay-slider'); s.value = String(t);
        for (const type of ['input', 'change']) s.dispatchEvent(new Event(type, { bubbles: true })); }""",
                  t)


def dashboard(page) -> dict:
    return page.evaluate("""() => ({
        c1: Number(document.querySelector('#tension-bars .tbar[data-cable="1"]').dataset.value),
        a1: Number(document.querySelector('[data-angle="a1"]').dataset.value),
        b2: Number(document.querySelector('[data-angle="b2"]').dataset.value),
        stamp: document.querySelector('#tension-stamp').textContent,
        replayT: Number(document.querySelector('#tension-stamp').dataset.replayT),
        tick: Number(document.querySelector('#tension-stamp').dataset.tick),
        frameT: Number(document.querySelector('#replay-bar').dataset.frameT),
        t: Number(document.querySelector('#replay-bar').dataset.t)})""")


def both_shots(page, artifacts, name: str) -> None:
    shot(page, artifacts, name)
    page.screenshot(path=f"/tmp/{name}.png")


# ============================================================================ tests
def test_the_replay_route_checks_its_body_and_acts_on_its_session_only(console_server):
    url = console_server.url + "/api/console/replay"
    session = scene_session(console_server)
    frame = {"t_s": 1.0, "measured_angles": [[0.1, 0.0]] + [[0.0, 0.0]] * 5, "desired_angles": [[0.0, 0.0]] * 6,
             "table_measured": 0.0, "table_desired": 0.0, "measured_tensions": [10.0] * 17 + [None],
             "tension_classes": ["nominal"] * 18}
    assert httpx.put(url, json={"session": session, "frame": frame}, timeout=5).status_code == 401
    r = httpx.put(url, headers=AUTH, json={"session": "x" * 24, "frame": frame}, timeout=5)
    assert r.status_code == 404 and "scene session" in r.text, r.text
    bad = [({"session": session}, "frame"),
           ({"session": session, "frame": {**frame, "measured_angles": [[0.1, 0.0]] * 5}}, "measured_angles"),
           ({"session": session, "frame": {**frame, "measured_angles": [[9.0, 0.0]] + [[0.0, 0.0]] * 5}},
            "measured_angles"),
           ({"session": session, "frame": {**frame, "measured_tensions": [10.0] * 3}}, "measured_tensions"),
           ({"session": session, "frame": {**frame, "tension_classes": ["purple"] * 18}}, "tension_classes"),
           ({"session": session, "frame": {**frame, "table_measured": "0.1"}}, "table_measured"),
           ({"session": session, "frame": {**frame, "speed": 2}}, "speed"),
           ({"session": "short", "frame": None}, "session")]
    for body, field in bad:
        r = httpx.put(url, headers=AUTH, json=body, timeout=5)
        assert r.status_code == 422 and field in r.text, (body, r.status_code, r.text)
    r = httpx.put(url, headers=AUTH, content=b'{"session": "%s", "frame": {"t_s": NaN}}' % session.encode(),
                  timeout=5)
    assert r.status_code == 422, r.text
    # a session without a view connected: the replay is kept for it, no other session has one
    r = httpx.put(url, headers=AUTH, json={"session": session, "frame": frame}, timeout=5)
    assert r.status_code == 200, r.text
    assert r.json()["active"] and r.json()["t_s"] == 1.0 and r.json()["clients"] == 0
    assert not replay_state(console_server, scene_session(console_server))["active"]
    r = httpx.put(url, headers=AUTH, json={"session": session, "frame": None}, timeout=5)
    assert r.status_code == 200 and not r.json()["active"], r.text


def test_a_recording_replays_in_the_dashboard_and_the_3d_view(console, console_server, artifacts):
    page, srv = console, console_server
    ensure_running_at_home(srv)
    # a recording with a job: a joint move, then back home (the live arm straight again)
    def move_job() -> dict:
        with httpx.Client(base_url=srv.url, headers=operator_headers(srv), timeout=10) as c:
            r = c.post("/api/jobs/move-to", json={"angles_deg": TARGET_DEG, "settle_s": 0.8})
            assert r.status_code == 202, r.text
            job = r.json()
            job = wait_for(lambda: (j := c.get(f"/api/jobs/{job['id']}").json())["state"] not in ("queued", "running")
                           and j, 40, "the move job to end")
            c.delete("/api/auth/lease")
        assert job["state"] == "succeeded", job
        return job
    name = retry_once_after_environment_trip(srv, move_job, "the move job")["recording"]
    ensure_running_at_home(srv)
    meta = wait_for(lambda: (r := httpx.get(f"{srv.url}/api/recordings/{name}/replay", timeout=5)).status_code == 200
                    and not r.json()["active"] and r.json(), 10, "the recording to close")
    duration = meta["duration_s"]
    assert duration > 1.0, meta

    # open it from the Jobs panel
    page.click(".tabs button[data-tab=jobs]")
    button = page.locator(f'#recordings li[data-name="{name}"] button.replay-open')
    button.wait_for(timeout=15_000)
    button.click()
    page.wait_for_function("document.body.classList.contains('replaying')", timeout=10_000)
    assert page.locator("#replay-bar").is_visible()
    assert name in page.inner_text("#replay-name") and "REPLAY" in page.inner_text("#replay-bar")
    assert page.locator("#replay-scene-badge").is_visible()
    assert page.evaluate("['#panel-joints', '#panel-path', '#panel-teleop', '#panel-control']"
                         ".every((sel) => document.querySelector(sel).inert)")
    assert page.evaluate("!document.querySelector('#panel-jobs').inert")

    # the slider near the end (the arm bent, the live one straight): the dashboard and the 3D view
    session = page.evaluate("window.csrConsole.sceneSession")
    assert session, "the console has no scene session"
    other = SceneListener(srv.url.replace("http://", "ws://") + "/scene")      # another console's view
    try:
        t = round(duration - 0.35, 2)
        set_slider(page, t)
        frame = frame_at(srv, name, t)
        page.wait_for_function("(ft) => Math.abs(Number(document.querySelector('#replay-bar').dataset.frameT) - ft)"
                               " < 1e-6", arg=frame["t_s"], timeout=10_000)
        state = wait_for(lambda: (s := replay_state(srv, session))["clients"] >= 1
                         and abs(s["t_s"] - frame["t_s"]) < 1e-6 and s, 15, "the 3D view to draw the frame")
        time.sleep(1.0)                                  # live frames arrive meanwhile: they must not show
        shown = dashboard(page)
        live = snapshot(srv)
        assert shown["frameT"] == pytest.approx(frame["t_s"], abs=1e-6)
        assert shown["c1"] == pytest.approx(frame["measured_tensions"][0], abs=1e-3)
        assert shown["a1"] == pytest.approx(frame["measured_angles"][0][0], abs=1e-9)
        assert shown["b2"] == pytest.approx(frame["measured_angles"][1][1], abs=1e-9)
        assert np.degrees(shown["a1"]) > 10.0 and abs(np.degrees(live["measured_angles"][0][0])) < 1.0
        assert shown["stamp"] == f"at {frame['t_s']:.2f} s" and shown["replayT"] == pytest.approx(frame["t_s"]), shown
        assert page.inner_text("#readout-alpha [data-angle=a1]") == f"{np.degrees(frame['measured_angles'][0][0]):.1f}"
        # the scene's replayed tip is the recorded measured tip; the live tip is elsewhere
        recorded_tip = np.array(frame["joint_centres_measured"][-1])
        assert np.allclose(state["tip"], recorded_tip, atol=1e-6), (state["tip"], recorded_tip)
        assert state["table"] == pytest.approx(frame["table_measured"], abs=1e-6)
        assert np.linalg.norm(np.array(live["joint_centres_measured"][-1]) - recorded_tip) > 0.02
        wait_for(lambda: page.get_attribute("#loop-state", "data-state") == snapshot(srv)["state"], 5,
                 "the header's state chip to show the live state")            # the header stays live
        page.click(".scene-tools button[data-view=arm]")
        time.sleep(2.5)                                  # SwiftShader draws a few frames
        both_shots(page, artifacts, "replay-seek")
        page.click(".tabs button[data-tab=joints]")              # inert, and says so
        assert "Inactive during the replay" in page.evaluate(
            "getComputedStyle(document.querySelector('#panel-joints'), '::before').content")
        both_shots(page, artifacts, "replay-joints-inactive")
        page.click(".tabs button[data-tab=log]")
        assert other.messages > 0, "the other view received nothing"
        assert not other.client_scoped, f"another console's view got replay nodes: {sorted(other.client_scoped)}"
    finally:
        other.close()

    # play from the start: the time advances, the recording's events are logged as they pass
    set_slider(page, 0.0)
    page.wait_for_function("Number(document.querySelector('#replay-bar').dataset.t) === 0", timeout=5_000)
    page.select_option("#replay-speed", "0.5")
    page.click("#replay-play")
    time.sleep(0.4)
    first, t0 = dashboard(page), time.monotonic()
    time.sleep(1.0)
    second, t1 = dashboard(page), time.monotonic()
    assert 0.0 < first["t"] < second["t"] < duration, (first, second)
    assert second["frameT"] > first["frameT"]
    rate = (second["t"] - first["t"]) / (t1 - t0)                   # recording s per s at 0.5x
    assert 0.2 < rate < 0.7, rate
    both_shots(page, artifacts, "replay-playing")
    page.select_option("#replay-speed", "4")
    page.wait_for_function(f"Number(document.querySelector('#replay-bar').dataset.t) >= {duration - 1e-3}",
                           timeout=20_000)
    for event in meta["events"]:                                     # job.start, job.end
        text = f"replay {event['t_s']:.1f} s: {event['kind']} {event['message']}"
        page.wait_for_function("(text) => Array.from(document.querySelectorAll('#log li.replay'),"
                               " (li) => li.textContent).some((x) => x.includes(text))", arg=text, timeout=5_000)
    assert {"job.start", "job.end"} <= {e["kind"] for e in meta["events"]}, meta["events"]
    assert page.locator("#alarms-mini li:not(.replay)", has_text="job.").count() == 0
    assert "Play" in page.inner_text("#replay-play")                 # paused at the end

    # the view at the end shows the replayed arm, and the tip preset aims at the replayed tip
    # (bent away from the live one): the links fill the canvas's centre
    last = dashboard(page)["frameT"]                                 # the last frame the page shows
    assert last > duration - 0.1, (last, duration)
    wait_for(lambda: (s := replay_state(srv, session))["clients"] >= 1 and abs(s["t_s"] - last) < 1e-6
             and s, 10, "the 3D view to draw the last frame")
    before = scene_canvas(page, artifacts, "replay-end-arm-canvas")
    page.click(".scene-tools button[data-view=tip]")
    wait_for(lambda: (im := scene_canvas(page, artifacts, "replay-end-tip-canvas")).shape == before.shape
             and float(np.abs(im - before).mean()) > 8.0, 30, "the 3D view to move to the tip preset", 0.5)
    time.sleep(1.0)                                                  # the camera's last frames
    image = scene_canvas(page, artifacts, "replay-end-tip-canvas")
    h, w = image.shape[:2]
    centre = link_pixels(image[h // 3: 2 * h // 3, w // 3: 2 * w // 3])
    assert centre > 200, f"the replayed arm is not at the centre of the tip view ({centre} blue pixels)"
    page.click(".scene-tools button[data-view=arm]")

    # the e-stop acts on the live robot during the replay
    try:
        page.click("#estop")
        wait_for(lambda: snapshot(srv)["state"] == "estop", 5, "the live robot to e-stop")
        page.wait_for_function("document.querySelector('#loop-state').dataset.state === 'estop'", timeout=5_000)
        assert page.evaluate("document.body.classList.contains('replaying')")
        both_shots(page, artifacts, "replay-estop")
        count = ("Array.from(document.querySelectorAll('#log li'), (li) => li.textContent)"
                 ".filter((x) => x.includes('E-STOP pressed')).length")
        pressed = page.evaluate(count)
        assert pressed >= 1
        page.keyboard.press("Escape")                                     # Esc is live as well
        page.wait_for_function(f"{count} > {pressed}", timeout=5_000)
    finally:
        with httpx.Client(base_url=srv.url, headers=operator_headers(srv), timeout=10) as c:
            reset_until_running(srv, c)
            c.delete("/api/auth/lease")

    # leave: the live dashboard and the live arm again
    page.click("#replay-leave")
    page.wait_for_function("!document.body.classList.contains('replaying')", timeout=5_000)
    assert not page.locator("#replay-bar").is_visible()
    assert not page.evaluate("document.querySelector('#panel-joints').inert")
    wait_for(lambda: not (s := replay_state(srv, session))["active"] and s["clients"] == 0, 10,
             "the replay nodes to go")
    page.wait_for_function("document.querySelector('#tension-stamp').textContent.startsWith('t = ')", timeout=5_000)
    before = dashboard(page)
    time.sleep(1.0)
    after = dashboard(page)
    assert after["tick"] > before["tick"], "the dashboard does not follow the live telemetry"
    live = snapshot(srv)
    assert after["a1"] == pytest.approx(live["measured_angles"][0][0], abs=np.radians(0.5))
    wait_for(lambda: page.get_attribute("#loop-state", "data-state") == snapshot(srv)["state"], 10,
             "the header's state chip to show the live state")
    time.sleep(2.0)
    both_shots(page, artifacts, "replay-left")
    page.click(".tabs button[data-tab=joints]")
