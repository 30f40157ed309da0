"""Gain presets from gain files (``data_dir/gains/*.toml``, :mod:`model.gain_files`) in the service:
listed by ``GET /api/gains``, ``/api/console/config`` and ``/api/robot``, applied by ``PUT
/api/gains`` (a schedule at the payload the robot model declares), ``CSR_GAINS`` naming one at
start-up, and a gain file that does not load reported, never a 500. Against a real ``csr serve``."""

from __future__ import annotations

import os
import signal
import time

import httpx
import pytest

from backend.cli import main
from backend.config import Settings
from model.gain_files import GainPreset, GainSchedule
from model.gains import GAIN_PRESETS
from model.params import Payload, RobotParams
from serverproc import ServerProcess, wait_running

PAYLOAD_KG = 0.05
TUNED = GAIN_PRESETS["tuned"]
LAB = GainPreset("lab", gains=TUNED.model_copy(update={"k_pp": 0.01, "k_pf": 2e-7}), description="a lab test")
SCHEDULE = GainPreset("by-payload", schedule=GainSchedule((0.0, 0.1), (TUNED, TUNED.model_copy(update={"k_pp": 0.012}))),
                      description="k_pp by payload")
BROKEN = "[gains]\nk_pa = 1e6\n"          # beyond k_pa's bound: load_gain_file refuses it


def dump(gains) -> dict:
    return gains.model_dump(mode="json")


def write_library(data_dir):
    LAB.write(data_dir / "gains" / "lab.toml")
    SCHEDULE.write(data_dir / "gains" / "schedule.toml")
    (data_dir / "gains" / "broken.toml").write_text(BROKEN)


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    """A server whose robot model declares a 0.05 kg payload, with the lab preset at start-up."""
    root = tmp_path_factory.mktemp("gains")
    data_dir = root / "var"
    write_library(data_dir)
    params = root / "payload.toml"
    RobotParams(payload=Payload(mass=PAYLOAD_KG)).to_toml(params)
    server = ServerProcess(data_dir, env={"CSR_GAINS": "lab", "CSR_ROBOT_PARAMS": str(params)})
    yield server
    assert server.stop() in (0, -15), server.log()
    assert "Traceback" not in server.log(), server.log()


@pytest.fixture
def op(srv) -> dict:
    return srv.operator()


def test_a_file_preset_named_at_start_up_is_in_use(srv):
    g = httpx.get(srv.url + "/api/gains", timeout=10).json()
    assert g["in_use"] == "lab" and g["gains"] == dump(LAB.gains)
    assert g["payload_kg"] == PAYLOAD_KG


def test_gain_files_are_listed_with_their_gains_schedules_and_errors(srv):
    g = httpx.get(srv.url + "/api/gains", timeout=10).json()
    assert list(g["presets"]) == ["paper", "tuned", "lab", "by-payload"]       # by file name; the broken one not offered
    assert g["presets"]["lab"] == dump(LAB.gains)
    assert g["presets"]["by-payload"] == pytest.approx(dump(SCHEDULE.for_payload(PAYLOAD_KG)))
    info = g["preset_info"]
    assert info["lab"]["source"] == str(srv.data_dir / "gains" / "lab.toml") and info["lab"]["description"] == "a lab test"
    assert info["lab"]["schedule_payloads_kg"] is None and info["tuned"]["source"] is None
    assert info["by-payload"]["schedule_payloads_kg"] == [0.0, 0.1] and info["by-payload"]["covers_payload"] is True
    [error] = g["preset_errors"]
    assert "broken.toml" in error and "k_pa" in error                           # load_gain_file's message
    config = httpx.get(srv.url + "/api/console/config", timeout=10).json()
    assert config["gain_presets"] == list(g["presets"])
    assert httpx.get(srv.url + "/api/robot", timeout=10).json()["gain_presets"] == list(g["presets"])


def test_a_file_preset_and_a_schedule_at_the_declared_payload_are_applied(srv, op):
    with srv.client() as c:
        r = c.put("/api/gains", headers=op, json={"preset": "tuned"})
        assert r.status_code == 200 and r.json()["in_use"] == "tuned"
        r = c.put("/api/gains", headers=op, json={"preset": "lab"})
        assert r.status_code == 200, r.text
        g = c.get("/api/gains").json()
        assert g["gains"] == dump(LAB.gains) and g["in_use"] == "lab"
        r = c.put("/api/gains", headers=op, json={"preset": "by-payload"})
        assert r.status_code == 200, r.text
        g = c.get("/api/gains").json()
        assert g["in_use"] == "by-payload"
        assert g["gains"]["k_pp"] == pytest.approx(0.010)                    # halfway between 0 and 0.1 kg
        assert g["gains"] == pytest.approx(dump(SCHEDULE.schedule.at(PAYLOAD_KG)))
        r = c.put("/api/gains", headers=op, json={"gains": {"k_pp": 0.009}})
        assert r.status_code == 200 and r.json()["in_use"] == "custom"
        assert c.get("/api/gains").json()["in_use"] == "custom"
        c.put("/api/gains", headers=op, json={"preset": "lab"})


