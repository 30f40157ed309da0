"""Robot description export: URDF (for Pinocchio, ROS tools, viewers) and MJCF (MuJoCo).

Both describe the same chain, in the conventions of :mod:`model.kinematics`:
``link_0`` (fixed), then for i = 1..6 a revolute joint ``alpha_i`` about the parent link's y
axis at O_mi into the hollow ring ``ring_i``, and a revolute joint ``beta_i`` about the ring's
z axis into ``link_i``. Every body frame sits at its joint centre O_mi with the axes of its
eigenvectors; ``tip`` is a fixed frame at O_m7. Inertias are about each body's centre of mass
in body axes, as in :class:`model.params.BodyInertia`.

The MJCF adds the 18 cables as spatial tendons ``cable_1``..``cable_18`` through sites at the
hole positions ``P_i_j`` (proximal disc of Link_i) and ``D_i_j`` (distal disc of Link_(i-1)),
numbered as in the paper (1-based cable j). A tendon's length is ``C_sj`` of eq 7 plus the
constant straight runs inside the links. With ``segments=True`` it also has one tendon
``seg_i_j`` per cable and joint gap (the s_ij of eq 4), which a plant needs for friction.
"""

from __future__ import annotations

import numpy as np

from model.params import CABLE_JOINT, HOLE_ANGLES, N_CABLES, N_JOINTS, BodyInertia, DiscGeometry, RobotParams


def _f(x: float) -> str:
    return f"{x:.12g}"


def _vec(v) -> str:
    return " ".join(_f(float(x)) for x in v)


def _body_names() -> list[str]:
    return ["link_0"] + [n for i in range(1, N_JOINTS + 1) for n in (f"ring_{i}", f"link_{i}")]


# ---------------------------------------------------------------------------- URDF
def _urdf_inertial(body: BodyInertia) -> str:
    i = body.inertia_array
    return (f'    <inertial>\n      <origin xyz="{_vec(body.com)}" rpy="0 0 0"/>\n'
            f'      <mass value="{_f(body.mass)}"/>\n'
            f'      <inertia ixx="{_f(i[0, 0])}" ixy="{_f(i[0, 1])}" ixz="{_f(i[0, 2])}" '
            f'iyy="{_f(i[1, 1])}" iyz="{_f(i[1, 2])}" izz="{_f(i[2, 2])}"/>\n    </inertial>\n')


def _urdf_tube_visual(x0: float, x1: float, radius: float) -> str:
    length = x1 - x0
    return (f'    <visual>\n      <origin xyz="{_f(0.5 * (x0 + x1))} 0 0" rpy="0 1.5707963267949 0"/>\n'
            f'      <geometry><cylinder radius="{_f(radius)}" length="{_f(length)}"/></geometry>\n'
            f'    </visual>\n')


def to_urdf(params: RobotParams, name: str = "csr") -> str:
    """URDF text of the arm (fixed ``link_0`` as the root; the sliding table is not included)."""
    lengths = params.link_length_array()
    lim = params.joint_limit_array()
    d, radius = params.disc_offset, 0.8 * params.disc_radius
    out = [f'<?xml version="1.0"?>\n<robot name="{name}">\n']
    out.append('  <link name="link_0">\n' + _urdf_inertial(params.links[0])
               + _urdf_tube_visual(0.0, lengths[0] - d, radius) + '  </link>\n')
    for i in range(1, N_JOINTS + 1):
        parent = f"link_{i - 1}"
        for kind, axis, child, body in (("alpha", "0 1 0", f"ring_{i}", params.rings[i - 1]),
                                        ("beta", "0 0 1", f"link_{i}", params.links[i])):
            lo, hi = lim[i - 1, 0 if kind == "alpha" else 1]
            origin = f"{_f(lengths[i - 1])} 0 0" if kind == "alpha" else "0 0 0"
            out.append(f'  <joint name="{kind}_{i}" type="revolute">\n'
                       f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
                       f'    <origin xyz="{origin}" rpy="0 0 0"/>\n    <axis xyz="{axis}"/>\n'
                       f'    <limit lower="{_f(lo)}" upper="{_f(hi)}" effort="100" velocity="2"/>\n'
                       f'  </joint>\n')
            visual = "" if kind == "alpha" else _urdf_tube_visual(d, lengths[i] - (d if i < N_JOINTS else 0.0), radius)
            out.append(f'  <link name="{child}">\n' + _urdf_inertial(body) + visual + '  </link>\n')
            parent = child
    out.append(f'  <joint name="tip_joint" type="fixed">\n    <parent link="link_{N_JOINTS}"/>\n'
               f'    <child link="tip"/>\n    <origin xyz="{_f(lengths[-1])} 0 0" rpy="0 0 0"/>\n'
               f'  </joint>\n  <link name="tip"/>\n</robot>\n')
    return "".join(out)


