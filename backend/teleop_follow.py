"""Follow-the-leader teleoperation: steer the tip and feed the arm in; the body follows the tip's path.

A *session* starts with the first steering update from an operator (the console's keys or
gamepad over ``POST /api/console/follow``, or a script) and lives while updates keep arriving.
An update holds the operator's command: the feed speed (m/s along the path: positive advances,
negative retracts) and the heading rates (rad/s, yaw and pitch in the tip frame). The session's
:class:`~model.planning.steering.SteeredPath` grows where the tip is steered and keeps every
joint centre on it as the table feeds; retracting slides the arm back along exactly that path,
down to where the session started.

A worker streams the motion to the control loop as short trajectories (:data:`STREAM_RATE_HZ`).
Each one starts where the loop's reference will be when it is applied (the table's position,
speed and acceleration continuous; the joint angles those of the chain on the path there) and
**ends at rest**: the feed blends to the commanded speed over :data:`BLEND_S`, then stops over
:data:`STOP_S`. While updates arrive, each trajectory replaces the last before its stop begins;
if they stop arriving (a stalled server, a dead client) the robot comes to rest on the path by
itself within ``BLEND_S + STOP_S``.

Limits are said before they bite: each trajectory looks ahead along the path it would feed; a
joint limit, the chain no longer able to follow, the table's travel, or (retracting) the
session's start shorten it so that it stops short, and the status names what stopped the feed
(``stopped_by``). Steering away or retracting is always allowed.

The deadman is the tip mode's (server-side): an explicit end, no update for
:data:`~backend.deadman.DEADMAN_TIMEOUT` s, the loop leaving RUNNING, a job on the robot, or
another command replacing the reference end the session; the first two stop it along the
path (a trajectory of the stop alone), the others leave the robot to what replaced it.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from backend.control.loop import ReferenceSuperseded
from backend.deadman import DEADMAN_TIMEOUT, DeadmanStream, TeleopRefused, check_can_teleoperate, created_once
from model.dynamics import inverse_dynamics
from model.kinematics import cable_lengths, world_joint_centres
from model.obstacles import sphere_clearances
from model.planning import PlanningError
from model.planning.steering import SteeredPath, curvature_from_steering

STREAM_RATE_HZ = 25.0      # trajectories a second while the feed runs
BLEND_S = 0.12             # s over which a trajectory's feed blends to the commanded speed
STOP_S = 0.25              # s of its stop at the end (the robot's own stop if no update comes)
LOOKAHEAD_STEP = 0.001     # m: the path is extended and checked ahead in steps of this
SAMPLE_DT = 0.005          # s between a trajectory's samples
MAX_HEADING_RATE = 1.0     # rad/s an operator may steer at
MIN_FEED = 1e-4            # m/s: slower counts as not feeding
MIN_CLEARANCE = 0.002      # m between a link tube and an obstacle before the feed stops


@dataclass
class FeedProfile:
    """The table's motion in one trajectory: from (tau0, v0, a0) at reference time ``t0`` the
    speed blends to ``v`` over ``blend`` s (a cubic in speed), then comes to rest over ``stop`` s
    (speed ``v (1 - 3u^2 + 2u^3)``). Sampled every millisecond."""

    t0: float
    times: np.ndarray          # s from t0
    tau: np.ndarray            # table, m
    speed: np.ndarray          # m/s

    @classmethod
    def make(cls, t0: float, tau0: float, v0: float, a0: float, v: float, blend: float = BLEND_S,
             stop: float = STOP_S) -> "FeedProfile":
        dt = 0.001
        t = np.arange(0.0, blend + stop + 0.5 * dt, dt)
        u = np.clip(t / blend, 0.0, 1.0)
        h00, h10, h01 = 1 - 3 * u**2 + 2 * u**3, u - 2 * u**2 + u**3, 3 * u**2 - 2 * u**3
        speed = h00 * v0 + h10 * blend * a0 + h01 * v
        w = np.clip((t - blend) / stop, 0.0, 1.0)
        speed = np.where(t <= blend, speed, v * (1 - 3 * w**2 + 2 * w**3))
        tau = tau0 + np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt)])
        return cls(t0, t, tau, speed)

    @property
    def end(self) -> float:
        return float(self.tau[-1])

    def state(self, t: float) -> tuple[float, float, float]:
        """Table position (m), speed (m/s), acceleration (m/s^2) at reference time ``t``."""
        x = min(max(t - self.t0, 0.0), float(self.times[-1]))
        tau = float(np.interp(x, self.times, self.tau))
        speed = float(np.interp(x, self.times, self.speed))
        accel = float(np.interp(x, self.times[1:], np.diff(self.speed) / np.diff(self.times)))
        if x >= self.times[-1]:
            accel = 0.0
        return tau, speed, accel


@dataclass
class _Session:
    owner: str
    path: SteeredPath
    feed: float = 0.0          # m/s, commanded
    yaw_rate: float = 0.0      # rad/s
    pitch_rate: float = 0.0
    last_update: float = 0.0
    started: float = 0.0
    updates: int = 0
    profile: FeedProfile | None = None
    reference_id: int | None = None
    stopped_by: str | None = None
    dirty: bool = True
    last_post: float = 0.0
    plan_times: deque = field(default_factory=lambda: deque(maxlen=100))   # s each post took to plan


@dataclass(frozen=True)
class _Spheres:
    """The console's obstacles as arrays: ``centres`` (K, 3) m, ``radii`` (K,) m, their names."""

    centres: np.ndarray
    radii: np.ndarray
    names: list[str]

    def clearances(self, joint_centres: np.ndarray, base: np.ndarray, link_radius: float) -> np.ndarray:
        """(K, 7) m: each link tube's exact clearance from each sphere (:func:`sphere_clearances`)."""
        return sphere_clearances(self.centres, self.radii, joint_centres, base, link_radius)