def test_an_unknown_or_broken_preset_is_a_clear_422(srv, op):
    with srv.client() as c:
        before = c.get("/api/gains").json()["gains"]
        for name in ("nope", "broken"):
            r = c.put("/api/gains", headers=op, json={"preset": name})
            assert r.status_code == 422, r.text
            msg = r.json()["detail"][0]["msg"]
            assert f"unknown gain preset {name!r}" in msg and "lab" in msg and "by-payload" in msg, msg
            assert "broken.toml" in msg and "k_pa" in msg, msg                  # why the file is not offered
        assert c.get("/api/gains").json()["gains"] == before


def test_gain_files_added_or_broken_later_are_seen_without_a_restart(srv, op):
    gains_dir = srv.data_dir / "gains"
    extra = GainPreset("later", gains=TUNED.model_copy(update={"k_pp": 0.011}))
    extra.write(gains_dir / "later.toml")
    (gains_dir / "garbled.toml").write_text("name = [unclosed\n")
    (gains_dir / "twin.toml").write_text(LAB.to_toml())                     # a name another file has
    try:
        with srv.client() as c:
            g = c.get("/api/gains")
            assert g.status_code == 200, g.text
            g = g.json()
            assert "later" in g["presets"] and "later" in c.get("/api/console/config").json()["gain_presets"]
            errors = " | ".join(g["preset_errors"])
            assert "garbled.toml" in errors and "twin.toml" in errors and "'lab' is taken" in errors, errors
            r = c.put("/api/gains", headers=op, json={"preset": "later"})
            assert r.status_code == 200 and r.json()["gains"] == dump(extra.gains) and r.json()["in_use"] == "later"
            c.put("/api/gains", headers=op, json={"preset": "lab"})
    finally:
        for name in ("later", "garbled", "twin"):
            (gains_dir / f"{name}.toml").unlink()


def test_a_new_loop_process_carries_on_with_the_gains_in_use(srv, op):
    """A reset after the loop process died starts a new one with the gains the old one had: a
    recovery does not change the control (the start-up preset at first)."""
    with srv.client() as c:
        for preset in ("by-payload", "lab"):
            c.put("/api/gains", headers=op, json={"preset": preset})
            expected = c.get("/api/gains").json()["gains"]
            pid = c.get("/api/health").json()["loop_process"]["pid"]
            os.kill(pid, signal.SIGKILL)
            deadline = time.monotonic() + 5
            while c.get("/api/health").json()["loop_process"]["alive"]:
                assert time.monotonic() < deadline, "the server did not notice the loop process died"
                time.sleep(0.05)
            assert c.post("/api/commands/reset", headers=op).status_code == 200
            wait_running(c, op, timeout=30)
            g = c.get("/api/gains").json()
            assert g["in_use"] == preset and g["gains"] == expected


def _distal_reference_tension(c) -> float:
    """The mean tension reference (N) of the three cables of joint 6, as the loop computes it."""
    t = c.get("/api/state").json()["snapshot"]["desired_tensions"]
    return sum(t[j] for j in (5, 11, 17)) / 3


