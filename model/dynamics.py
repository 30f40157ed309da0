"""Inverse dynamics: the cable tensions that move the arm along (q, qd, qdd) (section 4).

Method (docs/architecture.md has the derivation):

1. Newton-Euler over the 12 moving bodies (hollow rings and links, chain order): angular
   velocities and accelerations, and the accelerations of the joint centres and centres of
   mass, follow analytically from (q, qd, qdd); each body's inertial and gravity wrench
   (eqs 23-26) is summed inward from the tip to give, at every revolute pair, the
   generalised force tau that the cables must supply (the same quantity a rigid-body RNEA
   gives). Gravity is -Z.
2. The cables supply ``-sum_j T_ij ds_ij/dq_i`` at joint i, T_ij the tension of cable j in the
   gap of joint i. Along a cable, the tension changes across each pass through a link by the
   capstan factor exp(+-mu theta) of eqs 18-20 (theta the turning angles at the pass's two
   holes); the sign is + on the proximal side when the cable slides towards the base.
3. Inward recursion over the joints, distal first: the cables that pass joint i are known
   from the joints beyond it; the three cables fixed on Link_i are the unknowns of two
   equations. Their solution is a line T_p + lambda n (n the null vector); the pretension rule
   picks lambda so that the smallest of the three equals T_pre. If n is not all positive, no
   lambda keeps all three at or above T_pre: the joint is reported as not holdable.
4. The joint reaction forces follow from the same cut: at each revolute pair, the wrench the
   proximal side applies to everything distal of it.

On an as-built robot (``params.disc_geometry``) the hole distances and their gradients, hence
the moment arms of step 2, are the as-built discs'; the capstan turning angles of step 2 keep
the nominal disc offset and hole circle (sub-millimetre errors change exp(mu theta) by a part in
10^4).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model import _dynamics_kernel
from model._per_params import per_params
from model.kinematics import KinematicsError, _coefficients, check_angles
from model.params import GRAVITY, N_CABLES, N_JOINTS, RobotParams

#: Sliding speed (m/s) below which the capstan direction is smoothed (tanh(v / eps)).
DEFAULT_SLIDE_EPS = 1e-4


class TensionLimitError(ValueError):
    """The motion needs a tension outside [T_pre, T_max], or a joint cannot be held."""

    def __init__(self, message: str, result: "InverseDynamicsResult"):
        super().__init__(message)
        self.result = result


@dataclass(frozen=True)
class InverseDynamicsResult:
    """Cable tensions and joint loads for one configuration; read ``feasible`` before use.

    tensions          (18,)      N, on the motor side (what the force transducers read)
    anchor_tensions   (18,)      N, in each cable's last gap, at its anchor on Link_t
    segment_tensions  (6, 18)    N, in the gap of joint i (0 where cable j does not run)
    joint_forces      (12,)      generalised forces tau the cables supply (N m), q order
    reaction_forces   (6, 2, 3)  N, on the distal side at joint i's pitch (0) / yaw (1) pair
    reaction_moments  (6, 2, 3)  N m, same, about the joint centre O_mi
    overloaded        (18,)      bool, a tension of the cable above T_max somewhere
    unholdable_joints tuple      1-based joints whose three cables cannot all stay >= T_pre
    """

    tensions: np.ndarray
    anchor_tensions: np.ndarray
    segment_tensions: np.ndarray
    joint_forces: np.ndarray
    reaction_forces: np.ndarray
    reaction_moments: np.ndarray
    overloaded: np.ndarray
    unholdable_joints: tuple[int, ...]
    problems: list[str] = field(default_factory=list)

    @property
    def feasible(self) -> bool:
        """True when every tension is within [T_pre, T_max] and every joint is holdable."""
        return not self.problems

    def raise_if_infeasible(self) -> "InverseDynamicsResult":
        if self.problems:
            raise TensionLimitError("; ".join(self.problems), self)
        return self


@per_params
def _param_arrays(params: RobotParams) -> dict:
    """The parameters as kernel arrays, cached per params object (hashing one is slow)."""
    links, rings = params.links[1:-1] + (params.tip_link(),), params.rings     # the payload on Link_6
    k0, g = _coefficients(params)             # the discs' hole distances (as built, when calibrated)
    return dict(
        lengths=params.link_length_array(),
        link_mass=np.array([b.mass for b in links]),
        link_com=np.array([b.com for b in links], dtype=float),
        link_inertia=np.array([b.inertia for b in links], dtype=float),
        ring_mass=np.array([b.mass for b in rings]),
        ring_com=np.array([b.com for b in rings], dtype=float),
        ring_inertia=np.array([b.inertia for b in rings], dtype=float),
        k0=k0, g=g,
    )


def _vector(value, shape: tuple[int, ...], name: str, unit: str) -> np.ndarray:
    a = np.ascontiguousarray(value, dtype=float)
    if a.shape != shape:
        raise KinematicsError(f"{name} must have shape {shape} in {unit}; got shape {a.shape}")
    if not np.isfinite(a.sum()) and not np.all(np.isfinite(a)):   # one reduction in the common case
        raise KinematicsError(f"{name} contains a non-finite value")
    return a


def inverse_dynamics(angles, rates, accels, params: RobotParams, tip_wrench=None,
                     cable_velocities=None, *, slide_eps: float = DEFAULT_SLIDE_EPS,
                     friction: bool = True, strict: bool = False) -> InverseDynamicsResult:
    """Cable tensions for joint angles, rates and accelerations, each (6, 2) (rad, rad/s, rad/s^2).

    ``tip_wrench`` (6,): force (N) and moment (N m, about the tip O_m7) that the environment
    applies to the tip, global frame. ``cable_velocities`` (18,) m/s: haul-in speed of each
    cable (positive towards the base); when given, its sign sets the capstan direction at
    every hole of that cable, otherwise the sliding at each hole follows from the joint rates
    (a cable at rest relative to a hole has no friction there). ``friction=False`` sets
    mu = 0. With ``strict`` an infeasible result raises :class:`TensionLimitError`.
    """
    q = np.ascontiguousarray(check_angles(angles))
    if q.shape != (N_JOINTS, 2):
        raise KinematicsError(f"angles must have shape (6, 2) for inverse dynamics; got {q.shape}")
    qd = _vector(rates, (N_JOINTS, 2), "rates", "rad/s")
    qdd = _vector(accels, (N_JOINTS, 2), "accels", "rad/s^2")
    wrench = np.zeros(6) if tip_wrench is None else _vector(tip_wrench, (6,), "tip_wrench", "N and N m")
    use_vel = cable_velocities is not None
    cable_vel = _vector(cable_velocities, (N_CABLES,), "cable_velocities", "m/s") if use_vel else np.zeros(N_CABLES)
    if not slide_eps > 0.0:
        raise KinematicsError(f"slide_eps must be positive; got {slide_eps}")
    p = _param_arrays(params)
    tau = np.empty(2 * N_JOINTS)
    seg = np.empty((N_JOINTS, N_CABLES))
    motor = np.empty(N_CABLES)
    anchor = np.empty(N_CABLES)
    react_f = np.empty((N_JOINTS, 2, 3))
    react_m = np.empty((N_JOINTS, 2, 3))
    holdable = np.empty(N_JOINTS, dtype=np.bool_)
    mu = params.friction_coefficient if friction else 0.0
    _dynamics_kernel.solve(q, qd, qdd, p["lengths"], p["link_mass"], p["link_com"], p["link_inertia"],
                           p["ring_mass"], p["ring_com"], p["ring_inertia"], params.disc_offset,
                           params.hole_circle_radius, mu, GRAVITY, p["k0"], p["g"], wrench, cable_vel,
                           use_vel, slide_eps, params.pretension, tau, seg, motor, anchor, react_f, react_m,
                           holdable)
    peak = np.maximum(seg.max(axis=0), motor)
    overloaded = peak > params.max_tension
    unholdable: tuple[int, ...] = ()
    problems: list[str] = []
    if not holdable.all() or overloaded.any():          # the common case costs nothing more
        unholdable = tuple(int(i) + 1 for i in np.flatnonzero(~holdable))
        problems = [f"cable C{j + 1} needs {peak[j]:.1f} N, above T_max = {params.max_tension:g} N"
                    for j in np.flatnonzero(overloaded)]
        problems += [f"joint {i}: its three cables cannot hold it with all of them at or above "
                     f"T_pre = {params.pretension:g} N" for i in unholdable]
    result = InverseDynamicsResult(motor, anchor, seg, tau, react_f, react_m, overloaded, unholdable, problems)
    if strict:
        result.raise_if_infeasible()
    return result


def static_tensions(angles, params: RobotParams, **kwargs) -> InverseDynamicsResult:
    """Tensions holding the arm at rest at ``angles`` (6, 2) against gravity."""
    zeros = np.zeros((N_JOINTS, 2))
    return inverse_dynamics(angles, zeros, zeros, params, **kwargs)
