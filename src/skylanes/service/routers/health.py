"""``/healthz`` and ``/metrics`` (Prometheus text)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Response, status
from prometheus_client import CONTENT_TYPE_LATEST

from skylanes.service.deps import OptionalCallerDep, UssDep
from skylanes.service.schemas import HealthPublic

__all__ = ["router"]

router = APIRouter(tags=["health"])


@router.get(
    "/healthz",
    response_model=HealthPublic,
    response_model_exclude_none=True,
    responses={503: {"description": "lagging: too far behind the shared log to approve"}},
)
def healthz(uss: UssDep, actor: OptionalCallerDep, response: Response) -> Any:  # noqa: ANN401
    """Liveness: ``ok``; with a valid key, also the present step and a few facts.

    With several servers on one PostgreSQL database, ``lagging`` (503) while this one is
    too far behind the shared log of changes to approve (a load balancer then sends the
    requests elsewhere); with a key, how far behind it is.
    """
    status_ = "ok"
    if uss.lagging:
        status_ = "lagging"
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    if actor is None:
        return {"status": status_}
    behind, lag_s = uss.lag()
    shared = uss.replica is not None
    return {
        "status": status_,
        "log_behind_changes": behind if shared else None,
        "log_lag_seconds": round(lag_s, 3) if shared else None,
        "now": uss.stamp(uss.now_step()),
        "operations_in_airspace": uss.operations_in_airspace,
        "hover": uss.settings.hover,
        "semantics": uss.settings.semantics,
        "step_seconds": uss.settings.step_seconds,
    }


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {"content": {"text/plain": {}}, "description": "Prometheus text format"},
        401: {"description": "no valid key (setting metrics=key)"},
        403: {"description": "the key is neither an authority's nor an admin's"},
        404: {"description": "not served here (setting metrics=off)"},
    },
    summary="Prometheus metrics",
)
def metrics(uss: UssDep, actor: OptionalCallerDep) -> Response:
    """Requests, approvals, rejections by reason, planning latency.

    By default it needs an authority's or an admin's key (``metrics=key``); ``public``
    serves it to anyone, ``off`` not at all (``metrics_port`` serves it on a listener of
    its own).
    """
    access = uss.settings.metrics
    if access == "off":
        raise HTTPException(status.HTTP_404_NOT_FOUND, "the metrics are not served here")
    if access == "key":
        if actor is None:
            raise HTTPException(
                status.HTTP_401_UNAUTHORIZED,
                "the metrics need an authority's or an admin's key",
                headers={"WWW-Authenticate": "Bearer"},
            )
        if not actor.sees_traffic:
            raise HTTPException(
                status.HTTP_403_FORBIDDEN, "the metrics need the authority or admin role"
            )
    return Response(uss.metrics.render(), media_type=CONTENT_TYPE_LATEST)
