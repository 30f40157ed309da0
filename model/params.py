"""Robot parameters: geometry, inertia, cables and limits of the nominal robot.

Everything is in SI units (m, kg, rad, N). :class:`RobotParams` is immutable; derive a
variant with ``params.model_copy(update={...})`` and re-validate with
``RobotParams.model_validate(variant.model_dump())``, or load one from TOML.

Conventions (``docs/conventions.md``): Link_0 is fixed to the base box, Link_1..Link_6 move;
joint i (1..6) is a universal joint whose hollow ring HR_i pitches by alpha_i about the
parent's y axis and then Link_i yaws by beta_i about the ring's z axis.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from model._per_params import per_params
from model.fields import Finite, NonNegative, Positive

N_JOINTS = 6
N_LINKS = 7
N_CABLES = 18
N_ANGLES = 12
GRAVITY = 9.81  # m/s^2, along -Z of the global frame


Vec3 = tuple[Finite, Finite, Finite]
Mat3 = tuple[Vec3, Vec3, Vec3]


class BodyInertia(BaseModel):
    """Inertial data of one rigid body, in its own body frame.

    ``com`` (m, shape 3) is the centre of mass from the body frame's origin (the joint
    centre O_mi for Link_i and HR_i, the global origin for Link_0); ``inertia`` (kg m^2,
    shape 3x3) is the inertia tensor about the centre of mass, in body axes.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    mass: Positive
    com: Vec3 = (0.0, 0.0, 0.0)
    inertia: Mat3

    @model_validator(mode="after")
    def _inertia_physical(self) -> "BodyInertia":
        inertia = np.asarray(self.inertia)
        if not np.allclose(inertia, inertia.T, rtol=1e-9, atol=1e-15):
            raise ValueError("inertia must be a symmetric 3x3 matrix")
        eig = np.linalg.eigvalsh(inertia)
        if eig.min() <= 0.0:
            raise ValueError(f"inertia must be positive definite, eigenvalues {eig.tolist()}")
        # Triangle inequality of the principal moments: any real mass distribution obeys it.
        if eig[0] + eig[1] < eig[2] * (1.0 - 1e-9):
            raise ValueError(f"inertia principal moments {eig.tolist()} violate the triangle inequality")
        return self

    @property
    def com_array(self) -> np.ndarray:
        """Centre of mass, shape (3,), m."""
        return np.asarray(self.com, dtype=float)

    @property
    def inertia_array(self) -> np.ndarray:
        """Inertia about the centre of mass in body axes, shape (3, 3), kg m^2."""
        return np.asarray(self.inertia, dtype=float)


def cylinder_tube_inertia(mass: float, length: float, r_outer: float, r_inner: float,
                          com_x: float) -> BodyInertia:
    """A thick-walled tube along the body x axis, centre of mass at ``com_x`` on x."""
    r2 = r_outer**2 + r_inner**2
    ixx = 0.5 * mass * r2
    iyy = mass * (3.0 * r2 + length**2) / 12.0
    return BodyInertia(mass=mass, com=(com_x, 0.0, 0.0),
                       inertia=((ixx, 0.0, 0.0), (0.0, iyy, 0.0), (0.0, 0.0, iyy)))


def ring_inertia(mass: float, radius: float, width: float) -> BodyInertia:
    """A hollow ring (short tube) centred on the joint centre, axis along body x."""
    ixx = mass * radius**2
    iyy = mass * (0.5 * radius**2 + width**2 / 12.0)
    return BodyInertia(mass=mass, com=(0.0, 0.0, 0.0),
                       inertia=((ixx, 0.0, 0.0), (0.0, iyy, 0.0), (0.0, 0.0, iyy)))


_LINK_LENGTH = 0.0992     # m, as the comparable published 12-link design
_LINK_MASS = 0.062        # kg
_LINK_COM = 0.0477        # m from the joint centre
_DISC_RADIUS = 0.024      # m, outer radius of the discs and link tubes


def _default_links() -> tuple[BodyInertia, ...]:
    link0 = cylinder_tube_inertia(0.080, _LINK_LENGTH, _DISC_RADIUS, 0.016, 0.5 * _LINK_LENGTH)
    moving = cylinder_tube_inertia(_LINK_MASS, _LINK_LENGTH, _DISC_RADIUS, 0.016, _LINK_COM)
    return (link0,) + (moving,) * N_JOINTS


