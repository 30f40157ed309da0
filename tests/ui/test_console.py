"""The operator console in a real browser (headless Chromium) against a real ``csr serve``.

Loads the console and sees the 3D scene rendered (a non-blank canvas with the robot in it),
signs out and in, moves joint sliders and sees the simulated robot arrive, sees the tensions
update live, plans and runs a short tip path, drives the tip with held keys and sees the
deadman hold it, checks the layout at 1280x800 and on a tablet-sized screen (nothing
overlapping, cut off or scrolling sideways), and last presses the e-stop mid-move and sees the
robot stop. The tests share one page (and run in this order). Screenshots of the main views
are saved in ``artifacts/ui/``.
"""

from __future__ import annotations

import math
import re
import time
import warnings

import httpx
import numpy as np
import pytest

from consolehelpers import (ensure_running_at_home, link_pixels, measured_deg, operator_headers,
                            retry_once_after_environment_trip, scene_canvas, set_all_joints, set_joint, shot, snapshot,
                            take_control, tip_of, wait_for)
from uihelpers import OPERATOR, TOKEN, open_console

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


# ============================================================================ tests
def test_console_loads_and_the_3d_scene_renders(console, console_server, artifacts):
    page = console
    ensure_running_at_home(console_server)             # (the scene's start loads both cores: a trip is reset)
    wait_for(lambda: page.locator("#loop-state").inner_text().lower() == "running", 10,
             "the header to show the loop running")
    assert page.locator("#tension-bars .tbar[data-cable]").count() == 18
    iframe_src = page.get_attribute("#scene", "src")
    assert f"localhost:{console_server.port}/scene/s/" in iframe_src, iframe_src   # this console's scene session
    time.sleep(2.0)                                    # a few frames at SwiftShader's ~10 fps
    assert page.get_attribute("#scene", "src") == iframe_src, "the 3D view was reloaded"
    image = scene_canvas(page, artifacts, "scene-canvas")
    shot(page, artifacts, "console-1280x800")
    assert image.std() > 8.0, "the 3D canvas is blank"
    assert len(np.unique(image.reshape(-1, 3) // 8, axis=0)) > 40, "the 3D canvas shows almost nothing"
    robot = link_pixels(image)                         # the blue links of the measured robot
    assert robot > 300, f"no robot in the scene ({robot} blue pixels)"


_COUNT_FRAMES = """(ms) => new Promise((done) => {
    let n = 0; const t0 = performance.now();
    const frame = () => { n++; if (performance.now() - t0 < ms) requestAnimationFrame(frame); else done(n); };
    requestAnimationFrame(frame);
})"""


def test_without_a_gpu_the_3d_view_renders_lighter(console, console_server, browser):
    """Headless Chromium renders WebGL in software (SwiftShader), on the CPUs the control service
    may share: the 3D view's WebGL has no multisampling there (a frame costs about half) and its
    animation frames are capped at scene_software_fps (6/s) while the scene moves by itself, at
    scene_software_interactive_fps (24/s) while the operator moves the camera; a view's URL sets
    its own (?maxFps=0: the browser's own frames, ?antialias=1: multisampled), passed on by the
    console's."""
    attributes = "document.querySelector('canvas').getContext('webgl2').getContextAttributes().antialias"
    scene = console.query_selector("#scene").content_frame()
    pace = scene.evaluate("window.__csrSceneRendering")
    assert pace["software"] and pace["antialias"] is False, pace   # e.g. SwiftShader
    assert (pace["capHz"], pace["interactiveHz"]) == (6, 24), pace
    assert scene.evaluate(attributes) is False                      # the context viser draws with
    frames = scene.evaluate(_COUNT_FRAMES, 2000)
    assert 2 <= frames <= 2 * 6 + 2, frames                         # at most 6 a second, yet drawing
    # a button held down on the view (as a camera drag starts; here a synthetic event that moves
    # nothing) lifts the cap to 24/s for as long as the input goes on and half a second after
    frames = scene.evaluate("""(ms) => {
        const held = setInterval(() => window.dispatchEvent(new PointerEvent("pointermove", {buttons: 1})), 100);
        window.dispatchEvent(new PointerEvent("pointerdown", {buttons: 1}));
        return (""" + _COUNT_FRAMES + """)(ms).finally(() => clearInterval(held));
    }""", 2000)
    assert 2 * 6 + 2 < frames <= 2 * 24 + 2, frames
    time.sleep(0.6)                                                 # the input's half second is over
    frames = scene.evaluate(_COUNT_FRAMES, 2000)
    assert 2 <= frames <= 2 * 6 + 2, frames                         # back to 6 a second
    page = console.context.new_page()
    try:
        page.goto(f"{console_server.url}/scene/?maxFps=0")
        page.wait_for_function("window.__csrSceneRendering !== undefined")
        assert page.evaluate("window.__csrSceneRendering.capHz") == 0
        assert "[native code]" in page.evaluate("requestAnimationFrame.toString()")   # not wrapped
    finally:
        page.close()
    # the console passes its ?sceneMaxFps and ?sceneAntialias on to its view (here a view only:
    # not signed in, so this page takes no lease from the module's console)
    page = open_console(browser, console_server, signed_in=False)
    try:
        page.goto(f"{console_server.url}/?sceneMaxFps=5&sceneAntialias=1")
        page.wait_for_function("document.querySelector('#scene').src.includes('/scene/')")
        assert "maxFps=5&antialias=1" in page.get_attribute("#scene", "src")
        view = page.query_selector("#scene").content_frame()
        view.wait_for_function("document.querySelector('canvas') !== null", timeout=60_000)
        assert view.evaluate("window.__csrSceneRendering.capHz") == 5 and view.evaluate(attributes) is True
        assert view.evaluate(_COUNT_FRAMES, 2000) <= 2 * 5 + 2
    finally:
        page.context.close()


def test_layers_show_the_joint_frames(console, console_server, artifacts):
    page = console
    page.click("#layers-toggle")
    page.check("#layers input[data-flag=frames]")
    page.wait_for_function("window.csrConsole.scene.view.frames === true")
    assert httpx.get(console_server.url + "/api/console/scene", timeout=5).json()["view"]["frames"] is True
    page.click(".scene-tools button[data-view=tip]")
    time.sleep(1.5)
    shot(page, artifacts, "layers-frames")
    page.uncheck("#layers input[data-flag=frames]")
    page.wait_for_function("window.csrConsole.scene.view.frames === false")
    page.click("#layers-toggle")
    page.click(".scene-tools button[data-view=arm]")


def test_sign_out_and_sign_in_again(console, console_server, artifacts):
    page = console
    page.click("#signin")
    page.click("#signout")                                 # read-only without the token
    page.wait_for_function("document.body.classList.contains('readonly')", timeout=10_000)
    assert page.inner_text("#who") == "read-only"
    assert page.locator("#apply-joints").evaluate("(el) => getComputedStyle(el).pointerEvents") == "none"
    page.click("#signin")
    page.fill("#signin-operator", OPERATOR)
    page.fill("#signin-token", "not-the-token")
    page.click("#signin-ok")
    page.wait_for_selector("#signin-error:visible")
    assert "not the operator token" in page.inner_text("#signin-error")
    page.fill("#signin-token", TOKEN)
    shot(page, artifacts, "sign-in")
    page.once("dialog", lambda d: d.accept())              # take it over if someone holds the lease
    page.click("#signin-ok")
    page.wait_for_function("document.body.classList.contains('has-lease')", timeout=10_000)
    assert f"{OPERATOR} (you)" in page.inner_text("#lease-info")
    holder = httpx.get(console_server.url + "/api/auth/lease", timeout=5).json()["holder"]
    assert holder["operator"] == OPERATOR


def test_joint_sliders_move_the_robot(console, console_server, artifacts):
    ensure_running_at_home(console_server)
    page = console
    take_control(page)
    page.click(".tabs button[data-tab=joints]")
    target = set_all_joints(page, a2=8, b4=-6)
    page.locator("#j-a5").fill("5")                  # the slider itself
    target[4, 0] = 5
    assert page.input_value("#j-a5-num") == "5"
    set_joint(page, "a6", 40)                        # outside the limits: refused in the page
    assert page.locator("#apply-joints").is_disabled()
    assert "α6 must be within" in page.inner_text("#joint-error")
    set_joint(page, "a6", 0)
    seen = {}

    def arrived():
        s = snapshot(console_server)
        seen.update(state=s["state"], done=s["reference_done"], trips=s["trips"],
                    measured=np.degrees(s["measured_angles"]).round(2).tolist(),
                    desired=np.degrees(s["desired_angles"]).round(2).tolist())
        return s["state"] != "running" or (
            np.abs(np.degrees(s["measured_angles"]) - target).max() < 0.5 and s["reference_done"])

    def move():
        take_control(page)
        page.click("#apply-joints")
        wait_for(arrived, 20, "the robot to reach the slider targets")
        assert seen["state"] == "running", f"the move stopped: {seen}; page log: {page.inner_text('#log')}"
    retry_once_after_environment_trip(console_server, move, "the slider move")
    page.wait_for_function("Math.abs(parseFloat(document.querySelector('#j-a2-meas').textContent) - 8) < 0.5",
                           timeout=5_000)
    shot(page, artifacts, "joints-after-move")


def test_tensions_update_live(console, console_server, artifacts):
    ensure_running_at_home(console_server)
    page = console

    def read():
        return page.evaluate("""() => ({
            tick: Number(document.querySelector('#tension-stamp').dataset.tick),
            values: Array.from(document.querySelectorAll('#tension-bars .tbar[data-cable]'),
                               (el) => el.dataset.value)})""")
    page.wait_for_function("document.querySelector('#tension-stamp').dataset.tick", timeout=10_000)
    first = read()
    time.sleep(1.0)
    second = read()
    assert second["tick"] > first["tick"], "the tension bars' timestamp did not advance"
    values = [float(v) for v in second["values"]]
    assert len(values) == 18 and all(math.isfinite(v) and v >= 0 for v in values)
    assert min(values) > 0.5, f"a slack cable on the resting robot: {values}"
    # bend joint 1: the tensions of its cables change on the bars while it moves
    headers = operator_headers(console_server)
    r = httpx.post(console_server.url + "/api/commands/joint-target", headers=headers, timeout=5,
                   json={"angles_deg": [[12.0, 0.0]] + [[0.0, 0.0]] * 5})
    assert r.status_code == 200, r.text
    wait_for(lambda: read()["values"] != second["values"], 5, "the tension bars to change")
    wait_for(lambda: snapshot(console_server)["reference_done"], 10, "the move to end")
    shot(page, artifacts, "tensions-bent")


def test_the_telemetry_rate_reads_true_through_a_blocked_page(console):
    """The header's and the Loop card's telemetry rate counts frames by their stamps: after the
    page's main thread was blocked for 1.5 s (as software WebGL does while it compiles shaders) the
    frames of that time arrive in one burst, and the rate still reads what the service sends, not
    about 1 Hz and then several times the rate as it did when counted by arrival."""
    page = console

    def rates(seconds: float) -> list[float]:
        return page.evaluate("""(ms) => new Promise((done) => {
            const out = [], t0 = performance.now();
            const id = setInterval(() => {
                out.push(window.csrConsole.dashboard.fps);
                if (performance.now() - t0 > ms) { clearInterval(id); done(out); }
            }, 50); })""", seconds * 1000)

    before = rates(2.0)
    nominal = float(np.median(before))
    assert nominal > 5, f"the telemetry rate before: {before}"
    page.evaluate("() => { const t0 = performance.now(); while (performance.now() - t0 < 1500) {} }")
    after = rates(3.0)
    assert all(0.7 * nominal <= r <= 1.3 * nominal for r in after), (nominal, after)
    chip = re.fullmatch(r"live (\d+) Hz", page.inner_text("#conn").strip())
    assert chip and 0.7 * nominal <= float(chip.group(1)) <= 1.3 * nominal, (page.inner_text("#conn"), nominal)


def test_a_resting_console_rewrites_only_what_changes(console, console_server):
    """The header, the mode switch and the tension bars' names are written only when they change:
    rewriting the same text 20 times a second (each telemetry frame) cost the page a layout, a
    repaint and a composite each time, most of its CPU at rest in a browser without a GPU."""
    ensure_running_at_home(console_server)
    page = console
    counts = page.evaluate("""() => new Promise((done) => {
        const watched = ["#loop-state", "#mode-chip", "#faults", "#mode-switch", "#loop-stats"];
        const counts = Object.fromEntries(watched.map((sel) => [sel, 0]));
        const observers = watched.map((sel) => {
            const o = new MutationObserver((records) => { counts[sel] += records.length; });
            o.observe(document.querySelector(sel), { subtree: true, childList: true, characterData: true, attributes: true });
            return o;
        });
        const ticks = [];
        const id = setInterval(() => ticks.push(window.csrConsole.snap.tick), 100);
        setTimeout(() => { observers.forEach((o) => o.disconnect()); clearInterval(id);
                           done({ ...counts, frames: new Set(ticks).size }); }, 2000); })""")
    assert counts.pop("frames") >= 10, "the console got no telemetry while it was watched"
    loop_stats = counts.pop("#loop-stats")
    assert counts == {"#loop-state": 0, "#mode-chip": 0, "#faults": 0, "#mode-switch": 0}, counts
    # the Loop card's figures do change (ticks, period): in place, 8 rows a draw at 10 Hz at most
    assert 0 < loop_stats <= 2 * 8 * 21, loop_stats


def test_plan_and_run_a_short_tip_path(console, console_server, artifacts):
    ensure_running_at_home(console_server)
    page = console
    take_control(page)
    page.click(".tabs button[data-tab=path]")
    page.click("#wp-clear")
    page.wait_for_function("window.csrConsole.scene.waypoints.length === 0")
    page.click("#wp-add")
    page.wait_for_function("window.csrConsole.scene.waypoints.length === 1")
    page.click("#wp-add")
    page.wait_for_function("window.csrConsole.scene.waypoints.length === 2")
    page.wait_for_selector("#wp-rows tr[data-index='1']")
    y = page.locator("#wp-rows tr[data-index='1'] input").nth(1)     # W2's y, mm
    y.fill("15")
    y.dispatch_event("change")
    page.wait_for_function("Math.abs(window.csrConsole.scene.waypoints[1][1] - 0.015) < 1e-9")
    start = snapshot(console_server)
    page.click("#plan")
    page.wait_for_function("document.querySelector('#plan-report').dataset.state === 'succeeded'", timeout=60_000)
    report = page.inner_text("#plan-report")
    assert "Plan ready" in report and "feasible\nyes" in report.replace("\t", "\n"), report
    page.click(".scene-tools button[data-view=tip]")      # the camera close to the tip
    page.click("#preview-play")
    time.sleep(2.0)                                        # the scene draws the plan and animates it
    shot(page, artifacts, "path-planned")
    def execute():
        from playwright.sync_api import TimeoutError as PageTimeout

        take_control(page)
        before = page.get_attribute("#plan-report", "data-job")           # the plan's job
        page.click("#execute")
        # (failures as AssertionError, with the console's log: a trip of the loaded machine is retried)
        ended = "['succeeded', 'failed', 'cancelled'].includes(r.dataset.state)"
        for what, done, timeout in (("submitted", "true", 20_000), ("ended", ended, 90_000)):
            try:
                page.wait_for_function("(before) => { const r = document.querySelector('#plan-report');"
                                       f" return r.dataset.job && r.dataset.job !== before && {done}; }}",
                                       arg=before, timeout=timeout)
            except PageTimeout:
                raise AssertionError(f"the path execution was not {what} within {timeout / 1000:.0f} s; the"
                                     f" report: {page.inner_text('#plan-report')!r}; the console's log, newest"
                                     f" first: {page.inner_text('#log')[:800]!r}") from None
        assert page.get_attribute("#plan-report", "data-state") == "succeeded", page.inner_text("#plan-report")
        assert "executed" in page.inner_text("#plan-report")
    retry_once_after_environment_trip(console_server, execute, "the path execution")
    time.sleep(1.0)                                        # the trace drawn
    jobs = httpx.get(console_server.url + "/api/jobs?kind=tip_path&limit=1", timeout=5).json()["jobs"]
    assert jobs[0]["state"] == "succeeded" and jobs[0]["params"]["action"] == "execute"
    assert jobs[0]["result"]["max_angle_error_deg"] < 1.0
    end = snapshot(console_server)
    assert end["table_desired"] > start["table_desired"] + 0.03, "the sliding table did not feed the path"
    shot(page, artifacts, "path-executed")
    page.click(".scene-tools button[data-view=arm]")


def test_keyboard_teleop_follows_and_the_deadman_holds(console, console_server, artifacts):
    ensure_running_at_home(console_server)
    page = console
    page.click(".tabs button[data-tab=teleop]")

    def drive():
        take_control(page)
        page.check("#teleop-keys")
        page.locator("#panel-teleop .panel-head").first.click()      # focus on the page, not in a field
        start = tip_of(snapshot(console_server))
        page.keyboard.down("ArrowLeft")                   # -x and +z at 10 mm/s, held (the straight
        page.keyboard.down("ArrowUp")                     # arm is at full reach: only inward is open)
        statuses = []
        try:
            # held for 1.2 s of an active session (its start may take seconds while the browser
            # renders the scene in software on this machine's two cores)
            deadline = time.monotonic() + 8.0
            while time.monotonic() < deadline and sum(st["active"] for st in statuses) < 12:
                time.sleep(0.1)
                statuses.append(httpx.get(console_server.url + "/api/console/teleop", timeout=5).json())
        finally:
            page.keyboard.up("ArrowUp")
            page.keyboard.up("ArrowLeft")
        assert any(st["active"] and st["source"] == "keyboard" for st in statuses), statuses[-1]
        wait_for(lambda: not httpx.get(console_server.url + "/api/console/teleop", timeout=5).json()["active"],
                 1.0, "the teleoperation session to end on key up")
        rise = tip_of(snapshot(console_server)) - start
        targets = [np.round((np.array(st["target"]) - start) * 1e3, 1).tolist() for st in statuses if st["active"]]
        assert rise[2] > 0.004 and rise[0] < -0.004 and abs(rise[1]) < 0.002, \
            f"the tip did not follow the keys: {rise} m; targets (mm from the start) {targets}; {statuses[-1]}"
        # the session's end stops the reference smoothly: it comes to rest and stays there
        wait_for(lambda: snapshot(console_server)["reference_done"], 2.0, "the reference to come to rest")
        a = snapshot(console_server)["desired_angles"]
        time.sleep(0.4)
        b = snapshot(console_server)["desired_angles"]
        assert np.allclose(a, b), "the reference still moves after the key was let go"
    retry_once_after_environment_trip(console_server, drive, "keyboard teleoperation")
    shot(page, artifacts, "teleop")


def test_follow_the_leader_by_keys_and_gamepad_then_retract(console, console_server, artifacts):
    """W and A held: the table feeds and the arm bends left; a gamepad (navigator.getGamepads
    provided by the test) with A held, RT pulled and the stick right bends it right; letting go
    of the deadman stops it; the retract button brings it back to where it started."""
    ensure_running_at_home(console_server)
    page = console
    page.click(".tabs button[data-tab=teleop]")
    url = console_server.url + "/api/console/follow"

    def session_for(seconds_active: float) -> list:
        statuses = []
        deadline = time.monotonic() + 8.0 + seconds_active
        while time.monotonic() < deadline and sum(st["active"] for st in statuses) < seconds_active / 0.1:
            time.sleep(0.1)
            statuses.append(httpx.get(url, timeout=5).json())
        return statuses

    def heading(snap) -> np.ndarray:
        """The tip link's direction, world frame."""
        from model.kinematics import world_joint_centres
        from model.params import RobotParams

        c = world_joint_centres(np.array(snap["desired_angles"]), snap["table_desired"], RobotParams())
        return (c[-1] - c[-2]) / np.linalg.norm(c[-1] - c[-2])

    def drive():
        take_control(page)
        page.check("#follow-keys")
        page.select_option("#follow-rate", "8")                 # deg/s
        page.locator("#panel-teleop .panel-head").first.click()
        start = snapshot(console_server)
        page.keyboard.down("w")
        page.keyboard.down("a")
        try:
            statuses = session_for(1.5)
        finally:
            page.keyboard.up("a")
            page.keyboard.up("w")
        assert any(st["active"] for st in statuses), statuses[-1]
        keyed_curvature = [st["curvature"][0] for st in statuses if st["active"]][-1]
        assert keyed_curvature > 0, statuses[-1]                      # turning left (+y)
        wait_for(lambda: not httpx.get(url, timeout=5).json()["active"], 1.5, "the session to end on key up")
        wait_for(lambda: snapshot(console_server)["reference_done"], 2.0, "the robot to come to rest")
        keyed = snapshot(console_server)
        fed = keyed["table_desired"] - start["table_desired"]
        left = np.degrees(np.arcsin(heading(keyed)[1]))
        assert fed > 0.008 and left > 0.5, f"fed {fed * 1e3:.1f} mm, heading {left:.2f} deg to the left"
        shot(page, artifacts, "follow-keys")
        # the gamepad: deadman A held, right trigger pulled, left stick right
        page.uncheck("#follow-keys")
        page.check("#follow-pad")
        page.evaluate("""() => {
            const button = (pressed, value) => ({ pressed, touched: pressed, value });
            window.csrTestPad = { id: "test pad (standard)", connected: true, mapping: "standard", index: 0,
                axes: [1, 0, 0, 0], buttons: Array.from({ length: 17 }, () => button(false, 0)), timestamp: 0 };
            window.csrTestPad.buttons[0] = button(true, 1);
            window.csrTestPad.buttons[7] = button(true, 1);
            Object.defineProperty(navigator, "getGamepads", { configurable: true, value: () => [window.csrTestPad] });
        }""")
        try:
            statuses = session_for(1.5)
        finally:
            page.evaluate("() => { window.csrTestPad.buttons[0] = { pressed: false, touched: false, value: 0 }; }")
        assert any(st["active"] and st["feed"] > 0 and st["yaw_rate"] < 0 for st in statuses), statuses[-1]
        wait_for(lambda: not httpx.get(url, timeout=5).json()["active"], 1.5, "the session to end on the deadman")
        wait_for(lambda: snapshot(console_server)["reference_done"], 2.0, "the robot to come to rest")
        padded = snapshot(console_server)
        assert padded["table_desired"] - keyed["table_desired"] > 0.008
        # steering right: the path's curvature swings from left towards right (it is continuous, C2)
        padded_curvature = [st["curvature"][0] for st in statuses if st["active"]][-1]
        assert padded_curvature < keyed_curvature - 1.0, (keyed_curvature, padded_curvature)
        assert "test pad" in page.inner_text("#follow-pad-state")
        page.uncheck("#follow-pad")
        shot(page, artifacts, "follow-gamepad")
        # retract to the start of the path, by the button (a job)
        page.click("#follow-retract")
        wait_for(lambda: abs(snapshot(console_server)["table_desired"] - start["table_desired"]) < 1e-6
                 and snapshot(console_server)["reference_done"], 20, "the retract to the start")
        back = snapshot(console_server)
        assert np.linalg.norm(tip_of(back) - tip_of(start)) < 0.5e-3
    retry_once_after_environment_trip(console_server, drive, "follow-the-leader teleoperation")

    # the straight course from the Path panel, entered by feeding straight in (W held)
    page.click(".tabs button[data-tab=path]")
    page.locator("#panel-path summary", has_text="Obstacles").click()
    page.select_option("#course", "rings-straight")
    page.click("#course-load")
    wait_for(lambda: len(httpx.get(console_server.url + "/api/console/scene", timeout=5).json()["obstacles"]) == 36,
             5, "the course's 36 spheres")

    def enter():
        take_control(page)
        page.click(".tabs button[data-tab=teleop]")
        page.check("#follow-keys")
        page.locator("#panel-teleop .panel-head").first.click()
        page.keyboard.down("w")
        try:
            session_for(2.0)
        finally:
            page.keyboard.up("w")
        wait_for(lambda: snapshot(console_server)["reference_done"], 3.0, "the robot to come to rest")
        entered = snapshot(console_server)
        alarms = page.evaluate("Array.from(document.querySelectorAll('#log li')).slice(0, 6).map(e => e.textContent)")
        assert tip_of(entered)[0] > 0.80 and entered["state"] == "running", (tip_of(entered), alarms)   # in ring 1
    retry_once_after_environment_trip(console_server, enter, "entering the straight course")
    page.wait_for_timeout(1500)                                  # the scene redraws (software WebGL)
    shot(page, artifacts, "follow-course")
    page.uncheck("#follow-keys")
    headers = operator_headers(console_server)
    httpx.put(console_server.url + "/api/console/obstacles", headers=headers, json={"obstacles": []}, timeout=5)


def test_teleop_deadman_without_updates(console_server):
    """No browser: one teleoperation step, then silence: the server holds within the timeout."""
    ensure_running_at_home(console_server)
    headers = operator_headers(console_server)
    with httpx.Client(base_url=console_server.url, headers=headers, timeout=10) as c:
        timeout = c.get("/api/console/config").json()["teleop_timeout_s"]
        r = c.post("/api/console/teleop", json={"delta": [-0.004, 0.0, 0.004]})
        assert r.status_code == 200 and r.json()["active"], r.text
        time.sleep(timeout + 0.25)
        status = c.get("/api/console/teleop").json()
        assert not status["active"] and status["last_end"]["reason"].startswith("deadman"), status
        a = snapshot(console_server)["desired_angles"]
        time.sleep(0.3)
        assert np.allclose(a, snapshot(console_server)["desired_angles"]), "the robot did not hold"
        far = c.post("/api/console/teleop", json={"position": [5.0, 0.0, 0.0]})
        assert far.status_code == 422 and "reach" in far.text
        c.delete("/api/auth/lease")


def test_jobs_panel_runs_and_cancels_experiments_and_downloads_recordings(console, console_server, artifacts):
    """An experiment from the Jobs panel: progress, then its plot and table; a long one cancelled;
    a recording downloaded from its link is an MCAP file."""
    page = console
    ensure_running_at_home(console_server)
    r = httpx.post(console_server.url + "/api/commands/joint-target", headers=operator_headers(console_server),
                   json={"angles_deg": [[3.0, 0.0]] + [[0.0, 0.0]] * 5}, timeout=5)
    assert r.status_code == 200, r.text                    # a motion, hence a motion recording
    take_control(page)
    page.click(".tabs button[data-tab=jobs]")
    page.click("#panel-jobs summary")
    page.select_option("#exp-protocol", "single-joint")
    page.select_option("#exp-mode", "dual")
    page.click("#exp-run")
    job = wait_for(lambda: next((j for j in httpx.get(console_server.url + "/api/jobs?kind=experiment&limit=1",
                                                      timeout=5).json()["jobs"]), None), 10, "the experiment job")
    item = f"#job-list li[data-id='{job['id']}']"
    page.wait_for_selector(f"{item}[data-state=succeeded]", timeout=120_000)
    page.click(f"{item} button:has-text('Result')")
    page.wait_for_selector(f"{item} .exp-plot canvas", timeout=10_000)
    report = page.inner_text(f"{item} pre")
    assert "dual" in report and "joint 6" in report, report[:500]
    shot(page, artifacts, "experiment-result")
    # a long one (every protocol, every mode) is cancelled from its Cancel button
    page.select_option("#exp-protocol", "all")
    page.select_option("#exp-mode", "all")
    page.click("#exp-run")
    long = wait_for(lambda: next((j for j in httpx.get(console_server.url + "/api/jobs?kind=experiment&limit=1",
                                                       timeout=5).json()["jobs"] if j["id"] != job["id"]), None),
                    10, "the second experiment job")
    item = f"#job-list li[data-id='{long['id']}']"
    page.wait_for_selector(f"{item}[data-state=running] button:has-text('Cancel')", timeout=30_000)
    page.click(f"{item} button:has-text('Cancel')")
    page.wait_for_selector(f"{item}[data-state=cancelled]", timeout=30_000)
    # recordings: the newest link downloads an MCAP file
    link = page.locator("#recordings a").first
    link.wait_for(timeout=10_000)
    r = httpx.get(console_server.url + link.get_attribute("href"), timeout=10)
    assert r.status_code == 200 and r.content.startswith(b"\x89MCAP0\r\n"), (r.status_code, r.content[:16])
    page.click(".tabs button[data-tab=joints]")


@pytest.mark.parametrize("width,height", [(1280, 800), (1024, 768)])
def test_layout_fits_without_overlap(console, artifacts, width, height):
    page = console
    page.set_viewport_size({"width": width, "height": height})
    try:
        page.click(".tabs button[data-tab=joints]")
        time.sleep(1.5)
        boxes = page.evaluate("""() => Object.fromEntries(
            ['.topbar', '#estop', '.scene-area', '.dash', '.side', '.tensions-card', '.angles-card', '.stats-card',
             '.tabs'].map((s) => { const r = document.querySelector(s).getBoundingClientRect();
                                  return [s, [r.left, r.top, r.right, r.bottom]]; }))""")
        for name, (left, top, right, bottom) in boxes.items():
            assert left >= -0.5 and top >= -0.5 and right <= width + 0.5 and bottom <= height + 0.5, \
                f"{name} is cut off at {width}x{height}: {boxes[name]}"
            assert right - left > 40 and bottom - top > 20, f"{name} is squashed at {width}x{height}"
        def overlap(a, b):
            return min(a[2], b[2]) - max(a[0], b[0]) > 0.5 and min(a[3], b[3]) - max(a[1], b[1]) > 0.5
        regions = ['.topbar', '.scene-area', '.dash', '.side']
        for i, a in enumerate(regions):
            for b in regions[i + 1:]:
                assert not overlap(boxes[a], boxes[b]), f"{a} overlaps {b} at {width}x{height}"
        cards = ['.tensions-card', '.angles-card', '.stats-card']
        for i, a in enumerate(cards):
            for b in cards[i + 1:]:
                assert not overlap(boxes[a], boxes[b]), f"{a} overlaps {b} at {width}x{height}"
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth + 1"), "sideways scrolling"
        estop = boxes['#estop']
        assert estop[2] - estop[0] >= 90 and estop[3] - estop[1] >= 36, "the e-stop is too small"
        # every tension row is readable and its value is not clipped
        rows = page.evaluate("""() => Array.from(document.querySelectorAll('#tension-bars .tbar[data-cable]'), (el) => {
            const v = el.querySelector('.val'); return [el.getBoundingClientRect().height, v.scrollWidth - v.clientWidth]; })""")
        assert all(h >= 7 and clip <= 0 for h, clip in rows), rows
        tops = page.evaluate("""() => Array.from(document.querySelectorAll('#tension-bars .tbar[data-cable] .name'),
            (el) => { const r = el.getBoundingClientRect(); return [r.top, r.bottom]; })""")
        assert all(b[0] >= a[1] - 0.5 for a, b in zip(tops, tops[1:])), f"tension labels overlap: {tops}"
        shot(page, artifacts, f"layout-{width}x{height}")
        for tab in ("path", "teleop", "control", "jobs"):
            page.click(f".tabs button[data-tab={tab}]")
            clipped = page.evaluate("""(tab) => { const p = document.querySelector('#panel-' + tab);
                return p.scrollWidth - p.clientWidth; }""", tab)
            assert clipped <= 1, f"the {tab} panel is cut off sideways at {width}x{height}"
            shot(page, artifacts, f"panel-{tab}-{width}x{height}")
    finally:
        page.set_viewport_size({"width": 1280, "height": 800})
        page.click(".tabs button[data-tab=joints]")


def test_estop_mid_move_stops_the_robot(console, console_server, artifacts):
    ensure_running_at_home(console_server)
    page = console
    take_control(page)
    page.click(".tabs button[data-tab=joints]")
    stopped_at = None
    for attempt, goal in enumerate((30.0, 0.0, 30.0)):    # moves of almost 3 s, there and back
        set_all_joints(page, a1=goal)
        before = measured_deg(console_server)[0, 0]
        page.click("#apply-joints")
        wait_for(lambda: abs(measured_deg(console_server)[0, 0] - before) > 1.0, 10, "the move to start")
        # the button's own click handler, without Playwright's actionability round trips: with
        # the 3D view rendered in software in the same renderer process those take ~2 s here
        t0 = time.monotonic()
        page.evaluate("document.querySelector('#estop').click()")
        clicked = time.monotonic() - t0
        wait_for(lambda: snapshot(console_server)["state"] == "estop", 3, "the e-stop")
        latency = time.monotonic() - t0
        angle = measured_deg(console_server)[0, 0]
        if abs(angle - goal) > 1.5:
            stopped_at = angle
            break
        # a loaded machine can take seconds over a click in the page: then the move was over
        warnings.warn(f"the e-stop landed after the move had ended (alpha_1 at {angle:.1f} deg, "
                      f"attempt {attempt + 1}; the click took {clicked:.2f} s, the stop {latency:.2f} s): "
                      f"trying the move the other way")
        page.click("#reset")
        wait_for(lambda: snapshot(console_server)["state"] == "running" and not snapshot(console_server)["tensioning"],
                 10, "the reset")
    assert stopped_at is not None, "in three moves the e-stop never landed while the robot was moving"
    page.wait_for_function("document.querySelector('#loop-state').dataset.state === 'estop'", timeout=5_000)
    samples = []
    for _ in range(8):
        time.sleep(0.15)
        samples.append(measured_deg(console_server)[0, 0])
    assert max(samples) - min(samples) < 0.2, f"the robot kept moving after the e-stop: {samples}"
    assert abs(np.mean(samples) - stopped_at) < 0.5
    shot(page, artifacts, "estop-latched")
    # Esc is the e-stop too, and Reset clears it
    page.click("#reset")
    wait_for(lambda: snapshot(console_server)["state"] == "running", 10, "the reset")
    page.locator("#panel-joints .panel-head").first.click()     # the keyboard on the page
    page.keyboard.press("Escape")
    wait_for(lambda: snapshot(console_server)["state"] == "estop", 2, "the e-stop by the Esc key")
    page.click("#reset")
    wait_for(lambda: snapshot(console_server)["state"] == "running", 10, "the second reset")
    # after a reset the cables are tensioned up again before the configured mode takes over
    page.wait_for_function("document.querySelector('#loop-state').textContent === 'running'", timeout=10_000)
    assert not snapshot(console_server)["tensioning"]
