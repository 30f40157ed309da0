"""The operator console's 3D scene: a viser server beside the HTTP API (the console embeds it).

What it shows, in the world frame (``x_arm + table X``, m; Z up):

- the robot **as measured** (sensor angles, table encoder): links, hollow rings and discs, the
  sliding table with its rails and the base box; the robot **as commanded** as a translucent
  ghost (the loop's reference); optionally the simulator's **truth** (sim driver only);
- the **18 cables** as line segments hole to hole (base box, Link_0's discs, each gap, up to the
  link they end on), coloured by the class of their measured tension
  (:func:`backend.telemetry.tension_classes`): slack (below T_min), nominal (green to
  yellow up to 80 % of T_max), high (orange), overload (red, T_max and above);
- **joint frames** on demand (view flag ``frames``);
- the **tip path draft**: waypoints (spheres with labels; in the ``waypoints`` scene mode a click
  adds one on the horizontal plane at the last waypoint's height, shift-click deletes the
  nearest, their gizmos drag them), obstacles (spheres);
- the **last planned path** (the newest ``tip_path`` preview job: the tip's path and the swept
  backbone), an animation of it on request (``POST /api/console/preview/play``), and the
  **executed trace** of the tip while a path job runs;
- the **teleoperation gizmo** at the tip (``teleop`` scene mode): dragging it drives the robot
  through the tip IK with a deadman (:mod:`backend.teleop`).

**Who may act.** The viser server listens on loopback and accepts the service's own proxy
only (``/scene/...`` on the API's port, ``backend/api/routes/scene.py``); each connection
carries the scene session it came through (:mod:`backend.scene.sessions`). Every drag and click
that changes something is accepted only from a session bound to the current control lease; any
other client sees the scene and moves its camera, nothing more.

The scene state shared with the HTML panels is :class:`backend.console_state.ConsoleState`.
Updates run in a thread of their own at ``rate_hz`` and send only what changed. viser takes
the next free port when the requested one is busy: :attr:`ConsoleScene.port` is the real one.

This module owns :class:`ConsoleScene`: its start, the update thread that draws the robot, its
cables and the shared state (waypoints, obstacles), and its stop. The rest is in its mixins:
the build (:mod:`~backend.scene.build`), the clients' gestures and who may make them
(:mod:`~backend.scene.inputs`), the plan and the trace (:mod:`~backend.scene.plan_animation`),
the camera presets (:mod:`~backend.scene.cameras`) and a console's replay of a recording, drawn
for its own views only (:mod:`~backend.scene.replay`).
"""

from __future__ import annotations

import contextlib
import io
import threading
import time
from dataclasses import dataclass

import numpy as np

from backend.console_state import console_of, current_lease_id
from backend.control.supervisor import SupervisorLimits
from backend.scene.build import SceneBuild
from backend.scene.cameras import SceneCameras
from backend.scene.geometry import (OBSTACLE_COLOUR, WAYPOINT_COLOUR, X_AXIS, backbone_points, polyline_segments,
                                    tension_colours, wxyz_from_matrices)
from backend.scene.inputs import SceneInputs, on_raw_connect, on_raw_disconnect
from backend.scene.plan_animation import PlanAnimation
from backend.scene.replay import SceneReplay
from backend.teleop import teleop_of
from backend.telemetry import tension_classes
from model.kinematics import pose_from_angles

_DEFAULT_T_MIN = SupervisorLimits().min_tension    # N: the supervisor's default, for the colours without a loop


ANGLE_STEP = 1e-3            # rad of a measured angle that counts as a visible move (0.06 deg: the tip
#                              moves < 1 mm; a reading toggles over 2-3 steps of 1.9e-4 rad at rest)
COMMAND_STEP = 1e-6          # rad of a commanded angle
TABLE_STEP = 2e-5            # m of the table
COLOUR_STEP = 8              # of 255: a nominal cable's colour change redrawn (a tension's noise moves it 1-2)