def test_a_payload_declared_at_run_time_changes_the_dynamics_and_reads_the_schedule_again(srv, op):
    with srv.client() as c:
        wait_running(c, op, timeout=30)
        assert c.put("/api/gains", headers=op, json={"preset": "by-payload"}).status_code == 200
        before = _distal_reference_tension(c)
        r = c.put("/api/robot/payload", headers=op, json={"mass_kg": 0.1})
        assert r.status_code == 200, r.text
        assert r.json()["payload_kg"] == 0.1 and "payload 0.1 kg" in r.json()["robot_model"]
        assert r.json()["gains_in_use"] == "by-payload" and r.json()["gains"]["k_pp"] == pytest.approx(0.012)
        g = c.get("/api/gains").json()
        assert g["payload_kg"] == 0.1 and g["gains"]["k_pp"] == pytest.approx(0.012)
        assert "payload 0.1 kg" in c.get("/api/console/config").json()["robot_model"]
        time.sleep(0.3)
        # a heavier tip needs more tension on the cables that hold the last joint
        assert _distal_reference_tension(c) > before + 0.05, (before, _distal_reference_tension(c))
        # a new loop process (after the old one died) keeps the declared payload
        pid = c.get("/api/health").json()["loop_process"]["pid"]
        os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 5
        while c.get("/api/health").json()["loop_process"]["alive"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert c.post("/api/commands/reset", headers=op).status_code == 200
        wait_running(c, op, timeout=30)
        assert _distal_reference_tension(c) > before + 0.05
        # cleared: back to the bare arm
        r = c.put("/api/robot/payload", headers=op, json={"mass_kg": 0})
        assert r.status_code == 200 and r.json()["payload_kg"] == 0 and "payload" not in r.json()["robot_model"]
        assert c.get("/api/gains").json()["gains"]["k_pp"] == pytest.approx(0.008)    # the schedule at 0 kg
        assert c.put("/api/robot/payload", headers=op, json={"mass_kg": PAYLOAD_KG}).status_code == 200
        c.put("/api/gains", headers=op, json={"preset": "lab"})


@pytest.mark.parametrize("body, field, words", [
    ({"mass_kg": -0.1}, "mass_kg", "greater than or equal to 0"),
    ({"mass_kg": 3.0}, "mass_kg", "less than or equal to 2"),
    ({"mass_kg": 0, "com_m": [0.1, 0, 0]}, "mass_kg", "give its mass_kg > 0"),
    ({"mass_kg": 0.1, "inertia_kgm2": [[1e-4, 0, 0], [0, 1e-4, 0], [0, 0, 1e-2]]}, "inertia_kgm2", "not those of a real body"),
    ({"mass_kg": 0.1, "inertia_kgm2": [[1e-4, 1e-5, 0], [0, 1e-4, 0], [0, 0, 1e-4]]}, "inertia_kgm2", "symmetric"),
    ({"mass": 0.1}, "mass", "Extra inputs"),
])
def test_a_bad_payload_is_a_clear_422_and_changes_nothing(srv, op, body, field, words):
    with srv.client() as c:
        r = c.put("/api/robot/payload", headers=op, json=body)
        assert r.status_code == 422, r.text
        assert field in r.text and words in r.text, r.text
        assert c.get("/api/gains").json()["payload_kg"] == PAYLOAD_KG


def test_declaring_a_payload_needs_the_lease(srv):
    r = httpx.put(srv.url + "/api/robot/payload", json={"mass_kg": 0.1}, timeout=10)
    assert r.status_code in (401, 403), r.text
    assert httpx.get(srv.url + "/api/gains", timeout=10).json()["payload_kg"] == PAYLOAD_KG


def test_an_experiment_job_takes_a_gain_file_preset_by_name(srv, op):
    with srv.client() as c:
        r = c.post("/api/jobs/experiment", headers=op, json={"protocol": "composite", "mode": "dual", "gains": "nope"})
        assert r.status_code == 422 and "gains" in r.text and "unknown gain preset 'nope'" in r.text, r.text
        r = c.post("/api/jobs/experiment", headers=op, json={"protocol": "composite", "mode": "dual", "gains": "lab"})
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["params"]["gains_file"] == str(srv.data_dir / "gains" / "lab.toml")
        c.post(f"/api/jobs/{job['id']}/cancel", headers=op)


# ----------------------------------------------------------------------------- settings
def test_the_start_up_preset_is_checked_with_the_settings(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("CSR_CONFIG", raising=False)
    data_dir = tmp_path / "var"
    write_library(data_dir)
    assert Settings(data_dir=data_dir, gains="lab").gains == "lab"
    assert Settings(data_dir=data_dir, gains="by-payload").gains == "by-payload"
    path = GainPreset("elsewhere", gains=TUNED).write(tmp_path / "elsewhere.toml")
    assert Settings(data_dir=data_dir, gains=str(path)).gains == str(path)
    with pytest.raises(ValueError, match=r"unknown gain preset 'fast'.*lab.*broken\.toml.*k_pa"):
        Settings(data_dir=data_dir, gains="fast")
    with pytest.raises(ValueError, match=r"broken\.toml.*k_pa"):
        Settings(data_dir=data_dir, gains=str(data_dir / "gains" / "broken.toml"))
    with pytest.raises(ValueError, match=r"missing\.toml: no such file"):
        Settings(data_dir=data_dir, gains=str(tmp_path / "missing.toml"))
    clash = GainPreset("tuned", gains=LAB.gains).write(tmp_path / "clash.toml")
    with pytest.raises(ValueError, match=r"the name 'tuned' is taken"):
        Settings(data_dir=data_dir, gains=str(clash))
    # csr serve refuses it before anything starts, naming the preset, without a traceback
    monkeypatch.setenv("CSR_GAINS", "fast")
    assert main(["serve", "--data-dir", str(data_dir), "--no-viser", "--no-foxglove"]) == 2
    err = capsys.readouterr().err
    assert "unknown gain preset 'fast'" in err and "Traceback" not in err
