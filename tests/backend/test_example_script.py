"""The script in ``examples/`` against a real ``csr serve``: what a new user copies must work.

In a module of its own, so that no other module's server runs beside it: two servers' real-time
processes on two cores delay each other's ticks (their robots then trip), which is not what this
checks. The ideal robot in open loop goes where it is told; the control is measured elsewhere.
"""

from __future__ import annotations

import pytest

from serverproc import ServerProcess


@pytest.fixture(scope="module")
def ideal_server(tmp_path_factory):
    """A server on the ideal robot in open loop: it goes where it is told, without the rare
    protective stops of the prototype in dual loop (measured by the soak, not here)."""
    srv = ServerProcess(tmp_path_factory.mktemp("ideal") / "var",
                        env={"CSR_SIM_PRESET": "ideal", "CSR_CONTROL_MODE": "open"})
    yield srv
    assert srv.stop() in (0, -15), srv.log()


def test_the_example_script_runs_a_job(ideal_server):
    """The script in examples/ is what a new user copies: it must work against the API as documented."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    server = ideal_server
    script = Path(__file__).resolve().parents[2] / "examples" / "scripted_job.py"
    env = {**os.environ, "CSR_URL": server.url, "CSR_TOKEN": server.token}
    out = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "arrived at +5.0 deg" in out.stdout and "state running" in out.stdout