def _default_rings() -> tuple[BodyInertia, ...]:
    return (ring_inertia(0.012, 0.010, 0.008),) * N_JOINTS


Pair = tuple[Finite, Finite]


class DiscGeometry(BaseModel):
    """The as-built geometry of the discs the cables cross each joint between (SI units).

    Each field holds 6 pairs, one per joint i (1..6): (the parent link's distal disc, D side;
    the child link's proximal disc, P side). ``offsets``: the disc centre's distance from the
    joint centre along its link's x axis (the nominal ``disc_offset`` d), m; ``radii``: its hole
    circle's radius (the nominal r_d), m; ``clockings``: the rotation of its hole pattern about
    the link's x axis (hole j sits at psi_j + clocking), rad. A calibration identifies them; the
    nominal design is ``DiscGeometry.nominal(params)``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    offsets: tuple[Pair, ...]
    radii: tuple[Pair, ...]
    clockings: tuple[Pair, ...]
    #: radial play of the disc's holes, m (hole radius less cable radius): a cable turned in a
    #: hole hugs the inside of the bend and its path shortens (E_fir); zero in the design
    plays: tuple[Pair, ...] = ((0.0, 0.0),) * N_JOINTS
    #: each hole's own radial (m) and angular (rad) position error on its disc, beyond the
    #: disc's circle and clocking: [joint][D, P side][cable], 6 x 2 x 18; None: none
    hole_radius_errors: tuple[tuple[tuple[Finite, ...], ...], ...] | None = None
    hole_angle_errors: tuple[tuple[tuple[Finite, ...], ...], ...] | None = None

    @model_validator(mode="after")
    def _shapes(self) -> "DiscGeometry":
        for name in ("hole_radius_errors", "hole_angle_errors"):
            value = getattr(self, name)
            if value is not None and np.shape(value) != (N_JOINTS, 2, N_CABLES):
                raise ValueError(f"disc_geometry.{name}: expected {N_JOINTS} x 2 x {N_CABLES} values "
                                 f"([joint][D, P side][cable]); got shape {np.shape(value)}")
        for name in ("offsets", "radii", "clockings", "plays"):
            value = getattr(self, name)
            if len(value) != N_JOINTS:
                raise ValueError(f"disc_geometry.{name}: expected {N_JOINTS} (D side, P side) pairs, one per "
                                 f"joint; got {len(value)}")
        plays = np.asarray(self.plays, dtype=float)
        if plays.min() < 0.0:
            i, k = np.unravel_index(int(plays.argmin()), plays.shape)
            raise ValueError(f"disc_geometry.plays[{i}][{k}] (joint {i + 1}, {'DP'[k]} side) must not be negative, "
                             f"m; got {plays[i, k]!r}")
        for name in ("offsets", "radii"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.min() <= 0.0:
                i, k = np.unravel_index(int(a.argmin()), a.shape)
                raise ValueError(f"disc_geometry.{name}[{i}][{k}] (joint {i + 1}, {'DP'[k]} side) must be positive, "
                                 f"m; got {a[i, k]!r}")
        return self

    @classmethod
    def nominal(cls, params: "RobotParams") -> "DiscGeometry":
        """The design: every disc at ``disc_offset``, its holes on ``hole_circle_radius``, unclocked."""
        d, r = params.disc_offset, params.hole_circle_radius
        return cls(offsets=((d, d),) * N_JOINTS, radii=((r, r),) * N_JOINTS, clockings=((0.0, 0.0),) * N_JOINTS)

    def holes(self) -> tuple[np.ndarray, np.ndarray]:
        """Hole positions relative to each joint centre: (a, b), each (6, 18, 3) m; a: on the D-side
        disc in the parent link's frame, b: on the P-side disc in the child link's frame."""
        errors = [None if getattr(self, n) is None else np.asarray(getattr(self, n), dtype=float)
                  for n in ("hole_radius_errors", "hole_angle_errors")]
        return disc_holes(*(np.asarray(getattr(self, n), dtype=float) for n in ("offsets", "radii", "clockings")),
                          *errors)


def disc_holes(offsets: np.ndarray, radii: np.ndarray, clockings: np.ndarray, radius_errors: np.ndarray | None = None,
               angle_errors: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The holes (a, b), each (6, 18, 3) m, of discs with ``offsets``, ``radii`` (m) and
    ``clockings`` (rad), each (6, 2) [joint, (D side, P side)], and each hole's own errors
    (6, 2, 18) m / rad: see :meth:`DiscGeometry.holes`."""
    out = []
    for k, sign in ((0, -1.0), (1, 1.0)):
        psi = HOLE_ANGLES[None, :] + clockings[:, k, None]                    # (6, 18)
        rad = np.broadcast_to(radii[:, k, None], (N_JOINTS, N_CABLES))
        if angle_errors is not None:
            psi = psi + angle_errors[:, k, :]
        if radius_errors is not None:
            rad = rad + radius_errors[:, k, :]
        pts = np.empty((N_JOINTS, N_CABLES, 3))
        pts[..., 0] = sign * offsets[:, k, None]
        pts[..., 1] = rad * np.cos(psi)
        pts[..., 2] = rad * np.sin(psi)
        out.append(pts)
    return out[0], out[1]


