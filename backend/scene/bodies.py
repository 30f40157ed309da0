"""The arm as viser draws it: links, discs and rings as three batched meshes per drawing.

:class:`Body` is one such drawing (the measured robot, the commanded ghost), placed from a
:class:`model.kinematics` pose and the table position; its meshes and colours come from
:mod:`backend.scene.geometry`. :class:`Arm` is the whole arm the scene shows: the measured body,
the commanded ghost, the cables and the tip, placed from angles and table positions.
"""

from __future__ import annotations

import numpy as np

from backend.scene.geometry import (CABLE_OF_SEGMENT, DISC_COLOUR, GHOST_COLOUR, LINK_COLOUR, NOMINAL_LOW, RING_COLOUR,
                                    TIP_COLOUR, X_AXIS, cable_segments, cylinder_mesh, wxyz_from_matrices)
from model.kinematics import pose_from_angles


class Body:
    """One drawing of the arm (links, discs, rings) as three batched meshes."""

    def __init__(self, scene, name: str, params, *, colour=None, opacity: float | None = None):
        self.params = params
        lengths = params.link_length_array()
        r_link = 0.35 * params.disc_radius
        self._link_scales = np.column_stack([lengths, np.full(7, r_link), np.full(7, r_link)])
        self._disc_scales = np.tile([0.003, params.disc_radius, params.disc_radius], (13, 1))
        self._ring_scales = np.tile([0.010, 0.6 * params.disc_radius, 0.6 * params.disc_radius], (6, 1))
        cyl_v, cyl_f = cylinder_mesh()
        disc_v, disc_f = cylinder_mesh(24, centred=True)
        pose = pose_from_angles(np.zeros((6, 2)), params)
        links, discs, rings = self._instances(pose, 0.0)
        kw = {} if opacity is None else {"opacity": opacity}
        self.links = scene.add_batched_meshes_simple(
            f"{name}/links", cyl_v, cyl_f, links[1], links[0], batched_scales=self._link_scales,
            batched_colors=colour or LINK_COLOUR, lod="off", cast_shadow=False, receive_shadow=False, **kw)
        self.discs = scene.add_batched_meshes_simple(
            f"{name}/discs", disc_v, disc_f, discs[1], discs[0], batched_scales=self._disc_scales,
            batched_colors=colour or DISC_COLOUR, lod="off", cast_shadow=False, receive_shadow=False,
            opacity=opacity if opacity is not None else 0.4)
        self.rings = scene.add_batched_meshes_simple(
            f"{name}/rings", disc_v, disc_f, rings[1], rings[0], batched_scales=self._ring_scales,
            batched_colors=colour or RING_COLOUR, lod="off", cast_shadow=False, receive_shadow=False, **kw)
        self._visible = True

    def _instances(self, pose, table: float):
        off = table * X_AXIS
        link_pos = np.vstack([np.zeros((1, 3)), pose.joint_centers[:-1]]) + off        # Link_i starts at O_mi
        link_q = wxyz_from_matrices(pose.link_frames)
        disc_pos = np.vstack([pose.disc_b, pose.disc_a]) + off
        disc_q = np.vstack([link_q, link_q[:-1]])                                      # O_ai on Link_(i-1)
        ring_pos = pose.joint_centers[:-1] + off
        ring_q = wxyz_from_matrices(pose.ring_frames)
        return (link_pos, link_q), (disc_pos, disc_q), (ring_pos, ring_q)

    def update(self, pose, table: float) -> None:
        if not self._visible:
            return
        links, discs, rings = self._instances(pose, table)
        for handle, (pos, q) in ((self.links, links), (self.discs, discs), (self.rings, rings)):
            handle.batched_positions = pos.astype(np.float32)
            handle.batched_wxyzs = q.astype(np.float32)

    @property
    def visible(self) -> bool:
        return self._visible

    @visible.setter
    def visible(self, value: bool) -> None:
        if value != self._visible:
            self._visible = value
            for h in (self.links, self.discs, self.rings):
                h.visible = value


class Arm:
    """The arm as measured (a :class:`Body`), as commanded (a translucent ghost :class:`Body`), its
    18 cables coloured by tension and its tip, under one name (``/robot``: the live scene's; a
    replay draws another, client-scoped)."""

    def __init__(self, scene, name: str, params):
        self.params = params
        zero = pose_from_angles(np.zeros((6, 2)), params)
        self.measured = Body(scene, f"{name}/measured", params)
        self.ghost = Body(scene, f"{name}/ghost", params, colour=GHOST_COLOUR, opacity=0.22)
        segs = cable_segments(zero, 0.0)
        self.cables = scene.add_line_segments(f"{name}/cables", segs, np.tile(NOMINAL_LOW, (len(segs), 2, 1)),
                                              thickness=2.0, thickness_units="screen")
        self.tip = scene.add_icosphere(f"{name}/tip", 0.006, TIP_COLOUR, position=tuple(zero.joint_centers[-1]))

    def draw(self, measured_angles, desired_angles, table_measured: float, table_desired: float,
             colours: np.ndarray, *, ghost: bool, cables: bool):
        """Place the arm: angles (6, 2) rad, table positions m, ``colours`` (18, 3) of the cables
        (:func:`~backend.scene.geometry.tension_colours`); the ghost and the cables shown or not.
        Returns the measured pose, the measured tip and the commanded tip (world frame, m)."""
        p = self.params
        measured = pose_from_angles(np.asarray(measured_angles, dtype=float), p)
        self.measured.update(measured, table_measured)
        tip = measured.joint_centers[-1] + table_measured * X_AXIS
        self.tip.position = tuple(tip)
        self.ghost.visible = ghost
        desired = pose_from_angles(np.asarray(desired_angles, dtype=float), p)
        desired_tip = desired.joint_centers[-1] + table_desired * X_AXIS
        if ghost:
            self.ghost.update(desired, table_desired)
        self.cables.visible = cables
        if cables:
            self.cables.points = cable_segments(measured, table_measured).astype(np.float32)
            self.cables.colors = np.repeat(np.asarray(colours)[CABLE_OF_SEGMENT][:, None, :], 2, axis=1)
        return measured, tip, desired_tip
