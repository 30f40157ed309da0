"""Identification of an as-built robot from data taken at rest: the calibration of issue 15.

The data are static poses, each held with every cable taut (dual loop), averaged: the angle
sensors' readings ``angles`` (N, 6, 2) rad, the transducers' ``forces`` (N, 18) N and the
motors' positions ``motors`` (N, 18) m. At rest a taut cable's motor position is

    L_s = [C_s(q; discs) - C_s(0; discs)] - E_fir(q; play) - T l / EA - z,    q = (q_sensed - o) / (1 + s)

(the path's change from the straight arm, less the cable's stretch, less its encoder-zero
error: :func:`model.control.open_loop_command` inverted). The parameters, 102 in eight groups
(:data:`GROUPS`), are the discs' offsets, hole-circle radii and clockings, each cable's EA and
encoder zero, each angle sensor's offset and scale, and each joint's hole play (the D and P
holes' together: only their sum shortens the path, E_fir); with ``per_hole``, also each
hole's own radial and angular position error (two more groups). :func:`identify` fits them by nonlinear
least squares (``scipy.optimize.least_squares`` with the model's analytic Jacobian,
:meth:`_Model.jacobian`, and a robust loss on the data), each parameter in
units of its typical as-built error and with that error as a prior (a Gaussian around
nominal): a maximum a posteriori estimate, and the standard uncertainty of each from the
Jacobian at the solution.

Not every parameter is separable from this data. The discs' axial offsets are not at all
(another set of offsets fits the same data exactly: :data:`STRUCTURALLY_UNIDENTIFIED`), and a
transducer's gain error is an EA error of its cable (only ``T / EA`` enters; the EA
identified is the effective one); those, and the holes no cable runs through, are left at
nominal. A parameter the data leave uncertain by more than half its typical error is reported
as *weakly determined*: the data fix some combination of it with others, not its own value.
It keeps its MAP value all the same: the prior shrinks it toward nominal as far as the data
allow, and the combination the data fix is kept. Setting such parameters to nominal after the
joint fit undoes what their correlated partners made up for; on simulated per-hole data it made
the calibrated model predict unseen poses 15-80x worse (61 um instead of 4 um of motor
position, ``tests/model/test_calibration.py``). The rank and condition number of the data's
Jacobian are reported too. On data simulated from a perturbed model (80 poses within +-0.4 rad)
the other 84 are all identified, to 3.5 % of their typical errors (median), the errors within
their reported uncertainties (RMS of error / uncertainty 1.0). Known simplifications: joint
compliance and friction are not modelled.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timezone

import numpy as np
from scipy.optimize import least_squares

from model._cable_kernels import cable_lengths_batch, hole_coefficients_from_holes
from model.cables import cable_free_lengths
from model.kinematics import BEND_SMOOTHING, CABLE_IN_JOINT, play_shortening
from model.params import (ANGLE_NAMES, HOLE_ANGLES, N_CABLES, N_JOINTS, CableCalibration, CalibrationRecord,
                          DiscGeometry, RobotParams, SensorCalibration, disc_holes)

#: (name, shape, unit, typical as-built error): the parameters, in the order of the vector
GROUPS = (("disc_offsets", (N_JOINTS, 2), "m", 1e-4),
          ("disc_radii", (N_JOINTS, 2), "m", 4.5e-4),
          ("disc_clockings", (N_JOINTS, 2), "rad", 0.01),
          ("axial_stiffness", (N_CABLES,), "N", 1.2e3),
          ("zero_offsets", (N_CABLES,), "m", 2.5e-5),
          ("angle_offsets", (N_JOINTS, 2), "rad", 5e-4),
          ("angle_scales", (N_JOINTS, 2), "", 2e-3),
          ("hole_plays", (N_JOINTS,), "m", 5e-4),
          ("hole_radii", (N_JOINTS, 2, N_CABLES), "m", 2e-4),
          ("hole_angles", (N_JOINTS, 2, N_CABLES), "rad", 0.01))


def _slices() -> dict[str, slice]:
    """Where each group sits in the parameter vector."""
    out, start = {}, 0
    for name, shape, _, _ in GROUPS:
        size = int(np.prod(shape))
        out[name] = slice(start, start + size)
        start += size
    return out


SLICES = _slices()

#: groups that static cable data cannot determine at all, and why: they stay at nominal
STRUCTURALLY_UNIDENTIFIED = {
    "disc_offsets": ("the cable lengths at rest do not determine a disc's axial offset: another set of "
                     "offsets (a joint's two trading against each other and the cables' zeros) fits the "
                     "same data exactly"),
}

#: a parameter counts as identified when the data leave its standard uncertainty below this
#: share of its typical error (the prior's)
IDENTIFIED_BELOW = 0.5


def parameter_names() -> list[str]:
    """One name per parameter of the vector, e.g. ``disc_radii[joint 3, P]``, ``zero_offsets[C5]``,
    ``angle_scales[beta_2]``."""
    out = []
    for name, shape, _, _ in GROUPS:
        if shape == (N_CABLES,):
            out += [f"{name}[C{j + 1}]" for j in range(N_CABLES)]
        elif shape == (N_JOINTS,):
            out += [f"{name}[joint {i + 1}]" for i in range(N_JOINTS)]
        elif len(shape) == 3:
            out += [f"{name}[joint {i + 1}, {side}, C{j + 1}]" for i in range(N_JOINTS) for side in "DP"
                    for j in range(N_CABLES)]
        elif name.startswith("disc"):
            out += [f"{name}[joint {i + 1}, {side}]" for i in range(N_JOINTS) for side in "DP"]
        else:
            out += [f"{name}[{a}]" for a in ANGLE_NAMES]
    return out


def _sizes() -> np.ndarray:
    return np.concatenate([np.full(int(np.prod(shape)), typical) for _, shape, _, typical in GROUPS])


@dataclass(frozen=True)
class CalibrationData:
    """Static poses at rest: ``angles`` (N, 6, 2) rad as sensed, ``forces`` (N, 18) N as sensed,
    ``motors`` (N, 18) m."""

    angles: np.ndarray
    forces: np.ndarray
    motors: np.ndarray

    def __post_init__(self):
        a, f, m = (np.asarray(getattr(self, k), dtype=float) for k in ("angles", "forces", "motors"))
        n = len(a)
        for name, value, shape in (("angles", a, (n, N_JOINTS, 2)), ("forces", f, (n, N_CABLES)),
                                   ("motors", m, (n, N_CABLES))):
            if value.shape != shape:
                raise ValueError(f"calibration data: {name} must have shape {shape}; got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"calibration data: {name} has a non-finite value")
        if n < 8:
            raise ValueError(f"calibration data: {n} poses are too few (at least 8)")
        object.__setattr__(self, "angles", a)
        object.__setattr__(self, "forces", f)
        object.__setattr__(self, "motors", m)


@dataclass(frozen=True)
class Estimate:
    """One parameter's estimate: ``value`` and ``nominal`` in ``unit``, its standard uncertainty
    ``std`` (None when not identified), why not when it was not (``not_identified``: left at
    nominal), and why its value is uncertain when the data determine it only in combination
    with others (``weakly_determined``)."""

    name: str
    value: float
    nominal: float
    std: float | None
    unit: str
    not_identified: str | None = None
    weakly_determined: str | None = None

    @property
    def identified(self) -> bool:
        """Determined by the data on its own (to better than :data:`IDENTIFIED_BELOW`)."""
        return self.not_identified is None and self.weakly_determined is None


@dataclass(frozen=True)
class Calibration:
    """What :func:`identify` found: the calibrated ``params``, every parameter's :class:`Estimate`,
    the rank and condition number of the (scaled) Jacobian with every parameter free, and the
    residual RMS (m of motor position) of the nominal model and of the calibrated one, overall
    and per cable (18,) m."""

    params: RobotParams
    estimates: list[Estimate]
    rank: int
    condition: float
    residual_rms_nominal: float
    residual_rms: float
    samples: int
    notes: list[str] = field(default_factory=list)
    cable_residual_rms: np.ndarray = field(default_factory=lambda: np.zeros(N_CABLES))

    def recorded(self, source: str) -> RobotParams:
        """The calibrated params with their :class:`~model.params.CalibrationRecord`: where the
        data came from (``source``), now, how well the model fits them, and the counts of the
        parameters identified, weakly determined and not identifiable (the holes no cable runs
        through and the per-hole ones not fitted are not counted)."""
        record = CalibrationRecord(
            source=source, created=datetime.now(timezone.utc).isoformat(timespec="seconds"), poses=self.samples,
            residual_rms_nominal=self.residual_rms_nominal, residual_rms=self.residual_rms,
            cable_residual_rms=[float(v) for v in self.cable_residual_rms],
            identified=sum(e.identified for e in self.estimates), weakly_determined=len(self.weakly_determined),
            not_identified=sum(not e.not_identified.startswith(("not fitted", "no cable runs"))
                               for e in self.not_identified))
        return self.params.model_copy(update={"calibration_record": record})

    @property
    def not_identified(self) -> list[Estimate]:
        """The parameters left at nominal, each with why."""
        return [e for e in self.estimates if e.not_identified is not None]

    @property
    def weakly_determined(self) -> list[Estimate]:
        """The parameters the data fix only in combination with others (MAP values kept)."""
        return [e for e in self.estimates if e.weakly_determined is not None]


class _Model:
    """The motor positions the parameter vector predicts for the data (scaled deviations from
    nominal, :data:`GROUPS` order)."""

    def __init__(self, data: CalibrationData, params: RobotParams):
        self.data = data
        self.params = params
        d, r = params.disc_offset, params.hole_circle_radius
        self.nominal = np.zeros(SLICES["hole_angles"].stop)
        self.nominal[SLICES["disc_offsets"]] = d
        self.nominal[SLICES["disc_radii"]] = r
        self.nominal[SLICES["axial_stiffness"]] = params.cable_axial_stiffness
        self.sizes = _sizes()
        self.free = cable_free_lengths(params)
        self.zero_angles = np.zeros((1, N_JOINTS, 2))

    def values(self, x: np.ndarray) -> np.ndarray:
        return self.nominal + x * self.sizes

    def predict(self, x: np.ndarray) -> np.ndarray:
        grp = _groups(self.values(x))
        ea, zero, play = grp["axial_stiffness"], grp["zero_offsets"], grp["hole_plays"]
        a_off, a_scale = grp["angle_offsets"], grp["angle_scales"]
        k0, g = hole_coefficients_from_holes(*disc_holes(grp["disc_offsets"], grp["disc_radii"], grp["disc_clockings"],
                                                         grp["hole_radii"], grp["hole_angles"]))
        q = np.ascontiguousarray((self.data.angles - a_off) / (1.0 + a_scale))
        c = np.empty((len(q), N_CABLES))
        c0 = np.empty((1, N_CABLES))
        cable_lengths_batch(q, k0, g, c)
        cable_lengths_batch(self.zero_angles, k0, g, c0)
        return c - c0 - play_shortening(q, play) - self.data.forces * self.free / ea - zero

    def jacobian(self, x: np.ndarray, which: np.ndarray) -> np.ndarray:
        """d predict(x).ravel() / d x[which], shape (n * 18, len(which)), in the scaled units.

        Analytic for the geometry (a hole distance s = |Q b - a| moves with its holes a, b by
        (a - Q b) / s and Q^T (Q b - a) / s, a hole with its radius and angle on the disc), the
        EA, the zeros and the hole play; central differences for the 24 angle-sensor parameters
        (they enter through the angles, where the play's smoothing makes it fiddly)."""
        grp = _groups(self.values(x))
        n = len(self.data.angles)
        holes = disc_holes(grp["disc_offsets"], grp["disc_radii"], grp["disc_clockings"], grp["hole_radii"],
                           grp["hole_angles"])                                     # D (6, 18, 3), P (6, 18, 3)
        q = (self.data.angles - grp["angle_offsets"]) / (1.0 + grp["angle_scales"])
        grads = [g - g0 for g, g0 in zip(_hole_gradients(q, *holes), _hole_gradients(self.zero_angles, *holes))]
        present = CABLE_IN_JOINT[None, :, :]
        jac = np.zeros((n, N_CABLES, len(self.nominal)))
        rows = np.arange(N_CABLES)
        for side, (sign, grad) in enumerate(zip((-1.0, 1.0), grads)):            # (n, 6, 18, 3) each
            psi = HOLE_ANGLES[None, :] + grp["disc_clockings"][:, side, None] + grp["hole_angles"][:, side, :]
            rad = grp["disc_radii"][:, side, None] + grp["hole_radii"][:, side, :]
            d_rad = (grad[..., 1] * np.cos(psi) + grad[..., 2] * np.sin(psi)) * present
            d_psi = rad * (grad[..., 2] * np.cos(psi) - grad[..., 1] * np.sin(psi)) * present
            d_off = sign * grad[..., 0] * present
            for i in range(N_JOINTS):
                for name, d in (("disc_radii", d_rad), ("disc_clockings", d_psi), ("disc_offsets", d_off)):
                    jac[:, :, SLICES[name].start + 2 * i + side] = d[:, i, :]
                for name, d in (("hole_radii", d_rad), ("hole_angles", d_psi)):
                    start = SLICES[name].start + (2 * i + side) * N_CABLES
                    jac[:, rows, start + rows] = d[:, i, :]
        ea = grp["axial_stiffness"]
        jac[:, rows, SLICES["axial_stiffness"].start + rows] = self.data.forces * self.free / ea ** 2
        jac[:, rows, SLICES["zero_offsets"].start + rows] = -1.0
        gamma = np.arccos(np.clip(np.cos(q[..., 0]) * np.cos(q[..., 1]), -1.0, 1.0))       # (n, 6)
        smooth = np.sqrt(gamma ** 2 + BEND_SMOOTHING ** 2) - BEND_SMOOTHING
        jac[:, :, SLICES["hole_plays"]] = -2.0 * (np.sin(0.25 * smooth)[:, :, None] * CABLE_IN_JOINT).transpose(0, 2, 1)
        jac = jac.reshape(n * N_CABLES, -1) * self.sizes
        out = jac[:, which]
        sensors = np.flatnonzero(np.isin(which, np.r_[SLICES["angle_offsets"], SLICES["angle_scales"]]))
        for col in sensors:
            step = np.zeros_like(x)
            step[which[col]] = 1e-4                      # of a typical error
            out[:, col] = ((self.predict(x + step) - self.predict(x - step)) / 2e-4).ravel()
        return out


def identify(data: CalibrationData, params: RobotParams | None = None, *, per_hole: bool = False) -> Calibration:
    """Identify the as-built robot from ``data``, starting from ``params`` (nominal by default);
    see the module docstring. ``per_hole``: also each hole's own radial and angular position
    (252 more parameters, for the holes a cable runs through; they need many poses)."""
    params = params or RobotParams()
    model = _Model(data, params)
    names = parameter_names()
    n = len(names)

    group = np.concatenate([[g] * int(np.prod(shape)) for g, shape, _, _ in GROUPS])
    empty = np.zeros(n, dtype=bool)                       # holes no cable runs through: no data on them
    for name in ("hole_radii", "hole_angles"):
        empty[SLICES[name]] = np.repeat(~CABLE_IN_JOINT[:, None, :], 2, axis=1).ravel()
    skipped = np.isin(group, ["hole_radii", "hole_angles"]) & (not per_hole)
    free = np.flatnonzero([g not in STRUCTURALLY_UNIDENTIFIED and not e and not k
                           for g, e, k in zip(group, empty, skipped)])

    def full(x_some, which):                     # the whole (scaled) vector, zero where not fitted
        x = np.zeros(n)
        x[which] = x_some
        return x

    def residuals(x_some, which):
        return (model.predict(full(x_some, which)) - data.motors).ravel()

    rms0 = float(np.sqrt(np.mean(residuals(np.zeros(len(free)), free) ** 2)))
    # 1. the data alone: their noise level, and the Jacobian's rank and condition
    def jacobian(x_some, which):
        return model.jacobian(full(x_some, which), which)

    plain = least_squares(residuals, np.zeros(len(free)), jac=jacobian, method="trf", x_scale=1.0, max_nfev=200,
                          args=(free,))
    noise = max(float(np.sqrt(np.mean(plain.fun ** 2))), 1e-9)
    sv = np.linalg.svd(plain.jac, compute_uv=False)
    rank = int((sv > sv[0] * 1e-9).sum())
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")

    # 2. the data (in units of their noise) with the prior: each parameter ~ N(nominal, its
    #    typical error); a robust loss on the data's rows
    def weighted(x_some, which):
        return np.concatenate([residuals(x_some, which) / noise, x_some])

    def weighted_jacobian(x_some, which):
        return np.vstack([jacobian(x_some, which) / noise, np.eye(len(which))])

    fit = least_squares(weighted, plain.x, jac=weighted_jacobian, method="trf", loss="soft_l1", f_scale=3.0,
                        x_scale=1.0, max_nfev=200, args=(free,))
    std = np.full(n, np.inf)                      # scaled: 1 = as uncertain as before the data
    std[free] = _posterior_std(fit.jac)
    x = np.zeros(n)
    x[free] = fit.x              # the weakly determined keep their MAP values too (see the docstring)
    values = model.values(x)
    sizes = model.sizes
    units = np.concatenate([[unit] * int(np.prod(shape)) for _, shape, unit, _ in GROUPS])
    fitted = np.zeros(n, dtype=bool)
    fitted[free] = True
    estimates = []
    for k in range(n):
        if fitted[k]:
            weak = None if std[k] <= IDENTIFIED_BELOW else (
                f"not separated from the others: the data leave {std[k]:.0%} of its typical error uncertain "
                f"(the estimate is the prior-weighted one; what the data determine is its combination)")
            estimates.append(Estimate(names[k], float(values[k]), float(model.nominal[k]), float(std[k] * sizes[k]),
                                      units[k], weakly_determined=weak))
            continue
        why = ("no cable runs through this hole" if empty[k] else "not fitted (per_hole is off)" if skipped[k]
               else STRUCTURALLY_UNIDENTIFIED[group[k]])
        estimates.append(Estimate(names[k], float(model.nominal[k]), float(model.nominal[k]), None, units[k],
                                  not_identified=why + "; left at nominal"))
    left = residuals(x[free], free).reshape(-1, N_CABLES)
    rms = float(np.sqrt(np.mean(left ** 2)))
    return Calibration(_calibrated(params, values), estimates, rank, condition, rms0, rms, len(data.motors),
                       notes=["transducer gains are not identified: only T / EA enters, the EA found is the "
                              "effective one", "joint compliance and friction are not modelled"],
                       cable_residual_rms=np.sqrt(np.mean(left ** 2, axis=0)))


def _hole_gradients(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ds/da and ds/db, each (n, 6, 18, 3), of the hole distances s = |Q b - a| of poses q
    (n, 6, 2) rad, for the D holes ``a`` (6, 18, 3) (parent frame) and the P holes ``b`` (child
    frame); Q = Ry(alpha) Rz(beta) as in :mod:`model._cable_kernels`."""
    ca, sa, cb, sb = np.cos(q[..., 0]), np.sin(q[..., 0]), np.cos(q[..., 1]), np.sin(q[..., 1])
    zero = np.zeros_like(ca)
    rot = np.stack([np.stack([ca * cb, -ca * sb, sa], -1), np.stack([sb, cb, zero], -1),
                    np.stack([-sa * cb, sa * sb, ca], -1)], -2)                    # (n, 6, 3, 3)
    w = np.einsum("nikl,ijl->nijk", rot, b) - a[None]                               # Q b - a
    s = np.linalg.norm(w, axis=-1, keepdims=True)
    return -w / s, np.einsum("nikl,nijk->nijl", rot, w) / s


def _posterior_std(jac: np.ndarray) -> np.ndarray:
    """Standard uncertainty of each (scaled) parameter from the Jacobian of the normalised data
    and prior rows: sqrt(diag((J^T J)^-1)); the prior's rows keep J^T J invertible."""
    return np.sqrt(np.diag(np.linalg.inv(jac.T @ jac)))


def _groups(v: np.ndarray) -> dict[str, np.ndarray]:
    """The parameter vector ``v`` (SI) as its groups, each in its shape."""
    return {name: v[SLICES[name]].reshape(shape) for name, shape, _, _ in GROUPS}


def _calibrated(params: RobotParams, v: np.ndarray) -> RobotParams:
    """``params`` carrying the estimates ``v`` (:data:`GROUPS` order, SI)."""
    g = _groups(v)
    play = np.maximum(g["hole_plays"], 0.0) / 2.0            # the joint's play, half on each disc
    geometry = DiscGeometry(offsets=g["disc_offsets"].tolist(), radii=g["disc_radii"].tolist(),
                            clockings=g["disc_clockings"].tolist(), plays=np.stack([play, play], axis=1).tolist(),
                            hole_radius_errors=g["hole_radii"].tolist() if g["hole_radii"].any() else None,
                            hole_angle_errors=g["hole_angles"].tolist() if g["hole_angles"].any() else None)
    cables = CableCalibration(axial_stiffness=g["axial_stiffness"].tolist(), zero_offsets=g["zero_offsets"].tolist())
    sensors = SensorCalibration(angle_offsets=g["angle_offsets"].tolist(), angle_scales=g["angle_scales"].tolist())
    return params.model_copy(update={"disc_geometry": geometry, "cable_calibration": cables,
                                     "sensor_calibration": sensors})