class CableCalibration(BaseModel):
    """The cables as built (SI units), 18 values each, C1 first: ``axial_stiffness`` EA, N (the
    nominal ``cable_axial_stiffness`` for all); ``zero_offsets``, m: each cable's free length with
    its motor at zero, less the model's (an encoder-zero error; the open-loop command hauls it in)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    axial_stiffness: tuple[Positive, ...]
    zero_offsets: tuple[Finite, ...]

    @model_validator(mode="after")
    def _shapes(self) -> "CableCalibration":
        for name in ("axial_stiffness", "zero_offsets"):
            if len(getattr(self, name)) != N_CABLES:
                raise ValueError(f"cable_calibration.{name}: expected {N_CABLES} values (C1..C18), "
                                 f"got {len(getattr(self, name))}")
        return self


class SensorCalibration(BaseModel):
    """What the angle sensors and force transducers read wrong, as a calibration found it: a
    sensor reads ``(1 + scale) x + offset`` for the true ``x``; the loop inverts it. Angles:
    ``angle_offsets`` rad and ``angle_scales`` (relative), 6 (alpha, beta) pairs; forces:
    ``force_offsets`` N and ``force_gains`` (relative), 18 values, C1 first."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    angle_offsets: tuple[Pair, ...] = ((0.0, 0.0),) * N_JOINTS
    angle_scales: tuple[Pair, ...] = ((0.0, 0.0),) * N_JOINTS
    force_offsets: tuple[Finite, ...] = (0.0,) * N_CABLES
    force_gains: tuple[Finite, ...] = (0.0,) * N_CABLES

    @model_validator(mode="after")
    def _shapes(self) -> "SensorCalibration":
        for name, n, what in (("angle_offsets", N_JOINTS, "(alpha, beta) pairs"),
                              ("angle_scales", N_JOINTS, "(alpha, beta) pairs"),
                              ("force_offsets", N_CABLES, "values (C1..C18)"),
                              ("force_gains", N_CABLES, "values (C1..C18)")):
            if len(getattr(self, name)) != n:
                raise ValueError(f"sensor_calibration.{name}: expected {n} {what}, got {len(getattr(self, name))}")
        gains = np.concatenate([np.ravel(self.angle_scales), np.ravel(self.force_gains)])
        if gains.min() <= -0.5:
            raise ValueError(f"sensor_calibration: a scale or gain error of {gains.min():g} (below -50 %) is "
                             f"not a calibration error")
        return self

    @property
    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(angle offsets (6, 2), 1 + scales (6, 2), force offsets (18,), 1 + gains (18,)), built
        once per object (a loop inverts them on every read)."""
        return _sensor_arrays(self)

    def true_angles(self, sensed: np.ndarray) -> np.ndarray:
        """The angles (6, 2) rad the sensors' readings ``sensed`` (6, 2) rad stand for."""
        offsets, scales, _, _ = self._arrays
        return (np.asarray(sensed) - offsets) / scales

    def true_forces(self, sensed: np.ndarray) -> np.ndarray:
        """The tensions (18,) N the transducers' readings ``sensed`` (18,) N stand for."""
        _, _, offsets, gains = self._arrays
        return (np.asarray(sensed) - offsets) / gains

    def sensed_angles(self, true: np.ndarray) -> np.ndarray:
        """What the angle sensors read (6, 2) rad for the true angles ``true`` (6, 2) rad: the
        inverse of :meth:`true_angles` (a calibrated loop's angles back to raw readings)."""
        offsets, scales, _, _ = self._arrays
        return np.asarray(true) * scales + offsets

    def sensed_forces(self, true: np.ndarray) -> np.ndarray:
        """What the transducers read (18,) N for the true tensions ``true`` (18,) N."""
        _, _, offsets, gains = self._arrays
        return np.asarray(true) * gains + offsets


