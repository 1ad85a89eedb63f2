"""``/uss/v1``: the ASTM F3548-21 USS-to-USS API (operational intents), for peer USSs.

Paths and bodies are the standard's (InterUSS's ``uas-standards`` types). Callers are
peer USSs with OAuth bearer JWTs (:mod:`skylanes.service._tokens`), not operators with
API keys. Errors are F3548's ``ErrorResponse`` (``{"message": ...}``): 400 for a bad
request, 401 for a missing or invalid token, 403 for a token without the scope, 404 for
an unknown intent.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any

from fastapi import APIRouter, Body, Depends, HTTPException, Path, Request, Response, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from uas_standards.astm.f3548.v21.constants import Scope

from skylanes.errors import InputError, SkylanesError
from skylanes.service._http import error_response
from skylanes.service._tokens import Peer

if TYPE_CHECKING:
    from collections.abc import Callable, Coroutine

    from skylanes.service._dss import Coordinator
    from skylanes.service._f3548 import F3548Desk

__all__ = ["router"]

_SC = Scope.StrategicCoordination.value
_CMSA = Scope.ConformanceMonitoringForSituationalAwareness.value


def _message(status_code: int, message: str, headers: dict[str, str] | None = None) -> Response:
    return JSONResponse({"message": message}, status_code=status_code, headers=headers)


class _F3548Route(APIRoute):
    """A route whose errors are F3548's ``ErrorResponse`` (bad input: 400, not 422)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def handle(request: Request) -> Response:
            try:
                return await handler(request)
            except RequestValidationError as exc:
                where = "; ".join(
                    f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg', '')}"
                    for e in exc.errors()
                )
                return _message(status.HTTP_400_BAD_REQUEST, f"bad request: {where}")
            except HTTPException as exc:
                return _message(exc.status_code, str(exc.detail), dict(exc.headers or {}))
            except InputError as exc:
                return _message(status.HTTP_400_BAD_REQUEST, str(exc))
            except SkylanesError as exc:
                answer = error_response(exc)  # (its status and Retry-After)
                headers = {k: v for k, v in answer.headers.items() if k == "retry-after"}
                if exc.http_status == status.HTTP_401_UNAUTHORIZED:
                    headers["WWW-Authenticate"] = "Bearer"
                return _message(answer.status_code, str(exc), headers)

        return handle


router = APIRouter(prefix="/uss/v1", tags=["F3548 USS-to-USS"], route_class=_F3548Route)

_bearer = HTTPBearer(
    auto_error=False, description="a peer USS's OAuth access token (an RS256 JWT)"
)

_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"description": "a bad request (ErrorResponse)"},
    401: {"description": "no valid access token (ErrorResponse)"},
    403: {"description": "the token lacks the scope (ErrorResponse)"},
}


def _desk(request: Request) -> F3548Desk:
    desk: F3548Desk = request.app.state.f3548
    return desk


def _peer(request: Request, scopes: tuple[str, ...]) -> Peer:
    return _desk(request).tokens.verify(request.headers.get("authorization"), scopes)


def _coordinating(
    request: Request,
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Peer:
    return _peer(request, (_SC, _CMSA))


def _notifying(
    request: Request,
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Peer:
    return _peer(request, (_SC,))


def _monitoring(
    request: Request,
    _credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Peer:
    return _peer(request, (_CMSA,))


CoordinatingPeer = Annotated[Peer, Depends(_coordinating)]
NotifyingPeer = Annotated[Peer, Depends(_notifying)]
MonitoringPeer = Annotated[Peer, Depends(_monitoring)]

_ENTITY = Path(description="the operational intent's entity id (a UUID)", max_length=64)


@router.get(
    "/operational_intents/{entityid}",
    responses={**_ERRORS, 404: {"description": "no such intent managed here"}},
    summary="An operational intent's details (GetOperationalIntentDetailsResponse)",
    operation_id="getOperationalIntentDetails",
)
def get_operational_intent_details(
    request: Request,
    _caller: CoordinatingPeer,
    entityid: Annotated[str, _ENTITY],
) -> Response:
    """The intent's reference and details: its volumes contain the operation's trajectory.

    Needs ``utm.strategic_coordination`` or ``utm.conformance_monitoring_sa``.
    """
    body = _desk(request).details(entityid)
    return Response(body, media_type="application/json")


@router.get(
    "/operational_intents/{entityid}/telemetry",
    responses={
        **_ERRORS,
        404: {"description": "no such intent managed here"},
        409: {"description": "the intent is not Nonconforming or Contingent"},
        412: {"description": "no position has been received yet"},
    },
    summary="The last position of an off-nominal intent's drone",
    operation_id="getOperationalIntentTelemetry",
)
def get_operational_intent_telemetry(
    request: Request,
    _caller: MonitoringPeer,
    entityid: Annotated[str, _ENTITY],
) -> Any:  # noqa: ANN401
    """The drone's last reported position (GetOperationalIntentTelemetryResponse).

    Needs ``utm.conformance_monitoring_sa``.
    """
    return _desk(request).telemetry(entityid)


@router.post(
    "/operational_intents",
    status_code=status.HTTP_204_NO_CONTENT,
    responses={**_ERRORS, 204: {"description": "taken"}},
    summary="A peer's operational intent changed (PutOperationalIntentDetailsParameters)",
    operation_id="notifyOperationalIntentDetailsChanged",
)
def notify_operational_intent_details_changed(
    request: Request,
    peer: NotifyingPeer,
    body: Annotated[dict[str, Any], Body(description="PutOperationalIntentDetailsParameters")],
) -> Response:
    """Block what the peer's intent covers (its volumes, rounded outwards), or lift it.

    Our approved operations that cross it are replanned at once, as for a zone; a
    notification without ``operational_intent`` lifts the peer's intent. Needs
    ``utm.strategic_coordination``.
    """
    dss: Coordinator | None = request.app.state.dss
    if dss is None:
        _desk(request).notify(peer.subject, body)
    else:  # (its OVN kept for our references' keys; ours that it rerouted updated)
        dss.took(peer.subject, body)
        dss.sync_quietly()
    return Response(status_code=status.HTTP_204_NO_CONTENT)
