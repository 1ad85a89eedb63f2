"""Dependencies of the routes: the USS of the app and the authenticated caller.

They are coroutines: FastAPI runs a plain function dependency in a worker thread, a
hand-off per dependency and request. A key found in the cache is checked on the event
loop; only one that must be read from storage goes to a worker thread.
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any

import anyio.to_thread
from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.exc import SQLAlchemyError

from skylanes.errors import StorageError
from skylanes.service.core import Actor, KeyRecord, Uss
from skylanes.service.security import parse_key, verify_secret

__all__ = [
    "AdminDep",
    "AuthorityDep",
    "CallerDep",
    "OptionalCallerDep",
    "UssDep",
    "authenticate",
    "authenticate_cached",
    "authenticated",
    "get_uss",
    "public_event",
    "public_operation",
    "runs",
    "utc",
]

_bearer = HTTPBearer(auto_error=False, description="an operator's API key")


async def get_uss(request: Request) -> Uss:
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


def _credentials(authorization: str | None) -> tuple[str, str]:
    """``(key id, secret)`` of the ``Authorization`` header value (401 otherwise)."""
    scheme, _, key = (authorization or "").strip().partition(" ")
    if not scheme:
        msg = "missing API key: send 'Authorization: Bearer KEY'"
        raise _unauthorized(msg)
    if scheme.lower() != "bearer":
        msg = f"the Authorization scheme must be Bearer, not {scheme!r}: send 'Bearer KEY'"
        raise _unauthorized(msg)
    key = key.strip()
    if not key:
        msg = "missing API key after 'Bearer': send 'Authorization: Bearer KEY'"
        raise _unauthorized(msg)
    parsed = parse_key(key)
    if parsed is None:
        msg = "malformed API key"
        raise _unauthorized(msg)
    return parsed


def _actor(uss: Uss, row: KeyRecord | None, secret: str) -> Actor:
    if row is None or not verify_secret(secret, row.key_hash) or row.disabled:
        msg = "invalid or disabled API key"
        raise _unauthorized(msg)
    uss.quotas.take(row.id)  # requests per second (QuotaError: 429 with Retry-After)
    return Actor(id=row.id, name=row.name, role=row.role)


def authenticate(uss: Uss, authorization: str | None) -> Actor:
    """The operator whose key is in the ``Authorization`` header value (401 otherwise).

    May read storage (a key not in the cache): call it from a worker thread.

    Raises
    ------
    fastapi.HTTPException
        401, saying what is wrong: no header, another scheme than ``Bearer``, a malformed
        key, or a key that is unknown, wrong or disabled.
    StorageError
        The key had to be read from storage, which failed (503).
    """
    key_id, secret = _credentials(authorization)
    try:
        row = uss.operator_for_key(key_id)
    except SQLAlchemyError as exc:  # (before a body is read too: no route's handler yet)
        msg = f"storage failed ({exc.__class__.__name__}) while checking the key; try again"
        raise StorageError(msg) from exc
    return _actor(uss, row, secret)


def authenticate_cached(uss: Uss, authorization: str | None) -> Actor | None:
    """:func:`authenticate` from the key cache alone: ``None`` if storage must be read.

    It never waits, so the event loop calls it; a ``None`` leaves it to
    :func:`authenticate` in a worker thread. Raises as :func:`authenticate`.
    """
    key_id, secret = _credentials(authorization)
    found, row = uss.cached_operator_for_key(key_id)
    return _actor(uss, row, secret) if found else None


async def authenticated(uss: Uss, authorization: str | None) -> Actor:
    """:func:`authenticate`, in a worker thread only when the key is not in the cache."""
    actor = authenticate_cached(uss, authorization)
    if actor is None:
        actor = await anyio.to_thread.run_sync(authenticate, uss, authorization)
    return actor


async def caller(
    request: Request,
    uss: UssDep,
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Actor:
    """The operator whose key is in ``Authorization: Bearer KEY`` (401 otherwise).

    Requests with a body were authenticated before it was read (see
    :class:`skylanes.service._http.BodyGate`); others are here.
    """
    known = request.scope.get("state", {}).get("actor")
    if isinstance(known, Actor):
        return known
    return await authenticated(uss, request.headers.get("authorization"))


CallerDep = Annotated[Actor, Depends(caller)]


async def optional_caller(request: Request, uss: UssDep) -> Actor | None:
    """The operator whose valid key is in ``Authorization``, if any (``None`` otherwise)."""
    known = request.scope.get("state", {}).get("actor")
    if isinstance(known, Actor):
        return known
    try:
        return await authenticated(uss, request.headers.get("authorization"))
    except HTTPException:
        return None


OptionalCallerDep = Annotated[Actor | None, Depends(optional_caller)]


async def admin(actor: CallerDep) -> Actor:
    """The caller, who must be an admin (403 otherwise)."""
    if not actor.is_admin:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this needs the admin role")
    return actor


AdminDep = Annotated[Actor, Depends(admin)]


async def authority(actor: CallerDep) -> Actor:
    """The caller, who must be an authority or an admin (403 otherwise)."""
    if actor.role not in ("authority", "admin"):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this needs the authority or admin role")
    return actor


AuthorityDep = Annotated[Actor, Depends(authority)]


def utc(when: dt.datetime) -> dt.datetime:
    """``when`` as an aware UTC instant (SQLite hands stored instants back naive)."""
    return when.replace(tzinfo=dt.UTC) if when.tzinfo is None else when.astimezone(dt.UTC)


def _held_until(uss: Uss, row: Any) -> dict[str, Any] | None:  # noqa: ANN401
    if row.state != "ended":
        return uss.stamp(row.t_end)
    return None if row.held_until is None else uss.stamp(row.held_until)


def public_event(uss: Uss, event: Any, names: dict[int, str]) -> dict[str, Any]:  # noqa: ANN401
    """The ``EventPublic`` form of an audit-log row."""
    return {
        "id": event.id,
        "operation": event.operation_id,
        "operator": names.get(event.operator_id, "?"),
        "actor": None if event.actor_id is None else names.get(event.actor_id, "?"),
        "from_state": event.from_state,
        "to_state": event.to_state,
        "reason": event.reason,
        "step": None if event.step is None else uss.stamp(event.step),
        "trajectory_version": event.trajectory_version,
        "at": utc(event.at),
        "detail": getattr(event, "detail", None),
    }


def runs(values: list[Any]) -> list[list[Any]]:
    """``values`` as runs ``[value, count]`` of equal neighbours.

    >>> runs([4, 4, 4, 7, 4])
    [[4, 3], [7, 1], [4, 1]]
    """
    out: list[list[Any]] = []
    for v in values:
        if out and out[-1][0] == v:
            out[-1][1] += 1
        else:
            out.append([v, 1])
    return out


def public_operation(
    uss: Uss,
    row: Any,  # noqa: ANN401
    operator: str,
    *,
    trajectory: str = "full",
) -> dict[str, Any]:
    """The ``OperationPublic`` form of an operation row.

    ``trajectory``: ``full`` (a vertex and a ground flag per step), ``compact`` (runs of
    equal vertices and of equal ground flags: hovering and ground steps in one run each)
    or ``none`` (the departure, arrival and visits only).
    """
    path: dict[str, Any] = {"departure": uss.stamp(row.t0), "arrival": uss.stamp(row.t_end)}
    if trajectory == "full":
        path.update(vertices=row.vertices, ground=[bool(g) for g in row.ground])
    elif trajectory == "compact":
        path.update(
            vertex_runs=runs(row.vertices), ground_runs=runs([bool(g) for g in row.ground])
        )
    return {
        "id": row.id,
        "operator": operator,
        "kind": row.kind,
        "state": row.state,
        "end_reason": row.end_reason,
        "end": None if row.ended_step is None else uss.stamp(row.ended_step),
        "held_until": _held_until(uss, row),
        "trajectory_version": row.trajectory_version or 1,
        "trajectory": path,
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
