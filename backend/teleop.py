"""Teleoperation of the tip with a deadman: the robot follows a tip target only while it is being moved.

A *session* starts with the first tip target from a source (the 3D scene's tip gizmo, or the
console's keyboard over the API) and lives while updates keep arriving. Each update solves
the tip inverse kinematics (``model.tip_ik.solve_tip_ik``, warm-started from the previous
solution, so the arm moves continuously) for a new joint goal. A worker thread streams the
goal to the control loop as short trajectories: each one starts where the loop's reference will
be when it is applied (position, rate and acceleration continuous) and ends at rest on the goal
(a quintic, timed within the loop's joint rate and acceleration limits), so the robot follows a
moving target smoothly and stops on it if the target stops.

The deadman, all server-side:

- the drag ends (the gizmo's ``end`` phase, or ``DELETE /api/console/teleop`` when a key is let
  go): hold at once;
- no update for :data:`DEADMAN_TIMEOUT` s (a stalled or vanished client, a frozen page): hold;
- the viser client that drags disconnects: hold;
- the loop leaves RUNNING (e-stop, protective stop), a job starts on the robot, or another
  command replaces the reference: the session ends (the robot does what that command says).

"Hold" is the loop's ``hold()``: the reference stops where it is. The sliding table does not
move during teleoperation. Targets are in the world frame (``x_arm + table * X``), m.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from backend.control.loop import ReferenceSuperseded
from backend.control.reference import synchronised_duration
from backend.deadman import (DEADMAN_TIMEOUT, TAKEN_OVER, DeadmanStream, TeleopRefused, check_can_teleoperate,
                             created_once)
from model.kinematics import cable_lengths, pose_from_angles
from model.profiles import quintic_to_rest

STREAM_RATE_HZ = 25.0     # how often a moving goal is re-sent to the loop
TAKEOVER_TOLERANCE = 0.01  # rad: the reference off our trajectory by more: someone else commands
                           # (used only with a loop that does not number its references)
_X = np.array([1.0, 0.0, 0.0])


@dataclass
class _Segment:
    """A quintic from (p0, v0, a0) to (p1, 0, 0) over ``duration`` s, starting at loop time ``t0``."""

    t0: float
    duration: float
    c: np.ndarray            # (6, 6, 2): coefficients c0..c5 of s in [0, 1]

    @classmethod
    def make(cls, t0: float, p0, v0, a0, p1, duration: float) -> "_Segment":
        return cls(t0, duration, quintic_to_rest(p0, v0, a0, p1, duration))

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, rate, acceleration (6, 2) at loop time ``t`` (held at the end)."""
        s = min(max((t - self.t0) / self.duration, 0.0), 1.0)
        c = self.c
        p = c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * (c[4] + s * c[5]))))
        if s >= 1.0:
            z = np.zeros_like(p)
            return p, z, z.copy()
        dp = c[1] + s * (2 * c[2] + s * (3 * c[3] + s * (4 * c[4] + s * 5 * c[5])))
        ddp = 2 * c[2] + s * (6 * c[3] + s * (12 * c[4] + s * 20 * c[5]))
        return p, dp / self.duration, ddp / self.duration**2

    def peaks(self) -> tuple[float, float]:
        s = np.linspace(0.0, 1.0, 41)[:, None, None]
        c = self.c
        dp = c[1] + s * (2 * c[2] + s * (3 * c[3] + s * (4 * c[4] + s * 5 * c[5])))
        ddp = 2 * c[2] + s * (6 * c[3] + s * (12 * c[4] + s * 20 * c[5]))
        return float(np.abs(dp).max() / self.duration), float(np.abs(ddp).max() / self.duration**2)

    def sample(self, dt: float, skip: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Times from 0 and positions (n, 6, 2) every ``dt`` from ``skip`` s into the segment to its end."""
        skip = min(max(skip, 0.0), 0.5 * self.duration)
        n = max(2, int(math.ceil((self.duration - skip) / dt)) + 1)
        s = np.linspace(skip / self.duration, 1.0, n)[:, None, None]
        c = self.c
        p = c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * (c[4] + s * c[5]))))
        return s[:, 0, 0] * self.duration - skip, p


@dataclass
class _Session:
    owner: str                 # "viser:<client id>" or "http:<operator>"
    source: str                # "gizmo" or "keyboard"
    target: np.ndarray         # world frame, m
    goal: np.ndarray           # (6, 2) rad
    table: float
    last_update: float         # monotonic
    started: float
    dirty: bool = True
    segment: _Segment | None = None
    unreachable: str | None = None
    updates: int = 0
    last_post: float = 0.0
    reference_id: int | None = None   # the loop's id of the trajectory posted last


class Teleop(DeadmanStream):
    """Tip teleoperation of one runtime; see the module docstring."""

    name = "teleoperation"

    def __init__(self, runtime, timeout: float = DEADMAN_TIMEOUT, rate_hz: float = STREAM_RATE_HZ):
        super().__init__(runtime, timeout, rate_hz)

    # ------------------------------------------------------------------ helpers
    def _check_can_move(self):
        snap = check_can_teleoperate(self.runtime)
        follow = getattr(self.runtime, "follow_teleop", None)
        if follow is not None and follow.active_owner is not None:
            raise TeleopRefused(f"cannot teleoperate the tip: follow-the-leader teleoperation is active "
                                f"({follow.active_owner}); end that first")
        return snap

    def tip_of(self, angles, table: float) -> np.ndarray:
        """World-frame tip position (3,) m of ``angles`` (6, 2) with the table at ``table`` m."""
        return pose_from_angles(np.asarray(angles), self.runtime.params).joint_centers[-1] + table * _X

    def _solve(self, target: np.ndarray, start: np.ndarray, table: float) -> np.ndarray:
        from model.tip_ik import solve_tip_ik

        return solve_tip_ik(target - table * _X, start, self.runtime.params)

    # ------------------------------------------------------------------ input (any thread)
    def update(self, position, *, owner: str, source: str = "gizmo") -> dict:
        """A new tip target (world, m) from ``owner``: starts or refreshes its session.

        Raises :class:`TeleopRefused` (409) when the robot cannot be teleoperated now and (422)
        when the target is not reachable (a running session stays, holding its previous goal;
        a session this target would have started is not started).
        """
        target = np.asarray(position, dtype=float)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise TeleopRefused(f"tip target must be 3 finite numbers (m); got {position!r}", 422)
        with self._lock:
            if self._closed:
                raise TeleopRefused("the service is stopping", 503)
            session = prior = self._session
            new = session is None or session.owner != owner
            if new:
                session = self._begin(owner, source)
            now = time.monotonic()
            session.last_update = now
            session.updates += 1
            session.target = target
            try:
                goal = self._solve(target, session.goal, session.table)
            except ValueError as exc:
                session.unreachable = str(exc)
                if new:                      # refused before it started: nothing is left behind
                    self._session = prior
                raise TeleopRefused(str(exc), 422) from None
            session.unreachable = None
            if np.abs(goal - session.goal).max() > 1e-6:
                session.goal = goal
                session.dirty = True
            return self._status(session)

    def nudge(self, delta, *, owner: str, source: str = "keyboard") -> dict:
        """Move the session's target by ``delta`` (3,) m (a session starts at the commanded tip)."""
        d = np.asarray(delta, dtype=float)
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            raise TeleopRefused(f"delta must be 3 finite numbers (m); got {delta!r}", 422)
        if np.abs(d).max() > 0.05:
            raise TeleopRefused(f"a teleoperation step may be at most 50 mm; got {np.round(d * 1e3, 1).tolist()} mm",
                                422)
        with self._lock:
            session = self._session
            if session is None or session.owner != owner:
                session = self._begin(owner, source)
            return self.update(session.target + d, owner=owner, source=source)

    def _begin(self, owner: str, source: str) -> _Session:
        snap = self._check_can_move()
        if not snap.reference_done and (self._session is None or self._session.segment is None):
            raise TeleopRefused("cannot teleoperate: the robot is moving; wait for the motion to end or hold")
        previous = self._session
        if previous is not None and previous.segment is not None:
            goal, table = previous.goal.copy(), previous.table       # a new owner continues from there
        else:
            goal, table = np.array(snap.desired_angles, dtype=float), float(snap.table_desired)
        now = time.monotonic()
        session = _Session(owner=owner, source=source, target=self.tip_of(goal, table), goal=goal, table=table,
                           last_update=now, started=now, dirty=False,
                           segment=None if previous is None else previous.segment,
                           reference_id=None if previous is None else previous.reference_id)
        self._session = session
        self._start_worker()
        return session

    def end(self, reason: str = "drag ended", *, owner: str | None = None, stop: bool = True) -> bool:
        """End the session (only ``owner``'s, if given) and, with ``stop``, hold the robot; False if
        there was none."""
        with self._lock:
            session = self._session
            if session is None or (owner is not None and session.owner != owner):
                return False
            self._session = None
            self.last_end = {"reason": reason, "time": time.time(), "held": stop, "owner": session.owner}
        # hold what this session set moving, and only that: a session that never moved the robot,
        # or whose last segment another command has replaced since, leaves the robot as it is
        with self._post_lock:                  # a segment in flight lands first (and is the one held)
            reference_id = session.reference_id
        if stop and self.loop is not None and reference_id is not None:
            try:
                self.loop.hold(supersedes=reference_id)
            except ReferenceSuperseded:
                pass
            except Exception:  # noqa: BLE001 - the loop is stopping: nothing to hold
                pass
        self._log_end(reason)
        return True

    # ------------------------------------------------------------------ status
    def _status(self, session: _Session | None) -> dict:
        if session is None:
            return {"active": False, "last_end": self.last_end, "timeout_s": self.timeout}
        return {"active": True, "owner": session.owner, "source": session.source,
                "target": session.target.tolist(), "goal_angles": session.goal.tolist(),
                "age_s": time.monotonic() - session.last_update, "updates": session.updates,
                "unreachable": session.unreachable, "timeout_s": self.timeout, "last_end": self.last_end}

    def status(self) -> dict:
        with self._lock:
            return self._status(self._session)

    @property
    def active_target(self) -> np.ndarray | None:
        session = self._session
        return None if session is None else session.target.copy()

    # ------------------------------------------------------------------ worker
    def _due(self, session: _Session) -> bool:
        return session.dirty and time.monotonic() - session.last_post >= self.period

    def _watch(self, session: _Session) -> tuple[str | None, bool]:
        reason, stop = super()._watch(session)
        if reason is not None or session.reference_id is not None:
            return reason, stop
        loop, seg = self.loop, session.segment      # a loop that does not number its references
        snap = loop.snapshot
        if seg is not None and snap.reference_time > seg.t0 + 4 * loop.period:
            expected, _, _ = seg.state(snap.reference_time)
            if np.abs(np.asarray(snap.desired_angles) - expected).max() > TAKEOVER_TOLERANCE:
                return TAKEN_OVER, False
        return None, False

    def _post(self, session: _Session) -> None:
        """The next segment towards the session's goal (called with ``_post_lock`` held)."""
        loop = self.loop
        cfg = loop.config
        with self._lock:
            goal = session.goal.copy()
            session.dirty = False
            session.last_post = time.monotonic()
        snap = loop.snapshot
        t_apply = snap.reference_time   # a trajectory posted now starts at the latest tick's reference time
        seg = session.segment
        if seg is not None:                       # continue our own trajectory smoothly
            p0, v0, a0 = seg.state(t_apply)
        else:
            p0 = np.array(snap.desired_angles, dtype=float)
            v0 = np.zeros((6, 2))
            a0 = np.zeros((6, 2))
        if np.abs(goal - p0).max() < 1e-6 and np.abs(v0).max() < 1e-6:
            return
        duration = max(synchronised_duration(p0, goal, cfg.max_joint_rate, cfg.max_joint_accel), 0.12)
        cable_limit = cfg.max_cable_speed
        dt = max(loop.period, 0.004)
        lim = self.runtime.params.joint_limit_array()
        for _ in range(10):
            new = _Segment.make(t_apply, p0, v0, a0, goal, duration)
            peak_v, peak_a = new.peaks()
            ratio = max(peak_v / cfg.max_joint_rate, math.sqrt(peak_a / cfg.max_joint_accel))
            times, angles = new.sample(dt)
            # the goal is within the limits (the tip IK keeps it so); a quintic from a moving state
            # can overshoot it on the way, and the overshoot stops at the limit instead
            angles = np.clip(angles, lim[..., 0], lim[..., 1])
            # the loop refuses cables faster than this
            speeds = np.abs(np.diff(cable_lengths(angles, self.runtime.params), axis=0)) / np.diff(times)[:, None]
            ratio = max(ratio, float(speeds.max()) / (0.9 * cable_limit))
            if ratio <= 1.0:
                break
            duration *= 1.05 * ratio
        # It agrees with the old trajectory in position, rate and acceleration at t_apply, and is
        # stamped with that time: applied a few ticks later (computing, the command channel), the
        # loop picks it up where it is by then, not from its start.
        times, angles = new.sample(dt)
        angles = np.clip(angles, lim[..., 0], lim[..., 1])
        table = np.full(len(times), session.table)
        # continuing our own reference: refused if another command issued one since (a move, a
        # hold, a job), which ends the session instead of silently overriding that command
        ref_id = loop.run_trajectory(times, angles, table, supersedes=session.reference_id, start_at=t_apply)
        session.reference_id = ref_id if isinstance(ref_id, int) else None
        session.segment = new


def teleop_of(runtime) -> Teleop:
    """The runtime's :class:`Teleop` (created on first use)."""
    return created_once(runtime, "teleop", Teleop)
