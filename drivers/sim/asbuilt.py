"""The as-built robot: the nominal design plus seeded manufacturing errors.

The plant never uses the nominal geometry directly. :func:`build_asbuilt` draws, from the
config's seed, the offsets of the link lengths, disc positions, hole angles and radii, masses,
cable stiffnesses, hole diameters and encoder zeros, and returns them with the MJCF of the
perturbed arm (``model.export.to_mjcf`` with overridden hole sites). Every random stream is
keyed by name, so adding a knob never reshuffles the others: the same seed gives the same robot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.export import hole_site_positions, to_mjcf
from model.params import CABLE_JOINT, HOLE_ANGLES, N_CABLES, N_JOINTS, N_LINKS, RobotParams

from drivers.sim.config import SimConfig

# Fixed ids of the random streams (never renumber: that would change every seeded robot).
_STREAMS = {"link_length": 1, "disc_offset": 2, "hole_angle": 3, "hole_radius": 4, "disc_circle": 5,
            "disc_clocking": 6, "mass": 7, "axial_stiffness": 8, "hole_diameter": 9, "zero_offset": 10,
            "force_offset": 11, "sensor_noise": 12, "angle_offset": 13, "angle_scale": 14, "force_gain": 15}


def rng_for(seed: int, stream: str) -> np.random.Generator:
    """The seeded generator of one named random stream."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, _STREAMS[stream]])


@dataclass(frozen=True)
class AsBuilt:
    """One seeded as-built robot.

    params            RobotParams with the as-built link lengths and masses, and the load's payload
    p_sites           (7, 18, 3) hole P_ij in Link_i's frame, m
    d_sites           (6, 18, 3) hole D_(i+1)j in Link_i's frame, m
    axial_stiffness   (18,) EA of each cable, N
    radial_play_d     (6, 18) radial play of hole D_ij (gap i+1), m (E_fir)
    radial_play_p     (6, 18) radial play of hole P_ij on Link_(i+1), m (E_fir)
    zero_offsets      (18,) encoder-zero error: free length at L_s = 0 minus the taut length, m
    joint_axial_stiffness (6,) N/m per joint-to-disc distance, inf = rigid (E_sec)
    disc_circle, disc_clocking  (13,) each disc's hole-circle radius error (m) and clocking (rad);
                      the 13 discs: the proximal disc of Link_0..6, then the distal of Link_0..5
    hole_radius_errors, hole_angle_errors  (13, 18) each hole's own radius (m) and angle (rad) error
    """

    params: RobotParams
    p_sites: np.ndarray
    d_sites: np.ndarray
    axial_stiffness: np.ndarray
    radial_play_d: np.ndarray
    radial_play_p: np.ndarray
    zero_offsets: np.ndarray
    joint_axial_stiffness: np.ndarray
    disc_circle: np.ndarray
    disc_clocking: np.ndarray
    hole_radius_errors: np.ndarray
    hole_angle_errors: np.ndarray

    def mjcf(self, config: SimConfig) -> str:
        """MJCF of the as-built arm, with per-gap tendons and the sliding table."""
        return to_mjcf(self.params, name="csr_asbuilt", table=True, segments=True,
                       timestep=config.physics.timestep, joint_damping=config.physics.joint_damping,
                       joint_frictionloss=config.physics.joint_frictionloss,
                       hole_sites=(self.p_sites, self.d_sites), payload_body=True)


def _scaled(body, factor: float):
    return body.model_copy(update={"mass": body.mass * factor,
                                   "inertia": tuple(tuple(float(x) * factor for x in row) for row in body.inertia)})


