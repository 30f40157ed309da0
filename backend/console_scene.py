"""The operator console's 3D scene: a viser server beside the HTTP API (the console embeds it).

What it shows, in the world frame (``x_arm + table X``, m; Z up):

- the robot **as measured** (sensor angles, table encoder): links, hollow rings and discs, the
  sliding table with its rails and the base box; the robot **as commanded** as a translucent
  ghost (the loop's reference); optionally the simulator's **truth** (sim driver only);
- the **18 cables** as line segments hole to hole (base box, Link_0's discs, each gap, up to the
  link they end on), coloured by their measured tension: slack (below T_min), nominal (green to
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
carries the scene session it came through (:mod:`backend.scene_sessions`). Every drag and click
that changes something is accepted only from a session bound to the current control lease; any
other client sees the scene and moves its camera, nothing more.

The scene state shared with the HTML panels is :class:`backend.console_state.ConsoleState`.
Updates run in a thread of their own at ``rate_hz`` and send only what changed. viser takes
the next free port when the requested one is busy: :attr:`ConsoleScene.port` is the real one.
"""

from __future__ import annotations

import contextlib
import io
import threading
import time

import numpy as np

from backend.console_state import console_of, current_lease_id
from backend.telemetry import HIGH_TENSION_FRACTION
from backend.teleop import TeleopRefused, teleop_of
from model.kinematics import pose_from_angles
from model.params import CABLE_JOINT, N_CABLES

_X = np.array([1.0, 0.0, 0.0])

# colours (RGB 0..255)
LINK_COLOUR = (35, 85, 215)
DISC_COLOUR = (185, 195, 215)
RING_COLOUR = (60, 60, 70)
GHOST_COLOUR = (235, 150, 40)
SLACK_COLOUR = np.array([70, 130, 255])
NOMINAL_LOW = np.array([40, 175, 80])
NOMINAL_HIGH = np.array([225, 205, 40])
HIGH_COLOUR = np.array([245, 140, 30])
OVERLOAD_COLOUR = np.array([225, 30, 30])
WAYPOINT_COLOUR = (250, 120, 20)
PATH_COLOUR = (20, 160, 90)
PATH_BAD_COLOUR = (220, 60, 60)
SWEPT_COLOUR = (120, 170, 140)
TRACE_COLOUR = (200, 40, 160)
PREVIEW_COLOUR = (150, 70, 220)
OBSTACLE_COLOUR = (220, 60, 60)
TRUTH_COLOUR = (230, 40, 230)


def wxyz_from_matrices(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) as (w, x, y, z) of rotation matrices (..., 3, 3).

    The magnitudes from the diagonal, the signs from the off-diagonal differences (w >= 0):
    exact for rotation matrices, and a few microseconds for the scene's batches.
    """
    m = np.asarray(r, dtype=float)
    d0, d1, d2 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    w = 0.5 * np.sqrt(np.maximum(0.0, 1.0 + d0 + d1 + d2))
    x = np.copysign(0.5 * np.sqrt(np.maximum(0.0, 1.0 + d0 - d1 - d2)), m[..., 2, 1] - m[..., 1, 2])
    y = np.copysign(0.5 * np.sqrt(np.maximum(0.0, 1.0 - d0 + d1 - d2)), m[..., 0, 2] - m[..., 2, 0])
    z = np.copysign(0.5 * np.sqrt(np.maximum(0.0, 1.0 - d0 - d1 + d2)), m[..., 1, 0] - m[..., 0, 1])
    q = np.stack([w, x, y, z], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def cylinder_mesh(segments: int = 20, centred: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A closed unit cylinder along +X (radius 1, length 1; from x=0, or centred), vertices and faces."""
    a = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    x0, x1 = (-0.5, 0.5) if centred else (0.0, 1.0)
    v = np.concatenate([np.column_stack([np.full(segments, x0), ring]),
                        np.column_stack([np.full(segments, x1), ring]),
                        [[x0, 0.0, 0.0], [x1, 0.0, 0.0]]])
    faces = []
    c0, c1 = 2 * segments, 2 * segments + 1
    for k in range(segments):
        n = (k + 1) % segments
        faces += [[k, n, segments + n], [k, segments + n, segments + k],      # side
                  [c0, n, k], [c1, segments + k, segments + n]]             # caps
    return v.astype(np.float32), np.asarray(faces, dtype=np.uint32)


