"""The 3D scene's build: theme, camera, ground, rails, table, the robot's drawings, the plan's
lines, the teleoperation gizmo and the callbacks (a part of :class:`ConsoleScene`).

:meth:`SceneBuild._build` runs once when the scene starts; it adds every handle the update
thread then moves (``_arm``, ``_path``, ``_gizmo``, ...) and sets the state the scene starts
from. :class:`SceneBuild` is a mixin of :class:`backend.scene.server.ConsoleScene`.
"""

from __future__ import annotations

import numpy as np

from backend.scene.bodies import Arm
from backend.scene.geometry import (FOLLOW_COLOUR, PATH_COLOUR, PREVIEW_COLOUR, SWEPT_COLOUR, TRACE_COLOUR,
                                    TRUTH_COLOUR, backbone_points, polyline_segments)
from model.kinematics import pose_from_angles


GROUND_CELL = 0.05           # m between the ground's lines
GROUND_SECTION = 0.25        # m between its darker lines


def ground_lines(x_span: tuple[float, float], y_span: tuple[float, float], z: float) -> dict:
    """The ground's grid as line segments at height ``z`` (m) over ``x_span`` x ``y_span`` (m):
    ``{"cells": (segments (n, 2, 3), colour, thickness px), "sections": ...}``. Lines rather than
    viser's grid, whose per-pixel shader made each frame of software WebGL (a browser without a
    GPU) cost a CPU for a good part of a second."""
    xs, ys = (np.arange(np.ceil(lo / GROUND_CELL - 1e-9), np.floor(hi / GROUND_CELL + 1e-9) + 1) * GROUND_CELL
              for lo, hi in (x_span, y_span))
    segments = np.array([[[x, y_span[0], z], [x, y_span[1], z]] for x in xs]
                        + [[[x_span[0], y, z], [x_span[1], y, z]] for y in ys], dtype=np.float32)
    at = np.concatenate([xs, ys]) / GROUND_SECTION
    section = np.abs(at - np.round(at)) < 1e-6
    return {"cells": (segments[~section], (205, 205, 210), 1.0), "sections": (segments[section], (150, 150, 158), 1.5)}


def light(scene) -> None:
    """Light ``scene`` (a :class:`viser.SceneApi`, +z up) with viser's default lights, shadows off
    (nothing in the scene casts one), and a sky-over-ground hemisphere light instead of viser's
    default environment map. The map's image-based lighting is what a browser without a GPU pays
    for most: prefiltering it took 5-6 s of a CPU at every page load in software WebGL, and sampling
    it about doubled the cost of each frame; the hemisphere light gives the same soft fill."""
    scene.configure_default_lights(enabled=True, cast_shadow=False)
    scene.configure_environment_map(hdri=None)
    scene.add_light_hemisphere("/lights/sky", sky_color=(255, 255, 255), ground_color=(110, 110, 120),
                               intensity=2.0, position=(0.0, 0.0, 1.0))