@dataclass(frozen=True, eq=False)
class RobotLook:
    """What the drawn robot shows: measured and commanded angles (6, 2) rad, table positions (2,)
    m, cable colours (18, 3) uint8 and tension classes (18,), and the scene's own state (view
    version, mode, teleoperation, traced job) that changes what is drawn."""

    measured: np.ndarray
    desired: np.ndarray
    table: np.ndarray
    colours: np.ndarray
    classes: tuple
    scene_state: tuple

    @classmethod
    def of(cls, snap, tension_window: tuple[float, float], scene_state: tuple) -> "RobotLook":
        classes = tension_classes(snap.measured_tensions, *tension_window)
        return cls(np.asarray(snap.measured_angles), np.asarray(snap.desired_angles),
                   np.array([snap.table_measured, snap.table_desired]),
                   tension_colours(snap.measured_tensions, *tension_window, classes=classes),
                   tuple(classes), scene_state)

    def visibly_differs(self, drawn: "RobotLook") -> bool:
        """Whether this look differs from ``drawn`` by more than noise: any change of the scene's
        state or of a cable's class (slack, nominal, high, overload), a colour change of
        ``COLOUR_STEP`` levels, or a move of ``ANGLE_STEP`` (measured), ``COMMAND_STEP``
        (commanded) or ``TABLE_STEP``; a teleoperation session always (its target moves)."""
        if self.scene_state != drawn.scene_state or self.classes != drawn.classes or self.scene_state[2]:
            return True
        return bool(np.abs(self.colours.astype(int) - drawn.colours).max() >= COLOUR_STEP
                    or np.abs(self.measured - drawn.measured).max() > ANGLE_STEP
                    or np.abs(self.desired - drawn.desired).max() > COMMAND_STEP
                    or np.abs(self.table - drawn.table).max() > TABLE_STEP)