def _disc_holes(rng_angle, rng_radius, rng_circle, rng_clock, tol, r_nominal: float, n_discs: int):
    """Hole (y, z) positions of ``n_discs`` discs with perturbed pattern, shape (n, 18, 2), and the
    draws: each disc's circle and clocking error (n,), each hole's angle and radius error (n, 18)."""
    clock = rng_clock.normal(0.0, 1.0, n_discs) * tol.disc_clocking_sigma
    circle = rng_circle.normal(0.0, 1.0, n_discs) * tol.disc_circle_sigma
    dpsi = rng_angle.normal(0.0, 1.0, (n_discs, N_CABLES)) * tol.hole_angle_sigma
    dr = rng_radius.normal(0.0, 1.0, (n_discs, N_CABLES)) * tol.hole_radius_sigma
    psi = HOLE_ANGLES[None, :] + clock[:, None] + dpsi
    r = r_nominal + circle[:, None] + dr
    return np.stack([r * np.cos(psi), r * np.sin(psi)], axis=-1), (circle, clock, dpsi, dr)


def build_asbuilt(config: SimConfig) -> AsBuilt:
    """Draw the as-built robot of ``config`` (its seed and tolerance knobs)."""
    nominal, tol, seed = config.robot, config.tolerances, config.seed
    lengths = nominal.link_length_array() + rng_for(seed, "link_length").normal(0.0, 1.0, N_LINKS) * tol.link_length_sigma
    mass = 1.0 + rng_for(seed, "mass").normal(0.0, 1.0, N_LINKS + N_JOINTS) * tol.mass_sigma
    mass = np.clip(mass, 0.5, 1.5)
    links = tuple(_scaled(b, float(f)) for b, f in zip(nominal.links, mass[:N_LINKS]))
    rings = tuple(_scaled(b, float(f)) for b, f in zip(nominal.rings, mass[N_LINKS:]))
    params = RobotParams.model_validate(
        nominal.model_copy(update={"link_lengths": tuple(float(x) for x in lengths), "links": links,
                                   "rings": rings, "payload": config.load.payload}).model_dump())
    p_sites, d_sites = hole_site_positions(params)
    p_sites, d_sites = p_sites.copy(), d_sites.copy()
    # 13 discs: the proximal disc of Link_0..Link_6 (P holes), then the distal discs of Link_0..Link_5.
    yz, (circle, clock, dpsi, dr) = _disc_holes(
        rng_for(seed, "hole_angle"), rng_for(seed, "hole_radius"), rng_for(seed, "disc_circle"),
        rng_for(seed, "disc_clocking"), tol, nominal.hole_circle_radius, N_LINKS + N_JOINTS)
    dx = rng_for(seed, "disc_offset").normal(0.0, 1.0, N_LINKS + N_JOINTS) * tol.disc_offset_sigma
    p_sites[:, :, 1:] = yz[:N_LINKS]
    d_sites[:, :, 1:] = yz[N_LINKS:]
    p_sites[1:, :, 0] += dx[1:N_LINKS, None]       # Link_0's proximal disc is the base plate: no gap
    d_sites[:, :, 0] -= dx[N_LINKS:, None]          # positive offset = disc further from its joint
    cab = config.cables
    ea = nominal.cable_axial_stiffness * (1.0 + cab.axial_stiffness_error) * (
        1.0 + rng_for(seed, "axial_stiffness").normal(0.0, 1.0, N_CABLES) * cab.axial_stiffness_sigma)
    holes = cab.hole_diameter + rng_for(seed, "hole_diameter").normal(0.0, 1.0, (2, N_JOINTS, N_CABLES)) * cab.hole_diameter_sigma
    play = np.clip(0.5 * (holes - nominal.cable_diameter), 0.0, None)
    present = np.arange(1, N_JOINTS + 1)[:, None] <= CABLE_JOINT[None, :]
    play = play * present[None]
    zero = rng_for(seed, "zero_offset").normal(0.0, 1.0, N_CABLES) * cab.zero_offset_sigma
    k_ax = np.full(N_JOINTS, np.inf if config.joints.axial_stiffness is None else config.joints.axial_stiffness)
    return AsBuilt(params, p_sites, d_sites, ea, play[0], play[1], zero, k_ax, circle, clock, dr, dpsi)
