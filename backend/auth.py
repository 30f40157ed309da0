"""Access control: the operator token and the control lease.

- **Token.** Every request that changes anything carries ``Authorization: Bearer <token>``.
  The token is the configured one (``Settings.token``), else the one stored in
  ``data_dir/token``, else a new one generated at first start (stored with mode 0600 and
  printed once by ``csr serve``). Without it the API and the telemetry are read-only: command
  endpoints answer 401.
- **Lease.** Commands that move the robot or change its settings also need the control lease:
  one operator holds it at a time. ``POST /api/auth/lease {"operator": "ana"}`` takes it when
  it is free and returns a lease id to send as ``X-CSR-Lease``. The lease id is a bearer
  secret: renewing the lease means presenting it, and nobody is ever handed another
  operator's id (the holder's name is public, so a name proves nothing). While someone holds
  it the answer is 409 naming the holder, whatever name is asked for; taking it over is an
  explicit ``{"operator": "ben", "takeover": true}``, which issues a new id and is logged.
  Anyone may read who holds it. A command with the token but without the current lease id
  answers 403. The e-stop needs the token only.
"""

from __future__ import annotations

import hmac
import os
import secrets
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable


def load_or_create_token(configured: str | None, path: Path) -> tuple[str, bool]:
    """The operator token and whether it was generated just now (then show it once).

    A token file readable by others than its owner is made private (mode 0600) when read."""
    if configured:
        return configured, False
    if path.is_file():
        token = path.read_text().strip()
        if token:
            make_private(path)
            return token, False
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(24)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)             # O_CREAT's mode applies to a new file only
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token, True


def make_private(path: Path) -> None:
    """Owner-only access (0600) to ``path``, if it exists and we own it."""
    try:
        if path.stat().st_mode & 0o077:
            os.chmod(path, 0o600)
    except (FileNotFoundError, PermissionError):
        pass


def token_matches(expected: str, given: str | None) -> bool:
    return given is not None and secrets_equal(expected, given)


def secrets_equal(secret: str, given: str) -> bool:
    """Constant-time comparison of two secrets (text)."""
    return hmac.compare_digest(secret.encode(), given.encode())


def bearer_token(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header, or None."""
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return None
    return value.strip()


@dataclass(frozen=True)
class Lease:
    operator: str
    lease_id: str
    since: float        # wall clock, s since the epoch
    last_used: float    # monotonic, s


class LeaseError(Exception):
    """A lease request or check that fails; ``holder`` is the current lease (or None)."""

    def __init__(self, message: str, holder: Lease | None):
        super().__init__(message)
        self.holder = holder


class LeaseManager:
    """The one control lease; thread-safe."""

    def __init__(self, timeout: float | None = None,
                 on_change: Callable[[str, Lease | None, Lease | None], None] | None = None):
        self._timeout = timeout
        self._lease: Lease | None = None
        self._lock = threading.Lock()
        self._listener = on_change

    def _on_change(self, kind: str, lease: Lease | None, previous: Lease | None) -> None:
        if self._listener is not None:
            self._listener(kind, lease, previous)

    def _expire(self) -> None:
        if (self._lease is not None and self._timeout is not None
                and time.monotonic() - self._lease.last_used > self._timeout):
            self._lease = None

    @property
    def holder(self) -> Lease | None:
        with self._lock:
            self._expire()
            return self._lease

    def acquire(self, operator: str, takeover: bool = False, lease_id: str | None = None) -> Lease:
        """Take the lease when it is free; renew it when ``lease_id`` is the current one; take it
        over from its holder only with ``takeover``; else raise :class:`LeaseError` (409).

        A renewal keeps the id (and the holder's name); every other outcome issues a new id and
        is reported to ``on_change(kind, lease, previous)`` with kind "taken" or "takeover".
        """
        with self._lock:
            self._expire()
            current = self._lease
            if current is not None and lease_id is not None and secrets_equal(current.lease_id, lease_id):
                self._lease = replace(current, last_used=time.monotonic())
                return self._lease
            if current is not None and not takeover:
                raise LeaseError(f"the control lease is held by {current.operator!r} since "
                                 f"{time.strftime('%H:%M:%S', time.localtime(current.since))}; "
                                 f"renew it by sending its id as X-CSR-Lease, or take it over with "
                                 f"takeover=true", current)
            self._lease = lease = Lease(operator, secrets.token_urlsafe(16), time.time(), time.monotonic())
        self._on_change("takeover" if current is not None else "taken", lease, current)
        return lease

    def release(self, lease_id: str | None) -> None:
        with self._lock:
            previous = self._check(lease_id)
            self._lease = None
        self._on_change("released", None, previous)

    def check(self, lease_id: str | None) -> Lease:
        """The current lease if ``lease_id`` is it (and mark it used), else raise LeaseError."""
        with self._lock:
            return self._check(lease_id)

    def _check(self, lease_id: str | None) -> Lease:
        self._expire()
        current = self._lease
        if current is None:
            raise LeaseError("this command needs the control lease: take it with POST /api/auth/lease", None)
        if lease_id is None or not secrets_equal(current.lease_id, lease_id):
            raise LeaseError(f"the control lease is held by {current.operator!r}; send its id as X-CSR-Lease "
                             f"or take it over with POST /api/auth/lease (takeover=true)", current)
        self._lease = replace(current, last_used=time.monotonic())
        return self._lease