# ---------------------------------------------------------------------------- MJCF
def _mjcf_inertial(body: BodyInertia, indent: str) -> str:
    i = body.inertia_array
    full = (i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2])
    return f'{indent}<inertial pos="{_vec(body.com)}" mass="{_f(body.mass)}" fullinertia="{_vec(full)}"/>\n'


def _mjcf_payload(params: RobotParams, indent: str) -> str:
    payload = params.payload
    tip = (float(params.link_lengths[-1]), 0.0, 0.0)
    if payload is None:
        pos, mass, inertia = tip, 1e-6, np.zeros((3, 3))
    else:
        pos = tip if payload.com is None else payload.com
        mass, inertia = payload.mass, np.asarray(payload.inertia, dtype=float)
    inertia = inertia + 1e-12 * np.eye(3)               # MuJoCo wants a body's inertia positive
    full = (inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2])
    return (f'{indent}<body name="payload" pos="{_vec(pos)}">\n'
            f'{indent}  <inertial pos="0 0 0" mass="{_f(mass)}" fullinertia="{_vec(full)}"/>\n{indent}</body>\n')


def hole_site_positions(params: RobotParams) -> tuple[np.ndarray, np.ndarray]:
    """Hole positions in their link's body frame: the robot's ``disc_geometry`` (as built) or the
    nominal design.

    Returns ``(p, d)``: ``p`` (7, 18, 3) holds P_ij on Link_i (i = 0..6) and ``d`` (6, 18, 3)
    holds D_(i+1)j on Link_i (i = 0..5), m. Link_0's P holes are the base plate's (nominal).
    """
    lengths = params.link_length_array()
    r = params.hole_circle_radius
    geometry = params.disc_geometry or DiscGeometry.nominal(params)
    a, b = geometry.holes()                           # joint i's D-side and P-side holes, from O_mi
    p = np.empty((N_JOINTS + 1, N_CABLES, 3))
    p[0] = np.stack([np.zeros(N_CABLES), r * np.cos(HOLE_ANGLES), r * np.sin(HOLE_ANGLES)], -1)
    p[1:] = b                                         # P_ij = O_bi + ..., O_bi = O_mi + d u_ix
    d = a.copy()
    d[:, :, 0] += lengths[:-1, None]                  # D_(i+1)j on Link_i, at O_m(i+1) - d u_ix
    return p, d