def tension_colours(tensions: np.ndarray, t_min: float, t_max: float) -> np.ndarray:
    """RGB (18, 3) uint8 for measured tensions (N): slack, nominal (green..yellow), high, overload."""
    t = np.nan_to_num(np.asarray(tensions, dtype=float), nan=0.0)
    frac = np.clip(t / (HIGH_TENSION_FRACTION * t_max), 0.0, 1.0)[:, None]
    out = NOMINAL_LOW + frac * (NOMINAL_HIGH - NOMINAL_LOW)
    out = np.where((t >= HIGH_TENSION_FRACTION * t_max)[:, None], HIGH_COLOUR, out)
    out = np.where((t >= t_max)[:, None], OVERLOAD_COLOUR, out)
    out = np.where((t < t_min)[:, None], SLACK_COLOUR, out)
    return out.astype(np.uint8)


# cable j runs through holes P_0j, D_1j, P_1j, ..., D_tj, P_tj: the segments it has
_CABLE_SEGMENTS = [(j, k) for j in range(N_CABLES) for k in range(2 * int(CABLE_JOINT[j]) + 1)]
_CABLE_OF_SEGMENT = np.array([j for j, _ in _CABLE_SEGMENTS])
BASE_STUB = 0.06        # m: each cable is drawn this far into the base box behind Link_0


def _cable_segment_index() -> tuple[np.ndarray, np.ndarray]:
    """For every cable segment, the rows of its two ends in ``holes`` = [P (7 x 18); D (6 x 18)]."""
    def p(i, j):
        return i * N_CABLES + j

    def d(i, j):                                             # D_(i+1)j: distal disc of Link_i
        return (7 + i) * N_CABLES + j

    start, end = [], []
    for j, k in _CABLE_SEGMENTS:
        if k == 0:                                           # into Link_0 from the motor side
            start.append(p(0, j)), end.append(p(0, j))
            continue
        i = (k - 1) // 2                                     # through Link_i, then across joint i+1
        if (k - 1) % 2 == 0:
            start.append(p(i, j)), end.append(d(i, j))
        else:
            start.append(d(i, j)), end.append(p(i + 1, j))
    return np.array(start), np.array(end)


_SEG_START, _SEG_END = _cable_segment_index()
_SEG_STUB = np.array([k == 0 for _, k in _CABLE_SEGMENTS])


def cable_segments(pose, table: float) -> np.ndarray:
    """Line segments (n, 2, 3) of all 18 cables, world frame, in the order of ``_CABLE_SEGMENTS``:
    P_0j, D_1j, P_1j, ..., D_tj, P_tj (the hole centres), and a stub into the base box."""
    holes = np.concatenate([pose.holes_p, pose.holes_d]).reshape(-1, 3) + table * _X
    out = np.stack([holes[_SEG_START], holes[_SEG_END]], axis=1)
    out[_SEG_STUB, 0, 0] -= BASE_STUB
    return out


def backbone_points(pose, table: float) -> np.ndarray:
    """Link_0's proximal end and O_m1..O_m7, world frame (8, 3)."""
    return np.vstack([np.zeros((1, 3)), pose.joint_centers]) + table * _X


