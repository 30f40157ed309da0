"""Who may act in the 3D scene: per-console capabilities for the viser scene.

The viser server listens on loopback only and accepts connections from the service's own
proxy only (``backend/api/routes/scene.py`` forwards ``/scene/...`` to it and adds
:attr:`SceneSessions.proxy_secret` to the handshake). A console that has the operator token
mints a *scene session* (``POST /api/console/scene-session``): an unguessable id in the path of
its 3D view (``/scene/s/<id>/``), bound to the control lease the console holds, if any, and
rebound whenever that changes. ``/scene/`` without a session is a view: it shows the robot and
the camera moves, but nothing it sends can change anything.

The scene (:class:`backend.scene.ConsoleScene`) asks :meth:`SceneSessions.may_control` on every
gizmo drag and click: only a session bound to the current lease may act, the same rule as the
REST API's token and lease. Thread-safe.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

from backend.auth import LeaseManager, secrets_equal

MAX_SESSIONS = 64          # minted by token holders only; the least recently used is forgotten first


@dataclass
class SceneSession:
    id: str
    lease_id: str | None       # the control lease it acts for (None: view only)
    created: float             # s since the epoch
    last_used: float           # monotonic s


class SceneSessions:
    """See the module docstring."""

    def __init__(self, leases: LeaseManager, max_sessions: int = MAX_SESSIONS):
        self.leases = leases
        self.proxy_secret = secrets.token_urlsafe(32)
        self._max = max_sessions
        self._sessions: OrderedDict[str, SceneSession] = OrderedDict()
        self._lock = threading.Lock()

    def mint(self, lease_id: str | None) -> SceneSession:
        """A new session acting for ``lease_id`` (already checked by the caller) or view only."""
        with self._lock:
            session = SceneSession(secrets.token_urlsafe(18), lease_id, time.time(), time.monotonic())
            self._sessions[session.id] = session
            while len(self._sessions) > self._max:
                self._sessions.popitem(last=False)
            return session

    def bind(self, session_id: str, lease_id: str | None) -> SceneSession | None:
        """Make ``session_id`` act for ``lease_id`` (None: view only); None if there is no such session."""
        with self._lock:
            session = self._find(session_id)
            if session is not None:
                session.lease_id = lease_id
            return session

    def get(self, session_id: str) -> SceneSession | None:
        with self._lock:
            return self._find(session_id)

    def _find(self, session_id: str) -> SceneSession | None:
        session = self._sessions.get(session_id)
        if session is not None:
            session.last_used = time.monotonic()
            self._sessions.move_to_end(session_id)
        return session

    def may_control(self, session_id: str | None) -> bool:
        """True when ``session_id`` is a session bound to the control lease in force now."""
        if session_id is None:
            return False
        with self._lock:
            session = self._sessions.get(session_id)
        holder = self.leases.holder
        return (session is not None and session.lease_id is not None and holder is not None
                and secrets_equal(holder.lease_id, session.lease_id))

    def is_proxy(self, secret: str | None) -> bool:
        return secret is not None and secrets_equal(self.proxy_secret, secret)
