"""Gain presets as files, and schedules by payload (model/gain_files.py)."""

from __future__ import annotations

import numpy as np
import pytest

from model.gain_files import GainPreset, GainSchedule, gain_library, load_gain_file, resolve_gains
from model.gains import TUNED_GAINS

LIGHT = TUNED_GAINS.model_copy(update={"k_pp": 0.008, "k_dp": 0.0})
HEAVY = TUNED_GAINS.model_copy(update={"k_pp": 0.012, "k_dp": 0.1})


def test_a_preset_file_round_trips(tmp_path):
    per_cable = TUNED_GAINS.model_copy(update={"k_pp": tuple(0.005 + 0.0002 * j for j in range(18))})
    path = GainPreset("lab", gains=per_cable, description="by hand", provenance={"tool": "test"}).write(
        tmp_path / "lab.toml")
    back = load_gain_file(path)
    assert (back.name, back.description, back.provenance, back.path) == ("lab", "by hand", {"tool": "test"}, path)
    assert back.gains == per_cable
    assert back.for_payload(0.3) == per_cable          # fixed gains whatever the payload


def test_a_schedule_interpolates_each_gain_between_its_payloads():
    schedule = GainSchedule((0.0, 0.1), (LIGHT, HEAVY))
    mid = schedule.at(0.025)
    assert mid.k_pp == pytest.approx(0.009) and mid.k_dp == pytest.approx(0.025)
    assert mid.k_pf == LIGHT.k_pf and mid.force_error == LIGHT.force_error
    assert schedule.at(0.0) == LIGHT and schedule.at(0.1) == HEAVY
    # beyond the schedule: the nearest end, and covers() says so
    assert schedule.at(0.3) == HEAVY and not schedule.covers(0.3) and schedule.covers(0.05)


def test_a_schedule_file_is_read_at_the_declared_payload(tmp_path):
    preset = GainPreset("by-load", schedule=GainSchedule((0.0, 0.05, 0.1), (LIGHT, LIGHT, HEAVY)))
    back = load_gain_file(preset.write(tmp_path / "by-load.toml"))
    assert back.schedule.payloads == (0.0, 0.05, 0.1)
    assert back.for_payload(0.075).k_pp == pytest.approx(0.010)
    assert back.for_payload(0.02) == LIGHT


@pytest.mark.parametrize("text, message", [
    ('[gains]\nk_pp = 5.0\n', "k_pp = 5 must be <= 2"),
    ('[gains]\nk_ia = 0.99\nrho = 0.5\n', "k_ia + rho"),
    ('[gains]\nkpp = 0.01\n', "kpp"),
    ('name = "x"\n', "either a [gains] table or [[schedule]]"),
    ('[gains]\n[[schedule]]\npayload_kg = 0\n', "either a [gains] table or [[schedule]]"),
    ('[[schedule]]\npayload_kg = 0.1\n[schedule.gains]\n[[schedule]]\npayload_kg = 0.0\n[schedule.gains]\n',
     "strictly ascending"),
    ('[[schedule]]\npayload_kg = 0\n[schedule.gains]\nforce_error = "cable"\n'
     '[[schedule]]\npayload_kg = 0.1\n[schedule.gains]\nforce_error = "joint_common"\n', "cannot be interpolated"),
    ('[[schedule]]\n[schedule.gains]\n', "needs payload_kg and gains"),
    ('gain = 1\n', "unknown keys ['gain']"),
    ('[gains\n', "gain file"),
])
def test_a_bad_gain_file_is_refused_naming_the_file_and_what_is_wrong(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as err:
        load_gain_file(path)
    assert message in str(err.value) and str(path) in str(err.value)


def test_an_interpolation_that_leaves_the_bounds_is_refused_when_loading():
    """K_PA K_PP is bilinear: two valid ends can interpolate to gains no loop survives."""
    a = TUNED_GAINS.model_copy(update={"k_pa": 3.0, "k_pp": 0.6})
    b = TUNED_GAINS.model_copy(update={"k_pa": 0.9, "k_pp": 2.0})
    with pytest.raises(ValueError, match="interpolated at"):
        GainSchedule((0.0, 1.0), (a, b))


def test_the_library_holds_the_built_ins_and_the_files_by_name(tmp_path):
    GainPreset("lab", gains=HEAVY).write(tmp_path / "lab.toml")
    library = gain_library(tmp_path)
    assert list(library) == ["paper", "tuned", "lab"] and library["lab"].gains == HEAVY
    assert resolve_gains("lab", tmp_path).gains == HEAVY
    assert resolve_gains(str(tmp_path / "lab.toml")).gains == HEAVY
    assert resolve_gains("tuned").gains == TUNED_GAINS
    with pytest.raises(ValueError, match="unknown gain preset 'nope'; use one of paper, tuned, lab"):
        resolve_gains("nope", tmp_path)
    GainPreset("tuned", gains=HEAVY).write(tmp_path / "clash.toml")
    with pytest.raises(ValueError, match="the name 'tuned' is taken"):
        gain_library(tmp_path)


def test_experiments_take_a_gain_file_and_read_a_schedule_at_the_declared_payload(tmp_path):
    from backend.experiments.runner import gains_for
    from model.params import Payload, RobotParams

    path = GainPreset("s", schedule=GainSchedule((0.0, 0.1), (LIGHT, HEAVY))).write(tmp_path / "s.toml")
    assert gains_for(str(path), RobotParams()) == LIGHT
    loaded = RobotParams(payload=Payload(mass=0.05))
    assert gains_for(str(path), loaded).k_pp == pytest.approx(0.010)
    assert np.allclose(gains_for(HEAVY, loaded).arrays()["k_pp"], 0.012)


def test_the_gain_files_shipped_in_docs_load():
    from pathlib import Path

    docs = Path(__file__).resolve().parents[2] / "docs" / "gains"
    presets = gain_library(docs)
    assert {"proto-b", "sched"} <= set(presets)
    assert presets["sched"].schedule.payloads == (0.0, 0.05, 0.1)