def polyline_segments(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if len(pts) < 2:
        return np.zeros((1, 2, 3))
    return np.stack([pts[:-1], pts[1:]], axis=1)


class _Body:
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
        off = table * _X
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


class ConsoleScene:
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
            _on_raw_connect(self.server, self._admit)
            _on_raw_disconnect(self.server, lambda client_id: self._session_of.pop(client_id, None))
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

    # ------------------------------------------------------------------ who may act
    async def _admit(self, client_id: int, request_headers) -> bool:
        """A new viser connection: the service's proxy only (else refused); note its session."""
        if not self.sessions.is_proxy(request_headers.get("X-CSR-Scene-Proxy")):
            return False
        self._session_of[client_id] = request_headers.get("X-CSR-Scene-Session")
        return True

    def _may_act(self, event, what: str) -> bool:
        """Whether the event's client may change something; if not, it is told why (once per gesture)."""
        if self.sessions.may_control(self._session_of.get(event.client_id)):
            return True
        if event.client is not None and getattr(event, "phase", "start") in ("start", None):
            event.client.add_notification(
                f"{what}: view only", "This 3D view does not act for the control lease: sign in and take "
                "control in the console.", auto_close_seconds=5.0, color="yellow")
        return False

    # ------------------------------------------------------------------ building
    def _build(self) -> None:
        server, scene, p = self.server, self.server.scene, self.params
        server.gui.configure_theme(show_logo=False, show_share_button=False, dark_mode=False,
                                   brand_color=(40, 90, 180))
        scene.set_up_direction("+z")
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
        scene.add_grid("/ground", width=span[1] - span[0], height=0.8, cell_size=0.05, section_size=0.25,
                       position=(0.5 * (span[0] + span[1]), 0.0, floor), shadow_opacity=0.0)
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
        # the robot: measured, commanded ghost, truth, cables, frames, tip
        self._measured = _Body(scene, "/robot/measured", p)
        self._ghost = _Body(scene, "/robot/ghost", p, colour=GHOST_COLOUR, opacity=0.22)
        zero = pose_from_angles(np.zeros((6, 2)), p)
        self._truth = scene.add_line_segments("/robot/truth", polyline_segments(backbone_points(zero, 0.0)),
                                              TRUTH_COLOUR, thickness=3.0, thickness_units="screen", visible=False)
        segs = cable_segments(zero, 0.0)
        self._cables = scene.add_line_segments("/robot/cables", segs, np.tile(NOMINAL_LOW, (len(segs), 2, 1)),
                                               thickness=2.0, thickness_units="screen")
        self._frames = scene.add_batched_axes("/robot/frames", np.tile([1.0, 0, 0, 0], (8, 1)), np.zeros((8, 3)),
                                              axes_length=0.035, axes_radius=0.0016, visible=False)
        self._tip = scene.add_icosphere("/robot/tip", 0.006, (30, 60, 160), position=tuple(zero.joint_centers[-1]))
        # path draft, plan, trace, obstacles
        line = {"thickness_units": "screen", "visible": False}
        self._path = scene.add_line_segments("/plan/path", np.zeros((1, 2, 3)), PATH_COLOUR, thickness=4.0, **line)
        self._swept = scene.add_line_segments("/plan/swept", np.zeros((1, 2, 3)), SWEPT_COLOUR, thickness=1.2,
                                              **line)
        self._preview = scene.add_line_segments("/plan/preview", np.zeros((1, 2, 3)), PREVIEW_COLOUR,
                                                thickness=7.0, **line)
        self._trace = scene.add_line_segments("/plan/trace", np.zeros((1, 2, 3)), TRACE_COLOUR, thickness=3.0,
                                              **line)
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
                self.frames_drawn += 1
            except Exception:  # noqa: BLE001 - a bad frame must not end the scene
                import traceback

                traceback.print_exc()
                time.sleep(0.5)

    def _tension_window(self) -> tuple[float, float]:
        """(T_min, T_max) N of the cable colours: the supervisor's (the console's bars use the same)."""
        return self.runtime.tension_window() or (0.5, self.params.max_tension)

    def _needs_redraw(self, snap) -> bool:
        """Whether the robot moved visibly since the last drawing (sensor noise at rest does not
        count): a still robot costs no messages, so the browser and the loop stay unloaded."""
        key = (np.asarray(snap.measured_angles), np.asarray(snap.desired_angles),
               np.array([snap.table_measured, snap.table_desired]),
               tension_colours(snap.measured_tensions, *self._tension_window()),
               self.state.version, self._mode, self.teleop.active_target is not None, self._trace_job)
        last = self._last_drawn
        self._last_drawn = key
        if last is None or key[4:] != last[4:] or not np.array_equal(key[3], last[3]):
            return True
        if (np.abs(key[0] - last[0]).max() > 3e-4 or np.abs(key[1] - last[1]).max() > 1e-6
                or np.abs(key[2] - last[2]).max() > 2e-5 or self.teleop.active_target is not None):
            return True
        self._last_drawn = last                      # compare the next frames with what is on screen
        return False

    def _draw_robot(self, snap) -> None:
        p = self.params
        view = self.state.view
        measured = pose_from_angles(np.asarray(snap.measured_angles), p)
        table = float(snap.table_measured)
        self._table.position = (table, 0.0, 0.0)
        self._measured.update(measured, table)
        tip = measured.joint_centers[-1] + table * _X
        self._tip.position = tuple(tip)
        self._ghost.visible = view["ghost"]
        desired = pose_from_angles(np.asarray(snap.desired_angles), p)
        desired_tip = desired.joint_centers[-1] + float(snap.table_desired) * _X
        if view["ghost"]:
            self._ghost.update(desired, float(snap.table_desired))
        self._cables.visible = view["cables"]
        if view["cables"]:
            colours = tension_colours(snap.measured_tensions, *self._tension_window())[_CABLE_OF_SEGMENT]
            self._cables.points = cable_segments(measured, table).astype(np.float32)
            self._cables.colors = np.repeat(colours[:, None, :], 2, axis=1)
        self._frames.visible = view["frames"]
        if view["frames"]:
            pos = np.vstack([np.zeros((1, 3)), measured.joint_centers]) + table * _X
            frames = np.concatenate([measured.link_frames, measured.link_frames[-1:]])
            self._frames.batched_positions = pos.astype(np.float32)
            self._frames.batched_wxyzs = wxyz_from_matrices(frames).astype(np.float32)
        self._draw_truth(view["truth"])
        # the executed trace follows the measured tip while a path job runs
        if self._trace_job is not None:
            if not self._trace_points or np.linalg.norm(tip - self._trace_points[-1]) > 5e-4:
                self._trace_points.append(tip)
                del self._trace_points[:-6000]
                if len(self._trace_points) > 1:
                    self._trace.points = polyline_segments(np.array(self._trace_points)).astype(np.float32)
        self._trace.visible = view["trace"] and len(self._trace_points) > 1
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
        self._path.visible = view["path"] and self._plan_preview is not None
        self._swept.visible = view["swept"] and self._plan_preview is not None
        if self.state.trace_clear != self._trace_clear:
            self._trace_clear = self.state.trace_clear
            self._trace_points = []
            self._trace.visible = False
        if self.state.preview_play != self._preview_play:
            self._preview_play = self.state.preview_play
            self._play_requested = time.monotonic()      # played as soon as there is a plan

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

    def _waypoint_callback(self, index: int):
        def on_update(event) -> None:
            if self._mode != "waypoints" or not self._may_act(event, "Moving a waypoint"):
                return
            position = np.asarray(event.target.position, dtype=float)
            with self._lock:
                self._dragging_waypoint = None if event.phase == "end" else index
                try:
                    self.state.move_waypoint(index, position)
                except ValueError:
                    pass
        return on_update

    def _on_click(self, event) -> None:
        if self._mode != "waypoints" or not self._may_act(event, "Adding a waypoint"):
            return
        origin = np.asarray(event.ray_origin, dtype=float)
        direction = np.asarray(event.ray_direction, dtype=float)
        points = self.state.waypoints
        snap = self.runtime.loop.snapshot if self.runtime.loop is not None else None
        if points:
            z = points[-1][2]
        elif snap is not None:
            z = float(pose_from_angles(np.asarray(snap.desired_angles), self.params).joint_centers[-1, 2])
        else:
            z = 0.0
        if abs(direction[2]) < 1e-6:
            return
        s = (z - origin[2]) / direction[2]
        if s <= 0:
            return
        point = origin + s * direction
        try:
            self.state.add_waypoint(point)
        except ValueError as exc:
            event.client.add_notification("Waypoint not added", str(exc), auto_close_seconds=4.0, color="red")

    def _on_shift_click(self, event) -> None:
        if self._mode != "waypoints" or not self.state.waypoints or not self._may_act(event, "Deleting a waypoint"):
            return
        origin = np.asarray(event.ray_origin, dtype=float)
        direction = np.asarray(event.ray_direction, dtype=float)
        direction /= np.linalg.norm(direction)
        pts = np.asarray(self.state.waypoints)
        rel = pts - origin
        along = rel @ direction
        dist = np.linalg.norm(rel - along[:, None] * direction, axis=1)
        dist[along < 0] = np.inf
        k = int(np.argmin(dist))
        if dist[k] < 0.03:
            try:
                self.state.delete_waypoint(k)
            except ValueError:
                pass

    # ------------------------------------------------------------------ teleoperation
    def _on_gizmo(self, event) -> None:
        owner = f"viser:{event.client_id}"
        if self._mode != "teleop":
            return
        position = np.asarray(event.target.position, dtype=float)
        if event.phase != "end" and not self._may_act(event, "Teleoperation"):
            return
        if event.phase == "end":
            self._gizmo_owner = None
            self.teleop.end("drag ended", owner=owner)
            return
        self._gizmo_owner = owner
        try:
            self.teleop.update(position, owner=owner, source="gizmo")
        except TeleopRefused as exc:
            if event.phase == "start" and event.client is not None:
                event.client.add_notification("Teleoperation refused", str(exc), auto_close_seconds=5.0,
                                              color="red")

    def _on_disconnect(self, client) -> None:
        owner = f"viser:{client.client_id}"
        if self._gizmo_owner == owner:
            self._gizmo_owner = None
        self.teleop.disconnected(owner)

    # ------------------------------------------------------------------ jobs: plan and trace
    # The runtime tells the scene when a job starts and ends (``job_started``, ``job_ended``, from
    # the job's lane thread). Jobs are not polled from the store: a listing decodes every result
    # (previews, experiments) while holding the GIL, long enough to make the control loop late.
    def job_started(self, job) -> None:
        if job.kind == "tip_path" and job.params.get("action") == "execute":
            self._trace_start = job.id

    def job_ended(self, job, state) -> None:
        if job.kind != "tip_path":
            return
        if job.params.get("action") == "execute":
            self._trace_end = job.id
        elif job.params.get("action") == "preview" and getattr(state, "value", state) == "succeeded":
            self._plan_pending = (job.id, time.monotonic())   # its result is stored just after this

    def _latest_plan(self) -> None:
        """At start: the newest preview job's plan, if there is one (one decode, once)."""
        try:
            jobs = self.runtime.store.list(kind="tip_path", limit=5)
        except Exception:  # noqa: BLE001 - no store (tests) or closing
            return
        preview = next((j for j in jobs if j.params.get("action") == "preview" and j.state.value == "succeeded"
                        and isinstance(j.result, dict) and "preview" in j.result), None)
        if preview is not None:
            self._show_plan(preview.result)
            self._plan_job = preview.id          # after it is drawn: readers take it as "shown"

    def _watch_jobs(self, snap) -> None:
        if self._trace_start is not None:
            self._trace_job, self._trace_start = self._trace_start, None
            self._trace_points = []
        if self._trace_end is not None:
            if self._trace_end == self._trace_job:
                self._trace_job = None                 # keep the trace on screen; stop extending it
            self._trace_end = None
        pending = self._plan_pending
        if pending is None or self.runtime.store is None:
            return
        job_id, since = pending
        job = self.runtime.store.get(job_id)
        if job is not None and job.state.value == "succeeded" and isinstance(job.result, dict) \
                and "preview" in job.result:
            self._plan_pending = None
            self._show_plan(job.result)
            self._plan_job = job_id              # after it is drawn: readers take it as "shown"
        elif time.monotonic() - since > 5.0:
            self._plan_pending = None

    def _show_plan(self, result: dict) -> None:
        pv = result["preview"]
        tips = np.asarray(pv["tip"], dtype=float)
        centres = np.asarray(pv["joint_centers"], dtype=float)          # (n, 7, 3), world
        table = np.asarray(pv["table"], dtype=float)
        feasible = bool(result.get("report", {}).get("feasible", True))
        self._path.points = polyline_segments(tips).astype(np.float32)
        self._path.colors = np.asarray(PATH_COLOUR if feasible else PATH_BAD_COLOUR, dtype=np.uint8)
        idx = np.unique(np.linspace(0, len(centres) - 1, min(24, len(centres))).round().astype(int))
        segs = [polyline_segments(np.vstack([[table[i], 0.0, 0.0], centres[i]])) for i in idx]
        self._swept.points = np.concatenate(segs).astype(np.float32)
        self._plan_preview = {"times": np.asarray(pv["times"], dtype=float), "centres": centres, "table": table}
        view = self.state.view
        self._path.visible = view["path"]
        self._swept.visible = view["swept"]

    def _animate(self) -> None:
        if self._play_requested is not None and self._plan_preview is not None:
            self._anim = (time.monotonic(), self._plan_preview)
            self._play_requested = None
        elif self._play_requested is not None and time.monotonic() - self._play_requested > 10.0:
            self._play_requested = None                  # no plan came: forget the request
        if self._anim is None:
            return
        started, pv = self._anim
        t = time.monotonic() - started
        times = pv["times"]
        if t > times[-1] + 1.0:
            self._anim = None
            self._preview.visible = False
            return
        k = int(np.clip(np.searchsorted(times, t), 0, len(times) - 1))
        pts = np.vstack([[pv["table"][k], 0.0, 0.0], pv["centres"][k]])
        self._preview.points = polyline_segments(pts).astype(np.float32)
        self._preview.visible = True

    # ------------------------------------------------------------------ camera
    CAMERA_PRESETS = ("arm", "tip", "top", "side", "travel")

    def camera_preset(self, name: str) -> tuple[tuple, tuple]:
        """Camera position and look-at point (world, m) of a preset, from the commanded pose:
        ``arm`` three-quarter view of the arm, ``tip`` close to the tip, ``top`` from above,
        ``side`` from -Y, ``travel`` the whole table travel."""
        loop = self.runtime.loop
        snap = None if loop is None else loop.snapshot
        p = self.params
        angles = np.zeros((6, 2)) if snap is None else np.asarray(snap.desired_angles)
        table = p.table_travel[0] if snap is None else float(snap.table_desired)
        centres = pose_from_angles(angles, p).joint_centers + table * _X
        tip = centres[-1]
        mid = np.array([table + 0.5 * float(centres[-1, 0] - table), 0.0, 0.0])
        if name == "tip":
            position, look_at = tip + (0.10, -0.32, 0.16), tip + (-0.08, 0.0, -0.02)
        elif name == "top":
            position, look_at = mid + (0.0, -0.06, 1.05), mid
        elif name == "side":
            position, look_at = mid + (0.0, -0.95, 0.04), mid
        elif name == "travel":
            lo, hi = p.table_travel
            centre = np.array([0.5 * (lo - 0.2 + hi + float(p.link_length_array().sum())), 0.0, 0.0])
            position, look_at = centre + (0.25, -0.95, 0.45), centre + (-0.05, 0.0, -0.04)
        elif name == "arm":
            position, look_at = mid + (0.3, -0.62, 0.32), mid + (0.0, 0.0, -0.04)
        else:
            raise ValueError(f"unknown camera preset {name!r}; use one of {', '.join(self.CAMERA_PRESETS)}")
        return tuple(float(v) for v in position), tuple(float(v) for v in look_at)

    def set_camera(self, name: str) -> int:
        """Move every connected client's camera to a preset; the number of clients moved."""
        position, look_at = self.camera_preset(name)
        clients = list(self.server.get_clients().values())
        for client in clients:
            with client.atomic():
                client.camera.look_at = look_at
                client.camera.position = position
        return len(clients)

    # ------------------------------------------------------------------ lifecycle
    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self._gizmo_owner is not None:
            self.teleop.end("the 3D scene stopped", owner=self._gizmo_owner)
        self.server.stop()



# ---------------------------------------------------------------------------- viser's connections
# viser (1.1) has no public hook that sees a connection's handshake. These reach its WebSocket
# server, where each connection's request is kept, and fail loudly at start if viser changes:
# then the scene does not start, rather than start without checking its clients.
def _websock_server(server):
    ws = getattr(server, "_websock_server", None)
    if ws is None or not hasattr(ws, "_live_connections") or not hasattr(ws, "on_client_connect"):
        import viser

        raise RuntimeError(f"viser {viser.__version__} does not expose its connections as 1.1 did: the 3D "
                           f"scene cannot check who connects to it (pin viser 1.1)")
    return ws


def _on_raw_connect(server, admit) -> None:
    """``await admit(client_id, headers)`` for every new connection, before any of its messages is
    handled; a False answer closes it (code 1008)."""
    ws = _websock_server(server)

    async def check(conn) -> None:
        connection = ws._live_connections.get(conn.client_id)
        request = getattr(connection, "request", None)
        if connection is None:
            return
        if request is None or not await admit(conn.client_id, request.headers):
            await connection.close(1008, "connect through the console's /scene/ (token and lease checked there)")

    ws.on_client_connect(check)


def _on_raw_disconnect(server, forget) -> None:
    _websock_server(server).on_client_disconnect(lambda conn: forget(conn.client_id))