class Payload(BaseModel):
    """A load carried at the tip, as the operator declares it (the controller's inverse dynamics
    adds it to Link_6): ``mass`` kg; ``com`` m, its centre of mass in Link_6's frame (None: at the
    tip O_m7); ``inertia`` kg m^2 about that centre, in Link_6's axes (zero: a point mass)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mass: Positive
    com: Vec3 | None = None
    inertia: Mat3 = ((0.0, 0.0, 0.0),) * 3

    @model_validator(mode="after")
    def _inertia_physical(self) -> "Payload":
        inertia = np.asarray(self.inertia, dtype=float)
        if not np.allclose(inertia, inertia.T, rtol=1e-9, atol=1e-15):
            raise ValueError("payload.inertia must be a symmetric 3x3 matrix")
        eig = np.linalg.eigvalsh(inertia)
        if eig.min() < -1e-15 or eig[0] + eig[1] < eig[2] * (1.0 - 1e-9) - 1e-15:
            raise ValueError(f"payload.inertia: principal moments {eig.tolist()} are not those of a real body "
                             f"(each >= 0, and any two at least the third)")
        return self


def body_with_payload(body: BodyInertia, payload: Payload, tip: np.ndarray) -> BodyInertia:
    """``body`` (Link_6) and the ``payload`` as one rigid body: the masses added, the centre of
    mass their mean, the inertias moved to it (parallel axes); ``tip`` (3,) m, O_m7 in the body's
    frame, where a payload without ``com`` sits."""
    m1, m2 = body.mass, payload.mass
    c1 = body.com_array
    c2 = np.asarray(tip if payload.com is None else payload.com, dtype=float)
    c = (m1 * c1 + m2 * c2) / (m1 + m2)

    def moved(inertia: np.ndarray, mass: float, r: np.ndarray) -> np.ndarray:
        return inertia + mass * (float(r @ r) * np.eye(3) - np.outer(r, r))

    inertia = moved(body.inertia_array, m1, c1 - c) + moved(np.asarray(payload.inertia, dtype=float), m2, c2 - c)
    return BodyInertia(mass=m1 + m2, com=tuple(c.tolist()), inertia=tuple(map(tuple, inertia.tolist())))


class CalibrationRecord(BaseModel):
    """Where a calibrated model came from and how well it fits its data: ``source`` (the
    recordings or the simulated robot it was identified from), ``created`` (ISO 8601, UTC), the
    ``poses`` held, the residual RMS of motor position (m) with the nominal model and with the
    calibrated one, per cable (18, C1 first) too, and how many parameters were identified, only
    weakly determined, or left at nominal."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    source: str
    created: str
    poses: int = Field(ge=1)
    residual_rms_nominal: NonNegative
    residual_rms: NonNegative
    cable_residual_rms: tuple[NonNegative, ...]
    identified: int = Field(ge=0)
    weakly_determined: int = Field(ge=0)
    not_identified: int = Field(ge=0)

    @model_validator(mode="after")
    def _shapes(self) -> "CalibrationRecord":
        if len(self.cable_residual_rms) != N_CABLES:
            raise ValueError(f"calibration_record.cable_residual_rms: expected {N_CABLES} values (C1..C18), "
                             f"got {len(self.cable_residual_rms)}")
        return self


@per_params
def _sensor_arrays(cal: SensorCalibration) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (np.asarray(cal.angle_offsets, dtype=float), 1.0 + np.asarray(cal.angle_scales, dtype=float),
            np.asarray(cal.force_offsets, dtype=float), 1.0 + np.asarray(cal.force_gains, dtype=float))


