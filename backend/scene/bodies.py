"""The arm as viser draws it: links, discs and rings as three batched meshes per drawing.

:class:`Body` is one such drawing (the measured robot, the commanded ghost), placed from a
:class:`model.kinematics` pose and the table position; its meshes and colours come from
:mod:`backend.scene.geometry`.
"""

from __future__ import annotations

import numpy as np

from backend.scene.geometry import DISC_COLOUR, LINK_COLOUR, RING_COLOUR, X_AXIS, cylinder_mesh, wxyz_from_matrices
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

