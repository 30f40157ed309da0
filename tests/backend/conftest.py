"""Fixtures of the backend tests: a shared ``csr serve`` per module (see serverproc.py)."""

from __future__ import annotations

import pytest

from serverproc import ServerProcess


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """One server for a module's tests; each test leaves the robot running (reset if it stops it).
    Per module, not per session: a server left running would load the machine's two cores (its loop
    and simulated robot take most of one) under every later test, the browser tests among them."""
    srv = ServerProcess(tmp_path_factory.mktemp("csr") / "var")
    yield srv
    code = srv.stop()
    # uvicorn re-raises the SIGTERM it handled once it has shut down: -15 is a clean exit too
    assert code in (0, -15) and "stopped cleanly" in srv.log(), f"unclean shutdown ({code}):\n{srv.log()}"


@pytest.fixture
def op(server) -> dict:
    """Operator headers (token + lease) on the shared server."""
    return server.operator()


