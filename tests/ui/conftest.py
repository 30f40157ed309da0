"""Fixtures of the browser tests: a real ``csr serve`` with the 3D scene, and headless Chromium.

The server is the one of the backend tests (``tests/backend/serverproc.py``: the simulated robot
in real time, a temporary data directory), here with the viser scene on a free port and a
known operator token. The browser is Debian's Chromium driven by Playwright's sync API (never
``playwright install``: it downloads a browser). ``scripts/test`` installs Chromium when it is
missing and runs as root; without it these tests are skipped, saying why.

Screenshots go to ``artifacts/ui/`` (gitignored): look at them.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "backend"))
from serverproc import ServerProcess, free_port  # noqa: E402
from uihelpers import ARTIFACTS, CHROMIUM, CHROMIUM_ARGS, TOKEN, skip_reason, open_console  # noqa: E402


# The console is under test here, not the control: the ideal simulated robot in open loop moves
# where it is told without protective stops, also while Chromium's software WebGL loads both cores.
# And the loop at 200 Hz: here the browser shares the controller's two cores and renders the 3D
# scene in software; at 500 Hz the loop and simulated robot processes take about one core of this
# machine, and the browser, with what is left, takes 30-50 s to draw the scene instead of 1-3 s.
# A real console's browser runs elsewhere; the loop's timing under a browser is measured by
# benchmarks/bench_service.py.
SERVER_ENV = {"CSR_TOKEN": TOKEN, "CSR_SIM_PRESET": "ideal", "CSR_CONTROL_MODE": "open", "CSR_LOOP_RATE_HZ": "200"}


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


def _other_servers() -> list[str]:
    """The ``csr serve`` processes this test session started and has not stopped (pid and args)."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            if not proc.name.isdigit() or int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1]) != os.getpid():
                continue
            args = (proc / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        if b"serve" in args and any(b"backend.cli" in a for a in args):
            found.append(f"{proc.name}: {b' '.join(args).decode(errors='replace')[:200]}")
    return found


@pytest.fixture(scope="module")
def console_server(tmp_path_factory):
    """``csr serve`` with the 3D scene for one module (it is stopped before the rest of the suite
    runs); its ``viser_port`` is the loopback port viser took (browsers use /scene/ on ``url``).
    No other server of the session may still run: its loop would take a core from the browser."""
    others = _other_servers()
    assert not others, f"servers of earlier tests still run under the browser tests: {others}"
    srv = ServerProcess(tmp_path_factory.mktemp("ui") / "var", "--viser-port", str(free_port()), env=SERVER_ENV)
    import httpx

    srv.viser_port = httpx.get(srv.url + "/api/health", timeout=5).json()["viser_port"]
    yield srv
    code = srv.stop()
    assert code in (0, -15) and "stopped cleanly" in srv.log(), f"unclean shutdown ({code}):\n{srv.log()}"
    assert "Traceback" not in srv.log(), srv.log()


@pytest.fixture(scope="module")
def browser(console_server, tmp_path_factory):
    reason = skip_reason()
    if reason:
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright

    from benchmarks._service import chromium_launcher

    # Chromium renders WebGL in software here and would take both cores from the control loop
    # (whose late ticks then disturb the simulated robot): it runs at a lower priority. As root
    # it would raise its GPU process to nice -8 itself: CAP_SYS_NICE is dropped first.
    launcher = chromium_launcher(tmp_path_factory.mktemp("chromium"), CHROMIUM, 15)

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(launcher), args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def console_page(browser, console_server):
    """One signed-in console page at 1280x800 for a module's tests: every page load costs the
    3D scene's start (shaders compiled in software), seconds of both cores."""
    page = open_console(browser, console_server)
    time.sleep(3.0)                  # the scene's first seconds load both cores: let them pass
    yield page
    page.context.close()


@pytest.fixture
def console(console_page):
    """The module's console page; an error in the page during the test fails it, and so does a
    panel reading a telemetry field the wire schema does not define (the page runs with
    ``?wirecheck=1``: frontend/wirecheck.js)."""
    before = len(console_page.errors)
    yield console_page
    errors = console_page.errors[before:]
    assert not errors, f"errors in the page: {errors}"
    unknown = console_page.evaluate("window.csrUnknownFields || []")
    assert not unknown, f"the console reads telemetry fields the schema (backend/wire.py) does not define: {unknown}"
