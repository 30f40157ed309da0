"""Dependencies of the routers: the runtime, the operator token, the control lease."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from backend.auth import Lease, LeaseError, token_matches
from backend.control.snapshot import LoopState
from backend.runtime import Runtime

_bearer = HTTPBearer(auto_error=False, description="the operator token (see `csr serve` output or data_dir/token)")
_lease_header = APIKeyHeader(name="X-CSR-Lease", auto_error=False,
                             description="the lease id returned by POST /api/auth/lease")


def get_runtime(request: Request) -> Runtime:
    runtime = getattr(request.app.state, "runtime", None)
    if runtime is None or runtime.loop is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the service is starting or stopping")
    return runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def require_token(runtime: RuntimeDep,
                  credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
    if credentials is None or not token_matches(runtime.token, credentials.credentials):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED,
                            "this command needs the operator token: send 'Authorization: Bearer <token>'",
                            headers={"WWW-Authenticate": "Bearer"})


Authenticated = Annotated[None, Depends(require_token)]


def require_lease(runtime: RuntimeDep, _: Authenticated,
                  lease_id: Annotated[str | None, Depends(_lease_header)]) -> Lease:
    try:
        return runtime.leases.check(lease_id)
    except LeaseError as exc:
        raise HTTPException(status.HTTP_403_FORBIDDEN, str(exc)) from None


Operator = Annotated[Lease, Depends(require_lease)]


def optional_lease_id(lease_id: Annotated[str | None, Depends(_lease_header)]) -> str | None:
    return lease_id


def is_authenticated(runtime: Runtime, credentials: HTTPAuthorizationCredentials | None) -> bool:
    return credentials is not None and token_matches(runtime.token, credentials.credentials)


Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def require_running(runtime: Runtime, what: str) -> None:
    """409 unless the loop runs (after an e-stop or a trip, commands wait for a reset)."""
    lost = runtime.loop.lost
    if lost is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"cannot {what}: {lost}")
    snap = runtime.loop.snapshot
    if snap is None or snap.state is not LoopState.RUNNING:
        state = "starting" if snap is None else snap.state.value
        why = "" if snap is None or not snap.trips else " (" + "; ".join(t.message for t in snap.trips) + ")"
        raise HTTPException(status.HTTP_409_CONFLICT, f"cannot {what}: the control loop is {state}{why}; "
                            f"reset it first (POST /api/commands/reset)")


def require_robot_free(runtime: Runtime, what: str) -> None:
    busy = runtime.jobs.robot_busy() if runtime.jobs is not None else None
    if busy is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"cannot {what}: job {busy} is running on the robot "
                            f"(cancel it with POST /api/jobs/{busy}/cancel)")