class FollowTeleop(DeadmanStream):
    """Follow-the-leader teleoperation of one runtime; see the module docstring."""

    name = "follow-the-leader"
    polls_per_period = 4

    def __init__(self, runtime, timeout: float = DEADMAN_TIMEOUT, rate_hz: float = STREAM_RATE_HZ):
        super().__init__(runtime, timeout, rate_hz)
        self.last_path: SteeredPath | None = None       # the last session's path (for a retract job)
        self._ended: tuple | None = None                # (reference id, FeedProfile) of the last stop posted
        self._obstacle_cache: tuple = (None, None)

    # ------------------------------------------------------------------ input (any thread)
    def steer(self, *, feed: float, yaw_rate: float = 0.0, pitch_rate: float = 0.0, owner: str) -> dict:
        """The operator's command (feed m/s, heading rates rad/s); starts or refreshes ``owner``'s
        session. :class:`TeleopRefused` (409) when the robot cannot be teleoperated now, (422) for
        a command out of bounds."""
        params = self.runtime.params
        for name, value, bound, unit in (("feed", feed, params.table_max_speed, "m/s"),
                                         ("yaw_rate", yaw_rate, MAX_HEADING_RATE, "rad/s"),
                                         ("pitch_rate", pitch_rate, MAX_HEADING_RATE, "rad/s")):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and abs(value) <= bound):
                raise TeleopRefused(f"{name} must be a number within +-{bound:g} {unit}; got {value!r}", 422)
        with self._lock:
            if self._closed:
                raise TeleopRefused("the service is stopping", 503)
            session = self._session
            if session is not None and session.owner != owner:
                self.end(f"{owner} took over", owner=session.owner)
                session = None
            if session is None:
                session = self._begin(owner)
            session.feed, session.yaw_rate, session.pitch_rate = float(feed), float(yaw_rate), float(pitch_rate)
            session.last_update = time.monotonic()
            session.updates += 1
            session.dirty = True
            return self._status(session)

    def _begin(self, owner: str) -> _Session:
        snap = check_can_teleoperate(self.runtime)
        tip = getattr(self.runtime, "teleop", None)
        if tip is not None and tip.active_owner is not None:
            raise TeleopRefused("cannot start follow-the-leader: the tip is being teleoperated "
                                f"({tip.active_owner}); end that first")
        ended = self._ended                                 # the last session's stop, if still running
        ours = ended is not None and ended[0] is not None and self.loop.last_reference_id == ended[0]
        if not snap.reference_done and not ours:
            raise TeleopRefused("cannot teleoperate: the robot is moving; wait for the motion to end or hold")
        angles, table = np.array(snap.desired_angles, dtype=float), float(snap.table_desired)
        path = self._continued_path(angles, table)
        now = time.monotonic()
        session = _Session(owner=owner, path=path, last_update=now, started=now)
        if ours and path is self.last_path and not snap.reference_done:
            # the last session's stop is still under way on this path: take it over where it is
            session.reference_id, session.profile = ended[0], ended[1]
        self._session = session
        self._start_worker()
        return session

    def _continued_path(self, angles: np.ndarray, table: float) -> SteeredPath:
        """The last session's path if the robot is still on it (a new owner, a new session after a
        pause, continue it: a retract then goes back to where the first started), else a new one."""
        last = self.last_path
        if last is not None and last.start_table <= table <= last.fed_to + 1e-9:
            try:
                if np.abs(last.pose_at([table])[0] - angles).max() < 1e-6:
                    last.move_to(table)
                    return last
            except (ValueError, PlanningError):
                pass
        try:
            return SteeredPath(angles, table, self.runtime.params)
        except ValueError as exc:
            raise TeleopRefused(f"cannot start follow-the-leader here: {exc}", 409) from None

    def end(self, reason: str = "stopped by the operator", *, owner: str | None = None, stop: bool = True) -> bool:
        """End the session (only ``owner``'s, if given); ``stop``: bring the robot to rest along the path."""
        with self._lock:
            session = self._session
            if session is None or (owner is not None and session.owner != owner):
                return False
            self._session = None
            self.last_end = {"reason": reason, "time": time.time(), "stopped": stop, "owner": session.owner}
            self.last_path = session.path
        with self._post_lock:
            if stop and session.reference_id is not None:
                try:
                    self._post_motion(session, 0.0)
                    self._ended = (session.reference_id, session.profile)
                except ReferenceSuperseded:
                    pass
                except Exception:  # noqa: BLE001 - the loop refused or is stopping: hold instead
                    try:
                        self.loop.hold(supersedes=session.reference_id)
                    except Exception:  # noqa: BLE001
                        pass
        self._log_end(reason)
        return True

    # ------------------------------------------------------------------ status
    def _status(self, session: _Session | None) -> dict:
        if session is None:
            return {"active": False, "timeout_s": self.timeout, "last_end": self.last_end}
        steered = session.path
        path = steered.path                                 # (a copy: read once)
        plans = list(session.plan_times)                    # (a copy: the worker appends)
        hi = self.runtime.params.table_travel[1]
        return {"active": True, "owner": session.owner, "feed": session.feed, "yaw_rate": session.yaw_rate,
                "pitch_rate": session.pitch_rate, "age_s": time.monotonic() - session.last_update,
                "updates": session.updates, "timeout_s": self.timeout, "stopped_by": session.stopped_by,
                "start_table": steered.start_table, "fed": steered.fed, "path_length": path.length,
                "table_travel_left": hi - steered.table, "min_bend_radius": steered.min_radius,
                "curvature": steered.curvature.tolist(), "heading": steered.tip_frame.T.tolist(),
                "plan_time": ({"median": float(np.median(plans)), "max": max(plans), "period": self.period}
                              if plans else None),
                "tip": steered.centres[-1].tolist(),
                **self._live_view(path), "last_end": self.last_end}

    def _live_view(self, path) -> dict:
        """The body against its path and the obstacles now: the measured joint centres' (and, on
        the simulator, the true ones') largest distance from the path, and the least clearance of
        the measured link tubes to an obstacle (m; None when there is nothing to measure)."""
        params = self.runtime.params
        snap = self.loop.snapshot if self.loop is not None else None
        if snap is None:
            return {}
        measured = world_joint_centres(np.asarray(snap.measured_angles), float(snap.table_measured), params)
        out = {"deviation_measured": float(path.closest(measured[1:])[1].max()), "deviation_true": None,
               "clearance": None}
        truth = self.loop.truth()
        if truth is not None:
            true = world_joint_centres(np.asarray(truth.angles), float(truth.table_position), params)
            out["deviation_true"] = float(path.closest(true[1:])[1].max())
        obstacles = self._obstacles()
        if obstacles is not None:
            base = np.array([float(snap.table_measured), 0.0, 0.0])
            out["clearance"] = float(obstacles.clearances(measured, base, params.disc_radius).min())
        return out

    def status(self) -> dict:
        with self._lock:
            return self._status(self._session)

    @property
    def current_path(self) -> SteeredPath | None:
        """The active session's path (None without one)."""
        session = self._session
        return None if session is None else session.path

    # ------------------------------------------------------------------ worker
    def _due(self, session: _Session) -> bool:
        return ((abs(session.feed) >= MIN_FEED or session.dirty)
                and time.monotonic() - session.last_post >= self.period)

    def _post(self, session: _Session) -> None:
        started = time.perf_counter()
        self._post_motion(session, session.feed)
        session.plan_times.append(time.perf_counter() - started)

    # ------------------------------------------------------------------ planning one trajectory
    def _post_motion(self, session: _Session, feed: float) -> None:
        """Plan and post the next trajectory at ``feed`` m/s (0: the stop alone); see the module
        docstring. Called with ``_post_lock`` held."""
        loop = self.loop
        session.dirty = False
        session.last_post = time.monotonic()
        snap = loop.snapshot
        t_apply = snap.reference_time
        path = session.path
        if session.profile is not None:
            tau0, v0, a0 = session.profile.state(t_apply)
        else:
            tau0, v0, a0 = float(snap.table_desired), 0.0, 0.0
        if session.profile is None and abs(feed) < MIN_FEED:
            return                                          # nothing moving, nothing asked
        tau0 = min(max(tau0, path.start_table), path.fed_to)
        path.move_to(tau0)
        profile = FeedProfile.make(t_apply, tau0, v0, a0, feed)
        stopped_by = None
        if profile.end > tau0 + 1e-9:                       # feeding: extend the path ahead, checking it
            if feed >= MIN_FEED:
                kappa = curvature_from_steering(session.yaw_rate, session.pitch_rate, feed)
            else:                                           # coming to rest: no new steering
                kappa = path.curvature
            reach, stopped_by = self._extend_ahead(path, kappa, profile.end, max(feed, v0))
            if profile.end > reach:
                profile = self._fitted(t_apply, tau0, v0, a0, feed, reach)
        if profile.tau.min() < path.start_table:            # retracting past the start: stop at it
            profile = self._fitted(t_apply, tau0, v0, a0, feed, path.start_table)
            stopped_by = stopped_by or "the start of the path (retracted all the way)"
        at_start = profile.end < path.start_table + 1e-6
        session.stopped_by = stopped_by
        times = np.arange(0.0, float(profile.times[-1]) + 1e-9, max(loop.period, SAMPLE_DT))
        taus = np.interp(times, profile.times, profile.tau)
        taus = np.clip(taus, path.start_table, path.fed_to)
        if at_start:                                        # land on the start exactly (the fitted
            taus[-1] = path.start_table                     # profile's end is within a micron of it)
        angles = path.pose_at(taus)
        ref_id = loop.run_trajectory(times, angles, taus, supersedes=session.reference_id, start_at=t_apply)
        session.reference_id = ref_id if isinstance(ref_id, int) else None
        session.profile = profile

    def _extend_ahead(self, path: SteeredPath, kappa: np.ndarray, target: float, speed: float
                      ) -> tuple[float, str | None]:
        """Extend ``path`` from its tip towards table ``target`` (m), steering towards curvature
        ``kappa`` (2,) 1/m, in steps of :data:`LOOKAHEAD_STEP`, at most ``speed`` m/s; returns how
        far it got (table, m) and what stopped it, if anything."""
        speed = max(abs(speed), MIN_FEED)
        params = self.runtime.params
        hi = params.table_travel[1]
        cable_limit = 0.9 * self.loop.config.max_cable_speed
        last = cable_lengths(path.angles, params)
        while path.table < target - 1e-12:
            ds = min(LOOKAHEAD_STEP, target - path.table)
            if path.table + ds > hi:
                return path.table, f"the table's travel (at {hi * 1e3:.0f} mm)"
            try:
                angles = path.advance(ds, kappa)
            except ValueError as exc:                       # a PlanningError, or the table's travel
                return path.table, str(exc)
            # cables must not need more than the drives' speed at this feed
            lengths = cable_lengths(angles, params)
            if float(np.abs(lengths - last).max()) / ds * speed > cable_limit:
                return path.table - ds, (f"the cable speed this bend needs at {speed * 1e3:.0f} mm/s "
                                         f"(feed slower)")
            why = self._pose_problem(angles, path.table, path.centres)
            if why is not None:
                return path.table - ds, why
            last = lengths
        return path.table, None

    def _pose_problem(self, angles: np.ndarray, table: float, centres: np.ndarray) -> str | None:
        """What forbids the chain at ``angles`` (6, 2) rad, table ``table`` m, joint centres
        ``centres`` (7, 3) m world: a cable tension outside [T_min, T_max] by the model (at rest),
        or a link touching an obstacle."""
        params = self.runtime.params
        inv = inverse_dynamics(angles, np.zeros((6, 2)), np.zeros((6, 2)), params)
        t_min, t_max = self.runtime.tension_window()
        j = int(np.argmax(inv.tensions))
        if inv.problems or inv.tensions[j] > t_max:
            return (f"cable C{j + 1} would need {inv.tensions[j]:.0f} N there (T_max {t_max:.0f} N)" if not inv.problems
                    else f"the inverse dynamics cannot hold the pose there: {inv.problems[0]}")
        j = int(np.argmin(inv.tensions))
        if inv.tensions[j] < t_min:
            return f"cable C{j + 1} would go slack there ({inv.tensions[j]:.1f} N, T_min {t_min:.1f} N)"
        obstacles = self._obstacles()
        if obstacles is not None:
            clear = obstacles.clearances(centres, np.array([table, 0.0, 0.0]), params.disc_radius)   # (K, 7)
            k, link = np.unravel_index(int(np.argmin(clear)), clear.shape)
            if clear[k, link] < MIN_CLEARANCE:
                return (f"obstacle {obstacles.names[k]}: link {link} would come within "
                        f"{max(clear[k, link], 0.0) * 1e3:.1f} mm of it (the feed stops {MIN_CLEARANCE * 1e3:.0f} mm short)")
        return None

    def _obstacles(self) -> _Spheres | None:
        """The console's obstacles (spheres, world frame) as arrays, rebuilt when they change; None
        without any."""
        console = self.runtime.console
        if self._obstacle_cache[0] != console.version:
            spheres = list(console.obstacles)
            self._obstacle_cache = (console.version, _Spheres(
                np.array([o.center for o in spheres], dtype=float).reshape(-1, 3),
                np.array([o.radius for o in spheres], dtype=float), [o.name for o in spheres]) if spheres else None)
        return self._obstacle_cache[1]

    @staticmethod
    def _fitted(t_apply, tau0, v0, a0, feed, bound) -> FeedProfile:
        """The profile from (tau0, v0, a0) whose end lands on ``bound`` (m) or short of it: the
        commanded speed scaled down (the distance is linear in it), at most to a stop."""
        base = FeedProfile.make(t_apply, tau0, v0, a0, 0.0)
        per = FeedProfile.make(t_apply, tau0, v0, a0, 1.0).end - base.end     # m per m/s: (blend + stop) / 2
        # the speed that lands on the bound; never faster than commanded or than it moves now (a
        # bound inside the stopping distance backs off to it rather than run past it)
        limit = max(abs(feed), abs(v0))
        v = min(max((bound - base.end) / per, -limit), limit)
        return FeedProfile.make(t_apply, tau0, v0, a0, v)


def follow_teleop_of(runtime) -> FollowTeleop:
    """The runtime's :class:`FollowTeleop` (created on first use)."""
    return created_once(runtime, "follow_teleop", FollowTeleop)