class SceneBuild:
    """The scene's one-time build; see the module docstring."""

    def _build(self) -> None:
        server, scene, p = self.server, self.server.scene, self.params
        server.gui.configure_theme(show_logo=False, show_share_button=False, dark_mode=False,
                                   brand_color=(40, 90, 180))
        scene.set_up_direction("+z")
        light(scene)
        reach = float(p.link_length_array().sum())
        lo, hi = p.table_travel
        position, look_at = self.camera_preset("arm")
        server.initial_camera.position = position
        server.initial_camera.look_at = look_at
        server.initial_camera.fov = np.radians(50.0)
        server.gui.main_panel.minimize()            # viser's own panel: the console's panels are HTML
        # ground, rails, carriage and base box
        floor = -0.09
        span = (lo - 0.3, hi + reach + 0.3)
        for name, (segments, colour, thickness) in ground_lines(span, (-0.4, 0.4), floor).items():
            scene.add_line_segments(f"/ground/{name}", segments, colour, thickness=thickness, thickness_units="screen")
        rail_len = hi - lo + 0.3
        for k, y in enumerate((-0.055, 0.055)):
            scene.add_box(f"/rails/r{k}", (150, 150, 160), (rail_len, 0.012, 0.012),
                          position=(lo - 0.2 + 0.5 * rail_len, y, floor + 0.006), cast_shadow=False)
        for k, x in enumerate((lo, hi)):
            scene.add_box(f"/rails/stop{k}", (90, 90, 100), (0.006, 0.14, 0.02),
                          position=(x - 0.1, 0.0, floor + 0.01), cast_shadow=False)
        self._table = scene.add_frame("/table", show_axes=False, position=(0.0, 0.0, 0.0))
        scene.add_box("/table/carriage", (110, 115, 125), (0.22, 0.15, 0.014), position=(-0.1, 0.0, floor + 0.02),
                      cast_shadow=False)
        scene.add_box("/table/base_box", (160, 165, 175), (0.16, 0.13, 0.1), position=(-0.1, 0.0, floor + 0.077),
                      opacity=0.5, cast_shadow=False)
        scene.add_box("/table/pillar", (130, 135, 145), (0.03, 0.05, -floor - 0.027),
                      position=(-0.02, 0.0, 0.5 * (floor + 0.027)), cast_shadow=False)
        # the robot: measured, commanded ghost, cables and tip (an Arm), truth, frames
        self._arm = Arm(scene, "/robot", p)
        zero = pose_from_angles(np.zeros((6, 2)), p)
        self._truth = scene.add_line_segments("/robot/truth", polyline_segments(backbone_points(zero, 0.0)),
                                              TRUTH_COLOUR, thickness=3.0, thickness_units="screen", visible=False)
        self._frames = scene.add_batched_axes("/robot/frames", np.tile([1.0, 0, 0, 0], (8, 1)), np.zeros((8, 3)),
                                              axes_length=0.035, axes_radius=0.0016, visible=False)
        # path draft, plan, trace, obstacles
        line = {"thickness_units": "screen", "visible": False}
        self._path = scene.add_line_segments("/plan/path", np.zeros((1, 2, 3)), PATH_COLOUR, thickness=4.0, **line)
        self._swept = scene.add_line_segments("/plan/swept", np.zeros((1, 2, 3)), SWEPT_COLOUR, thickness=1.2,
                                              **line)
        self._preview = scene.add_line_segments("/plan/preview", np.zeros((1, 2, 3)), PREVIEW_COLOUR,
                                                thickness=7.0, **line)
        self._trace = scene.add_line_segments("/plan/trace", np.zeros((1, 2, 3)), TRACE_COLOUR, thickness=3.0,
                                              **line)
        self._follow_path = scene.add_line_segments("/follow/path", np.zeros((1, 2, 3)), FOLLOW_COLOUR,
                                                    thickness=4.0, **line)
        self._follow_swept = scene.add_line_segments("/follow/swept", np.zeros((1, 2, 3)), SWEPT_COLOUR,
                                                     thickness=1.2, **line)
        self._follow_drawn = None             # (path object, its furthest table) last drawn
        self._waypoints: list[dict] = []
        self._obstacles: list = []
        self._drawn_obstacles: list | None = None
        self._dragging_waypoint: int | None = None
        # teleoperation gizmo and target marker
        self._gizmo = scene.add_transform_controls("/teleop/gizmo", scale=0.09, disable_rotations=True,
                                                   depth_test=False, visible=False,
                                                   position=tuple(zero.joint_centers[-1]))
        self._teleop_target = scene.add_icosphere("/teleop/target", 0.007, (20, 200, 90), opacity=0.8,
                                                  visible=False)
        self._gizmo_owner: str | None = None
        self._gizmo.on_update(self._on_gizmo)
        scene.on_click()(self._on_click)
        scene.on_click(modifier="shift")(self._on_shift_click)
        server.on_client_disconnect(self._on_disconnect)
        # what is drawn now
        self._version = -1
        self._plan_job: str | None = None
        self._plan_preview: dict | None = None
        self._trace_job: str | None = None
        self._trace_points: list[np.ndarray] = []
        self._preview_play = self.state.preview_play
        self._trace_clear = self.state.trace_clear
        self._anim: tuple[float, dict] | None = None
        self._play_requested: float | None = None
        self._trace_start: str | None = None     # set by job_started / job_ended (other threads)
        self._trace_end: str | None = None
        self._plan_pending: tuple[str, float] | None = None
        self._latest_plan()
        self._mode = "view"
        self._last_drawn = None
        self._build_replays()
