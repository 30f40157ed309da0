"""Shared fixtures of the driver tests: simulated robots, and a guard against leaked threads."""

from __future__ import annotations

import threading

import pytest

from sim_helpers import make_driver


@pytest.fixture(autouse=True)
def no_leaked_physics_thread():
    """Fail a test that leaves a simulator's real-time thread running."""
    before = {t for t in threading.enumerate() if t.name == "sim-physics"}
    yield
    leaked = [t for t in threading.enumerate() if t.name == "sim-physics" and t not in before and t.is_alive()]
    assert not leaked, f"test leaked {len(leaked)} simulator thread(s)"


@pytest.fixture(scope="module")
def ideal():
    drv = make_driver("ideal")
    yield drv
    drv.close()


@pytest.fixture(scope="module")
def prototype():
    drv = make_driver("prototype")
    yield drv
    drv.close()
