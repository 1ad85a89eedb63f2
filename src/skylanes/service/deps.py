"""Dependencies of the routes: the USS of the app and the authenticated caller."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from skylanes.service.core import Actor, Uss
from skylanes.service.security import parse_key, verify_secret

__all__ = [
    "AdminDep",
    "AuthorityDep",
    "CallerDep",
    "UssDep",
    "get_uss",
    "public_operation",
    "utc",
]

_bearer = HTTPBearer(auto_error=False, description="an operator's API key")


def get_uss(request: Request) -> Uss:
    """The USS this app serves."""
    uss: Uss = request.app.state.uss
    return uss


UssDep = Annotated[Uss, Depends(get_uss)]


def _unauthorized(detail: str) -> HTTPException:
    return HTTPException(
        status_code=status.HTTP_401_UNAUTHORIZED,
        detail=detail,
        headers={"WWW-Authenticate": "Bearer"},
    )


def caller(
    uss: UssDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Actor:
    """The operator whose key is in ``Authorization: Bearer KEY`` (401 otherwise)."""
    if credentials is None or credentials.scheme.lower() != "bearer":
        msg = "missing API key: send 'Authorization: Bearer KEY'"
        raise _unauthorized(msg)
    parsed = parse_key(credentials.credentials)
    if parsed is None:
        msg = "malformed API key"
        raise _unauthorized(msg)
    key_id, secret = parsed
    row = uss.operator_for_key(key_id)
    if row is None or not verify_secret(secret, row.key_hash) or row.disabled:
        msg = "invalid or disabled API key"
        raise _unauthorized(msg)
    return Actor(id=row.id, name=row.name, role=row.role)


CallerDep = Annotated[Actor, Depends(caller)]


def admin(actor: CallerDep) -> Actor:
    """The caller, who must be an admin (403 otherwise)."""
    if not actor.is_admin:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this needs the admin role")
    return actor


AdminDep = Annotated[Actor, Depends(admin)]


def authority(actor: CallerDep) -> Actor:
    """The caller, who must be an authority or an admin (403 otherwise)."""
    if actor.role not in ("authority", "admin"):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this needs the authority or admin role")
    return actor


AuthorityDep = Annotated[Actor, Depends(authority)]


def utc(when: dt.datetime) -> dt.datetime:
    """``when`` as an aware UTC instant (SQLite hands stored instants back naive)."""
    return when.replace(tzinfo=dt.UTC) if when.tzinfo is None else when.astimezone(dt.UTC)


def public_operation(uss: Uss, row: Any, operator: str) -> dict[str, Any]:  # noqa: ANN401
    """The ``OperationPublic`` form of an operation row."""
    return {
        "id": row.id,
        "operator": operator,
        "kind": row.kind,
        "state": row.state,
        "end_reason": row.end_reason,
        "trajectory": {
            "departure": uss.stamp(row.t0),
            "arrival": uss.stamp(row.t_end),
            "vertices": row.vertices,
            "ground": [bool(g) for g in row.ground],
        },
        "visits": [
            {
                "group": v["group"],
                "vertex": v["vertex"],
                "arrival": uss.stamp(v["arrival"]),
                "departure": uss.stamp(v["departure"]),
            }
            for v in row.visits
        ],
        "delivery_case": row.delivery_case,
        "created_at": utc(row.created_at),
        "affected_by": uss.zones.affecting(row.id),
    }
