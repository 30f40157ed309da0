"""The control lease: who holds it (anyone may ask), taking it, taking it over, releasing it."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from backend.api.guard import StrictJsonRoute
from backend.api.deps import Authenticated, Credentials, RuntimeDep, is_authenticated, optional_lease_id
from backend.api.routes.state import lease_info
from backend.api.schemas import LeaseRequest, LeaseResponse, LeaseStatus, WhoAmI
from backend.auth import LeaseError, secrets_equal
from fastapi import Depends
from typing import Annotated

router = APIRouter(prefix="/api/auth", tags=["auth"], route_class=StrictJsonRoute)
LeaseId = Annotated[str | None, Depends(optional_lease_id)]


@router.get("/lease", response_model=LeaseStatus, summary="who holds the control lease")
def get_lease(runtime: RuntimeDep) -> LeaseStatus:
    info = lease_info(runtime)
    return LeaseStatus(held=info is not None, holder=info)


@router.post("/lease", response_model=LeaseResponse, summary="take (or renew, or take over) the control lease",
             responses={409: {"description": "held by another operator"}})
def take_lease(body: LeaseRequest, runtime: RuntimeDep, _: Authenticated, lease_id: LeaseId) -> LeaseResponse:
    """Free: it is yours. Held, and this request sends its id as ``X-CSR-Lease``: renewed, same
    id. Held otherwise (whatever the operator name): 409 unless ``takeover``, which issues a new
    id and is logged."""
    try:
        lease = runtime.leases.acquire(body.operator, takeover=body.takeover, lease_id=lease_id)
    except LeaseError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    return LeaseResponse(operator=lease.operator, lease_id=lease.lease_id, since=lease.since)


@router.delete("/lease", response_model=LeaseStatus, summary="release the control lease")
def release_lease(runtime: RuntimeDep, _: Authenticated, lease_id: LeaseId) -> LeaseStatus:
    try:
        runtime.leases.release(lease_id)
    except LeaseError as exc:
        raise HTTPException(status.HTTP_403_FORBIDDEN, str(exc)) from None
    return LeaseStatus(held=False, holder=None)


@router.get("/whoami", response_model=WhoAmI, summary="does this request carry the token and the lease")
def whoami(runtime: RuntimeDep, credentials: Credentials, lease_id: LeaseId) -> WhoAmI:
    authenticated = is_authenticated(runtime, credentials)
    holder = runtime.leases.holder
    holds = authenticated and holder is not None and lease_id is not None and secrets_equal(holder.lease_id, lease_id)
    return WhoAmI(authenticated=authenticated, holds_lease=holds, lease=lease_info(runtime))
