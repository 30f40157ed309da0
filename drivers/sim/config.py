"""Settings of the simulated robot: one pydantic model, loaded from the TOML presets.

:class:`SimConfig` holds every knob of the plant in SI units (m, rad, N, s); the presets in
``drivers/sim/presets/*.toml`` set them (``ideal``: a perfect robot, ``prototype``: the
default, errors of the order of the paper's prototype). The numbers and their reasons are in
``drivers/sim/README.md``.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import Field, model_validator

from model.fields import Finite, FrozenSection, NonNegative, Positive

from model.params import RobotParams


class PhysicsConfig(FrozenSection):
    """Integration and passive dissipation."""

    timestep: Positive = 0.001             # s, MuJoCo step (implicitfast)
    joint_damping: NonNegative = 0.05      # N m s/rad, viscous, every revolute joint
    joint_frictionloss: NonNegative = 0.0  # N m, dry (Coulomb) friction, every revolute joint
    cable_damping_time: NonNegative = 0.002  # s, cable material damping: T_d = (EA/l) * beta * d(stretch)/dt
    settle_time: NonNegative = 1.0         # s simulated at construction so the first read is at rest

    @model_validator(mode="after")
    def _step(self) -> "PhysicsConfig":
        if not 1e-5 <= self.timestep <= 0.005:
            raise ValueError(f"physics.timestep = {self.timestep} s is outside [1e-5, 5e-3] s "
                             f"(the cable stiffness needs a step of a few ms at most)")
        return self


class CableConfig(FrozenSection):
    """The 18 cables: elastic one-sided members with capstan friction at every hole."""

    axial_stiffness_error: Finite = 0.0    # relative, systematic: as-built EA = nominal EA (1 + this)
    axial_stiffness_sigma: NonNegative = 0.0  # relative, seeded per cable scatter of EA
    hole_friction: NonNegative = 0.0       # mu of the capstan law at every hole (eq 18)
    friction_slip: Positive = 2.0e-5       # m, Dahl characteristic slip of the friction state
    hole_diameter: Positive = 0.0008       # m; radial play (E_fir) = (hole_diameter - cable_diameter)/2
    hole_diameter_sigma: NonNegative = 0.0  # m, seeded per hole scatter of the diameter
    zero_offset_sigma: NonNegative = 0.0   # m, seeded encoder-zero (calibration) error per cable


class JointConfig(FrozenSection):
    """Axial compliance of the universal joints (E_sec)."""

    axial_stiffness: Positive | None = None  # N/m per joint-to-disc distance; None = rigid (no E_sec)

    @model_validator(mode="after")
    def _stiff_enough(self) -> "JointConfig":
        # The compression is updated once per step from the previous tensions; that fixed-point
        # iteration contracts only when the joint is much stiffer than the cables through it.
        if self.axial_stiffness is not None and self.axial_stiffness < 1e7:
            raise ValueError(f"joints.axial_stiffness = {self.axial_stiffness:g} N/m is below 1e7 N/m: "
                             f"the explicit update of E_sec would oscillate (use None for rigid)")
        return self


class ToleranceConfig(FrozenSection):
    """Manufacturing tolerances: seeded random offsets (one standard deviation each)."""

    link_length_sigma: NonNegative = 0.0   # m, l_0..l_6
    disc_offset_sigma: NonNegative = 0.0   # m, axial position of each disc (joint-to-disc distance d)
    hole_angle_sigma: NonNegative = 0.0    # rad, angle psi of each hole
    hole_radius_sigma: NonNegative = 0.0   # m, radius of each hole from its disc centre
    disc_circle_sigma: NonNegative = 0.0   # m, hole-circle radius r_d of each disc (all its holes)
    disc_clocking_sigma: NonNegative = 0.0  # rad, rotation of each disc's hole pattern about the link axis
    mass_sigma: NonNegative = 0.0          # relative, mass (and inertia) of each link and ring


class MotorConfig(FrozenSection):
    """The 18 cable drives: position loop, velocity loop, speed and force limits (Figure 9)."""

    bandwidth: Positive = 45.0             # Hz, natural frequency of the closed position loop
    damping_ratio: Positive = 0.7          # of the closed position loop
    max_speed: Positive = 0.05             # m/s of cable
    max_force: Positive = 250.0            # N, haul-in force at the current limit (stall above)
    travel: tuple[Finite, Finite] = (-0.03, 0.03)  # m, L_s range (soft limits = hard stops)
    stall_time: Positive = 0.5             # s at the current limit before a MOTOR_STALL fault

    @model_validator(mode="after")
    def _travel(self) -> "MotorConfig":
        lo, hi = self.travel
        if not lo < 0.0 < hi:
            raise ValueError(f"motors.travel = {self.travel}: need lower < 0 < upper (m)")
        return self


class TableConfig(FrozenSection):
    """Sliding-table drive: a position servo on the slide joint."""

    stiffness: Positive = 2.0e4            # N/m, servo proportional gain
    damping: Positive = 600.0              # N s/m, servo derivative gain
    max_force: Positive = 400.0            # N
    initial_position: Finite = 0.0         # m


class SensorConfig(FrozenSection):
    """Angle sensors, force transducers and encoders."""

    angle_resolution: NonNegative = 0.0    # rad per count (0: no quantisation)
    angle_noise: NonNegative = 0.0         # rad, standard deviation
    angle_delay: NonNegative = 0.0         # s
    angle_offset_sigma: NonNegative = 0.0  # rad, seeded zero error of each angle sensor (after its calibration)
    angle_scale_sigma: NonNegative = 0.0   # relative, seeded scale (gain) error of each angle sensor
    force_noise: NonNegative = 0.0         # N, standard deviation
    force_offset_sigma: NonNegative = 0.0  # N, seeded zero offset of each transducer
    force_gain_sigma: NonNegative = 0.0    # relative, seeded gain (sensitivity) error of each transducer
    force_delay: NonNegative = 0.0         # s
    encoder_resolution: NonNegative = 0.0  # m of cable per count
    table_resolution: NonNegative = 0.0    # m per count


class LoadConfig(FrozenSection):
    """What the arm carries, unknown to the controller unless the operator declares it
    (``RobotParams.payload``): a rigid payload welded to Link_6 and a constant external force."""

    tip_mass: NonNegative = 0.0            # kg, the payload (0: none)
    tip_com: tuple[Finite, Finite, Finite] | None = None   # m, its centre of mass in Link_6's frame (None: the tip)
    tip_inertia: tuple[NonNegative, NonNegative, NonNegative] = (0.0, 0.0, 0.0)  # kg m^2, principal, Link_6 axes
    tip_force: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)  # N, world frame, at the payload (the tip)

    @property
    def payload(self):
        """The payload as a :class:`~model.params.Payload` (None without mass)."""
        from model.params import Payload

        if self.tip_mass <= 0.0:
            return None
        i = self.tip_inertia
        return Payload(mass=self.tip_mass, com=self.tip_com, inertia=((i[0], 0.0, 0.0), (0.0, i[1], 0.0),
                                                                      (0.0, 0.0, i[2])))


class InitialConfig(FrozenSection):
    """The state the plant starts in (arm straight, drives off, brakes holding)."""

    pretension: NonNegative = 5.0          # N: motors start hauled in by this tension's stretch
    angles: tuple[Finite, ...] = (0.0,) * 12  # rad, alpha_1, beta_1, ..., beta_6

    @model_validator(mode="after")
    def _shape(self) -> "InitialConfig":
        if len(self.angles) != 12:
            raise ValueError(f"initial.angles: expected 12 values (rad), got {len(self.angles)}")
        return self


class SimConfig(FrozenSection):
    """Everything the simulated robot needs: nominal robot, error sources, drives, sensors."""

    name: str = "custom"
    description: str = ""
    seed: int = 0
    robot: RobotParams = Field(default_factory=RobotParams)
    physics: PhysicsConfig = Field(default_factory=PhysicsConfig)
    cables: CableConfig = Field(default_factory=CableConfig)
    joints: JointConfig = Field(default_factory=JointConfig)
    tolerances: ToleranceConfig = Field(default_factory=ToleranceConfig)
    motors: MotorConfig = Field(default_factory=MotorConfig)
    table: TableConfig = Field(default_factory=TableConfig)
    sensors: SensorConfig = Field(default_factory=SensorConfig)
    initial: InitialConfig = Field(default_factory=InitialConfig)
    load: LoadConfig = Field(default_factory=LoadConfig)

    @model_validator(mode="after")
    def _consistent(self) -> "SimConfig":
        if self.cables.hole_diameter < self.robot.cable_diameter:
            raise ValueError(f"cables.hole_diameter = {self.cables.hole_diameter} m is smaller than the "
                             f"cable ({self.robot.cable_diameter} m)")
        lo, hi = self.robot.table_travel
        if not lo <= self.table.initial_position <= hi:
            raise ValueError(f"table.initial_position = {self.table.initial_position} m is outside the "
                             f"table travel [{lo}, {hi}] m")
        return self

    def with_updates(self, **sections: dict[str, Any]) -> "SimConfig":
        """A copy with some fields changed, validated: ``cfg.with_updates(cables={"hole_friction": 0})``."""
        data = self.model_dump()
        for key, value in sections.items():
            if isinstance(value, dict) and isinstance(data.get(key), dict):
                data[key] = {**data[key], **value}
            else:
                data[key] = value
        return SimConfig.model_validate(data)


PRESETS = ("ideal", "prototype", "prototype-load")
DEFAULT_PRESET = "prototype"


def preset_path(name: str) -> Path:
    """Path of the preset TOML ``name`` (``ideal``, ``prototype``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown simulator preset {name!r}; choose one of {', '.join(PRESETS)} "
                         f"or give a TOML file path")
    return Path(str(resources.files("drivers.sim") / "presets" / f"{name}.toml"))


def load_config(source: str | Path = DEFAULT_PRESET, *, seed: int | None = None) -> SimConfig:
    """A :class:`SimConfig` from a preset name or a TOML file path; ``seed`` overrides the file's."""
    looks_like_path = isinstance(source, Path) or "/" in str(source) or str(source).endswith(".toml")
    if not looks_like_path:
        path = preset_path(str(source))               # ValueError naming the presets if unknown
    else:
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"simulator config {str(source)!r}: no such file")
    with open(path, "rb") as f:
        data = tomllib.load(f)
    if seed is not None:
        data["seed"] = int(seed)
    return SimConfig.model_validate(data)