class ConsoleScene(SceneBuild, SceneInputs, PlanAnimation, SceneCameras, SceneReplay):
    """The console's viser server and the thread that keeps it current; see the module docstring."""

    def __init__(self, runtime, host: str, port: int, rate_hz: float = 12.0):
        import viser

        self.runtime = runtime
        self.params = runtime.params
        self.state = console_of(runtime)
        self.teleop = teleop_of(runtime)
        self.sessions = runtime.scene_sessions
        self._session_of: dict[int, str | None] = {}      # viser client id -> its scene session
        with contextlib.redirect_stdout(io.StringIO()):      # its banner names a port nobody should open
            self.server = viser.ViserServer(host="127.0.0.1", port=port, label="CSR console", verbose=False)
        self.port = self.server.get_port()                 # loopback only: reached through the proxy
        try:
            on_raw_connect(self.server, self._admit)
            on_raw_disconnect(self.server, lambda client_id: self._session_of.pop(client_id, None))
        except BaseException:
            self.server.stop()
            raise
        self._period = 1.0 / rate_hz
        self._lock = threading.RLock()
        self.frames_drawn = 0
        try:
            self._build()
        except BaseException:
            self.server.stop()
            raise
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="console-scene", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        last_tick = -1
        while not self._stop.wait(self._period):
            loop = self.runtime.loop
            snap = None if loop is None else loop.snapshot
            if snap is None:
                continue
            try:
                with self._lock, self.server.atomic():
                    self._sync_state()
                    if snap.tick != last_tick and self._needs_redraw(snap):
                        last_tick = snap.tick
                        self._draw_robot(snap)
                    self._watch_jobs(snap)
                    self._animate()
                    self._sync_replays()
                self.frames_drawn += 1
            except Exception:  # noqa: BLE001 - a bad frame must not end the scene
                import traceback

                traceback.print_exc()
                time.sleep(0.5)

    def _tension_window(self) -> tuple[float, float]:
        """(T_min, T_max) N of the cable colours: the supervisor's (the console's bars use the same)."""
        return self.runtime.tension_window() or (_DEFAULT_T_MIN, self.params.max_tension)

    def _needs_redraw(self, snap) -> bool:
        """Whether the robot moved or its cables changed visibly since the last drawing (sensor
        noise at rest does not count): a still robot costs no messages, so the browser (whose 3D
        view renders only after a change) and the loop stay unloaded."""
        key = RobotLook.of(snap, self._tension_window(),
                           (self.state.version, self._mode, self.teleop.active_target is not None, self._trace_job))
        if self._last_drawn is not None and not key.visibly_differs(self._last_drawn):
            return False                             # compare the next frames with what is on screen
        self._last_drawn = key
        return True

    def _draw_robot(self, snap) -> None:
        view = self.state.view
        table = float(snap.table_measured)
        self._table.position = (table, 0.0, 0.0)
        colours = self._last_drawn.colours if view["cables"] else None     # this snapshot's, from _needs_redraw
        measured, tip, desired_tip = self._arm.draw(snap.measured_angles, snap.desired_angles, table,
                                                    float(snap.table_desired), colours, ghost=view["ghost"],
                                                    cables=view["cables"])
        self._frames.visible = view["frames"]
        if view["frames"]:
            pos = np.vstack([np.zeros((1, 3)), measured.joint_centers]) + table * X_AXIS
            frames = np.concatenate([measured.link_frames, measured.link_frames[-1:]])
            self._frames.batched_positions = pos.astype(np.float32)
            self._frames.batched_wxyzs = wxyz_from_matrices(frames).astype(np.float32)
        self._draw_truth(view["truth"])
        self._draw_trace(tip, view["trace"])
        self._draw_follow(view)
        # the teleoperation gizmo rests on the commanded tip unless it is being dragged
        teleop_on = self._mode == "teleop"
        self._gizmo.visible = teleop_on
        if self._gizmo_owner is None:
            self._gizmo.position = tuple(desired_tip)
        target = self.teleop.active_target
        self._teleop_target.visible = target is not None
        if target is not None:
            self._teleop_target.position = tuple(target)

    def _draw_truth(self, show: bool) -> None:
        """The simulator's true backbone (it crosses the snapshot ring with every tick)."""
        loop = self.runtime.loop
        t = None
        if show and loop is not None:
            try:
                t = loop.truth()
            except Exception:  # noqa: BLE001 - a driver without a truth frame now
                t = None
        self._truth.visible = t is not None
        if t is None:
            return
        pose = pose_from_angles(np.asarray(t.angles), self.params)
        self._truth.points = polyline_segments(backbone_points(pose, float(t.table_position))).astype(np.float32)

    # ------------------------------------------------------------------ shared state
    def _sync_state(self) -> None:
        mode = self.state.effective_mode(current_lease_id(self.runtime))
        if mode != self._mode:
            self._mode = mode
            if mode != "teleop" and self._gizmo_owner is not None:
                self.teleop.end("teleoperation disarmed", owner=self._gizmo_owner)
                self._gizmo_owner = None
            self._version = -1                        # gizmo visibility of the waypoints changes
        if self.state.version == self._version:
            return
        self._version = self.state.version
        view = self.state.view
        self._draw_waypoints()
        obstacles = list(self.state.obstacles)
        if obstacles != self._drawn_obstacles:
            for h in self._obstacles:
                h.remove()
            self._obstacles = [self.server.scene.add_icosphere(f"/obstacles/o{k}", o.radius, OBSTACLE_COLOUR,
                                                               opacity=0.35, position=o.center)
                               for k, o in enumerate(obstacles)]
            self._drawn_obstacles = obstacles
        for h in self._obstacles:
            h.visible = view["obstacles"]
        self._sync_plan(view)

    def _draw_waypoints(self) -> None:
        scene = self.server.scene
        points = list(self.state.waypoints)
        editing = self._mode == "waypoints"
        while len(self._waypoints) > len(points):
            w = self._waypoints.pop()
            for h in w.values():
                h.remove()
        for k, pt in enumerate(points):
            if k == len(self._waypoints):
                gizmo = scene.add_transform_controls(f"/waypoints/g{k}", scale=0.06, disable_rotations=True,
                                                     depth_test=False, position=pt, visible=editing)
                gizmo.on_update(self._waypoint_callback(k))
                ball = scene.add_icosphere(f"/waypoints/b{k}", 0.008, WAYPOINT_COLOUR, position=pt)
                label = scene.add_label(f"/waypoints/l{k}", f"W{k + 1}", position=(pt[0], pt[1], pt[2] + 0.02))
                self._waypoints.append({"gizmo": gizmo, "ball": ball, "label": label})
                continue
            w = self._waypoints[k]
            w["ball"].position = pt
            w["label"].position = (pt[0], pt[1], pt[2] + 0.02)
            if self._dragging_waypoint != k:
                w["gizmo"].position = pt
            w["gizmo"].visible = editing

    # ------------------------------------------------------------------ lifecycle
    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self._gizmo_owner is not None:
            self.teleop.end("the 3D scene stopped", owner=self._gizmo_owner)
        self.server.stop()
