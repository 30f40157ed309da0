"""Helpers of the browser tests (the fixtures are in conftest.py): constants and opening the console."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO / "artifacts" / "ui"
CHROMIUM = os.environ.get("CSR_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TOKEN = "ui-test-token"
OPERATOR = "ui-tester"


def skip_reason() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "Playwright for Python is not installed (pip install -e '.[test]')"
    if not (Path(CHROMIUM).is_file() or shutil.which(CHROMIUM)):
        how = "scripts/test installs it when run as root" if os.geteuid() != 0 else "apt-get install chromium"
        return f"Chromium is not installed at {CHROMIUM} ({how})"
    return None


# The 3D view at half resolution: a quarter of the pixels for Chromium's software WebGL to fill
SCENE_DPR = os.environ.get("CSR_UI_SCENE_DPR", "0.5")


def open_console(browser, server, *, width: int = 1280, height: int = 800, signed_in: bool = True):
    """A fresh page on the console; signed in (token and operator in the session) unless told."""
    context = browser.new_context(viewport={"width": width, "height": height})
    if signed_in:
        # in every frame, also those whose storage is not theirs to read (about:blank, the scene's)
        context.add_init_script(f"try {{ sessionStorage.setItem('csr.token', {TOKEN!r});"
                                f"localStorage.setItem('csr.operator', {OPERATOR!r}); }} catch (e) {{}}")
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.errors = errors
    # the 3D view from another site (localhost; the console is on 127.0.0.1): Chromium renders it in
    # a process of its own, where its software WebGL does not stall the console's panels
    page.goto(server.url + "/?sceneHost=localhost&wirecheck=1" + (f"&sceneDpr={SCENE_DPR}" if SCENE_DPR else ""))
    page.wait_for_function("window.csrConsole && window.csrConsole.snap !== null", timeout=20_000)
    scene = page.frame_locator("#scene")
    scene.locator("canvas").first.wait_for(state="visible", timeout=20_000)
    settle(page)
    # viser's "software WebGL" toast (SwiftShader here) would cover the scene in the screenshots
    close = scene.locator(".mantine-Notification-closeButton")
    if close.count():
        # a dispatched click: the scene's frame renders in software and may not scroll or hit-test
        # for many seconds after its first frame; the toast only has to go
        close.first.dispatch_event("click", timeout=90_000)
        page.locator(".tabs").click(position={"x": 1, "y": 1})   # the keyboard back to the console
    return page


_FRAME_TIME = """new Promise((resolve) => { const t0 = performance.now();
    requestAnimationFrame(() => requestAnimationFrame(() => resolve(performance.now() - t0))); })"""


def settle(page, timeout: float = 20.0) -> None:
    """Wait until the page answers promptly: the 3D scene's first frames (shaders compiled in
    software WebGL) block the page for seconds, and a click then lands seconds late."""
    deadline = time.monotonic() + timeout
    quick = 0
    while time.monotonic() < deadline and quick < 3:
        t0 = time.monotonic()
        frames = page.evaluate(_FRAME_TIME)
        quick = quick + 1 if frames < 150 and time.monotonic() - t0 < 0.3 else 0
        time.sleep(0.1)