class RobotParams(BaseModel):
    """Nominal parameters of the cable-driven snake-like robot (SI units).

    Field names follow the paper: ``link_lengths`` l_0..l_6 (m), ``disc_offset`` d (m, joint
    centre to each adjacent disc centre), ``hole_circle_radius`` r_d (m),
    ``friction_coefficient`` mu (capstan friction at the holes), ``pretension`` T_pre (N,
    the smallest driving tension of each joint), ``max_tension`` T_max (N).
    ``joint_limits`` holds (lower, upper) in rad for the 12 joint angles in the order
    alpha_1, beta_1, ..., alpha_6, beta_6.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    link_lengths: tuple[Positive, Positive, Positive, Positive, Positive, Positive, Positive] = (
        (_LINK_LENGTH,) * N_LINKS)
    disc_offset: Positive = 0.012
    hole_circle_radius: Positive = 0.019
    disc_radius: Positive = _DISC_RADIUS
    friction_coefficient: NonNegative = 0.14
    pretension: Positive = 10.0
    max_tension: Positive = 200.0
    joint_limits: tuple[tuple[Finite, Finite], ...] = ((-0.60, 0.60),) * N_ANGLES
    links: tuple[BodyInertia, ...] = Field(default_factory=_default_links)
    rings: tuple[BodyInertia, ...] = Field(default_factory=_default_rings)
    cable_diameter: Positive = 0.0008
    cable_axial_stiffness: Positive = 4.0e4  # EA, N (7x7 steel wire rope, 0.8 mm)
    cable_base_length: Positive = 0.35  # m, motor to the proximal end of Link_0
    table_travel: tuple[Finite, Finite] = (0.0, 0.60)  # m, sliding-table position range
    table_mass: Positive = 4.0  # kg, base box and carriage
    table_max_speed: Positive = 0.05  # m/s
    #: the as-built discs (a calibration's estimate); None: the nominal design (disc_offset,
    #: hole_circle_radius, no clocking) everywhere
    disc_geometry: DiscGeometry | None = None
    #: the cables as built (per-cable EA, encoder zeros); None: nominal
    cable_calibration: CableCalibration | None = None
    #: the angle sensors' and transducers' calibration errors; None: read as exact
    sensor_calibration: SensorCalibration | None = None
    #: where the calibrated parts came from (``csr calibrate``); None: not calibrated here
    calibration_record: CalibrationRecord | None = None
    #: the load the operator declares at the tip (the inverse dynamics carries it); None: none
    payload: Payload | None = None

    @model_validator(mode="after")
    def _geometry_consistent(self) -> "RobotParams":
        d, r_d, R = self.disc_offset, self.hole_circle_radius, self.disc_radius
        if len(self.links) != N_LINKS:
            raise ValueError(f"links: expected {N_LINKS} bodies (Link_0..Link_6), got {len(self.links)}")
        if len(self.rings) != N_JOINTS:
            raise ValueError(f"rings: expected {N_JOINTS} bodies (HR_1..HR_6), got {len(self.rings)}")
        if len(self.joint_limits) != N_ANGLES:
            raise ValueError(f"joint_limits: expected {N_ANGLES} (lower, upper) pairs, got {len(self.joint_limits)}")
        if r_d + 0.5 * self.cable_diameter >= R:
            raise ValueError(
                f"hole_circle_radius: holes at r_d = {r_d} m with a {self.cable_diameter} m cable "
                f"do not fit inside discs of radius {R} m")
        if r_d <= 2.0 * self.cable_diameter:
            raise ValueError(f"hole_circle_radius: r_d = {r_d} m is too small for {N_CABLES} holes")
        for i, length in enumerate(self.link_lengths):
            need = d if i in (0, N_LINKS - 1) else 2.0 * d
            if length <= need:
                raise ValueError(
                    f"link_lengths[{i}]: Link_{i} of {length} m cannot hold its discs "
                    f"{d} m from the joint centre (needs more than {need} m)")
        # Discs of radius R at distance d from the joint centre touch at a tilt of 2 atan(d/R).
        max_tilt = 2.0 * math.atan(d / R)
        for k, (lo, hi) in enumerate(self.joint_limits):
            name = f"{'alpha' if k % 2 == 0 else 'beta'}_{k // 2 + 1}"
            if not lo < hi:
                raise ValueError(f"joint_limits[{k}] ({name}): lower {lo} must be below upper {hi}")
            if max(abs(lo), abs(hi)) >= 0.5 * math.pi:
                raise ValueError(f"joint_limits[{k}] ({name}): |limit| must be below pi/2 rad")
        lim = self.joint_limit_array()
        worst = np.arccos(np.cos(np.abs(lim).max(axis=2)[:, 0]) * np.cos(np.abs(lim).max(axis=2)[:, 1]))
        if worst.max() >= max_tilt:
            j = int(worst.argmax()) + 1
            raise ValueError(
                f"joint_limits: joint {j} may tilt {math.degrees(worst.max()):.1f} deg, but its discs "
                f"(radius {R} m, {d} m from the centre) collide at {math.degrees(max_tilt):.1f} deg")
        if self.disc_geometry is not None:
            radii = np.asarray(self.disc_geometry.radii)
            if radii.max() + 0.5 * self.cable_diameter >= R:
                i, k = np.unravel_index(int(radii.argmax()), radii.shape)
                raise ValueError(f"disc_geometry.radii[{i}][{k}]: holes at {radii[i, k]} m do not fit inside discs "
                                 f"of radius {R} m")
        lo_t, hi_t = self.table_travel
        if not lo_t < hi_t:
            raise ValueError(f"table_travel: lower {lo_t} must be below upper {hi_t}")
        if not self.pretension < self.max_tension:
            raise ValueError(f"pretension {self.pretension} N must be below max_tension {self.max_tension} N")
        return self

    # ------------------------------------------------------------------ derived arrays
    def axial_stiffness_array(self) -> np.ndarray:
        """EA (18,) N of each cable: as built when calibrated, else the nominal one for all."""
        if self.cable_calibration is not None:
            return np.asarray(self.cable_calibration.axial_stiffness, dtype=float)
        return np.full(N_CABLES, float(self.cable_axial_stiffness))

    def zero_offset_array(self) -> np.ndarray:
        """Encoder-zero errors (18,) m of the cables (zero when not calibrated)."""
        if self.cable_calibration is not None:
            return np.asarray(self.cable_calibration.zero_offsets, dtype=float)
        return np.zeros(N_CABLES)

    def link_length_array(self) -> np.ndarray:
        """l_0..l_6, shape (7,), m."""
        return np.asarray(self.link_lengths, dtype=float)

    def joint_limit_array(self) -> np.ndarray:
        """Joint limits, shape (6, 2, 2): [joint, (alpha, beta), (lower, upper)], rad."""
        return np.asarray(self.joint_limits, dtype=float).reshape(N_JOINTS, 2, 2)

    # ------------------------------------------------------------------ TOML
    @classmethod
    def from_toml(cls, path: str | Path) -> "RobotParams":
        """Load parameters from a TOML file; absent fields take their defaults. A file that cannot
        be read or parsed, or whose values are invalid, raises ValueError naming the file (and
        the field)."""
        try:
            with open(path, "rb") as f:
                data = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ValueError(f"robot parameters {path}: {exc}") from None
        try:
            return cls.model_validate(data.get("robot", data))
        except ValidationError as exc:
            raise ValueError(f"robot parameters {path}: {exc}") from None

    def tip_link(self) -> BodyInertia:
        """Link_6's inertial data with the declared payload on it (:func:`body_with_payload`)."""
        if self.payload is None:
            return self.links[-1]
        return body_with_payload(self.links[-1], self.payload, np.array([self.link_lengths[-1], 0.0, 0.0]))

    def describe(self) -> str:
        """In a few words, which model this is: ``nominal``, or ``as built (...)`` naming the
        calibrated parts; and the declared payload, if any."""
        parts = [name for name, present in (("disc geometry", self.disc_geometry is not None),
                                             ("cables", self.cable_calibration is not None),
                                             ("sensors", self.sensor_calibration is not None)) if present]
        name = "nominal" if not parts else f"as built ({', '.join(parts)})"
        return name if self.payload is None else f"{name}, payload {self.payload.mass:g} kg"

    def to_toml(self, path: str | Path | None = None) -> str:
        """The parameters as TOML text (under a ``[robot]`` table); write it if ``path``."""
        text = tomli_w.dumps({"robot": self.model_dump(mode="json", exclude_none=True)})
        if path is not None:
            Path(path).write_text(text)
        return text


def cable_joint(j: int) -> int:
    """Joint (1..6) whose link the cable C_(j+1) ends on, for a 0-based cable index j."""
    return j % N_JOINTS + 1


#: For each 0-based cable index, the 1-based joint it drives: 1..6, 1..6, 1..6.
CABLE_JOINT = np.array([cable_joint(j) for j in range(N_CABLES)])
#: 0-based indices of the three cables that drive joint i, row i-1: (i-1, i+5, i+11).
JOINT_CABLES = np.array([[i, i + 6, i + 12] for i in range(N_JOINTS)])
#: Hole angle psi_j of eq 3 for each 0-based cable index, rad.
HOLE_ANGLES = np.arange(N_CABLES) * (2.0 * np.pi / N_CABLES)
ANGLE_NAMES = tuple(f"{n}_{i}" for i in range(1, N_JOINTS + 1) for n in ("alpha", "beta"))