def to_mjcf(params: RobotParams, name: str = "csr", *, table: bool = True, segments: bool = False,
            timestep: float = 0.001, joint_damping: float = 0.0, joint_frictionloss: float = 0.0,
            joint_armature: float = 0.0, hole_sites: tuple[np.ndarray, np.ndarray] | None = None,
            payload_body: bool = False) -> str:
    """MJCF text of the arm with its 18 cables as spatial tendons.

    ``table`` adds the sliding table as a slide joint ``table`` along X carrying ``link_0``;
    ``segments`` adds the per-gap tendons ``seg_i_j``. ``hole_sites`` overrides the hole
    positions of :func:`hole_site_positions` (an as-built robot with manufacturing errors).
    Joint damping (N m s/rad), dry friction (N m) and armature (kg m^2) apply to every
    revolute joint. ``payload_body`` welds a body ``payload`` to Link_6 at ``params.payload``'s
    centre of mass (the tip without one; a speck of 1 mg without a payload), where an external
    tip force can act (``xfrc_applied``).
    """
    lengths = params.link_length_array()
    lim = params.joint_limit_array()
    dd, radius = params.disc_offset, 0.8 * params.disc_radius
    p_sites, d_sites = hole_site_positions(params) if hole_sites is None else hole_sites
    out = [f'<mujoco model="{name}">\n  <compiler angle="radian" autolimits="true"/>\n'
           f'  <option timestep="{_f(timestep)}" gravity="0 0 -9.81" integrator="implicitfast"/>\n'
           f'  <default>\n    <geom contype="0" conaffinity="0" group="1"/>\n'
           f'    <site size="0.0008" group="3"/>\n'
           f'    <joint damping="{_f(joint_damping)}" frictionloss="{_f(joint_frictionloss)}" '
           f'armature="{_f(joint_armature)}"/>\n  </default>\n  <worldbody>\n']
    indent = "    "
    if table:
        lo, hi = params.table_travel
        out.append(f'{indent}<body name="table">\n'
                   f'{indent}  <joint name="table" type="slide" axis="1 0 0" range="{_f(lo)} {_f(hi)}" '
                   f'damping="20" frictionloss="0" armature="0"/>\n'
                   f'{indent}  <inertial pos="-0.15 0 0" mass="{_f(params.table_mass)}" diaginertia="0.05 0.05 0.05"/>\n'
                   f'{indent}  <geom type="box" pos="-0.15 0 0" size="0.15 0.1 0.08" rgba="0.4 0.4 0.45 1"/>\n')
        indent += "  "

    def sites(link: int, ind: str) -> str:
        rows = [f'{ind}<site name="P_{link}_{j + 1}" pos="{_vec(p_sites[link, j])}"/>\n' for j in range(N_CABLES)]
        if link < N_JOINTS:
            rows += [f'{ind}<site name="D_{link + 1}_{j + 1}" pos="{_vec(d_sites[link, j])}"/>\n'
                     for j in range(N_CABLES)]
        return "".join(rows)

    out.append(f'{indent}<body name="link_0">\n' + _mjcf_inertial(params.links[0], indent + "  ")
               + f'{indent}  <geom type="cylinder" fromto="0 0 0 {_f(lengths[0] - dd)} 0 0" size="{_f(radius)}"/>\n'
               + sites(0, indent + "  "))
    depth = 1
    for i in range(1, N_JOINTS + 1):
        ind = indent + "  " * depth
        (lo_a, hi_a), (lo_b, hi_b) = lim[i - 1]
        out.append(f'{ind}<body name="ring_{i}" pos="{_f(lengths[i - 1])} 0 0">\n'
                   f'{ind}  <joint name="alpha_{i}" type="hinge" axis="0 1 0" range="{_f(lo_a)} {_f(hi_a)}"/>\n'
                   + _mjcf_inertial(params.rings[i - 1], ind + "  ")
                   + f'{ind}  <geom type="sphere" size="{_f(0.5 * dd)}" rgba="0.8 0.6 0.2 1"/>\n')
        ind2 = ind + "  "
        end = lengths[i] - (dd if i < N_JOINTS else 0.0)
        out.append(f'{ind2}<body name="link_{i}">\n'
                   f'{ind2}  <joint name="beta_{i}" type="hinge" axis="0 0 1" range="{_f(lo_b)} {_f(hi_b)}"/>\n'
                   + _mjcf_inertial(params.links[i], ind2 + "  ")
                   + f'{ind2}  <geom type="cylinder" fromto="{_f(dd)} 0 0 {_f(end)} 0 0" size="{_f(radius)}"/>\n'
                   + sites(i, ind2 + "  "))
        if i == N_JOINTS:
            out.append(f'{ind2}  <site name="tip" pos="{_f(lengths[-1])} 0 0"/>\n')
            if payload_body:
                out.append(_mjcf_payload(params, ind2 + "  "))
        depth += 2
    for level in range(depth - 1, -1, -1):
        out.append(f'{indent}{"  " * level}</body>\n')
    if table:
        out.append("    </body>\n")
    out.append("  </worldbody>\n  <tendon>\n")
    for j in range(N_CABLES):
        t = int(CABLE_JOINT[j])
        path = [f"P_0_{j + 1}"]
        for i in range(1, t + 1):
            path += [f"D_{i}_{j + 1}", f"P_{i}_{j + 1}"]
        out.append(f'    <spatial name="cable_{j + 1}" width="0.0004">\n'
                   + "".join(f'      <site site="{s}"/>\n' for s in path) + "    </spatial>\n")
    if segments:
        for i in range(1, N_JOINTS + 1):
            for j in range(N_CABLES):
                if CABLE_JOINT[j] >= i:
                    out.append(f'    <spatial name="seg_{i}_{j + 1}">\n'
                               f'      <site site="D_{i}_{j + 1}"/>\n      <site site="P_{i}_{j + 1}"/>\n'
                               f'    </spatial>\n')
    out.append("  </tendon>\n</mujoco>\n")
    return "".join(out)


def cable_length_offsets(params: RobotParams) -> np.ndarray:
    """MJCF tendon length minus C_s for each cable: the straight runs inside the links, from each
    link's P hole to its D hole (as built when the robot has a ``disc_geometry``), (18,), m."""
    p_sites, d_sites = hole_site_positions(params)
    inside = np.linalg.norm(d_sites - p_sites[:-1], axis=-1)                # (6, 18): runs in Link_0..Link_5
    return np.array([inside[: int(CABLE_JOINT[j]), j].sum() for j in range(N_CABLES)])


JOINT_NAMES = tuple(f"{n}_{i}" for i in range(1, N_JOINTS + 1) for n in ("alpha", "beta"))
BODY_NAMES = tuple(_body_names())
