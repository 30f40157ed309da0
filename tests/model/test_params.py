"""RobotParams: defaults, validation messages, TOML round trip."""

import math

import pytest
from pydantic import ValidationError

from model.params import RobotParams


def test_defaults_match_the_published_design_and_admit_30_degrees(params):
    assert params.link_lengths[1] == pytest.approx(0.0992)
    assert params.links[1].mass == pytest.approx(0.062)
    assert params.links[1].com[0] == pytest.approx(0.0477)
    assert params.hole_circle_radius == pytest.approx(0.019)
    assert params.friction_coefficient == pytest.approx(0.14)
    lim = params.joint_limit_array()
    assert (lim[..., 0] <= -math.radians(30)).all() and (lim[..., 1] >= math.radians(30)).all()


def test_toml_round_trip(tmp_path, params):
    path = tmp_path / "robot.toml"
    changed = params.model_copy(update={"pretension": 7.5, "link_lengths": (0.1,) * 7})
    changed = RobotParams.model_validate(changed.model_dump())
    changed.to_toml(path)
    loaded = RobotParams.from_toml(path)
    assert loaded == changed
    assert "pretension = 7.5" in path.read_text()


@pytest.mark.parametrize("update, field", [
    ({"disc_offset": -0.01}, "disc_offset"),
    ({"pretension": float("nan")}, "pretension"),
    ({"link_lengths": (0.1, 0.1, -0.1, 0.1, 0.1, 0.1, 0.1)}, "link_lengths"),
    ({"hole_circle_radius": 0.030}, "hole_circle_radius"),
    ({"link_lengths": (0.1, 0.1, 0.02, 0.1, 0.1, 0.1, 0.1)}, "link_lengths"),
    ({"joint_limits": ((-1.0, 1.0),) * 12}, "joint_limits"),
    ({"joint_limits": ((0.3, -0.3),) * 12}, "joint_limits"),
    ({"max_tension": 1.0}, "pretension"),
    ({"friction_coefficient": -0.1}, "friction_coefficient"),
])
def test_invalid_values_are_refused_naming_the_field(params, update, field):
    data = params.model_dump()
    data.update(update)
    with pytest.raises(ValidationError, match=field):
        RobotParams.model_validate(data)


def test_unknown_field_and_bad_inertia_are_refused(params):
    data = params.model_dump()
    data["link_length"] = 0.1
    with pytest.raises(ValidationError, match="link_length"):
        RobotParams.model_validate(data)
    data = params.model_dump()
    data["links"][2]["inertia"] = ((1.0, 0, 0), (0, 1.0, 0), (0, 0, 5.0))
    with pytest.raises(ValidationError, match="triangle inequality"):
        RobotParams.model_validate(data)


def test_params_are_frozen(params):
    with pytest.raises(ValidationError):
        params.pretension = 3.0
